"""The one schema behind the configuration files: each key declared once (type, unit,
default, bounds, meaning), and what is made from that declaration besides the loaders
(tests/test_mission.py, tests/test_machine.py): the reference tables of the docs and the
errors of settings built in code."""

from __future__ import annotations

import dataclasses
import pickle
import re

import pytest

from agentd.config.machine import known_machine_keys
from agentd.config.mission import known_keys
from agentd.config.reference import reference_markdown
from agentd.control.errors import InvalidSettings
from agentd.control.keys import entries
from agentd.control.settings import ControllerSettings, MpcSettings, Workspace


@pytest.mark.parametrize("kind, keys", [("mission", known_keys), ("machine", known_machine_keys)])
def test_the_reference_has_a_row_for_every_key_under_its_table(kind, keys):
    text = reference_markdown(kind)
    for dotted in keys():
        table, _, leaf = dotted.rpartition(".")
        heading = "### Top level" if not table else f"### `[[{table[:-2]}]]`" if table.endswith("[]") else f"### `[{table}]`"
        assert heading + "\n" in text, heading
        section = text[text.index(heading + "\n"):]
        section = section[: section.find("\n### ", 1) if "\n### " in section[1:] else len(section)]
        assert re.search(rf"^\| `{re.escape(leaf)}` \|", section, re.M), dotted
    with pytest.raises(ValueError):
        reference_markdown("plant")


def test_a_row_shows_type_unit_default_bounds_and_meaning():
    rows = {line.split(" | ")[0]: line for line in reference_markdown("mission").splitlines() if line.startswith("| `")}
    assert rows["| `T`"] == "| `T` | number | s | required | > 0 | sampling period |"
    assert rows["| `alpha`"] == "| `alpha` | number |  | `1.6` | in (0, 2) | OSQP's relaxation parameter |"
    assert "| `min` | 3 numbers (inf allowed) | m | `[-inf, -inf, -inf]` |" in rows["| `min`"]
    assert "weights_tau_s" not in reference_markdown("mission")  # set by the code, not a key of the file


def test_settings_built_in_code_name_the_key_in_the_words_of_the_loader():
    for kwargs, text in ((dict(T=-0.1), "controller.T: expected a number > 0 (s), found -0.1"),
                         (dict(Hp=2.0), "controller.Hp: expected an integer, found float 2.0 (write 2 without a decimal point)"),
                         (dict(Tt=1), "controller.Tt: unknown key; did you mean 'T'?"),
                         (dict(Hp=5, Hu=6), "controller.Hu: must be <= Hp (5); got 6")):
        with pytest.raises(InvalidSettings) as e:
            ControllerSettings(**kwargs)
        assert str(e.value).startswith(text), str(e.value)
    with pytest.raises(InvalidSettings, match=r"^workspace\.max: must be > workspace\.min"):
        Workspace(min_m=(0, 0, 0), max_m=(1, 0, 1))


def test_settings_stay_frozen_dataclasses():
    c = ControllerSettings(Hp=20, u_max=2)
    assert c.u_max == (2.0, 2.0, 2.0) and dataclasses.replace(c, Hp=25).Hp == 25
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.Hp = 3  # type: ignore[misc]
    with pytest.raises(InvalidSettings, match="controller.Hu"):
        dataclasses.replace(c, Hu=30)
    m = MpcSettings(controller=c)
    assert pickle.loads(pickle.dumps(m)) == m
    assert [e.key for e in entries(Workspace)] == ["min", "max"] and [f.name for f in dataclasses.fields(Workspace)] == ["min_m", "max_m"]
