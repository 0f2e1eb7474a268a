"""A new driver is one module: written here into a temporary directory that is made a
third-party package (on sys.path / PYTHONPATH, with a dist-info whose entry point of group
``agentd.drivers`` names it), without touching any file of the project. It is listed,
configurable (its own settings class: one key, bounded) and flown by real daemon processes.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from agentd.config.machine import MachineError, known_machine_keys, load_machine, write_machine_file
from drivers import base as registry
from fleetlib import MISSIONS, ROOT, LocalFleet

MODULE = '''
"""The ``warp`` driver: the kinematic plant, every command flown times ``scale``."""

import logging

import numpy as np

from agentd.control.keys import Float, key, settings
from drivers.kinematic import KinematicDriver, KinematicDriverSettings


@settings("driver.warp")
class WarpSettings:
    """Table ``[driver.warp]``: the kinematic plant with its commands scaled."""

    scale: Float = key(1.0, gt=0, le=2, doc="every command is flown times this")


class WarpDriver(KinematicDriver):
    name = "warp"
    settings_class = WarpSettings

    def __init__(self, settings, start_m, **kw):
        self.warp = settings
        super().__init__(KinematicDriverSettings(), start_m, **kw)
        logging.getLogger("agentd.driver.warp").info("warp driver, scale %s", settings.scale)

    def send_velocity(self, velocity_world_m_s, yaw_rate_rad_s=0.0):
        super().send_velocity(np.asarray(velocity_world_m_s, float) * self.warp.scale, yaw_rate_rad_s)
'''


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """The plugin package's directory, importable here and in the processes started."""
    pkg = tmp_path / "site"
    (pkg / "warp_plugin-0.1.dist-info").mkdir(parents=True)
    (pkg / "warp_plugin-0.1.dist-info" / "METADATA").write_text("Metadata-Version: 2.1\nName: warp-plugin\nVersion: 0.1\n")
    (pkg / "warp_plugin-0.1.dist-info" / "entry_points.txt").write_text("[agentd.drivers]\nwarp = warp_driver\n")
    (pkg / "warp_driver.py").write_text(textwrap.dedent(MODULE))
    monkeypatch.syspath_prepend(str(pkg))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(pkg), os.environ.get("PYTHONPATH")])))
    registry.refresh()
    yield pkg
    monkeypatch.undo()
    sys.modules.pop("warp_driver", None)
    registry.refresh()


def _machine(tmp_path: Path, table: str) -> Path:
    p = tmp_path / "m.toml"
    p.write_text(f'mission = "{MISSIONS / "swap-square-2.toml"}"\n[agent]\nid = "a1"\n[driver]\nname = "warp"\n{table}')
    return p


def test_a_new_driver_is_listed_and_configurable(plugin, tmp_path):
    assert "warp" in registry.known_drivers() and registry.driver_class("warp").__module__ == "warp_driver"
    assert "driver.warp.scale" in known_machine_keys()
    cfg = load_machine(_machine(tmp_path, "[driver.warp]\nscale = 1.5\n"))
    assert cfg.driver == "warp" and cfg.driver_settings["warp"].scale == 1.5
    assert load_machine(_machine(tmp_path, "")).driver_settings["warp"].scale == 1.0  # no table: its defaults
    for table, key, words in (("[driver.warp]\nscale = 5\n", "driver.warp.scale", "expected a number in (0, 2], found 5"),
                              ("[driver.warp]\nscale = \"x\"\n", "driver.warp.scale", "expected a number, found string 'x'"),
                              ("[driver.warp]\nscael = 1\n", "driver.warp.scael", "did you mean 'scale'")):
        path = _machine(tmp_path, table)
        with pytest.raises(MachineError) as e:
            load_machine(path)
        assert e.value.key == key and str(e.value).startswith(f"{path}: {key}: ") and words in e.value.message, str(e.value)


def test_the_lookup_by_name_imports_only_that_driver(plugin):
    code = ("import sys\nfrom drivers.base import driver_class\ndriver_class('warp')\n"
            "print(sorted(m for m in sys.modules if m.startswith('drivers.') or m.startswith('sim.plants')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    loaded = eval(out.stdout)  # the kinematic driver it wraps, nothing of the others
    assert "drivers.kinematic" in loaded and not {"drivers.dynamic", "drivers.mavlink", "drivers.bebop", "sim.plants.dynamic"} & set(loaded)
    out = subprocess.run([sys.executable, "-c", "from drivers.base import known_drivers; print(known_drivers())"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert "'warp'" in out.stdout, out.stderr


class WarpFleet(LocalFleet):
    def machine_file(self, agent_id: str, **daemon_over) -> Path:
        path = self.tmp / f"{agent_id}.toml"
        write_machine_file(path, mission_path=self.mission_file, agent_id=agent_id, driver="warp", connect=(self.endpoint,),
                           mode="client", daemon={**self.daemon_keys, **daemon_over}, log={"level": "info"},
                           driver_tables={"warp": {"scale": 1.0}})
        return path


@pytest.mark.alone  # two daemon processes and a router (tests/conftest.py)
@pytest.mark.timeout(60)
def test_a_new_driver_is_flown_by_real_daemons(plugin, tmp_path):
    fleet = WarpFleet(tmp_path, MISSIONS / "swap-square-2.toml", record=False)
    try:
        fleet.start()
        fleet.fly()
        assert fleet.wait_formation(20)["formation_reached"]
        for a in fleet.ids:
            assert "warp driver, scale 1.0" in fleet.daemons[a].text(), fleet.daemons[a].text()[-2000:]
        assert set(fleet.stop_daemons().values()) == {0}
    finally:
        fleet.close()
