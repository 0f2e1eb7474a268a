"""The table 4.1 runner and the published table (docs/results/table41-*.json): real trials
on the real missions, both formulations, compared with the figures the table publishes.

The runs are deterministic for a seed, and cell trial t flies seed ``doc["seed"] + t``, so
a few seeds of a cell re-flown here are members of the published 200: each must fall within
the cell's published figures (an all-success cell has no failure, a trial's reached step lies
within the cell's min and max, its closest pair is no closer than the cell's, ...)."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import pytest

from agentd.config.mission import load_mission
from sim.batch import table41
from sim.batch.trial import run_trial

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


@lru_cache(maxsize=None)
def _published(formulation: str) -> dict:
    return json.loads((RESULTS / f"table41-{formulation}.json").read_text())


def _agrees_with_published(cell: dict, key, *, success: bool, reached_step: int | None, violated: bool,
                           min_distance_m: float | None = None, as_published: bool = False) -> None:
    """One trial of ``cell`` (a published cell's figures) agrees with them. ``as_published``:
    it was flown as the table was (no settle period after the formation; see
    :func:`_published_settle_steps`), so that its closest pair and a cell without violations
    bind it too; otherwise only what a settle period cannot change is checked."""
    n = cell["trials"]
    if cell["successes"] == n:
        assert success, f"{key}: every published trial formed; this one did not"
    if cell["successes"] == 0:
        assert not success, f"{key}: no published trial formed; this one did (step {reached_step})"
    if success:
        its = cell["iterations_to_formation"]
        assert its["min"] <= reached_step <= its["max"], f"{key}: formed at step {reached_step}, published {its}"
    if cell["trials_with_violation"] == n:  # a settle period only adds ticks: a violation stays one
        assert violated, f"{key}: every published trial came below D; this one did not"
    if as_published:
        if cell["trials_with_violation"] == 0:
            assert not violated, f"{key}: no published trial came below D; this one did"
        assert min_distance_m >= cell["min_distance_m"] - 1e-12, (
            f"{key}: closest pair {min_distance_m} m, the published cell's closest {cell['min_distance_m']} m")


def _published_settle_steps(doc: dict, T_s: float) -> int:
    """Steps flown after the formation in the published table's trials: its ``settle_s``;
    the committed tables predate the settle period (each trial flew to the formation only)."""
    return int(round(doc.get("settle_s", 0.0) / T_s))


# a few cells of each formulation, cheap ones that say something: all form, none forms, all
# or none come below D, and the headline cell (4 agents, distributed, both)
CELLS = [
    ("ours", 2, "distributed", "both"),  # 200 of 200 formed, none below D
    ("ours", 2, "distributed", "soft"),  # 200 of 200 formed, every one below D
    ("ours", 4, "distributed", "both"),  # 199 of 200 formed, none below D
    ("ours", 4, "decentralized", "both"),  # 200 of 200, none below D
    ("thesis", 2, "distributed", "soft"),  # none formed (a deadlock), none below D
    ("thesis", 4, "distributed", "hard"),  # all formed, every one below D (the averaged hard row)
    ("thesis", 4, "distributed", "both"),  # 129 of 200 formed
    ("planes", 4, "distributed", "both"),  # the default formulation: 200 of 200 formed, none below D
]


@pytest.mark.parametrize("formulation,agents,architecture,mode", CELLS)
def test_seeds_of_a_cell_fall_within_the_published_table(formulation, agents, architecture, mode):
    doc = _published(formulation)
    key = (agents, architecture, mode)
    (cell,) = [c for c in doc["cells"] if (c["agents"], c["architecture"], c["mode"]) == key]
    mission = load_mission(table41.MISSIONS / f"swap-square-{agents}.toml", cell["overrides"])
    assert cell["overrides"] == [f"controller.architecture={architecture}", f"avoidance.mode={mode}",
                                 *table41.FORMULATIONS[formulation]]  # the runner's overrides today
    settle = _published_settle_steps(doc, mission.mpc.controller.T)
    for seed in (doc["seed"], doc["seed"] + 1):
        r = run_trial(mission, seed, settle_steps=settle)
        _agrees_with_published(cell, (formulation, *key, seed), success=r.reached_step is not None,
                               reached_step=r.reached_step, violated=r.violation_steps() > 0,
                               min_distance_m=r.min_pair_distance_m(), as_published=True)


@pytest.mark.slow
def test_table_runner_fills_every_cell_and_writes_json(tmp_path, capsys):
    assert table41.main(["--trials", "1", "--jobs", "2", "--formulation", "thesis", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "table41-thesis.json").read_text())
    cells = doc["cells"]
    assert len(cells) == 18 and doc["trials_per_cell"] == 1
    keys = {(c["agents"], c["architecture"], c["mode"]) for c in cells}
    assert keys == set(table41.THESIS)
    assert doc["seed"] == _published("thesis")["seed"]
    published = {(c["agents"], c["architecture"], c["mode"]): c for c in _published("thesis")["cells"]}
    for c in cells:
        key = (c["agents"], c["architecture"], c["mode"])
        assert c["trials"] == 1
        assert "avoidance.hard_form=average" in c["overrides"] and c["thesis_success_percent"] == table41.THESIS[key]
        # the one trial (seed 1) is the first of the published 200 of this cell: it agrees with them
        _agrees_with_published(published[key], key, success=c["successes"] == 1,
                               reached_step=c["iterations_to_formation"]["min"], violated=c["trials_with_violation"] == 1)
    out = capsys.readouterr().out
    assert out.startswith("| agents") and "\n|---" in out and out.count("\n| ") == 6  # header, rule, six rows
    assert "18 cells x 1 trials" in out


def test_table_runner_flies_some_cells_only(tmp_path, capsys):
    """--modes / --architectures: the default formulation's headline cells alone, one trial
    each (seed 1); a bad name is refused naming the flag."""
    assert table41.main(["--trials", "1", "--jobs", "2", "--formulation", "planes", "--modes", "both",
                         "--architectures", "distributed", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "table41-planes.json").read_text())
    assert doc["modes"] == ["both"] and doc["architectures"] == ["distributed"]
    assert [(c["agents"], c["architecture"], c["mode"]) for c in doc["cells"]] == [
        (2, "distributed", "both"), (3, "distributed", "both"), (4, "distributed", "both")]
    for c in doc["cells"]:
        assert "avoidance.hard_form=planes" in c["overrides"] and c["trials"] == 1
        assert c["successes"] == 1 and c["trials_with_violation"] == 0, c  # seed 1 forms, never below D
    out = capsys.readouterr().out
    assert out.count("\n| ") == 3 and "| 4 | distributed | - | - | 100.0 % (99.2 %) |" in out
    with pytest.raises(SystemExit, match="--modes"):
        table41.main(["--trials", "1", "--modes", "hard,nope"])
