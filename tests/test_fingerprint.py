"""`python -m sim.batch.fingerprint`: the same trial twice gives the same fingerprint, a
changed trial a different one, and an unknown case is refused by name."""

from __future__ import annotations

from sim.batch.fingerprint import CASES, fingerprint, main


def test_a_fingerprint_is_the_trial_bit_for_bit(capsys):
    name, mission, seed, plant, overrides = next(c for c in CASES if c[0] == "square-3-decentralized")
    a = fingerprint(mission, seed, plant, overrides)
    assert a == fingerprint(mission, seed, plant, overrides)
    assert a[1] != fingerprint(mission, seed, plant, overrides + ["controller.u_max=0.9"])[1]
    assert main(["--case", name]) == 0
    assert capsys.readouterr().out.split() == [name, str(a[0]), "steps", a[1]]


def test_an_unknown_case_is_named(capsys):
    assert main(["--case", "square-5"]) == 2
    err = capsys.readouterr().err
    assert "'square-5'" in err and "square-4" in err
