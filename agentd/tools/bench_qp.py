"""`agentd bench-qp`: the controller's QPs captured from flown missions, solved again by
every QP backend (agentd/control/qp.py), and compared.

Capture. :func:`capture` flies a mission in the batch simulator (:func:`sim.batch.trial.run_trial`)
with the mission's own solver, and wraps every controller's QP object (``_qp``, the
object with ``solve`` and ``is_set_up``) in a :class:`RecordingQp` right after the
controllers are built: each solve is forwarded unchanged, and a copy of what it was given
(P, q, A, l, u, x0 in the natural order of the two :class:`~agentd.control.qp.Pattern`
objects, which are kept by reference) is stored. The flight is the one the mission
flies; nothing in it is changed. :func:`save` and :func:`load` keep captured QPs in a
compressed ``.npz`` (no pickles).

Compare. :func:`compare` solves every captured QP with every backend twice:

- cold: a fresh solver object per QP (its setup included in the time), given the
  controller's x0;
- sequence: one solver object per agent, updated QP after QP in the order the controller
  solved them, with its x0 (the shifted previous plan) and its ``update_P`` flag: what the
  controller does every tick.

and measures the wall time of each call (``solve``, and in cold mode the construction as
well), the CPU time of this thread over the same call (the wall time a machine with
nothing else running would show: the machine's load average is in the result), the
solver's own time, iterations, and the QPs whose answer may not be flown (x is
None: the controller would brake). Every answer is held against a reference solution,
DAQP's with a fresh solver on the whole QP (no slack set; an active-set method solves exactly, up to its 1e-6 primal
tolerance; OSQP at 1e-9 where DAQP is missing or fails), itself checked against OSQP at
1e-9 on a sample (OSQP that tight is too slow to run on every QP: seconds on a few): by
the objective difference (relative to max(1, |J_ref|)), the largest difference of the
inputs (the first 3 Hu entries of x, m/s) and the largest constraint violation
max(l - Ax, Ax - u, 0) (normalised rows, about metres), computed here the same way for
every backend. DAQP (with its slack set where the controller would use one) is then held against its own whole-QP answer; its sequence row shows
what its warm start changes.
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from agentd.control.qp import Pattern, installed_backends, make_qp
from agentd.control.settings import SolverSettings

__all__ = ["CapturedQp", "RecordingQp", "capture", "compare", "save", "load", "default_sources", "run_bench_qp"]

#: OSQP far tighter than the controller's 1e-4: the reference where DAQP is missing, and its check
REFERENCE_SETTINGS = dict(eps_abs=1e-9, eps_rel=1e-9, max_iter=20_000, check_termination=1, accept_inaccurate=False)


@dataclass
class CapturedQp:
    """One QP as a controller gave it to its solver."""

    stream: str  #: "<mission>/<agent id>": the QPs of one controller, in order
    tick: int  #: index of this solve in its stream (every solve counts, captured or not)
    P: Pattern  #: shared by every QP of the stream
    A: Pattern
    nU: int  #: the first nU entries of x are the inputs (3 Hu)
    settings: SolverSettings  #: the mission's solver settings
    P_vals: np.ndarray
    q: np.ndarray
    A_vals: np.ndarray
    l: np.ndarray
    u: np.ndarray
    x0: np.ndarray | None
    update_P: bool = True
    status_val: int = 0  #: what the flown solver answered
    iterations: int = 0  #: and after how many iterations

    @property
    def source(self) -> str:
        return self.stream.rsplit("/", 1)[0]

    @property
    def n(self) -> int:
        return self.A.shape[1]

    @property
    def slacks(self) -> np.ndarray:
        """The slack columns (every column after the inputs), as the controller hands them to
        :func:`~agentd.control.qp.make_qp`: DAQP solves them as its slack set."""
        return np.arange(self.nU, self.n)

    @property
    def m(self) -> int:
        return self.A.shape[0]


class RecordingQp:
    """Forwards ``solve`` and ``is_set_up`` to the solver it wraps; stores a copy of every
    ``every``-th problem in ``out``."""

    def __init__(self, inner, stream: str, nU: int, settings: SolverSettings, out: list[CapturedQp], every: int = 1):
        if every < 1:
            raise ValueError("every must be >= 1")
        self._inner, self._stream, self._nU, self._settings = inner, stream, nU, settings
        self._out, self._every = out, every
        self._count = 0

    @property
    def is_set_up(self) -> bool:
        return self._inner.is_set_up

    def __getattr__(self, name: str):  # anything else the controller may ask its solver
        return getattr(self._inner, name)

    def solve(self, P_vals, q, A_vals, l, u, x0=None, *, update_P=True, update_A=True):
        keep = self._count % self._every == 0
        if keep:  # copied before the solve: the controller owns these arrays
            rec = CapturedQp(self._stream, self._count, self._inner.P, self._inner.A, self._nU, self._settings,
                             np.array(P_vals, float), np.array(q, float), np.array(A_vals, float),
                             np.array(l, float), np.array(u, float), None if x0 is None else np.array(x0, float),
                             bool(update_P))
        sol = self._inner.solve(P_vals, q, A_vals, l, u, x0, update_P=update_P, update_A=update_A)
        if keep:
            rec.status_val, rec.iterations = int(sol.status_val), int(sol.iterations)
            self._out.append(rec)
        self._count += 1
        return sol


def capture(mission, steps: int, every: int = 1, *, agents: int | None = None, seed: int | None = None,
            on_step: Callable[[int, float], None] | None = None) -> list[CapturedQp]:
    """Fly ``mission`` for at most ``steps`` ticks (fewer when the formation is reached: no
    settle period) and return the QPs its controllers solved, every ``every``-th of each;
    with ``agents``, of the first that many controlled agents only (all of them fly)."""
    import sim.batch.trial as batch

    if steps < 1:
        raise ValueError("steps must be >= 1")
    if agents is not None and agents < 1:
        raise ValueError("agents must be >= 1")
    flown = replace(mission, sim=replace(mission.sim, max_steps=int(steps)))
    out: list[CapturedQp] = []
    solver = mission.mpc.controller.solver

    def recording(ctls: list) -> None:
        for c in [c for c in ctls if c is not None][:agents]:
            c._qp = RecordingQp(c._qp, f"{mission.name}/{c.id}", c.nU, solver, out, every)

    batch.run_trial(flown, seed=mission.sim.seed if seed is None else seed, settle_steps=0, on_step=on_step,
                    on_controllers=recording)
    return out


# --------------------------------------------------------------------------- files


def save(qps: Sequence[CapturedQp], path: str | os.PathLike) -> None:
    """Write captured QPs to a compressed .npz: per stream its two patterns once and the
    values stacked tick by tick."""
    streams: dict[str, list[CapturedQp]] = {}
    where: dict[str, list[int]] = {}
    for i, r in enumerate(qps):
        streams.setdefault(r.stream, []).append(r)
        where.setdefault(r.stream, []).append(i)
    arrays: dict[str, np.ndarray] = {}
    meta = []
    for i, (name, recs) in enumerate(streams.items()):
        first = recs[0]
        for r in recs:
            if r.P is not first.P or r.A is not first.A:
                raise ValueError(f"stream {name}: its QPs do not share their patterns")
        pre = f"s{i}_"
        for key, pat in (("P", first.P), ("A", first.A)):
            rows, cols = pat.entries()
            arrays[pre + key + "_rows"], arrays[pre + key + "_cols"] = rows, cols
        for key in ("P_vals", "q", "A_vals", "l", "u"):
            arrays[pre + key] = np.stack([getattr(r, key) for r in recs])
        has_x0 = np.array([r.x0 is not None for r in recs])
        arrays[pre + "has_x0"] = has_x0
        arrays[pre + "x0"] = np.stack([r.x0 if r.x0 is not None else np.zeros(first.n) for r in recs])
        arrays[pre + "tick"] = np.array([r.tick for r in recs], np.int64)
        arrays[pre + "index"] = np.array(where[name], np.int64)  # the order of the list saved
        arrays[pre + "update_P"] = np.array([r.update_P for r in recs])
        arrays[pre + "status_val"] = np.array([r.status_val for r in recs], np.int64)
        arrays[pre + "iterations"] = np.array([r.iterations for r in recs], np.int64)
        meta.append({"stream": name, "P_shape": list(first.P.shape), "A_shape": list(first.A.shape),
                     "nU": first.nU, "settings": asdict(first.settings)})
    arrays["meta"] = np.array(json.dumps({"version": 1, "streams": meta}))
    np.savez_compressed(path, **arrays)


def load(path: str | os.PathLike) -> list[CapturedQp]:
    """Read what :func:`save` wrote (ValueError for a file that is not one)."""
    try:
        z = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except OSError as e:
        raise ValueError(f"{path}: cannot read it: {e.strerror or e}") from None
    except ValueError:
        raise ValueError(f"{path}: not a captured-QP file (not an .npz archive)") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: not a captured-QP file (one array, not an .npz archive)")
    with z:
        if "meta" not in z.files:
            raise ValueError(f"{path}: not a captured-QP file (no meta)")
        meta = json.loads(str(z["meta"]))
        if meta.get("version") != 1:
            raise ValueError(f"{path}: captured-QP file of an unknown version {meta.get('version')!r}")
        known = {f.name for f in fields(SolverSettings)}
        out: list[tuple[int, CapturedQp]] = []
        for i, s in enumerate(meta["streams"]):
            pre = f"s{i}_"
            pats = {}
            for key in ("P", "A"):
                pat = Pattern(*s[f"{key}_shape"])
                pat.add(z[pre + key + "_rows"], z[pre + key + "_cols"])
                pats[key] = pat
            kept = {k: v for k, v in s["settings"].items() if k in known}
            if kept.get("backend") not in installed_backends():  # flown by a solver not installed here
                kept.pop("backend", None)
            settings = SolverSettings(**kept)
            vals = {key: z[pre + key] for key in ("P_vals", "q", "A_vals", "l", "u", "x0", "has_x0", "tick", "index",
                                                  "update_P", "status_val", "iterations")}
            for j in range(len(vals["tick"])):
                out.append((int(vals["index"][j]), CapturedQp(
                    s["stream"], int(vals["tick"][j]), pats["P"], pats["A"], int(s["nU"]), settings,
                    vals["P_vals"][j], vals["q"][j], vals["A_vals"][j], vals["l"][j], vals["u"][j],
                    vals["x0"][j] if vals["has_x0"][j] else None, bool(vals["update_P"][j]),
                    int(vals["status_val"][j]), int(vals["iterations"][j]))))
    out.sort(key=lambda t: t[0])
    return [r for _i, r in out]


# --------------------------------------------------------------------------- compare


def _matrices(r: CapturedQp):
    """The full symmetric P (from its upper triangle) and A, sparse."""
    Pu = r.P.matrix(r.P_vals)
    return (Pu + Pu.T - sp.diags(Pu.diagonal())).tocsr(), r.A.matrix(r.A_vals).tocsr()


def _objective(r: CapturedQp, x: np.ndarray, mats=None) -> float:
    P = (mats or _matrices(r))[0]
    return float(0.5 * x @ (P @ x) + r.q @ x)


def _violation(r: CapturedQp, x: np.ndarray, mats=None) -> float:
    Ax = (mats or _matrices(r))[1] @ x
    return float(max(0.0, np.max(r.l - Ax), np.max(Ax - r.u)))


def _stats(v: Sequence[float]) -> dict:
    a = np.asarray(v, float)
    if a.size == 0:
        return {"median": None, "p99": None, "max": None}
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def _reference(qps: Sequence[CapturedQp], progress, checks: int) -> tuple[list[np.ndarray | None], dict]:
    """The reference solution of every QP: DAQP (an active-set method: exact up to its
    1e-6 primal tolerance) with a fresh solver, or OSQP at 1e-9 where DAQP is not installed
    or does not solve. DAQP is held against OSQP at 1e-9 on ``checks`` QPs spread evenly."""
    have = installed_backends()
    xs: list[np.ndarray | None] = []
    tight_used = missing = 0

    def tight(r: CapturedQp):
        sol = make_qp(r.P, r.A, replace(r.settings, backend="osqp", **REFERENCE_SETTINGS)).solve(
            r.P_vals, r.q, r.A_vals, r.l, r.u, r.x0)
        return sol.x if sol.status_val == 1 else None

    for r in qps:
        x = None
        if "daqp" in have:
            d = make_qp(r.P, r.A, replace(r.settings, backend="daqp", slack_set=False)).solve(r.P_vals, r.q, r.A_vals, r.l, r.u, r.x0)
            x = d.x if d.status_val == 1 else None
        if x is None:
            x = tight(r)
            tight_used += x is not None
        missing += x is None
        xs.append(x)
        if progress:
            progress()
    info: dict = {"solver": "daqp, a fresh solver per QP" if "daqp" in have else "osqp, eps_abs = eps_rel = 1e-9",
                  "osqp_1e-9_where_daqp_did_not_solve": tight_used, "without_reference": missing}
    if "daqp" in have and checks > 0:
        idx = np.unique(np.linspace(0, len(qps) - 1, min(checks, len(qps))).round().astype(int))
        d_u, d_obj, unconverged = [], [], 0
        for i in idx:
            r, xr = qps[i], xs[i]
            xt = tight(r)
            if xt is None or xr is None:
                unconverged += 1
                continue
            d_u.append(float(np.max(np.abs(xr[: r.nU] - xt[: r.nU]))))
            Jt = _objective(r, xt)
            d_obj.append(abs(_objective(r, xr) - Jt) / max(1.0, abs(Jt)))
        info["check_against_osqp_1e-9"] = {
            "qps": len(d_u), "osqp_not_converged": unconverged,
            "u_abs_max_m_s": max(d_u) if d_u else None, "objective_rel_max": max(d_obj) if d_obj else None}
    return xs, info


def _solve_all(qps: Sequence[CapturedQp], backend: str, mode: str, progress) -> list[tuple]:
    """(solution, wall_s, cpu_s) per QP, in the order of ``qps``. The CPU time (this
    thread's) is what the wall time would be on a machine with nothing else running."""
    out: list[tuple] = [None] * len(qps)  # type: ignore[list-item]
    if mode == "cold":
        for i, r in enumerate(qps):
            t0, c0 = time.perf_counter(), time.thread_time()
            sol = make_qp(r.P, r.A, replace(r.settings, backend=backend), slacks=r.slacks).solve(r.P_vals, r.q, r.A_vals, r.l, r.u, r.x0)
            out[i] = (sol, time.perf_counter() - t0, time.thread_time() - c0)
            if progress:
                progress()
        return out
    solvers: dict[str, object] = {}
    order = sorted(range(len(qps)), key=lambda i: (qps[i].stream, qps[i].tick))
    for i in order:
        r = qps[i]
        qp = solvers.get(r.stream)
        if qp is None:
            qp = solvers[r.stream] = make_qp(r.P, r.A, replace(r.settings, backend=backend), slacks=r.slacks)
        t0, c0 = time.perf_counter(), time.thread_time()
        sol = qp.solve(r.P_vals, r.q, r.A_vals, r.l, r.u, r.x0, update_P=r.update_P)
        out[i] = (sol, time.perf_counter() - t0, time.thread_time() - c0)
        if progress:
            progress()
    return out


def _summary(qps, results, ref_x, ref_J, mats) -> dict:
    wall = [w * 1e3 for _s, w, _c in results]
    cpu = [c * 1e3 for _s, _w, c in results]
    own = [s.run_time_s * 1e3 for s, _w, _c in results]
    iters = [s.iterations for s, _w, _c in results]
    statuses: dict[str, int] = {}
    for s, _w, _c in results:
        statuses[str(s.status_val)] = statuses.get(str(s.status_val), 0) + 1
    d_obj, d_u, viol = [], [], []
    for r, (s, _w, _c), xr, Jr, mt in zip(qps, results, ref_x, ref_J, mats):
        if s.x is None:
            continue
        viol.append(_violation(r, s.x, mt))
        if xr is not None:
            d_u.append(float(np.max(np.abs(s.x[: r.nU] - xr[: r.nU]))))
            d_obj.append(abs(_objective(r, s.x, mt) - Jr) / max(1.0, abs(Jr)))
    return {
        "wall_ms": _stats(wall),
        "cpu_ms": _stats(cpu),
        "solver_ms": _stats(own),
        "iterations": {"median": float(np.median(iters)), "p99": float(np.percentile(iters, 99)), "max": int(max(iters))},
        "failures": sum(s.x is None for s, _w, _c in results),
        "statuses": dict(sorted(statuses.items())),
        "vs_reference": {
            "compared": len(d_u),
            "objective_rel_max": max(d_obj) if d_obj else None,
            "u_abs_max_m_s": max(d_u) if d_u else None,
            "u_abs_p99_m_s": float(np.percentile(d_u, 99)) if d_u else None,
        },
        "violation_max": max(viol) if viol else None,
    }


def compare(qps: Sequence[CapturedQp], backends: Sequence[str] | None = None, *,
            progress: Callable[[], None] | None = None, checks: int = 60) -> dict:
    """Solve every QP with every backend (default: all installed), cold and in sequence;
    the figures of the module docstring, per backend and mode, and per source (mission)."""
    have = installed_backends()
    names = list(have if backends is None else backends)
    for b in names:
        if b not in have:
            raise ValueError(f"QP backend {b!r} is not installed; installed: {', '.join(have)}")
    if not qps:
        raise ValueError("no QPs to compare")
    ref_x, ref_info = _reference(qps, progress, checks)
    mats = [_matrices(r) for r in qps]
    ref_J = [_objective(r, x, mt) if x is not None else math.nan for r, x, mt in zip(qps, ref_x, mats)]
    sources = sorted({r.source for r in qps})
    out: dict = {"reference": ref_info, "backends": {}, "by_source": {s: {} for s in sources}}
    for b in names:
        out["backends"][b] = {}
        for mode in ("cold", "sequence"):
            res = _solve_all(qps, b, mode, progress)
            out["backends"][b][mode] = _summary(qps, res, ref_x, ref_J, mats)
            for src in sources:
                idx = [i for i, r in enumerate(qps) if r.source == src]
                wall = [res[i][1] * 1e3 for i in idx]
                cpu = [res[i][2] * 1e3 for i in idx]
                cell = out["by_source"][src].setdefault(b, {})
                cell[f"{mode}_wall_ms_median"] = float(np.median(wall))
                cell[f"{mode}_wall_ms_p99"] = float(np.percentile(wall, 99))
                cell[f"{mode}_cpu_ms_median"] = float(np.median(cpu))
                cell[f"{mode}_failures"] = sum(res[i][0].x is None for i in idx)
    return out


# --------------------------------------------------------------------------- the bench

#: generated scenarios of the default run: (family, N), seed 0
GENERATED = (("scatter-ring", 6), ("row-gates", 6), ("circle-swap-post", 8), ("grid-line", 9), ("grid-shape", 10))


def default_sources() -> list[Path]:
    """Every shipped mission (deploy/missions/*.toml of this checkout)."""
    root = Path(__file__).resolve().parents[2] / "deploy" / "missions"
    return sorted(root.glob("*.toml"))


def generated_missions(count: int) -> list:
    """The first ``count`` scenarios of :data:`GENERATED` (seed 0, then 1, ... past the end)."""
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover - exercised on Python 3.10 only
        import tomli as tomllib

    from agentd.config.mission import parse_mission
    from sim.batch.scenarios import generate

    out = []
    for k in range(count):
        fam, n = GENERATED[k % len(GENERATED)]
        sc = generate(fam, n, k // len(GENERATED))
        out.append(parse_mission(tomllib.loads(sc.toml()), sc.name))
    return out


def run_bench_qp(missions: Sequence, steps: int, backends: Sequence[str] | None = None, *,
                 every: int = 1, agents: int | None = None, qps: Sequence[CapturedQp] | None = None,
                 save_to: str | os.PathLike | None = None, quiet: bool = False) -> dict:
    """Capture (unless ``qps`` are given), optionally save, compare; the JSON-able result."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    if qps is None:
        captured: list[CapturedQp] = []
        for m in missions:
            with tqdm(total=steps, desc=f"capture {m.name}", unit="tick", file=sys.stderr, disable=quiet, leave=False) as bar:
                captured += capture(m, steps, every, agents=agents, on_step=lambda k, e: bar.update())
        qps = captured
    if save_to is not None:
        save(qps, save_to)
    t_capture = time.perf_counter() - t0
    names = list(installed_backends() if backends is None else backends)
    total = len(qps) * (1 + 2 * len(names))
    with tqdm(total=total, desc="solve", unit="QP", file=sys.stderr, disable=quiet, leave=False) as bar:
        res = compare(qps, names, progress=bar.update)
    n = np.array([r.n for r in qps])
    m = np.array([r.m for r in qps])
    per_source: dict[str, int] = {}
    flown_by: dict[str, str] = {}
    for r in qps:
        per_source[r.source] = per_source.get(r.source, 0) + 1
        flown_by[r.source] = r.settings.backend
    return {
        "qps": len(qps),
        "streams": len({r.stream for r in qps}),
        "per_source": per_source,
        "flown_by": flown_by,  #: the backend that flew each mission (its x0 are that solver's shifted plans)
        "sizes": {"n": {"min": int(n.min()), "median": float(np.median(n)), "max": int(n.max())},
                  "m": {"min": int(m.min()), "median": float(np.median(m)), "max": int(m.max())}},
        "steps": steps,
        "every": every,
        "agents_per_mission": agents,
        **res,
        "capture_s": t_capture,
        "wall_s": time.perf_counter() - t0,
        "machine": {"python": platform.python_version(), "processor": platform.machine(), "cpus": os.cpu_count(),
                    "load_average_1_5_15": list(os.getloadavg()) if hasattr(os, "getloadavg") else None},
    }
