"""`python -m sim.batch.dynamic_table`: iterations to formation of the post missions with the
kinematic, dynamic and rotorpy plants, on the committed clock (T = 0.01 s) and retimed
(`agentd retime`: the same per-tick problem at T = 0.05 and 0.1 s), next to the thesis's
Python (about 50) and Gazebo (about 300) runs. Prints a Markdown table and the real-time
factor of each run (simulated seconds per wall second, controllers and plants together)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from agentd.config.mission import load_mission, retime_overrides

from sim.batch.trial import run_trial
from sim.plants import PlantSpec

MISSIONS = Path(__file__).resolve().parents[2] / "deploy" / "missions"
NAMES = ("formation-4-post", "formation-4-post-connectivity")


def plants(with_rotorpy: bool) -> list[tuple[str, PlantSpec]]:
    out = [("kinematic", PlantSpec()), ("dynamic generic_1kg", PlantSpec(kind="dynamic")),
           ("dynamic bebop2", PlantSpec(kind="dynamic", vehicle="bebop2"))]
    if with_rotorpy:
        out.append(("rotorpy", PlantSpec(kind="rotorpy", rate_hz=200.0)))
    return out


def run(periods=(0.01, 0.05, 0.1), seconds: float = 30.0, with_rotorpy: bool = True, progress=None) -> list[dict]:
    rows = []
    for name in NAMES:
        base = load_mission(MISSIONS / f"{name}.toml")
        for T in periods:
            ov = [] if abs(T - base.mpc.controller.T) < 1e-12 else list(retime_overrides(base, T))
            ov.append(f"sim.max_steps={int(round(seconds / T))}")
            m = load_mission(MISSIONS / f"{name}.toml", ov)
            for label, spec in plants(with_rotorpy):
                t0 = time.perf_counter()
                r = run_trial(m, m.sim.seed, plant=spec)  # with the mission's settle period after the formation
                wall = time.perf_counter() - t0
                row = {"mission": name, "T_s": T, "plant": label, "iterations": r.reached_step, "max_steps": m.sim.max_steps,
                       "min_distance_m": round(r.min_pair_distance_m(), 3), "violation_steps": r.violation_steps(),
                       "min_distance_continuous_m": round(r.min_pair_distance_continuous_m(), 3),
                       "min_obstacle_clearance_m": round(r.min_obstacle_clearance_m(), 3),
                       "min_obstacle_clearance_continuous_m": round(r.min_obstacle_clearance_continuous_m(), 3),
                       "violation_steps_continuous": r.violation_steps_continuous(),
                       "violation_steps_after_formation": r.violation_steps_after_formation(),
                       "connectivity_violation_steps": r.connectivity_violation_steps(),
                       "real_time_factor": round(r.steps * T / wall, 1)}
                rows.append(row)
                if progress:
                    progress(row)
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| mission | T (s) | plant | iterations to formation | closest pair, ticks / true motion (m) | "
             "closest to the post, ticks / true motion (m) | steps below D, ticks / true motion | of those after the formation | "
             "steps beyond E | real-time factor |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        its = r["iterations"] if r["iterations"] is not None else f"not in {r['max_steps']}"
        e = r["connectivity_violation_steps"] if "connectivity" in r["mission"] else "-"
        after = "-" if r["violation_steps_after_formation"] is None else r["violation_steps_after_formation"]
        lines.append(f"| {r['mission']} | {r['T_s']:g} | {r['plant']} | {its} | {r['min_distance_m']:.3f} / "
                     f"{r['min_distance_continuous_m']:.3f} | {r['min_obstacle_clearance_m']:.3f} / "
                     f"{r['min_obstacle_clearance_continuous_m']:.3f} | {r['violation_steps']} / "
                     f"{r['violation_steps_continuous']} | {after} | {e} | {r['real_time_factor']:g} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.batch.dynamic_table", description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=30.0, help="simulated seconds per run before it counts as not reached (default 30)")
    p.add_argument("--no-rotorpy", action="store_true", help="leave rotorpy out (it is slow, and an optional extra)")
    p.add_argument("--out", type=Path, default=None, help="also write rows.json here")
    a = p.parse_args(argv)
    with_rotorpy = not a.no_rotorpy
    if with_rotorpy:
        try:
            import sim.plants.rotorpy_plant  # noqa: F401
        except ImportError as e:
            print(f"python -m sim.batch.dynamic_table: {e}; leaving rotorpy out", file=sys.stderr)
            with_rotorpy = False
    rows = run(seconds=a.seconds, with_rotorpy=with_rotorpy,
               progress=lambda r: print(f"{r['mission']} T={r['T_s']:g} {r['plant']}: {r['iterations']}", file=sys.stderr))
    print(table(rows))
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "rows.json").write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
