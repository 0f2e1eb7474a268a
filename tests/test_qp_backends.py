"""The QP backends (agentd/control/qp.py) against each other, on real controller QPs and on
small hand-built ones with known answers; the solver setting; the capture tool.

Tolerances. x* is unique: the input block of P is positive definite (its smallest
eigenvalue about 0.74 after the controller's normalisation to unit mean diagonal), the
slacks have curvature 1. A solver whose dual residual is within eps_d = eps_abs + eps_rel
|q|_inf (|q| reaches the slack weight, 1e3) has |x - x*|_2 <= |r_d|_2 / lambda_min <=
sqrt(n) eps_d / lambda_min (with the active rows fixed; near a change of the active set
the primal residual adds its share), and DAQP, an active-set method, solves exactly up to
its primal tolerance 1e-6.

- At eps = 1e-8, each QP with a fresh solver: the bound is below 1e-4 m/s; the inputs must
  agree within 1e-3 m/s, a tenfold margin. This checks that every backend is handed the
  same problem.
- At the controller's settings (1e-4), one solver per agent tick by tick (warm starts,
  in-place updates): every answer usable, within twice the bound above of DAQP's (it is
  0.8 m/s on these QPs: ADMM and the interior-point method stop that early), its rows
  kept to twice what the solver claims.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agentd.control import backends as backends_mod
from agentd.control.errors import InvalidSettings
from agentd.control.qp import BACKENDS, OsqpQp, Pattern, installed_backends, make_qp
from agentd.control.settings import SolverSettings
from agentd.config.mission import MissionError, load_mission, parse_mission

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
INSTALLED = installed_backends()
TIGHT = dict(eps_abs=1e-8, eps_rel=1e-8, max_iter=100_000, check_termination=1)


def settings_for(backend: str, **kw) -> SolverSettings:
    return SolverSettings(backend=backend, **kw)


# --------------------------------------------------------------------------- captured QPs


@pytest.fixture(scope="module")
def captured():
    """Real QPs: 25 ticks of the thesis's square swap (per-step rows, soft and hard
    avoidance) and of a generated scatter-ring of 6 (the default planes: equality rows that
    come and go, infinite bounds, posts none)."""
    from agentd.tools import bench_qp as qpbench

    square = load_mission(ROOT / "deploy" / "missions" / "swap-square-4.toml")
    ring = qpbench.generated_missions(1)[0]
    qps = qpbench.capture(square, 25) + qpbench.capture(ring, 25)
    assert {r.source for r in qps} == {"swap-square-4", ring.name}
    return qps


def _equality_rows(r) -> np.ndarray:
    return (r.l == r.u) & np.isfinite(r.l)


def test_the_capture_holds_real_variety(captured):
    """The sample exercises what the backends must handle: equality rows (and a changing
    set of them), infinite bounds on both sides, simple bounds on every variable."""
    assert len(captured) == 4 * 25 + 6 * 25
    eq_changes = 0
    by_stream: dict[str, list] = {}
    for r in captured:
        by_stream.setdefault(r.stream, []).append(r)
    for recs in by_stream.values():
        assert [r.tick for r in recs] == list(range(len(recs)))
        assert all(r.P is recs[0].P and r.A is recs[0].A for r in recs)
        eq_changes += sum(not np.array_equal(_equality_rows(a), _equality_rows(b)) for a, b in zip(recs, recs[1:]))
    assert any(_equality_rows(r).any() for r in captured)
    assert eq_changes > 0
    assert any(np.any(np.isinf(r.l) & np.isinf(r.u)) for r in captured)
    for r in captured:  # the controller's A begins with the identity over every variable
        rows, cols = r.A.entries()
        head = rows < r.n
        assert head.sum() == r.n and np.all(rows[head] == cols[head]) and np.all(r.A_vals[head] == 1.0)
        assert r.x0 is not None and r.status_val in (1, 2, 7, 8)  # what the mission's own solver did


def _violation(r, x) -> float:
    Ax = r.A.matrix(r.A_vals) @ x
    return float(max(0.0, np.max(r.l - Ax), np.max(Ax - r.u)))


def _in_sequence(captured, backend: str, **kw) -> list:
    """Solve every captured QP as the controller does: one solver per agent, tick by tick."""
    solvers, out = {}, []
    for r in captured:
        if r.stream not in solvers:
            solvers[r.stream] = make_qp(r.P, r.A, replace(r.settings, backend=backend, **kw))
        out.append(solvers[r.stream].solve(r.P_vals, r.q, r.A_vals, r.l, r.u, r.x0, update_P=r.update_P))
    return out


def _cold(captured, backend: str, **kw) -> list:
    """Solve every captured QP with a fresh solver."""
    return [make_qp(r.P, r.A, replace(r.settings, backend=backend, **kw)).solve(r.P_vals, r.q, r.A_vals, r.l, r.u, r.x0)
            for r in captured]


def _input_bound(r) -> float:
    """sqrt(n) eps_d / lambda_min(P) (m/s): how far a solver stopped at the controller's
    tolerances may leave the inputs from the optimum (module docstring)."""
    Pu = r.P.matrix(r.P_vals).toarray()
    lam = float(np.linalg.eigvalsh(Pu + np.triu(Pu, 1).T)[0])
    eps_d = r.settings.eps_abs + r.settings.eps_rel * float(np.max(np.abs(r.q)))
    return math.sqrt(r.n) * eps_d / lam


@pytest.fixture(scope="module")
def tight(captured):
    return {b: _cold(captured, b, **TIGHT) for b in INSTALLED}


@pytest.mark.parametrize("backend", INSTALLED)
def test_backends_agree_at_tight_tolerance(captured, tight, backend):
    """Same status (solved, every one: the slacks keep these QPs feasible), the same inputs
    within 1e-3 m/s of every other backend, rows kept to 1e-6."""
    mine = tight[backend]
    for r, s in zip(captured, mine):
        assert s.status_val == 1 and s.x is not None, (backend, r.stream, r.tick, s.status)
        assert _violation(r, s.x) < 1e-6, (backend, r.stream, r.tick)
        assert s.run_time_s > 0 and math.isfinite(s.primal_residual)
    for b in INSTALLED:
        for r, s, o in zip(captured, mine, tight[b]):
            du = float(np.max(np.abs(s.x[: r.nU] - o.x[: r.nU])))
            assert du < 1e-3, (backend, b, r.stream, r.tick, du)


@pytest.mark.parametrize("backend", INSTALLED)
def test_backends_at_the_controllers_settings(captured, tight, backend):
    """What the controller flies, tick by tick: every answer usable (solved, or OSQP's
    iterate at its iteration limit within accept_residual: the controller's own rule), its
    inputs within twice the bound of the docstring of the optimum, its rows kept to twice
    what the solver claims (ADMM and the proximal methods: eps_abs + eps_rel * the rows'
    scale; DAQP 1e-6; an iterate cut short: accept_residual)."""
    ref = tight["daqp" if "daqp" in INSTALLED else "osqp"]
    sols = _in_sequence(captured, backend)
    for r, s, o in zip(captured, sols, ref):
        assert s.x is not None, (r.stream, r.tick, s.status)
        if s.status_val in (7, 8):
            assert backend == "osqp" and s.primal_residual <= r.settings.accept_residual
            continue
        assert s.status_val in (1, 2), (r.stream, r.tick, s.status)
        du = float(np.max(np.abs(s.x[: r.nU] - o.x[: r.nU])))
        assert du <= 2 * _input_bound(r), (r.stream, r.tick, du, _input_bound(r))
        Ax = r.A.matrix(r.A_vals) @ s.x
        scale = max(np.max(np.abs(Ax)), np.max(np.abs(np.r_[r.l[np.isfinite(r.l)], r.u[np.isfinite(r.u)]])))
        claim = 1e-6 if backend == "daqp" else r.settings.eps_abs + r.settings.eps_rel * scale
        assert _violation(r, s.x) <= 2 * claim, (r.stream, r.tick, _violation(r, s.x), claim)
        if backend != "osqp":  # the others' residual is computed by the backend itself, the same way
            assert s.primal_residual == pytest.approx(_violation(r, s.x), abs=1e-9)
    if backend == "daqp":  # exact: the warm-started sequence lands where the fresh solver does
        assert max(float(np.max(np.abs(s.x - o.x))) for s, o in zip(sols, ref)) < 1e-5


@pytest.mark.skipif("daqp" not in INSTALLED, reason="daqp not installed")
def test_daqp_takes_the_identity_rows_as_simple_bounds(captured):
    r = captured[0]
    qp = make_qp(r.P, r.A, settings_for("daqp"))
    assert qp.simple_bounds
    assert qp.solve(r.P_vals, r.q, r.A_vals, r.l, r.u, r.x0).x is not None
    vals = r.A_vals.copy()
    rows, _cols = r.A.entries()
    vals[np.flatnonzero(rows == 0)] = 2.0  # row 0 is no simple bound now: 2 x0 in [l0, u0]
    l, u = r.l.copy(), r.u.copy()
    l[0], u[0] = 2 * r.l[0], 2 * r.u[0]  # the same bound on x0
    sol = qp.solve(r.P_vals, r.q, vals, l, u, r.x0)
    assert not qp.simple_bounds and sol.x is not None
    ref = make_qp(r.P, r.A, settings_for("osqp", **TIGHT)).solve(r.P_vals, r.q, r.A_vals, r.l, r.u, r.x0)
    assert np.max(np.abs(sol.x[: r.nU] - ref.x[: r.nU])) < 1e-3


# --------------------------------------------------------------------------- hand-built QPs


def tiny() -> tuple[Pattern, Pattern, dict]:
    """min x0^2 + 0.5 x0 x1 + x1^2 + 0.5 x2^2 - 2 x0 - 5 x1 over box rows (identity) and
    three general rows; P holds its upper triangle (the 0.5 x0 x1 as the entry (0, 1))."""
    P = Pattern(3, 3)
    P.add([0, 0, 1, 2], [0, 1, 1, 2])
    A = Pattern(6, 3)
    A.add([0, 1, 2], [0, 1, 2])  # box: every variable
    A.add([3, 3], [0, 1])  # x0 + x1
    A.add([4, 4], [0, 2])  # x0 - x2
    A.add([5, 5], [1, 2])  # x1 + x2
    data = {
        "P_vals": np.array([2.0, 0.5, 2.0, 1.0]),
        "q": np.array([-2.0, -5.0, 0.0]),
        "A_vals": np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, -1.0, 1.0, 1.0]),
        # x0 in [-0.25, 1], x1 <= 2 (no lower bound), x2 = 0.25; x0 + x1 = 1; x0 - x2 >= -10; row 5 free
        "l": np.array([-0.25, -np.inf, 0.25, 1.0, -10.0, -np.inf]),
        "u": np.array([1.0, 2.0, 0.25, 1.0, np.inf, np.inf]),
    }
    return P, A, data


@pytest.mark.parametrize("backend", INSTALLED)
def test_tiny_qp_with_equalities_and_infinite_bounds(backend):
    """The known optimum, then the same solver object through changed bounds: a free row in
    force, an equality row become an inequality (and the equalities' set with it)."""
    P, A, d = tiny()
    qp = make_qp(P, A, settings_for(backend, eps_abs=1e-7, eps_rel=1e-7, max_iter=100_000))
    assert not qp.is_set_up
    # on the line x0 + x1 = 1 the cost is 1.5 x0^2 + 1.5 x0 + const: x0 = -0.5 < -0.25, so x0 = -0.25
    s = qp.solve(d["P_vals"], d["q"], d["A_vals"], d["l"], d["u"])
    assert qp.is_set_up and s.status_val == 1 and s.x is not None
    np.testing.assert_allclose(s.x, [-0.25, 1.25, 0.25], atol=1e-4)
    assert s.primal_residual < 1e-5 and s.run_time_s > 0
    # row 5 in force: x1 + x2 <= 1, so x1 <= 0.75 and x0 >= 0.25 on the line: x0 = 0.25
    u = d["u"].copy()
    u[5] = 1.0
    s = qp.solve(d["P_vals"], d["q"], d["A_vals"], d["l"], u, np.array([0.0, 0.0, 0.25]), update_P=False)
    np.testing.assert_allclose(s.x, [0.25, 0.75, 0.25], atol=1e-4)
    # x0 + x1 >= 1 only: the free optimum (0.4, 2.4) has x1 > 0.75, so x1 = 0.75, x0 = 1 - 0.75 / 4
    u[3] = np.inf
    s = qp.solve(d["P_vals"], d["q"], d["A_vals"], d["l"], u)
    np.testing.assert_allclose(s.x, [0.8125, 0.75, 0.25], atol=1e-4)
    # and back to the first problem (row 5 free again, the equality again)
    s = qp.solve(d["P_vals"], d["q"], d["A_vals"], d["l"], d["u"])
    np.testing.assert_allclose(s.x, [-0.25, 1.25, 0.25], atol=1e-4)


@pytest.mark.parametrize("backend", INSTALLED)
def test_tiny_qp_without_simple_bounds(backend):
    """An A that does not begin with the identity: every row is a general row."""
    P, _A, d = tiny()
    A = Pattern(3, 3)
    A.add([0, 0, 1, 2], [0, 1, 0, 2])  # x0 + x1, x0, x2
    qp = make_qp(P, A, settings_for(backend, eps_abs=1e-7, eps_rel=1e-7, max_iter=100_000))
    s = qp.solve(d["P_vals"], d["q"], np.ones(4), np.array([1.0, -0.25, 0.25]), np.array([1.0, 1.0, 0.25]))
    if backend != "osqp":
        assert not qp.simple_bounds
    np.testing.assert_allclose(s.x, [-0.25, 1.25, 0.25], atol=1e-4)


@pytest.mark.parametrize("backend", INSTALLED)
def test_tiny_qp_with_simple_bounds_only(backend):
    """No general row at all (a controller without avoidance, workspace or rate rows)."""
    P, _A, d = tiny()
    A = Pattern(3, 3)
    A.add([0, 1, 2], [0, 1, 2])
    qp = make_qp(P, A, settings_for(backend, eps_abs=1e-7, eps_rel=1e-7, max_iter=100_000))
    # free optimum (0.4, 2.4, 0): x1 <= 2 binds, then x0 = 1 - 2 / 4
    for _ in range(2):
        s = qp.solve(d["P_vals"], d["q"], np.ones(3), np.array([-5.0, -np.inf, -1.0]), np.array([5.0, 2.0, np.inf]))
        np.testing.assert_allclose(s.x, [0.5, 2.0, 0.0], atol=1e-4)


@pytest.mark.parametrize("backend", INSTALLED)
def test_an_infeasible_qp_is_never_flown(backend):
    """x0 >= 0.9, x1 >= 0.5 and x0 + x1 = 1: no answer may be used, whatever the solver
    reports (infeasible, or its iteration limit with a large residual)."""
    P, A, d = tiny()
    l, u = d["l"].copy(), d["u"].copy()
    l[0], l[1] = 0.9, 0.5
    qp = make_qp(P, A, settings_for(backend, max_iter=200))
    s = qp.solve(d["P_vals"], d["q"], d["A_vals"], l, u)
    assert s.x is None and s.status_val not in (1, 2), s
    assert s.status_val in (3, 4, 7, 8) or s.status_val < 0


@pytest.mark.parametrize("backend", INSTALLED)
def test_a_lower_bound_above_the_upper_is_refused(backend):
    P, A, d = tiny()
    l = d["l"].copy()
    l[0] = 2.0  # x0 in [2, 1]
    s = make_qp(P, A, settings_for(backend)).solve(d["P_vals"], d["q"], d["A_vals"], l, d["u"])
    assert s.x is None and s.status_val == -100


def test_p_must_be_its_upper_triangle():
    _P, A, _d = tiny()
    P = Pattern(3, 3)
    P.add([0, 1, 1, 2], [0, 0, 1, 2])  # (1, 0): below the diagonal
    for b in INSTALLED:
        if b != "osqp":
            with pytest.raises(ValueError, match="upper triangle"):
                make_qp(P, A, settings_for(b))


def test_make_qp_builds_the_named_backend():
    P, A, _d = tiny()
    assert "osqp" in INSTALLED and INSTALLED == [b for b in BACKENDS if b in INSTALLED]
    for b in INSTALLED:
        qp = make_qp(P, A, settings_for(b))
        assert isinstance(qp, BACKENDS[b][1]) and qp.backend == b
    assert isinstance(make_qp(P, A, SolverSettings()), BACKENDS[SolverSettings().backend][1])
    assert OsqpQp.backend == "osqp"


# --------------------------------------------------------------------------- the setting


def test_an_unknown_backend_names_the_key_and_the_installed_ones():
    with pytest.raises(InvalidSettings) as e:
        SolverSettings(backend="gurobi")
    assert e.value.field == "controller.solver.backend"
    assert "'gurobi'" in e.value.message and f"installed here: {', '.join(INSTALLED)}" in e.value.message
    with pytest.raises(InvalidSettings, match="controller.solver.backend"):
        SolverSettings(backend=3)  # type: ignore[arg-type]


def test_a_backend_not_installed_is_refused(monkeypatch):
    monkeypatch.setattr(backends_mod, "_installed", lambda: ("osqp",))
    with pytest.raises(InvalidSettings) as e:
        SolverSettings(backend="daqp")
    assert e.value.field == "controller.solver.backend"
    assert "not installed" in e.value.message and "installed: osqp" in e.value.message
    assert SolverSettings(backend="osqp").backend == "osqp"


MISSION = """\
[mission]
name = "t"

[controller]
T = 0.01
Hp = 15
Hu = 10

[controller.solver]
backend = BACKEND

[[agents]]
id = "a1"
start = [0.0, 0.0, 1.0]
offset = [1.0, 1.0, 0.0]

[[agents]]
id = "a2"
start = [2.0, 2.0, 1.0]
offset = [-1.0, -1.0, 0.0]
"""


@pytest.mark.parametrize("backend", INSTALLED)
def test_the_backend_is_a_mission_key(tmp_path, backend):
    p = tmp_path / "m.toml"
    p.write_text(MISSION.replace("BACKEND", f'"{backend}"'))
    m = load_mission(p)
    assert m.mpc.controller.solver.backend == backend
    assert load_mission(p, [f"controller.solver.backend={backend}"]).mpc.controller.solver.backend == backend


def test_a_bad_backend_in_a_mission_file_is_a_clear_error(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text(MISSION.replace("BACKEND", '"cplex"'))
    with pytest.raises(MissionError) as e:
        load_mission(p)
    assert e.value.key == "controller.solver.backend" and "'cplex'" in str(e.value) and "osqp" in str(e.value)
    with pytest.raises(MissionError, match="controller.solver.backend.*string"):
        parse_mission(tomllib.loads(MISSION.replace("BACKEND", "2")))
    with pytest.raises(MissionError, match="controller.solver.backend"):
        load_mission(tmp_path / "m.toml", ["controller.solver.backend=osqpp"])


# --------------------------------------------------------------------------- the tool


def test_capture_copies_save_and_load_round_trip(captured, tmp_path):
    from agentd.tools import bench_qp as qpbench

    a, b = [r for r in captured if r.stream == captured[0].stream][:2]
    assert a.q is not b.q and b.tick == a.tick + 1 and not np.array_equal(a.q, b.q)
    f = tmp_path / "qps.npz"
    qpbench.save(captured, f)
    back = qpbench.load(f)
    assert len(back) == len(captured)
    for r, s in zip(captured, back):
        assert (r.stream, r.tick, r.nU, r.update_P, r.status_val) == (s.stream, s.tick, s.nU, s.update_P, s.status_val)
        for k in ("P_vals", "q", "A_vals", "l", "u", "x0"):
            np.testing.assert_array_equal(getattr(r, k), getattr(s, k))
        assert [np.array_equal(x, y) for x, y in zip(r.A.entries(), s.A.entries())] == [True, True]
        assert s.settings == r.settings
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a captured-QP file"):
        qpbench.load(tmp_path / "bad.npz")


def test_compare_and_the_command_line(captured, tmp_path, capsys):
    from agentd.tools import bench_qp as qpbench
    from agentd.cli import main

    few = [r for r in captured if r.tick < 5]
    res = qpbench.compare(few, INSTALLED, checks=5)
    for b in INSTALLED:
        for mode in ("cold", "sequence"):
            cell = res["backends"][b][mode]
            assert cell["failures"] == 0 and cell["vs_reference"]["compared"] == len(few)
            assert cell["wall_ms"]["median"] > 0 and cell["violation_max"] < 1e-2
    f = tmp_path / "few.npz"
    qpbench.save(few, f)
    assert main(["bench-qp", "--load", str(f), "--backends", "osqp", "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["qps"] == len(few) and list(out["backends"]) == ["osqp"]
    assert main(["bench-qp", "--backends", "nope"]) == 2
    assert "unknown backend 'nope'" in capsys.readouterr().err


# --------------------------------------------------------------------------- DAQP's slack set


def elastic(q_slack: float) -> tuple[Pattern, Pattern, dict]:
    """min 1/2 x^2 - 10 x + q s1 + 1/2 s1^2 + q s2 + 1/2 s2^2 over x in [-100, 100], s >= 0,
    rows -x + s1 >= -1 (x <= 1 + s1) and x + s2 >= -50: the controller's slack structure
    (a slack column in one row, its own simple bound at 0, a linear cost and curvature 1)."""
    P = Pattern(3, 3)
    P.add([0, 1, 2], [0, 1, 2])
    A = Pattern(5, 3)
    A.add([0, 1, 2], [0, 1, 2])
    A.add([3, 3, 4, 4], [0, 1, 0, 2])
    data = {
        "P_vals": np.ones(3),
        "q": np.array([-10.0, q_slack, q_slack]),
        "A_vals": np.array([1.0, 1.0, 1.0, -1.0, 1.0, 1.0, 1.0]),
        "l": np.array([-100.0, 0.0, 0.0, -1.0, -50.0]),
        "u": np.array([100.0, np.inf, np.inf, np.inf, np.inf]),
    }
    return P, A, data


needs_daqp = pytest.mark.skipif("daqp" not in INSTALLED, reason="daqp not installed")


@needs_daqp
def test_the_slack_set_refuses_a_hard_answer_whose_row_costs_more_than_its_slack():
    """With the row hard, x = 1 and the row's multiplier is 9. A slack weight of 20 pays for
    that (the hard answer is the whole QP's, stage 1); a weight of 2 does not: the whole QP
    gives way, x - 10 + 2 + (x - 1) = 0, x = 4.5, s1 = 3.5, and so must the slack set (stage 2)."""
    for q_slack, x, s1, stage in ((20.0, 1.0, 0.0, 1), (2.0, 4.5, 3.5, 2)):
        P, A, d = elastic(q_slack)
        qp = make_qp(P, A, settings_for("daqp"), slacks=np.array([1, 2]))
        assert qp.slack_set is not None
        sol = qp.solve(d["P_vals"], d["q"], d["A_vals"], d["l"], d["u"])
        assert sol.stage == stage and sol.x is not None, sol
        np.testing.assert_allclose(sol.x, [x, s1, 0.0], atol=1e-9)
        whole = make_qp(P, A, settings_for("daqp", slack_set=False), slacks=np.array([1, 2]))
        ref = whole.solve(d["P_vals"], d["q"], d["A_vals"], d["l"], d["u"])
        assert whole.slack_set is None and ref.stage == 0
        np.testing.assert_allclose(sol.x, ref.x, atol=1e-9)


@needs_daqp
def test_the_slack_set_gives_way_where_the_rows_cannot_all_hold():
    """x <= 1 + s1 and x >= 3 - s2: no x meets both hard rows. From a start that violates a
    row, stage 2 takes that row's slack; with no start, nothing points at a slack and the
    whole QP is solved (stage 3). Either way the whole QP's optimum: with q = 1, x - 10 +
    (x - 1) + 1 = 0 where only s1 gives way, x = 5."""
    P, A, d = elastic(1.0)
    d["l"][4] = 3.0
    ref = make_qp(P, A, settings_for("daqp", slack_set=False)).solve(d["P_vals"], d["q"], d["A_vals"], d["l"], d["u"])
    np.testing.assert_allclose(ref.x, [5.0, 4.0, 0.0], atol=1e-9)
    for x0, stage in ((np.array([2.0, 0.0, 0.0]), 2), (None, 3)):
        qp = make_qp(P, A, settings_for("daqp"), slacks=np.array([1, 2]))
        sol = qp.solve(d["P_vals"], d["q"], d["A_vals"], d["l"], d["u"], x0)
        assert sol.stage == stage, sol
        assert qp.slack_set.stages[stage] == 1 and qp.slack_set.stages.sum() == 1
        np.testing.assert_allclose(sol.x, ref.x, atol=1e-9)


@needs_daqp
def test_the_slack_set_needs_the_controllers_slack_structure():
    P, A, d = elastic(1.0)
    coupled = Pattern(3, 3)
    coupled.add([0, 0, 1, 2], [0, 1, 1, 2])  # x and s1 coupled in P
    with pytest.raises(ValueError, match="coupled"):
        make_qp(coupled, A, settings_for("daqp"), slacks=np.array([1, 2]))
    rows = Pattern(2, 3)
    rows.add([0, 0, 1, 1], [0, 1, 0, 2])  # no simple bounds
    with pytest.raises(ValueError, match="simple bounds"):
        make_qp(P, rows, settings_for("daqp"), slacks=np.array([1, 2]))
    # a slack whose lower bound is not 0 this tick: the whole QP (stage 3), the same answer
    qp = make_qp(P, A, settings_for("daqp"), slacks=np.array([1, 2]))
    l = d["l"].copy()
    l[2] = -1.0
    assert qp.solve(d["P_vals"], d["q"], d["A_vals"], l, d["u"]).stage == 3


@needs_daqp
def test_the_slack_set_gives_the_whole_qps_answers_in_a_crowd():
    """Ten agents through the centre of a polygon with the thesis's rows at every step (one
    slack per row: over 99 slack columns against 30 inputs): every QP three of them solve, solved
    again tick by tick with the slack set as the controller does and each with a fresh solver
    on the whole QP. Every stage but the last answers at some tick, and every answer is the
    whole QP's optimum to DAQP's tolerance. (The flights themselves part after some 50
    ticks: differences of 1e-16 grow tenfold every few ticks in a crowd, as any rounding
    change does.) A QP with 3 slacks against 30 inputs is solved whole, and so are the
    planes, whatever their number of slacks."""
    from agentd.tools import bench_qp as qpbench
    from agentd.tools.bench import bench_mission

    m = bench_mission(9, 80, "per_step", "daqp")
    m = replace(m, mpc=replace(m.mpc, avoidance=replace(m.mpc.avoidance, hard_steps=0)))  # rows at every step
    qps = qpbench.capture(m, 80, agents=3)
    stages, worst = np.zeros(4, np.int64), 0.0
    solvers: dict = {}
    for r in qps:
        slacks = np.arange(r.nU, r.n)
        assert slacks.size >= 9 * 11  # 9 neighbours' rows at every step
        qp = solvers.setdefault(r.stream, make_qp(r.P, r.A, r.settings, slacks=slacks))
        got = qp.solve(r.P_vals, r.q, r.A_vals, r.l, r.u, r.x0, update_P=r.update_P)
        ref = make_qp(r.P, r.A, replace(r.settings, slack_set=False)).solve(r.P_vals, r.q, r.A_vals, r.l, r.u, r.x0)
        assert got.x is not None and ref.x is not None
        stages[got.stage] += 1
        worst = max(worst, float(np.abs(got.x - ref.x).max()))
    assert stages[1] > 0 and stages[2] > 0 and stages[0] == 0, stages
    assert worst < 1e-6, worst
    few = qpbench.capture(bench_mission(3, 2, "planes", "daqp"), 2, agents=1)[0]
    assert make_qp(few.P, few.A, few.settings, slacks=np.arange(few.nU, few.n)).slack_set is None
    from agentd.control.mpc import AgentController

    planes = bench_mission(29, 2, "planes", "daqp")  # 29 slots and 15 workspace slacks, yet solved whole
    assert AgentController(planes.mpc, "a", np.zeros(3), 29).slack_set_stages is None
    assert AgentController(m.mpc, "a", np.zeros(3), 9).slack_set_stages == {"no_slack": 0, "some_slacks": 0, "whole_qp": 0}


@needs_daqp
def test_the_slack_sets_stages_share_the_solves_time_limit():
    """The stages run within one solve's time limit (the daemon's budget): past it, no stage
    starts, and the answer is the time limit's (x None: the controller falls back) rather
    than a whole-QP solve begun late. Within it, the same optimum as without a limit."""
    P, A, d = elastic(2.0)  # stage 1's answer is refused: stage 2 must run
    tight = make_qp(P, A, settings_for("daqp", time_limit_s=1e-9), slacks=np.array([1, 2]))
    sol = tight.solve(d["P_vals"], d["q"], d["A_vals"], d["l"], d["u"])
    assert sol.x is None and sol.status_val == 8, sol  # OSQP's "run time limit reached"
    roomy = make_qp(P, A, settings_for("daqp", time_limit_s=1.0), slacks=np.array([1, 2]))
    for _ in range(2):  # the second solve from a set-up model, whose limit the first left as it was
        sol = roomy.solve(d["P_vals"], d["q"], d["A_vals"], d["l"], d["u"])
        assert sol.stage == 2
        np.testing.assert_allclose(sol.x, [4.5, 3.5, 0.0], atol=1e-9)
    d["l"][4] = 3.0  # rows that cannot all hold, no start: the whole QP, within what is left
    whole = make_qp(P, A, settings_for("daqp", time_limit_s=1.0), slacks=np.array([1, 2]))
    for stage in (3, 2):  # the second time from the slack the first answer used
        sol = whole.solve(d["P_vals"], d["q"], d["A_vals"], d["l"], d["u"])
        assert sol.stage == stage
        np.testing.assert_allclose(sol.x, [4.5, 3.5, 0.0], atol=1e-9)  # (q = 2: row 2 holds at x = 4.5)
