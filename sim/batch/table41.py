"""Reproduce the thesis's table 4.1: 18 cells of seeded swap trials.

    python -m sim.batch.table41 --trials 200 --jobs 2 --out docs/table41            # our defaults
    python -m sim.batch.table41 --trials 200 --jobs 2 --formulation thesis ...      # the thesis's rows

Each cell is swap-square-{2,3,4} x {decentralized, distributed} x {hard, soft, both}.
``--formulation planes`` flies the default separating planes with none of the missions' tuning;
``--formulation thesis`` flies the thesis's own avoidance rows (one averaged hard row per
neighbour, linearised at U = 0, no margin beyond D, no swirl); ``ours`` flies the mission files as
they are (per-step rows linearised about the shifted plan, 0.1 m margin, the soft repulsion turned by swirl_deg). Writes
``table41-<formulation>.json`` (every cell's aggregate) and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from agentd.config.mission import load_mission

from sim.batch.montecarlo import aggregate, run_trials

MISSIONS = Path(__file__).resolve().parents[2] / "deploy" / "missions"
THESIS = {  # table 4.1, success %: (n agents, architecture, mode)
    (2, "decentralized", "hard"): 100, (2, "decentralized", "soft"): 0.6, (2, "decentralized", "both"): 100,
    (3, "decentralized", "hard"): 0, (3, "decentralized", "soft"): 100, (3, "decentralized", "both"): 100,
    (4, "decentralized", "hard"): 0, (4, "decentralized", "soft"): 99.8, (4, "decentralized", "both"): 100,
    (2, "distributed", "hard"): 100, (2, "distributed", "soft"): 0, (2, "distributed", "both"): 100,
    (3, "distributed", "hard"): 90.6, (3, "distributed", "soft"): 71.4, (3, "distributed", "both"): 100,
    (4, "distributed", "hard"): 25.6, (4, "distributed", "soft"): 12.9, (4, "distributed", "both"): 99.2,
}
FORMULATIONS = {
    "ours": [],
    # the default formulation on the thesis's missions: separating planes, weights from the
    # convergence time, none of the missions' per-mission tuning (margin, swirl, beta, gamma)
    "planes": ["avoidance.hard_form=planes", "avoidance.margin=0.0", "avoidance.swirl_deg=0.0",
               "controller.beta=0", "controller.gamma=0"],
    "thesis": ["avoidance.hard_form=average", "avoidance.linearization=zero", "avoidance.margin=0.0", "avoidance.swirl_deg=0.0"],
}


ARCHITECTURES = ("decentralized", "distributed")
MODES = ("hard", "soft", "both")


def run_table(trials: int, jobs: int, seed: int, formulation: str, progress: bool = True,
              architectures=ARCHITECTURES, modes=MODES) -> list[dict]:
    cells = []
    for n in (2, 3, 4):
        for arch in (a for a in ARCHITECTURES if a in architectures):
            for mode in (m for m in MODES if m in modes):
                sets = [f"controller.architecture={arch}", f"avoidance.mode={mode}", *FORMULATIONS[formulation]]
                mission = load_mission(MISSIONS / f"swap-square-{n}.toml", sets)
                t0 = time.perf_counter()
                agg = aggregate(run_trials(mission, trials, seed, jobs, progress=progress))
                agg.update(agents=n, architecture=arch, mode=mode, overrides=sets, elapsed_s=round(time.perf_counter() - t0, 2))
                agg["thesis_success_percent"] = THESIS[(n, arch, mode)]
                cells.append(agg)
                if progress:
                    print(f"{n} {arch:13s} {mode:4s} success {100 * agg['success_rate']:5.1f} % "
                          f"(thesis {THESIS[(n, arch, mode)]:5.1f} %), violations {agg['trials_with_violation']}, "
                          f"min distance {agg['min_distance_m']:.3f} m, {agg['elapsed_s']:.1f} s", file=sys.stderr)
    return cells


def markdown(cells: list[dict]) -> str:
    """The README's table: success against the thesis's, then safety judged at the ticks and
    on the true motion between ticks (the referee; the settle period after the formation
    included), per avoidance mode."""
    head = ("| agents | architecture | hard: ours (thesis) | soft: ours (thesis) | both: ours (thesis) | "
            "trials below D, ticks / true motion (hard; soft; both) | min distance (m), ticks / true motion (hard; soft; both) |")
    lines = [head, "|---|---|---|---|---|---|---|"]
    by = {(c["agents"], c["architecture"], c["mode"]): c for c in cells}
    for n in (2, 3, 4):
        for arch in ARCHITECTURES:
            row = [by.get((n, arch, m)) for m in MODES]
            if not any(row):
                continue  # a table of some cells only (--modes, --architectures)
            succ = ["-" if c is None else f"{100 * c['success_rate']:.1f} % ({c['thesis_success_percent']} %)" for c in row]
            viol = "; ".join("-" if c is None else f"{c['trials_with_violation']} / {c.get('trials_with_violation_continuous', '-')}"
                             for c in row)
            mind = "; ".join("-" if c is None else f"{c['min_distance_m']:.3f} / {_m(c.get('min_distance_continuous_m'))}"
                             for c in row)
            lines.append(f"| {n} | {arch} | {' | '.join(succ)} | {viol} | {mind} |")
    return "\n".join(lines)


def _pick(flag: str, text: str, known: tuple[str, ...]) -> tuple[str, ...]:
    got = tuple(x.strip() for x in text.split(",") if x.strip())
    bad = [x for x in got if x not in known]
    if bad or not got:
        raise SystemExit(f"python -m sim.batch.table41: {flag} {text!r}: expected some of {', '.join(known)}")
    return got


def _m(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.batch.table41", description=__doc__.split("\n\n")[0])
    p.add_argument("--trials", type=int, default=200)
    p.add_argument("--jobs", type=int, default=None)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--formulation", choices=sorted(FORMULATIONS), default="ours")
    p.add_argument("--out", type=Path, default=None, help="directory for table41-<formulation>.json")
    p.add_argument("--modes", default=",".join(MODES), metavar="M[,M...]", help="avoidance modes (default all three)")
    p.add_argument("--architectures", default=",".join(ARCHITECTURES), metavar="A[,A...]",
                   help="architectures (default both)")
    p.add_argument("--markdown", type=Path, default=None, metavar="JSON",
                   help="only print the table of a table41-<formulation>.json written before")
    args = p.parse_args(argv)
    if args.markdown is not None:
        print(markdown(json.loads(args.markdown.read_text())["cells"]))
        return 0
    modes, archs = _pick("--modes", args.modes, MODES), _pick("--architectures", args.architectures, ARCHITECTURES)
    t0 = time.perf_counter()
    cells = run_table(args.trials, args.jobs, args.seed, args.formulation, architectures=archs, modes=modes)
    total = time.perf_counter() - t0
    settle_s = load_mission(MISSIONS / "swap-square-2.toml").sim.settle_s
    doc = {"formulation": args.formulation, "trials_per_cell": args.trials, "seed": args.seed, "settle_s": settle_s,
           "modes": list(modes), "architectures": list(archs),
           "elapsed_s": round(total, 1), "cells": cells}
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"table41-{args.formulation}.json").write_text(json.dumps(doc, indent=2) + "\n")
    print(markdown(cells))
    print(f"\n{len(cells)} cells x {args.trials} trials in {total:.0f} s ({args.formulation} formulation)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
