"""The table 4.1 runner: real trials on the real missions, both formulations."""

from __future__ import annotations

import json

import pytest

from sim import table41


@pytest.mark.slow
def test_table_runner_fills_every_cell_and_writes_json(tmp_path, capsys):
    assert table41.main(["--trials", "1", "--jobs", "2", "--formulation", "thesis", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "table41-thesis.json").read_text())
    cells = doc["cells"]
    assert len(cells) == 18 and doc["trials_per_cell"] == 1
    keys = {(c["agents"], c["architecture"], c["mode"]) for c in cells}
    assert keys == set(table41.THESIS)
    for c in cells:
        assert c["trials"] == 1 and 0.0 <= c["success_rate"] <= 1.0
        assert "avoidance.hard_form=average" in c["overrides"] and c["thesis_success_percent"] == table41.THESIS[(c["agents"], c["architecture"], c["mode"])]
    out = capsys.readouterr().out
    assert out.startswith("| agents") and "\n|---" in out and out.count("\n| ") == 6  # header, rule, six rows
    assert "18 cells x 1 trials" in out
