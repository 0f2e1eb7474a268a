"""Machine files: the shipped examples, validation errors, overrides, paths, writing, docs."""

from __future__ import annotations

import dataclasses

import json
import os
import pickle
import re
import shutil
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import agentd.config.machine as machine
from agentd.config.machine import (
    MachineError,
    known_machine_keys,
    load_machine,
    machine_to_dict,
    write_machine_file,
)
from agentd.config.machine_settings import DaemonSettings, LogSettings, MachineConfig, ZenohSettings
from agentd.config.schema import Path as Path_
from agentd.control import keys
from drivers.kinematic import KinematicDriver, KinematicDriverSettings
from agentd.config.mission import MissionError, load_mission
from drivers import base as driver_registry
from drivers.base import known_drivers, settings_class

ROOT = Path(__file__).resolve().parents[1]
MACHINES_DIR = ROOT / "deploy" / "machines"
MACHINES = sorted(MACHINES_DIR.rglob("*.toml"))
MISSION = ROOT / "deploy" / "missions" / "formation-4-post.toml"
DOC = ROOT / "docs" / "reference" / "machine.md"  # the machine file reference page

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# --------------------------------------------------------------------------- shipped examples


def test_there_are_examples():
    assert [p.relative_to(MACHINES_DIR).as_posix() for p in MACHINES if p.parent.name == "post-4"] == [
        "post-4/a1.toml", "post-4/a2.toml", "post-4/a3.toml", "post-4/a4.toml"]


@pytest.mark.parametrize("path", MACHINES, ids=lambda p: p.relative_to(MACHINES_DIR).as_posix())
def test_every_machine_file_loads(path):
    cfg = load_machine(path)
    assert isinstance(cfg, MachineConfig)
    assert cfg.source == str(path)
    assert cfg.agent_id in cfg.mission.ids
    assert cfg.driver in cfg.driver_settings and cfg.driver in known_drivers()
    assert os.path.isabs(cfg.mission.source)
    json.dumps(machine_to_dict(cfg), allow_nan=False)  # strict JSON


def test_post_4_is_a_full_mesh_on_one_machine():
    cfgs = [load_machine(MACHINES_DIR / "post-4" / f"a{k}.toml") for k in range(1, 5)]
    mission = load_mission(MISSION)
    assert [c.agent_id for c in cfgs] == list(mission.ids)
    assert all(c.mission == mission and Path(c.mission.source) == MISSION for c in cfgs)
    listen = {c.agent_id: c.zenoh.listen for c in cfgs}
    assert listen == {f"a{k}": (f"tcp/127.0.0.1:{7450 + k}",) for k in range(1, 5)}
    links = set()
    for k, c in enumerate(cfgs, start=1):
        assert c.zenoh.connect == tuple(f"tcp/127.0.0.1:{7450 + j}" for j in range(1, k))
        assert c.zenoh.mode == "peer" and not c.zenoh.multicast_scouting
        assert c.driver == "kinematic" and c.driver_settings == {"kinematic": KinematicDriverSettings()}
        assert c.daemon == DaemonSettings(start="command") and c.log == LogSettings()
        for ep in c.zenoh.connect:
            links.add(frozenset((c.agent_id, f"a{int(ep.rsplit(':', 1)[1]) - 7450}")))
    assert len(links) == 6  # every pair once


# --------------------------------------------------------------------------- a base file

BASE = """\
mission = "../missions/post.toml"

[agent]
id = "a1"

[driver]
name = "kinematic"

[driver.kinematic]
tau_s = 0.0

[zenoh]
listen = ["tcp/127.0.0.1:7451"]
connect = ["tcp/127.0.0.1:7452"]

[daemon]
start = "command"

[log]
level = "info"
"""


@pytest.fixture
def fleet(tmp_path):
    """tmp/missions/post.toml (formation-4-post) and tmp/machines/ for machine files."""
    (tmp_path / "missions").mkdir()
    shutil.copy(MISSION, tmp_path / "missions" / "post.toml")
    (tmp_path / "machines").mkdir()
    return tmp_path


def write(fleet: Path, text: str, name: str = "m.toml") -> Path:
    p = fleet / "machines" / name
    p.write_text(text)
    return p


def edit(old: str, new: str, text: str = BASE) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def test_base_loads_with_defaults(fleet):
    path = write(fleet, BASE)
    cfg = load_machine(path)
    assert cfg.agent_id == "a1" and cfg.driver == "kinematic" and cfg.source == str(path)
    assert cfg.mission.source == str(fleet / "missions" / "post.toml")
    assert cfg.driver_settings == {"kinematic": KinematicDriverSettings()}
    assert cfg.zenoh == ZenohSettings(listen=("tcp/127.0.0.1:7451",), connect=("tcp/127.0.0.1:7452",))
    assert cfg.daemon == DaemonSettings() and cfg.log == LogSettings()


def test_minimal_file(fleet):
    cfg = load_machine(write(fleet, 'mission = "../missions/post.toml"\n[agent]\nid = "a2"\n'))
    assert cfg.agent_id == "a2" and cfg.driver == "kinematic"
    assert cfg.driver_settings == {"kinematic": KinematicDriverSettings()}  # the selected driver is always there
    assert cfg.zenoh == ZenohSettings()


def test_types_are_converted(fleet):
    text = edit("tau_s = 0.0", "tau_s = 1\nstart_m = [0, 1, 2]")
    text = edit('start = "command"', 'start = "now"\nstale_clearance_m = 1\ntick_offset_s = 0', text)
    cfg = load_machine(write(fleet, text))
    k = cfg.driver_settings["kinematic"]
    assert k.tau_s == 1.0 and type(k.tau_s) is float
    assert k.start_m == (0.0, 1.0, 2.0) and all(type(c) is float for c in k.start_m)
    assert type(cfg.daemon.stale_clearance_m) is float and type(cfg.daemon.tick_offset_s) is float
    assert type(cfg.zenoh.listen) is tuple


# --------------------------------------------------------------------------- bad input

BAD = [
    # (case id, text, key named, a word of the message)
    ("unknown table", BASE + "[zenho]\nlisten = []\n", "zenho", "'zenoh'"),
    ("key at the top that belongs in a table", "listen = []\n" + BASE, "listen", "[zenoh]"),
    ("unknown top-level key", "colour = 3\n" + BASE, "colour", "known here: mission, agent, driver"),
    ("unknown zenoh key", edit("[zenoh]", "[zenoh]\nlistn = []"), "zenoh.listn", "'listen'"),
    ("a number among the endpoints", edit('connect = ["tcp/127.0.0.1:7452"]', "connect = [1, 2]"), "zenoh.connect", "element 0 is an integer"),
    ("no mission", edit('mission = "../missions/post.toml"', ""), "mission", 'like mission = "../missions/'),
    ("misspelt mission", edit('mission = "', 'missin = "'), "missin", "did you mean 'mission'?"),
    ("unknown nested zenoh table", BASE + "[zenoh.extra]\nx = 1\n", "zenoh.extra", "unknown table"),
    ("key in the wrong table", edit('start = "command"', 'start = "command"\nlevel = "info"'), "daemon.level", "[log]"),
    ("unknown agent key", edit('id = "a1"', 'id = "a1"\nname = "x"'), "agent.name", "unknown key"),
    ("driver setting in [driver]", edit('name = "kinematic"', 'name = "kinematic"\ntau_s = 0.1'), "driver.tau_s", "[driver.kinematic]"),
    ("unknown driver key", edit('name = "kinematic"', 'name = "kinematic"\nspeed = 2'), "driver.speed", "kinematic"),
    ("unknown driver table", BASE + "[driver.mavlinkk]\nx = 1\n", "driver.mavlinkk", "known drivers: " + ", ".join(known_drivers())),
    ("unknown driver name", edit('name = "kinematic"', 'name = "kinematc"'), "driver.name", "'kinematic'"),
    ("driver name not a string", edit('name = "kinematic"', "name = 3"), "driver.name", "string"),
    ("driver table not a table", edit("[driver.kinematic]\ntau_s = 0.0\n", "").replace('name = "kinematic"', 'name = "kinematic"\nkinematic = 3'),
     "driver.kinematic", "table"),
    ("driver not a table", 'driver = "kinematic"\n' + edit('[driver]\nname = "kinematic"\n\n[driver.kinematic]\ntau_s = 0.0\n', ""), "driver", "table"),
    ("agent not a table", 'agent = "a1"\n' + edit('[agent]\nid = "a1"\n', ""), "agent", "table"),
    ("zenoh not a table", "zenoh = [1]\n" + edit('[zenoh]\nlisten = ["tcp/127.0.0.1:7451"]\nconnect = ["tcp/127.0.0.1:7452"]\n', ""), "zenoh", "table"),
    ("missing mission", edit('mission = "../missions/post.toml"\n', ""), "mission", "required"),
    ("mission not a string", edit('mission = "../missions/post.toml"', "mission = 5"), "mission", "path"),
    ("empty mission", edit('mission = "../missions/post.toml"', 'mission = ""'), "mission", "non-empty"),
    ("mission as a table", edit('mission = "../missions/post.toml"\n', "") + '[mission]\nname = "x"\n', "mission", "mission file"),
    ("no such mission file", edit("post.toml", "nope.toml"), "mission", "no such mission file"),
    ("mission is a directory", edit("../missions/post.toml", "../missions"), "mission", "directory"),
    ("a mission table in a machine file", BASE + "[controller]\nT = 0.01\n", "controller", "mission file"),
    ("[[agents]] in a machine file", BASE + '[[agents]]\nid = "a1"\n', "agents", "mission file"),
    ("[agents] for [agent]", edit("[agent]", "[agents]"), "agents", "'agent'"),
    ("missing agent id", edit('id = "a1"\n', ""), "agent.id", "a1, a2, a3, a4"),
    ("agent id not in the mission", edit('id = "a1"', 'id = "a9"'), "agent.id", "(ids: a1, a2, a3, a4)"),
    ("agent id misspelt", edit('id = "a1"', 'id = "A1"'), "agent.id", "did you mean 'a1'"),
    ("agent id with a slash", edit('id = "a1"', 'id = "a/1"'), "agent.id", "characters"),
    ("agent id not a string", edit('id = "a1"', "id = 1"), "agent.id", "string"),
    ("listen a string", edit('listen = ["tcp/127.0.0.1:7451"]', 'listen = "tcp/127.0.0.1:7451"'), "zenoh.listen", "for one entry"),
    ("listen bad endpoint", edit("tcp/127.0.0.1:7451", "tcp/127.0.0.1"), "zenoh.listen", "endpoint"),
    ("listen bad protocol", edit("tcp/127.0.0.1:7451", "http/127.0.0.1:7451"), "zenoh.listen", "protocols"),
    ("listen port too big", edit("tcp/127.0.0.1:7451", "tcp/127.0.0.1:70000"), "zenoh.listen", "endpoint"),
    ("listen non-ASCII port", edit("tcp/127.0.0.1:7451", "tcp/127.0.0.1:7²"), "zenoh.listen", "endpoint"),
    ("listen element not a string", edit('listen = ["tcp/127.0.0.1:7451"]', "listen = [7451]"), "zenoh.listen", "element 0"),
    ("listen twice", edit('listen = ["tcp/127.0.0.1:7451"]', 'listen = ["tcp/127.0.0.1:7451", "tcp/127.0.0.1:7451"]'), "zenoh.listen", "twice"),
    ("connect to itself", edit("tcp/127.0.0.1:7452", "tcp/127.0.0.1:7451"), "zenoh.connect", "itself"),
    ("connect bad endpoint", edit("tcp/127.0.0.1:7452", "tcp/:7452"), "zenoh.connect", "endpoint"),
    ("client without a router", edit('connect = ["tcp/127.0.0.1:7452"]', 'mode = "client"'), "zenoh.connect", "router"),
    ("bad mode", edit("[zenoh]", '[zenoh]\nmode = "server"'), "zenoh.mode", "'peer'"),
    ("lease too short", edit("[zenoh]", "[zenoh]\nlease_s = 0.01"), "zenoh.lease_s", ">= 0.1"),
    ("lease a string", edit("[zenoh]", '[zenoh]\nlease_s = "3"'), "zenoh.lease_s", "number"),
    ("lease nan", edit("[zenoh]", "[zenoh]\nlease_s = nan"), "zenoh.lease_s", "finite"),
    ("lease inf", edit("[zenoh]", "[zenoh]\nlease_s = inf"), "zenoh.lease_s", "finite"),
    ("lease huge integer", edit("[zenoh]", "[zenoh]\nlease_s = " + "9" * 400), "zenoh.lease_s", "finite"),
    ("lease bool", edit("[zenoh]", "[zenoh]\nlease_s = true"), "zenoh.lease_s", "number"),
    ("connect timeout zero", edit("[zenoh]", "[zenoh]\nconnect_timeout_s = 0"), "zenoh.connect_timeout_s", "> 0"),
    ("gossip an integer", edit("[zenoh]", "[zenoh]\ngossip = 1"), "zenoh.gossip", "boolean"),
    ("multicast a string", edit("[zenoh]", '[zenoh]\nmulticast_scouting = "yes"'), "zenoh.multicast_scouting", "boolean"),
    ("bad start", edit('start = "command"', 'start = "later"'), "daemon.start", "'command'"),
    ("start misspelt", edit('start = "command"', 'start = "comand"'), "daemon.start", "did you mean 'command'"),
    ("stale limit zero", edit("[daemon]", "[daemon]\nstale_limit_ticks = 0"), "daemon.stale_limit_ticks", ">= 1"),
    ("stale limit float", edit("[daemon]", "[daemon]\nstale_limit_ticks = 5.0"), "daemon.stale_limit_ticks", "without a decimal point"),
    ("stale limit bool", edit("[daemon]", "[daemon]\nstale_limit_ticks = true"), "daemon.stale_limit_ticks", "integer"),
    ("stale policy land", edit("[daemon]", '[daemon]\nstale_policy = "land"'), "daemon.stale_policy", "'obstacle', 'hold'"),
    ("lost policy", edit("[daemon]", '[daemon]\nlost_policy = "panic"'), "daemon.lost_policy", "'land'"),
    ("unhealthy policy", edit("[daemon]", '[daemon]\nunhealthy_policy = "obstacle"'), "daemon.unhealthy_policy", "'hold', 'land'"),
    ("negative clearance", edit("[daemon]", "[daemon]\nstale_clearance_m = -0.1"), "daemon.stale_clearance_m", ">= 0"),
    ("status period zero", edit("[daemon]", "[daemon]\nstatus_period_s = 0"), "daemon.status_period_s", "> 0"),
    ("negative tick offset", edit("[daemon]", "[daemon]\ntick_offset_s = -0.001"), "daemon.tick_offset_s", ">= 0"),
    ("tick offset of a whole period", edit("[daemon]", "[daemon]\ntick_offset_s = 0.01"), "daemon.tick_offset_s", "controller.T"),
    ("bad log level", edit('level = "info"', 'level = "verbose"'), "log.level", "'debug'"),
    ("log file not a string", edit('level = "info"', 'level = "info"\nfile = 3'), "log.file", "string"),
    ("record with a NUL", edit('level = "info"', 'level = "info"\nrecord = "a\\u0000b"'), "log.record", "NUL"),
    ("negative tau", edit("tau_s = 0.0", "tau_s = -1.0"), "driver.kinematic.tau_s", ">= 0"),
    ("unknown kinematic key", edit("tau_s = 0.0", "tau_s = 0.0\nstart = [0, 0, 1]"), "driver.kinematic.start", "'start_m'"),
    ("short start", edit("tau_s = 0.0", "tau_s = 0.0\nstart_m = [0.0, 0.0]"), "driver.kinematic.start_m", "3"),
    ("nan start", edit("tau_s = 0.0", "tau_s = 0.0\nstart_m = [0.0, nan, 1.0]"), "driver.kinematic.start_m", "element 1"),
    ("string in start", edit("tau_s = 0.0", 'tau_s = 0.0\nstart_m = [0.0, "a", 1.0]'), "driver.kinematic.start_m", "element 1"),
    ("start a string", edit("tau_s = 0.0", 'tau_s = 0.0\nstart_m = "x"'), "driver.kinematic.start_m", "array"),
    ("state file a bool", edit("tau_s = 0.0", "tau_s = 0.0\nstate_file = true"), "driver.kinematic.state_file", "string"),
]


@pytest.mark.parametrize("case, text, key, word", BAD, ids=[c[0] for c in BAD])
def test_bad_input_names_the_file_and_the_key(fleet, case, text, key, word):
    path = write(fleet, text)
    with pytest.raises(MachineError) as info:
        load_machine(path)
    e = info.value
    assert (e.source, e.key) == (str(path), key)
    assert str(e) == f"{path}: {key}: {e.message}"
    assert word in e.message


def test_toml_syntax_error_gives_the_line(fleet):
    path = write(fleet, edit('id = "a1"', 'id "a1"'))
    with pytest.raises(MachineError) as info:
        load_machine(path)
    assert info.value.key == "" and str(info.value).startswith(f"{path}: TOML syntax error at line 4")


def test_file_level_problems(fleet, tmp_path):
    missing = fleet / "machines" / "nope.toml"
    with pytest.raises(MachineError) as info:
        load_machine(missing)
    assert str(info.value) == f"{missing}: no such machine file"
    with pytest.raises(MachineError, match="is a directory, not a machine file"):
        load_machine(fleet / "machines")
    binary = fleet / "machines" / "bin.toml"
    binary.write_bytes(b'mission = "\xff"\n')
    with pytest.raises(MachineError, match="not UTF-8"):
        load_machine(binary)
    deep = write(fleet, "x = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(MachineError, match="nested too deeply"):
        load_machine(deep)
    with pytest.raises(MachineError, match="expected the path"):
        load_machine(None)  # type: ignore[arg-type]
    with pytest.raises(MachineError):
        load_machine(str(fleet / "machines" / "a\0b.toml"))


def test_a_mission_file_given_as_machine_file():
    with pytest.raises(MachineError) as info:
        load_machine(MISSION)
    assert info.value.source == str(MISSION) and info.value.key in ("mission", "controller")
    assert "belongs in a mission file" in info.value.message


def test_an_error_inside_the_mission_stays_a_mission_error(fleet):
    mission = fleet / "missions" / "post.toml"
    mission.write_text(mission.read_text().replace("Hu = 10", "Hu = 20"))
    with pytest.raises(MissionError) as info:
        load_machine(write(fleet, BASE))
    assert not isinstance(info.value, MachineError)
    assert info.value.source == str(mission) and info.value.key == "controller.Hu"


def test_mission_overrides_go_to_the_mission(fleet):
    path = write(fleet, BASE)
    cfg = load_machine(path, mission_overrides=["controller.Hp=20", "avoidance.mode=soft"])
    assert cfg.mission.mpc.controller.Hp == 20 and cfg.mission.mpc.avoidance.mode == "soft"
    with pytest.raises(MissionError) as info:
        load_machine(path, mission_overrides=["controller.Hp=0"])
    assert info.value.key == "controller.Hp" and "controller.Hp=0" in str(info.value)
    assert info.value.source == str(fleet / "missions" / "post.toml")


def test_machine_error_is_a_value_error_and_pickles():
    e = MachineError("m.toml", "zenoh.listen", "expected an endpoint")
    assert isinstance(e, ValueError) and not isinstance(e, MissionError)
    assert str(e) == "m.toml: zenoh.listen: expected an endpoint"
    assert str(MachineError("m.toml", "", "no such machine file")) == "m.toml: no such machine file"
    back = pickle.loads(pickle.dumps(e))
    assert (back.source, back.key, back.message, str(back)) == (e.source, e.key, e.message, str(e))


# --------------------------------------------------------------------------- overrides


def test_overrides(fleet):
    path = write(fleet, BASE)
    cfg = load_machine(path, overrides=[
        'zenoh.listen=["tcp/127.0.0.1:7000"]',
        "zenoh.connect=[]",
        "zenoh.lease_s = 1",
        "daemon.start=now",
        "daemon.tick_offset_s=0.005",
        "driver.kinematic.tau_s=0.1",
        "driver.kinematic.start_m=[1, 2, 3]",
        "agent.id=a3",
        "log.level=debug",
        "log.file=logs/a3.log",
    ])
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7000",) and cfg.zenoh.connect == () and cfg.zenoh.lease_s == 1.0
    assert cfg.daemon.start == "now" and cfg.daemon.tick_offset_s == 0.005
    assert cfg.driver_settings["kinematic"] == KinematicDriverSettings(tau_s=0.1, start_m=(1.0, 2.0, 3.0))
    assert cfg.agent_id == "a3" and cfg.log.level == "debug"
    assert cfg.log.file == str(fleet / "machines" / "logs" / "a3.log")  # relative to the machine file


def test_overrides_create_tables_and_replace_them(fleet):
    path = write(fleet, 'mission = "../missions/post.toml"\n')
    cfg = load_machine(path, overrides=["agent.id=a2", 'zenoh={listen=["tcp/127.0.0.1:7001"], gossip=false}',
                                        f"mission={fleet / 'missions' / 'post.toml'}"])
    assert cfg.agent_id == "a2" and cfg.zenoh == ZenohSettings(listen=("tcp/127.0.0.1:7001",), gossip=False)
    assert load_machine(path, overrides="agent.id=a4").agent_id == "a4"  # one string is one override


@pytest.mark.parametrize("override, key, word", [
    ("zenoh.listn=[]", "zenoh.listn", "'listen'"),
    ("zenho.listen=[]", "zenho.listen", "'zenoh'"),
    ("driver.warp.port=3", "driver.warp.port", "known drivers: " + ", ".join(known_drivers())),
    ("driver.kinematic.tauu=1", "driver.kinematic.tauu", "'tau_s'"),
    ("zenoh.listen.x=1", "zenoh.listen.x", "not a table"),
    ("mission.name=x", "mission.name", "not a table"),
    ("nonsense=1", "nonsense", "unknown key"),
    ("zenoh..listen=[]", "zenoh..listen", "dotted.key=value"),
    ("=3", "", "dotted.key=value"),
])
def test_override_of_an_unknown_key_names_it(fleet, override, key, word):
    path = write(fleet, BASE)
    with pytest.raises(MachineError) as info:
        load_machine(path, overrides=[override])
    e = info.value
    assert (e.source, e.key) == (str(path), key) and word in e.message
    assert override in e.message


def test_malformed_override(fleet):
    with pytest.raises(MachineError, match="dotted.key=value"):
        load_machine(write(fleet, BASE), overrides=["daemon.start"])


@pytest.mark.parametrize("override, key", [
    ("daemon.start=later", "daemon.start"),
    ('zenoh.listen=["tcp/x"]', "zenoh.listen"),
    ("zenoh.listen=tcp/127.0.0.1:7000", "zenoh.listen"),
    ("driver.kinematic.tau_s=-1", "driver.kinematic.tau_s"),
    ("driver.name=bebop9", "driver.name"),
    ("agent.id=a7", "agent.id"),
    ("zenoh=3", "zenoh"),
    ("daemon.tick_offset_s=0.5", "daemon.tick_offset_s"),
    ("mission=nope.toml", "mission"),
])
def test_bad_value_through_an_override_names_the_key(fleet, override, key):
    path = write(fleet, BASE)
    with pytest.raises(MachineError) as info:
        load_machine(path, overrides=[override])
    e = info.value
    assert (e.source, e.key) == (str(path), key)
    assert e.message.endswith(f"(set by override {override!r})")


def test_an_error_caused_by_an_override_elsewhere_is_still_named(fleet):
    path = write(fleet, edit('connect = ["tcp/127.0.0.1:7452"]\n', ""))
    with pytest.raises(MachineError) as info:
        load_machine(path, overrides=["zenoh.mode=client"])
    assert info.value.key == "zenoh.connect" and "router" in info.value.message


# --------------------------------------------------------------------------- --id and --driver


@keys.settings("driver.fake")
class FakeDriverSettings:
    """A driver made up for the tests."""

    port: keys.Int = keys.key(14550, ge=1, le=65535)
    address: keys.Str = keys.key("udp://:14550")
    params_file: Path_ = keys.key("")
    gains: keys.Floats = keys.key(())
    mode: keys.Str = keys.key("offboard")


class FakeDriver(KinematicDriver):
    name = "fake"
    settings_class = FakeDriverSettings


@pytest.fixture
def fake_driver(monkeypatch):
    """The registry as if a module defined FakeDriver (tests/test_driver_plugin.py adds a real one)."""
    known_drivers()
    monkeypatch.setitem(driver_registry._found, "fake", FakeDriver)
    return FakeDriverSettings


def test_id_wins_over_the_file_and_the_overrides(fleet):
    path = write(fleet, BASE)
    assert load_machine(path, agent_id="a2").agent_id == "a2"
    assert load_machine(path, agent_id="a4", overrides=["agent.id=a3"]).agent_id == "a4"
    cfg = load_machine(write(fleet, edit('id = "a1"\n', "")), agent_id="a3")  # a file without an id
    assert cfg.agent_id == "a3"
    with pytest.raises(MachineError) as info:
        load_machine(path, agent_id="a9")
    assert info.value.key == "agent.id" and "(from --id)" in info.value.message and "a1, a2, a3, a4" in info.value.message
    with pytest.raises(MachineError, match=r"agent\.id: expected 1 to 64"):
        load_machine(path, agent_id="a 1")
    with pytest.raises(MachineError, match=r"agent\.id: expected an agent id"):
        load_machine(path, agent_id=3)  # type: ignore[arg-type]


def test_driver_wins_over_the_file(fleet, fake_driver):
    text = BASE + '\n[driver.fake]\nport = 14551\nparams_file = "params/px4.params"\ngains = [1, 2.5]\n'
    path = write(fleet, text)
    cfg = load_machine(path)
    assert cfg.driver == "kinematic" and set(cfg.driver_settings) == {"kinematic", "fake"}
    fake = cfg.driver_settings["fake"]
    assert fake == FakeDriverSettings(port=14551, params_file=str(fleet / "machines" / "params" / "px4.params"), gains=(1.0, 2.5))
    assert fake.address == "udp://:14550"  # not a path: not resolved
    cfg = load_machine(path, driver="fake")
    assert cfg.driver == "fake" and cfg.driver_settings["fake"] == fake
    cfg = load_machine(write(fleet, BASE, "plain.toml"), driver="fake")  # no [driver.fake]: its defaults
    assert cfg.driver_settings == {"kinematic": KinematicDriverSettings(), "fake": FakeDriverSettings()}
    assert load_machine(path, driver="kinematic", overrides=["driver.name=fake"]).driver == "kinematic"
    assert "driver.fake.params_file" in known_machine_keys()


def test_a_table_of_another_driver_is_still_checked(fleet, fake_driver):
    path = write(fleet, BASE + "\n[driver.fake]\nport = 0\n")
    with pytest.raises(MachineError) as info:
        load_machine(path)
    assert info.value.key == "driver.fake.port" and "in [1, 65535]" in info.value.message
    path = write(fleet, BASE + "\n[driver.fake]\nprot = 1\n")
    with pytest.raises(MachineError, match=r"driver\.fake\.prot: unknown key; did you mean 'port'"):
        load_machine(path)


def test_unknown_driver_lists_the_known_ones(fleet, fake_driver):
    path = write(fleet, BASE)
    with pytest.raises(MachineError) as info:
        load_machine(path, driver="warp")
    e = info.value
    assert e.key == "driver.name" and "(from --driver)" in e.message
    assert f"known drivers: {', '.join(known_drivers())}" in e.message and "fake" in e.message
    with pytest.raises(MachineError, match=r"driver\.name: expected a driver name"):
        load_machine(path, driver=5)  # type: ignore[arg-type]
    with pytest.raises(MachineError, match=r"driver\.warp: unknown driver 'warp'"):
        load_machine(write(fleet, BASE + "[driver.warp]\nx = 1\n"))


def test_registry_mistakes_are_programming_errors(monkeypatch):
    known_drivers()
    monkeypatch.setitem(driver_registry._found, "name", KinematicDriver)  # "name" is the key of [driver]
    with pytest.raises(TypeError, match="cannot be a driver name"):
        known_machine_keys()
    monkeypatch.delitem(driver_registry._found, "name")

    @dataclass(frozen=True)
    class Odd:
        table: dict = None  # type: ignore[assignment]

    class OddDriver(KinematicDriver):
        name, settings_class = "odd", Odd

    monkeypatch.setitem(driver_registry._found, "odd", OddDriver)
    with pytest.raises(TypeError, match="agentd.control.keys.settings"):
        known_machine_keys()


# --------------------------------------------------------------------------- paths


def test_relative_paths_are_resolved_from_the_machine_file(fleet, monkeypatch):
    text = edit("tau_s = 0.0", 'tau_s = 0.0\nstate_file = "state/a1.json"')
    text = edit('level = "info"', 'level = "info"\nfile = "../logs/./a1.log"\nrecord = "/var/rec/fleet.mcap"', text)
    write(fleet, text)
    monkeypatch.chdir(fleet / "missions")  # the current directory does not matter
    cfg = load_machine(Path("..") / "machines" / "m.toml")
    assert cfg.source == os.path.join("..", "machines", "m.toml")
    assert cfg.mission.source == str(fleet / "missions" / "post.toml")
    assert cfg.driver_settings["kinematic"].state_file == str(fleet / "machines" / "state" / "a1.json")
    assert cfg.log.file == str(fleet / "logs" / "a1.log")
    assert cfg.log.record == "/var/rec/fleet.mcap"


def test_home_is_expanded_and_empty_paths_stay_empty(fleet, monkeypatch):
    monkeypatch.setenv("HOME", str(fleet))
    cfg = load_machine(write(fleet, edit('level = "info"', 'level = "info"\nfile = "~/a1.log"')))
    assert cfg.log.file == str(fleet / "a1.log") and cfg.log.record == ""
    assert cfg.driver_settings["kinematic"].state_file == ""


def test_absolute_mission_path(fleet):
    cfg = load_machine(write(fleet, edit("../missions/post.toml", str(MISSION).replace("\\", "\\\\"))))
    assert cfg.mission.source == str(MISSION)


# --------------------------------------------------------------------------- to dict, keys


def _leaves(d, prefix=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield prefix + k


def test_machine_to_dict_covers_every_known_key(fleet, fake_driver):
    tables = "".join(f"[driver.{n}]\n" for n in known_drivers() if n != "kinematic")
    cfg = load_machine(write(fleet, BASE + tables))
    d = machine_to_dict(cfg)
    assert sorted(_leaves(d)) == sorted(known_machine_keys())
    assert d["mission"] == str(fleet / "missions" / "post.toml") and d["agent"] == {"id": "a1"}
    assert d["zenoh"]["listen"] == ["tcp/127.0.0.1:7451"] and d["driver"]["kinematic"]["start_m"] is None
    assert json.loads(json.dumps(d, allow_nan=False)) == d


def test_known_keys_follow_the_dataclasses():
    keys = known_machine_keys()
    assert keys[:3] == ["mission", "agent.id", "driver.name"]
    assert len(keys) == len(set(keys))
    for table, cls in [("zenoh", ZenohSettings), ("daemon", DaemonSettings), ("log", LogSettings),
                       ("driver.kinematic", KinematicDriverSettings)]:
        assert [k for k in keys if k.rpartition(".")[0] == table] == [f"{table}.{f}" for f in cls.__dataclass_fields__]


# --------------------------------------------------------------------------- writing


def _write_from_dict(path: Path, d: dict) -> None:
    write_machine_file(
        path, mission_path=d["mission"], agent_id=d["agent"]["id"], driver=d["driver"]["name"],
        listen=d["zenoh"]["listen"], connect=d["zenoh"]["connect"], mode=d["zenoh"]["mode"],
        zenoh={k: v for k, v in d["zenoh"].items() if k not in ("mode", "listen", "connect")},
        daemon=d["daemon"], log=d["log"],
        driver_tables={k: v for k, v in d["driver"].items() if k != "name"},
    )


@pytest.mark.parametrize("path", MACHINES, ids=lambda p: p.relative_to(MACHINES_DIR).as_posix())
def test_writing_the_resolved_examples_gives_the_same_config(path, tmp_path):
    cfg = load_machine(path)
    out = tmp_path / "deep" / "again.toml"
    out.parent.mkdir()
    _write_from_dict(out, machine_to_dict(cfg))
    again = load_machine(out)
    assert again == MachineConfig(**{**cfg.__dict__, "source": str(out)})


def test_write_machine_file_basic(fleet, monkeypatch):
    monkeypatch.chdir(fleet)
    out = fleet / "gen" / "a2.toml"
    out.parent.mkdir()
    write_machine_file(out, mission_path="missions/post.toml", agent_id="a2",
                       listen=["tcp/127.0.0.1:7452"], connect=("tcp/127.0.0.1:7451",),
                       daemon={"start": "now", "stale_limit_ticks": 3}, log={"file": "logs/a2.log", "level": "debug"},
                       driver_tables={"kinematic": {"tau_s": 0.05, "start_m": (1, 2, 3), "state_file": "s.json"}})
    text = out.read_text()
    assert text.startswith("# Machine file of agent a2") and 'mission = "' + str(fleet / "missions" / "post.toml") in text
    assert not [p for p in out.parent.iterdir() if p != out]  # no temporary file left behind
    cfg = load_machine(out)
    assert cfg.agent_id == "a2" and cfg.mission.source == str(fleet / "missions" / "post.toml")
    assert cfg.zenoh == ZenohSettings(listen=("tcp/127.0.0.1:7452",), connect=("tcp/127.0.0.1:7451",))
    assert cfg.daemon == DaemonSettings(start="now", stale_limit_ticks=3)
    assert cfg.log == LogSettings(level="debug", file=str(fleet / "logs" / "a2.log"))  # from the current directory
    assert cfg.driver_settings["kinematic"] == KinematicDriverSettings(0.05, (1.0, 2.0, 3.0), str(fleet / "s.json"))


@pytest.mark.parametrize("kwargs, key", [
    (dict(agent_id="a 1"), "agent.id"),
    (dict(agent_id=None), "agent.id"),
    (dict(listen=["tcp/x"]), "zenoh.listen"),
    (dict(listen=["tcp/127.0.0.1:1"], connect=["tcp/127.0.0.1:1"]), "zenoh.connect"),
    (dict(mode="client"), "zenoh.connect"),
    (dict(driver="warp"), "driver.name"),
    (dict(driver_tables={"warp": {}}), "driver.warp"),
    (dict(daemon={"start": "soon"}), "daemon.start"),
    (dict(daemon={"sart": "now"}), "daemon.sart"),
    (dict(daemon={"stale_limit_ticks": None, "start": object()}), "daemon.start"),
    (dict(log={"level": 3}), "log.level"),
    (dict(log={"file": "a\ud800b"}), "log.file"),
    (dict(zenoh={"lease_s": float("nan")}), "zenoh.lease_s"),
    (dict(zenoh={"listen": []}), "zenoh.listen"),
    (dict(daemon={"stale_limit_ticks": 2**70}), "daemon.stale_limit_ticks"),
    (dict(mission_path=""), "mission"),
    (dict(mission_path=None), "mission"),
    (dict(agent_id="a\x00\x1b\n"), "agent.id"),  # no control characters reach the header comment
    (dict(listen="tcp/127.0.0.1:7451"), "zenoh.listen"),
    (dict(connect=5), "zenoh.connect"),
    (dict(daemon=[("start", "now")]), "daemon"),
    (dict(driver_tables=["kinematic"]), "driver"),
])
def test_write_machine_file_refuses_bad_settings(tmp_path, kwargs, key):
    out = tmp_path / "bad.toml"
    args = dict(mission_path=MISSION, agent_id="a1")
    args.update(kwargs)
    with pytest.raises(MachineError) as info:
        write_machine_file(out, **args)
    assert (info.value.source, info.value.key) == (str(out), key)
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_write_machine_file_replaces_an_existing_file(tmp_path):
    out = tmp_path / "a1.toml"
    out.write_text("old")
    write_machine_file(out, mission_path=MISSION, agent_id="a1")
    assert load_machine(out).agent_id == "a1"
    write_machine_file(out, mission_path=MISSION, agent_id="a4", listen=["tcp/127.0.0.1:9"])
    assert load_machine(out).agent_id == "a4" and sorted(tmp_path.iterdir()) == [out]


_fin = st.floats(allow_nan=False, allow_infinity=False)
_name_text = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="/\0"), min_size=1, max_size=12).filter(
    lambda s: s not in (".", ".."))
_port = st.integers(0, 65535)
_host = st.sampled_from(["127.0.0.1", "localhost", "[::1]", "0.0.0.0", "drone-7.local"])
_endpoint = st.builds(lambda proto, host, port: f"{proto}/{host}:{port}", st.sampled_from(["tcp", "udp", "tls", "quic"]), _host, _port)
_SETTINGS = dict(
    agent=st.sampled_from(["a1", "a2", "a3", "a4"]),
    eps=st.lists(_endpoint, unique=True, max_size=6),
    split=st.integers(0, 6),
    zen=st.fixed_dictionaries({}, optional={
        "multicast_scouting": st.booleans(), "gossip": st.booleans(), "lease_s": st.floats(0.1, 1e6),
        "connect_timeout_s": st.floats(1e-3, 1e6)}),
    daemon=st.fixed_dictionaries({}, optional={
        "start": st.sampled_from(["command", "now"]), "stale_limit_ticks": st.integers(1, 2**63 - 1),
        "stale_policy": st.sampled_from(["obstacle", "hold"]), "stale_clearance_m": st.floats(0, 1e9),
        "lost_policy": st.sampled_from(["obstacle", "hold", "land"]), "unhealthy_policy": st.sampled_from(["hold", "land"]),
        "status_period_s": st.floats(1e-6, 1e6), "tick_offset_s": st.floats(0, 0.01, exclude_max=True)}),
    log=st.fixed_dictionaries({}, optional={
        "level": st.sampled_from(["debug", "info", "warning", "error"]), "file": _name_text, "record": _name_text}),
    kin=st.fixed_dictionaries({}, optional={
        "tau_s": st.floats(0, 1e9), "start_m": st.tuples(_fin, _fin, _fin), "state_file": _name_text}),
)


def test_write_then_load_gives_back_what_was_written(tmp_path):
    """Property: whatever valid settings are written are read back unchanged (paths with
    quotes, backslashes, control characters and non-ASCII text included)."""

    @FAST  # an inner function: hypothesis examples cannot take function-scoped fixtures
    @given(**_SETTINGS)
    def check(agent, eps, split, zen, daemon, log, kin):
        listen, connect = eps[:split], eps[split:]
        base = tmp_path / "files"
        log = {k: (str(base / v) if k in ("file", "record") else v) for k, v in log.items()}
        kin = {k: (str(base / v) if k == "state_file" else v) for k, v in kin.items()}
        out = tmp_path / "m.toml"
        write_machine_file(out, mission_path=MISSION, agent_id=agent, listen=listen, connect=connect, zenoh=zen,
                           daemon=daemon, log=log, driver_tables={"kinematic": kin})
        cfg = load_machine(out)
        assert cfg.agent_id == agent and cfg.mission.source == str(MISSION)
        assert cfg.zenoh == ZenohSettings(listen=tuple(listen), connect=tuple(connect), **zen)
        assert cfg.daemon == DaemonSettings(**daemon)
        assert cfg.log == LogSettings(**log)
        assert cfg.driver_settings == {"kinematic": KinematicDriverSettings(**kin)}

    check()


_scalar = (st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.floats(allow_nan=False)
           | st.text(st.characters(blacklist_categories=("Cs",)), max_size=10))
_value = _scalar | st.lists(_scalar, max_size=4)
_keys = st.text(st.characters(blacklist_categories=("Cs",)), max_size=6)
_tables = st.recursive(st.dictionaries(_keys, _value, max_size=4),
                       lambda inner: st.dictionaries(_keys, _value | inner, max_size=4), max_leaves=12)


@settings(max_examples=300, deadline=None)
@given(_tables)
def test_the_toml_emitter_round_trips(data):
    assert tomllib.loads(machine._toml_text(data, "a header\n\nwith two lines")) == data


def test_the_toml_emitter_escapes_strings():
    tricky = 'quote " backslash \\ tab \t newline \n cr \r nul \0 del \x7f bell \x07 unicode é ✈ \U0001F681 \u2028'
    data = {"a b": {"c.d": tricky, "": [tricky, 1, -0.0, 1e300, 5e-324, float("inf")]}, "k": True}
    assert tomllib.loads(machine._toml_text(data)) == data


# --------------------------------------------------------------------------- robustness


_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8)
    | st.sampled_from(["peer", "client", "now", "land", "tcp/127.0.0.1:7", "kinematic", "a2", "../missions/post.toml", "[]"]),
    lambda ch: st.lists(ch, max_size=3) | st.dictionaries(st.text(max_size=5), ch, max_size=3), max_leaves=6)
_OV_KEYS = st.sampled_from(known_machine_keys()) | st.text(max_size=10)
_OV_VALUES = st.sampled_from(["0", "-1", "0.5", "1e400", "true", "[]", '["tcp/127.0.0.1:9"]', "inf", "nan", '"x"',
                              "x", "", "{a=1}", "[[1]]", "now", "client", "a2", "../missions/post.toml"])


def test_random_overrides_give_a_config_or_a_machine_error(fleet):
    path = write(fleet, BASE)

    @settings(max_examples=150, deadline=None)
    @given(st.lists(st.tuples(_OV_KEYS, _OV_VALUES).map("=".join), max_size=3))
    def check(ovs):
        try:
            cfg = load_machine(path, overrides=ovs)
        except MachineError as e:
            assert e.source == str(path)
            return
        json.dumps(machine_to_dict(cfg), allow_nan=False)

    check()


def test_random_files_give_a_config_or_a_machine_error(fleet):
    raw = tomllib.loads(BASE)

    @settings(max_examples=150, deadline=None)
    @given(st.sampled_from(["", "agent", "driver", "driver.kinematic", "zenoh", "daemon", "log"]),
           st.text(max_size=6) | st.sampled_from([k.rpartition(".")[2] for k in known_machine_keys()]),
           _VALUES)
    def check(table, key, value):
        d = json.loads(json.dumps(raw))
        node = d
        for part in filter(None, table.split(".")):
            node = node.setdefault(part, {})
        node[key] = value
        try:
            text = machine._toml_text(d)
        except machine._Unwritable:  # None inside an array, an integer too large for TOML
            return
        path = write(fleet, text, "fuzz.toml")
        try:
            load_machine(path)
        except MachineError as e:
            assert e.source == str(path)

    check()


# --------------------------------------------------------------------------- documentation


def _machine_section() -> str:
    from agentd.config.reference import expand_markers  # the key tables, as the docs build expands them

    return expand_markers("machine", DOC.read_text())


def test_reference_page_is_the_machine_files():
    sec = _machine_section()
    assert sec.splitlines()[0] == "# Machine files"
    assert "## Example" not in sec  # tests/test_mission.py finds the mission example by that heading


def test_readme_documents_every_machine_key():
    sec = _machine_section()
    for dotted in known_machine_keys():
        table, _, leaf = dotted.rpartition(".")
        heading = "## Top level" if not table else f"## Table `[{table}]`"
        assert re.search(rf"^{re.escape(heading)}$", sec, re.M), heading
        part = sec[sec.index(heading + "\n") + len(heading):]
        part = part[: min(i for i in (part.find("\n## "), part.find("\n# "), len(part)) if i >= 0)]
        assert f"| `{leaf}` |" in part, dotted


def test_readme_example_loads_and_shows_the_defaults(fleet):
    sec = _machine_section()
    start = sec.index("```toml\n", sec.index("## A complete machine file")) + len("```toml\n")
    text = sec[start: sec.index("```", start)]
    cfg = load_machine(write(fleet, text), overrides=[f"mission={MISSION}"])
    assert cfg.agent_id == "a1" and cfg.driver == "kinematic"
    assert cfg.zenoh == ZenohSettings(listen=("tcp/127.0.0.1:7451",))
    assert cfg.driver_settings["kinematic"] == KinematicDriverSettings(start_m=(0.0, 0.0, 1.0))
    for name, cls in ((n, settings_class(n)) for n in known_drivers()):  # every other driver's table shows its defaults
        if name != "kinematic":  # (a simulated plant's start_m defaults to the mission's: the example shows one)
            want = cls() if not hasattr(cls(), "start_m") else dataclasses.replace(cls(), start_m=(0.0, 0.0, 1.0))
            assert cfg.driver_settings[name] == want, name
    assert cfg.daemon == DaemonSettings() and cfg.log == LogSettings()
    assert sorted(_leaves(tomllib.loads(text))) == sorted(known_machine_keys())  # every key is shown


def test_every_driver_declares_its_table_in_its_own_module():
    for name in known_drivers():  # Driver.settings_class is the only registry
        cls = settings_class(name)
        assert cls.TABLE == f"driver.{name}" and cls.__module__ == driver_registry.find(name).__module__, name


def test_fuzz_findings_are_clear_errors(fleet):
    """Found by tests/test_fuzz.py: an integer beyond 64 bits, an unknown key named "",
    and tomllib's own limit (integers of more than 4300 digits) all end in a MachineError
    that says where."""
    huge = "0x" + "f" * 4000
    for text, key, words in (
        (BASE + f"\n[driver.mavlink]\nsysid = {huge}\n", "driver.mavlink.sysid", "expected an integer in [1, 255], found <4817-digit integer>"),
        (BASE + f"\n[driver.mavlink]\nbaud = {huge}\n", "driver.mavlink.baud", "64-bit range"),
        (BASE.replace('[agent]\nid = "a1"', '[agent]\nid = "a1"\n"" = 1'), 'agent.""', "unknown key"),
    ):
        with pytest.raises(MachineError) as e:
            load_machine(write(fleet, text))
        assert e.value.key == key and words in str(e.value), str(e.value)[:300]
    p = write(fleet, BASE.replace('id = "a1"', 'id = "a1"\nn = ' + "9" * 5000))
    with pytest.raises(MachineError) as e:
        load_machine(p)
    assert str(p) in str(e.value) and "not readable TOML" in str(e.value)
