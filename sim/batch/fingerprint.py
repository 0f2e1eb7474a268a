"""Fingerprints of the batch simulator's trajectories, for refactors that must not change
behaviour: ``python -m sim.batch.fingerprint`` flies a fixed set of cases (the shipped
missions on both plants, the formulation options, faults with noise) and prints one
SHA-256 of each case's true positions and commands. Run it on two commits and compare the
lines: equal lines mean bitwise equal trajectories.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

from agentd.config.mission import load_mission
from sim.batch.trial import run_trial
from sim.plants import PlantSpec

__all__ = ["CASES", "fingerprint"]

MISSIONS = Path(__file__).resolve().parents[2] / "deploy" / "missions"

#: (name, mission, seed, plant, overrides)
CASES: list[tuple[str, str, int, str, list[str]]] = [
    ("square-4", "swap-square-4", 1, "kinematic", []),
    ("post-4", "formation-4-post", 2, "kinematic", []),
    ("post-4-dynamic", "formation-4-post", 3, "dynamic", []),
    ("polygon-30", "swap-polygon-30", 1, "kinematic", ["sim.max_steps=300"]),
    ("post-4-connectivity", "formation-4-post-connectivity", 1, "kinematic", []),
    ("bebop-3-anchor", "bebop-3-anchor", 1, "kinematic", []),
    ("square-4-path", "swap-square-4", 2, "kinematic", ["controller.reference=predefined_path"]),
    ("square-4-lag", "swap-square-4", 3, "kinematic", ["controller.velocity_tau_s=0.2"]),
    ("post-4-planes-noise", "formation-4-post", 4, "kinematic", ["avoidance.hard_form=planes", "sim.neighbor_noise_std_m=0.01"]),
    ("square-3-decentralized", "swap-square-3", 5, "kinematic", ["controller.architecture=decentralized"]),
    ("square-4-faults", "swap-square-4", 6, "kinematic", [
        "faults.drop_rate=0.2", "faults.delay_s=0.1", "faults.jitter_s=0.05",
        'faults.partitions=[{a="a1", b="a2", start_s=1.0, duration_s=2.0}]',
        'faults.crashes=[{agent="a3", start_s=0.5, duration_s=1.0}]',
        'faults.driver_dropouts=[{agent="a4", start_s=0.5}]', "sim.neighbor_noise_std_m=0.01"]),
]


def fingerprint(mission: str, seed: int, plant: str, overrides: list[str]) -> tuple[int, str]:
    """(steps flown, SHA-256 of the true positions and the commands) of one trial."""
    r = run_trial(load_mission(MISSIONS / f"{mission}.toml", overrides), seed, plant=PlantSpec(kind=plant))
    return r.steps, hashlib.sha256(r.positions_m.tobytes() + r.commands_m_s.tobytes()).hexdigest()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.batch.fingerprint", description=__doc__.split("\n\n")[0])
    p.add_argument("--case", action="append", metavar="NAME", help="only these cases (repeatable; default all)")
    args = p.parse_args(argv)
    names = [c[0] for c in CASES]
    for n in args.case or ():
        if n not in names:
            print(f"sim.batch.fingerprint: error: --case {n!r}: known cases: {', '.join(names)}", file=sys.stderr)
            return 2
    for name, mission, seed, plant, overrides in CASES:
        if args.case and name not in args.case:
            continue
        steps, digest = fingerprint(mission, seed, plant, overrides)
        print(f"{name:24s} {steps:5d} steps  {digest}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
