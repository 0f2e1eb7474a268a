"""`python -m sim.batch.generalization` (`make generalization`): the controller's defaults on
generated missions, next to ORCA on the same geometries.

It writes the families of :mod:`sim.batch.scenarios` (mission files with no tuning at all)
into ``OUT/missions/``, flies every file once with the batch simulator
(:func:`sim.batch.trial.run_trial`, one trial per file, on ``--jobs`` processes) with the
kinematic point and with the dynamic quadrotor (``--plant dynamic``, only N <= 12), flies
ORCA (:mod:`sim.batch.orca`) on the same starts, goals and posts with the same plant, and
prints one Markdown table: per family and plant, and over all families,

- ``trials``;
- ``success``: formation reached within the file's ``max_steps``: the formation error
  (:func:`sim.batch.result.formation_errors`) within ``sim.formation_tolerance_m``, the same
  test for the MPC and for ORCA;
- ``below D``: trials in which the true motion between ticks (the referee,
  :mod:`agentd.agent.referee`, settle period included) brought a pair of agents, or an agent
  and a post's surface, closer than D - 0.1 mm (the 0.1 mm absorbs RVO2's single
  precision: ORCA agents in contact sit at D to within 1e-6 m);
- ``closest pair``: the smallest horizontal centre distance of any pair (true motion);
- ``closest post``: the smallest horizontal distance of any agent to a post's surface;
- ``median t``: the median time (s) to the formation over the successful trials.

With ORCA, two more: the trials both formed, and the median times of the MPC and of ORCA
over those trials (the comparison the benchmark is judged by: the MPC's median over all
its successes also holds missions ORCA never completes).

The same five columns follow for ORCA. Defaults: every family, N in 4, 6, 8, 12, 16, 20
with most seeds at small N (N = 30, about 20 minutes a trial on one core, only on request) (:data:`KINEMATIC_SEEDS`, :data:`DYNAMIC_SEEDS`: each
(family, N) gets its seeds 0, 1, ...; the dynamic plant flies the first seeds of the
same files). ``--quick``: N in 4, 8 with one seed. Writes ``OUT/generalization.json``
(the settings, every trial's row and the table) and ``OUT/table.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import statistics
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["DYNAMIC_SEEDS", "KINEMATIC_SEEDS", "build_work", "main", "run", "summarise", "table_markdown"]

#: seeds per N of the default run (kinematic point): 320 trials over the five families, most
#: at small N. A trial's cost grows about as N^2.5 per step, and a failed one flies its whole
#: budget: measured on 2 cores, N = 4 takes about 2 s, 12 about 10-60 s, 20 about 90-380 s and
#: 30 about 1000-1500 s, so N = 30 is not in the default run (``--n 30 --seeds 1`` flies it)
KINEMATIC_SEEDS = {4: 40, 6: 14, 8: 6, 12: 2, 16: 1, 20: 1}
#: seeds per N flown with the dynamic plant too (the first seeds of the same files): 100 trials
DYNAMIC_SEEDS = {4: 10, 6: 6, 8: 3, 12: 1}
DYNAMIC_MAX_N = 12
QUICK_N = (4, 8)
BELOW_D_TOL_M = 1e-4  #: a trial is "below D" when some distance fell under D - this (m)
#: what the generated missions are flown with: the thesis's point; the 12-state quadrotor with
#: its feedback-linearising velocity loop, as a generic 1 kg vehicle and with the Bebop 2's
#: parameter set (sim/plants/quadrotor.py, plausible values for the class, not an identified
#: vehicle); and rotorpy's multirotor (the [rotorpy] extra). All but the point fly the
#: dynamic plant's seeds, N <= 12.
PLANTS = ("kinematic", "dynamic", "bebop2", "rotorpy")


def plant_spec(plant: str):
    """The :class:`sim.plants.PlantSpec` of one of :data:`PLANTS`."""
    from sim.plants import DEFAULT_RATE_HZ, PlantSpec

    if plant == "bebop2":
        return PlantSpec(kind="dynamic", vehicle="bebop2")
    if plant == "rotorpy":
        return PlantSpec(kind="rotorpy", rate_hz=DEFAULT_RATE_HZ["rotorpy"])
    return PlantSpec(kind=plant)
#: the ORCA runs beside the MPC: (the row's key, ORCA's speed rule (sim.batch.orca), the key of
#: the median times over the trials both formed): heading for the goal at the box's reach in
#: that direction (the MPC's own limit), and at the corners' speed everywhere
ORCA_RUNS = (("orca", "box", "both_formed"), ("orca_disc", "disc", "both_formed_disc"))


def git_state() -> dict:
    """The commit the measurement ran on, and whether the controller's files differ from it."""
    root = Path(__file__).resolve().parents[2]

    def git(*a: str) -> str:
        try:
            return subprocess.run(["git", *a], cwd=root, capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    dirty = git("diff", "--name-only", "HEAD", "--", "agentd", "sim", "drivers")
    return {"commit": git("log", "-1", "--format=%h"), "dirty_files": dirty.split()}


def _estimated_cost(n: int, max_steps: int, plant: str) -> float:
    return max_steps * n ** 2.5 * {"kinematic": 1.0, "rotorpy": 4.0}.get(plant, 1.3)


def build_work(families, ns, seeds_for, plants, out: Path) -> tuple[list[dict], list[Path]]:
    """Write the missions and list the trials: one dict per (file, plant)."""
    from sim.batch.scenarios import generate

    from agentd.control.settings import AvoidanceSettings

    D = AvoidanceSettings().D
    mdir = out / "missions"
    mdir.mkdir(parents=True, exist_ok=True)
    work, paths = [], []
    for fam in families:
        for n in ns:
            seeds = {plant: seeds_for(plant, n) for plant in plants}
            for seed in range(max(seeds.values(), default=0)):
                sc = generate(fam, n, seed, D=D)
                p = mdir / f"{sc.name}.toml"
                p.write_text(sc.toml())
                paths.append(p)
                for plant in plants:
                    if seed < seeds[plant]:
                        work.append({"path": str(p), "name": sc.name, "family": fam, "n": n, "seed": seed, "plant": plant,
                                     "max_steps": sc.max_steps, "posts": len(sc.posts), "longest_m": round(sc.longest_m, 3)})
    work.sort(key=lambda w: -_estimated_cost(w["n"], w["max_steps"], w["plant"]))
    return work, paths


def budget_steps(file_steps: int, file_T_s: float, T_s: float) -> int:
    """A generated file's step budget (``[sim] max_steps``, written for its own T) for a
    flight at ``T_s`` instead: the budget is a time (sim/batch/scenarios.py), so the same
    seconds, in steps of the clock flown."""
    return int(math.ceil(file_steps * file_T_s / T_s - 1e-9))


def _fly(job: tuple[dict, bool]) -> dict:
    """One generated mission, one plant: the MPC's figures and ORCA's (worker process)."""
    w, with_orca = job
    from dataclasses import replace

    from agentd.config.mission import load_mission

    from sim.batch.scenarios import T_S
    from sim.batch.trial import run_trial, trial_summary

    overrides = w.get("overrides") or []
    mission = load_mission(w["path"], overrides=overrides)
    spec = plant_spec(w["plant"])
    T = mission.mpc.controller.T
    if T != T_S and not any(o.strip().startswith("sim.max_steps") for o in overrides):  # another clock: the same seconds
        mission = replace(mission, sim=replace(mission.sim, max_steps=budget_steps(mission.sim.max_steps, T_S, T)))
        w = {**w, "max_steps": mission.sim.max_steps}
    t0 = time.perf_counter()
    s = trial_summary(run_trial(mission, mission.sim.seed, plant=spec), mission.sim.seed)
    wall = time.perf_counter() - t0
    D = mission.mpc.avoidance.D
    row = dict(w)
    row["T_s"] = T
    row["D_m"] = D
    mpc = {k: s[k] for k in ("success", "iterations_to_formation", "steps", "min_distance_m", "min_obstacle_clearance_m",
                             "violation_steps", "min_distance_continuous_m", "min_obstacle_clearance_continuous_m",
                             "violation_steps_continuous", "violation_steps_after_formation", "fallbacks", "slack_steps",
                             "final_formation_error_m", "horizon_caveat")}
    mpc["time_to_formation_s"] = None if s["iterations_to_formation"] is None else s["iterations_to_formation"] * T
    mpc["below_D"] = _below(mpc, D)
    mpc["wall_s"] = round(wall, 2)
    row["mpc"] = _finite(mpc)
    if with_orca:
        from sim.batch.orca import OrcaSetup, fly_orca

        for key, rule, _both in ORCA_RUNS:
            o = fly_orca(mission, spec, setup=OrcaSetup(mission, rule))
            o["below_D"] = _below(o, D)
            row[key] = _finite(o)
    return row


def _below(fig: dict, D: float) -> bool:
    worst = min(v for v in (fig.get("min_distance_continuous_m"), fig.get("min_obstacle_clearance_continuous_m"), math.inf)
                if v is not None)
    return worst < D - BELOW_D_TOL_M


def _finite(d: dict) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def _progress_line(done: int, total: int, t0: float, r: dict) -> str:
    m = r["mpc"]

    def part(f: dict, key_t: str) -> str:
        ok = f"reached in {f[key_t]:.1f} s" if f["success"] else "FAILED"
        d = f["min_distance_continuous_m"]
        c = f["min_obstacle_clearance_continuous_m"]
        txt = f"{ok}, closest {d:.3f} m" if d is not None else ok
        if c is not None:
            txt += f", post {c:.3f} m"
        return txt + (" BELOW D" if f["below_D"] else "")

    line = f"[{done}/{total} {time.perf_counter() - t0:6.0f} s] {r['name']} {r['plant']}: MPC {part(m, 'time_to_formation_s')} ({m['wall_s']:.0f} s)"
    if "orca" in r:
        line += f" | ORCA {part(r['orca'], 'time_to_goal_s')}"
    return line


def run(work: list[dict], jobs: int, with_orca: bool, progress=None) -> list[dict]:
    """Fly every trial of ``work`` on ``jobs`` processes; rows in the order of ``work``'s names."""
    t0 = time.perf_counter()
    jobs = max(1, min(jobs, len(work)))
    rows: list[dict] = []
    items = [(w, with_orca) for w in work]
    if jobs == 1:
        for it in items:
            rows.append(_fly(it))
            if progress:
                progress(_progress_line(len(rows), len(items), t0, rows[-1]))
    else:
        ctx = mp.get_context("fork" if sys.platform.startswith("linux") else "spawn")
        with ctx.Pool(jobs) as pool:
            for r in pool.imap_unordered(_fly, items, chunksize=1):
                rows.append(r)
                if progress:
                    progress(_progress_line(len(rows), len(items), t0, r))
    return sorted(rows, key=lambda r: (r["plant"], r["family"], r["n"], r["seed"]))


def _group(rows: list[dict], key: str, t_key: str) -> dict:
    figs = [r[key] for r in rows if key in r]
    if not figs:
        return {"trials": 0}
    times = [f[t_key] for f in figs if f["success"]]
    mins = lambda k: min((f[k] for f in figs if f[k] is not None), default=None)  # noqa: E731
    return {
        "trials": len(figs),
        "success": sum(1 for f in figs if f["success"]),
        "below_D": sum(1 for f in figs if f["below_D"]),
        "closest_pair_m": mins("min_distance_continuous_m"),
        "closest_post_m": mins("min_obstacle_clearance_continuous_m"),
        "median_time_s": statistics.median(times) if times else None,
    }


def summarise(rows: list[dict], families, plants) -> list[dict]:
    """The table: per plant, each family and then "all"."""
    out = []
    for plant in plants:
        pr = [r for r in rows if r["plant"] == plant]
        if not pr:
            continue
        for fam in [*families, "all"]:
            sel = pr if fam == "all" else [r for r in pr if r["family"] == fam]
            if not sel:
                continue
            row = {"family": fam, "plant": plant, "n": sorted({r["n"] for r in sel}),
                   "mpc": _group(sel, "mpc", "time_to_formation_s"),
                   **{okey: _group(sel, okey, "time_to_goal_s") for okey, _rule, _both in ORCA_RUNS}}
            # the must-reach's comparison: median times over the trials both formed (ORCA
            # heading for its goal at the box's speed; and at the corners' speed everywhere)
            for okey, _rule, key in ORCA_RUNS:
                both = [r for r in sel if okey in r and r["mpc"]["success"] and r[okey]["success"]]
                row[key] = {
                    "trials": len(both),
                    "mpc_median_time_s": statistics.median(r["mpc"]["time_to_formation_s"] for r in both) if both else None,
                    "orca_median_time_s": statistics.median(r[okey]["time_to_goal_s"] for r in both) if both else None,
                }
            out.append(row)
    return out


def table_markdown(table: list[dict], with_orca: bool) -> str:
    def f(v, nd=3):
        return "-" if v is None else f"{v:.{nd}f}"

    def frac(g, k):
        return f"{g[k]}/{g['trials']}"

    head = ["family", "plant", "N", "trials", "success", "below D", "closest pair (m)", "closest post (m)", "median t (s)"]
    if with_orca:
        head += ["ORCA trials", "ORCA success", "ORCA below D", "ORCA closest pair (m)", "ORCA closest post (m)", "ORCA median t (s)",
                 "both formed", "median t, both formed: MPC / ORCA (s)",
                 "ORCA at the corner speed: success", "median t, both formed: MPC / ORCA (s)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for t in table:
        g, o = t["mpc"], t["orca"]
        ns = t["n"]
        cells = [t["family"], t["plant"], f"{ns[0]}-{ns[-1]}" if len(ns) > 1 else str(ns[0]), str(g["trials"]),
                 frac(g, "success"), frac(g, "below_D"), f(g["closest_pair_m"]), f(g["closest_post_m"]), f(g["median_time_s"], 1)]
        if with_orca:
            if o["trials"]:
                b = t.get("both_formed") or {"trials": 0, "mpc_median_time_s": None, "orca_median_time_s": None}
                cells += [str(o["trials"]), frac(o, "success"), frac(o, "below_D"), f(o["closest_pair_m"]),
                          f(o["closest_post_m"]), f(o["median_time_s"], 1), str(b["trials"]),
                          f"{f(b['mpc_median_time_s'], 1)} / {f(b['orca_median_time_s'], 1)}"]
                od = t.get("orca_disc") or {"trials": 0}
                bd = t.get("both_formed_disc") or {"trials": 0, "mpc_median_time_s": None, "orca_median_time_s": None}
                cells += [frac(od, "success") if od["trials"] else "-",
                          f"{f(bd['mpc_median_time_s'], 1)} / {f(bd['orca_median_time_s'], 1)}" if od["trials"] else "-"]
            else:
                cells += ["-"] * 10
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _parse_plants(text: str) -> list[str]:
    from agentd.errors import UsageError

    out = []
    for p in (x.strip() for x in text.split(",")):
        if p not in PLANTS:
            raise UsageError(f"--plants {p!r}: unknown plant; known: {', '.join(PLANTS)}")
        if p not in out:
            out.append(p)
    return out


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sim.batch.generalization", description=__doc__.split("\n\n")[0])
    p.add_argument("--families", default=None, metavar="F[,F...]", help="families (default all)")
    p.add_argument("--n", default=None, metavar="N[,N...]", help="numbers of agents, 2..64 (default 4,6,8,12,16,20; N = 30 took 31 s for one seed of each family on 2 jobs)")
    p.add_argument("--seeds", type=int, default=None,
                   help="seeds per family and N, for every plant (default: the schedule KINEMATIC_SEEDS / DYNAMIC_SEEDS, "
                        "most seeds at small N)")
    p.add_argument("--plants", default="kinematic,dynamic",
                   help=f"of {','.join(PLANTS)} (default kinematic,dynamic; all but kinematic only N <= 12; rotorpy needs "
                        "the [rotorpy] extra)")
    p.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--no-orca", action="store_true", help="do not fly ORCA (no need for the [bench] extra)")
    p.add_argument("--quick", action="store_true", help="smoke run: N in 4, 8 and one seed (2-3 minutes on 2 cores)")
    p.add_argument("--out", type=Path, default=Path("out/generalization"), help="output directory (default out/generalization)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override a mission key in every file, as agentd sim --set (repeatable); the table then "
                        "measures those settings, not the defaults")
    return p


def main(argv: list[str] | None = None) -> int:
    from agentd.errors import UsageError

    from sim.batch.scenarios import check_out_dir, parse_families, parse_n_list

    args = parser().parse_args(argv)
    try:
        families = parse_families(args.families, flag="--families")
        plants = _parse_plants(args.plants)
        if args.n is not None:
            ns = parse_n_list(args.n)
        else:
            ns = list(QUICK_N) if args.quick else sorted(KINEMATIC_SEEDS)
        if args.seeds is not None and args.seeds < 1:
            raise UsageError(f"--seeds {args.seeds}: must be >= 1")
        if args.jobs < 1:
            raise UsageError(f"--jobs {args.jobs}: must be >= 1")
        out = check_out_dir(args.out)
        with_orca = not args.no_orca
        if with_orca:
            from sim.batch.orca import require_pyrvo

            try:
                require_pyrvo()
            except ImportError as e:
                raise UsageError(str(e)) from None
    except UsageError as e:
        print(f"sim.batch.generalization: error: {e}", file=sys.stderr)
        return 2

    def seeds_for(plant: str, n: int) -> int:
        if plant not in plants or (plant != "kinematic" and n > DYNAMIC_MAX_N):
            return 0
        if args.seeds is not None:
            return args.seeds
        if args.quick:
            return 1
        table = KINEMATIC_SEEDS if plant == "kinematic" else DYNAMIC_SEEDS
        return table.get(n, 1)

    from agentd.control.settings import AvoidanceSettings
    from agentd.config.mission import load_mission, mission_to_dict

    work, paths = build_work(families, ns, seeds_for, plants, out)
    if work and args.overrides:
        from agentd.config.mission import MissionError

        try:  # a bad key or value is refused here, naming it, before anything flies
            load_mission(paths[0], overrides=args.overrides)
        except MissionError as e:
            print(f"sim.batch.generalization: error: --set: {e}", file=sys.stderr)
            return 2
        for w in work:
            w["overrides"] = list(args.overrides)
    if not work:
        print("sim.batch.generalization: error: nothing to fly (the plants other than kinematic fly only N <= 12)",
              file=sys.stderr)
        return 2
    first = load_mission(paths[0], overrides=args.overrides)
    c = first.mpc.controller
    info = {"git": git_state(), "families": families, "n": ns, "plants": plants, "jobs": args.jobs,
            "seeds": {p: {n: seeds_for(p, n) for n in ns} for p in plants},
            "trials": {p: sum(1 for w in work if w["plant"] == p) for p in plants},
            "overrides": list(args.overrides), "D_m": AvoidanceSettings().D, "T_s": c.T, "below_D_tolerance_m": BELOW_D_TOL_M,
            "defaults": mission_to_dict(first)}
    for key in ("agents", "obstacles", "mission", "sim"):
        info["defaults"].pop(key, None)
    line = (f"{len(work)} trials ({', '.join(f'{v} {k}' for k, v in info['trials'].items())}) of {len(paths)} generated mission files "
            f"in {out / 'missions'}, {args.jobs} jobs; controller defaults of commit {info['git']['commit']}"
            f"{' (working tree differs in ' + ', '.join(info['git']['dirty_files']) + ')' if info['git']['dirty_files'] else ''}")
    if with_orca:
        from sim.batch.orca import OrcaSetup

        s = OrcaSetup(first).as_dict()
        s.pop("max_neighbors")
        info["orca"] = s
        line += (f"\nORCA (pyrvo/RVO2): max speed the reach of the MPC's input box u in [{c.u_min[0]:g}, {c.u_max[0]:g}] x "
                 f"[{c.u_min[1]:g}, {c.u_max[1]:g}] m/s in the direction of the goal (and, in the last columns, "
                 f"{s['max_speed_m_s']:.3f} m/s in every direction, the box's corners), radius D/2 = "
                 f"{s['radius_m']:.3f} m, posts as {s['polygon_sides']}-gons around radius + D/2 (agent radius D/2 + polygon "
                 f"D/2 = D from the surface), time step T = {c.T:g} s, horizons {s['time_horizon_s']:g} s / "
                 f"{s['time_horizon_obst_s']:g} s (agents / posts), preferred velocity (goal - x) / "
                 f"{s['arrival_time_constant_s']:g} s capped at the max speed")
    if not args.quiet:
        print(line, file=sys.stderr)
    t0 = time.perf_counter()
    try:
        rows = run(work, args.jobs, with_orca, progress=None if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True)))
    except KeyboardInterrupt:
        print("sim.batch.generalization: interrupted", file=sys.stderr)
        return 130
    elapsed = time.perf_counter() - t0
    table = summarise(rows, families, plants)
    md = table_markdown(table, with_orca)
    info["elapsed_s"] = round(elapsed, 1)
    doc = {"settings": info, "table": table, "trials": rows}
    (out / "generalization.json").write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    what = "defaults" if not args.overrides else "defaults with " + ", ".join(args.overrides)
    head = (f"Generalization: the controller's {what} (commit {info['git']['commit']}) on {len(paths)} generated "
            f"mission files, {len(rows)} trials, {elapsed:.0f} s on {args.jobs} jobs. below D: the true motion came closer than "
            f"D = {info['D_m']:g} m (less {BELOW_D_TOL_M * 1e3:g} mm) to another agent or a post's surface; closest: the "
            f"smallest distances over all trials; median t: over the successful trials.")
    (out / "table.md").write_text(head + "\n\n" + md + "\n")
    print(head)
    print()
    print(md)
    if not args.quiet:
        print(f"wrote {out / 'generalization.json'} and {out / 'table.md'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
