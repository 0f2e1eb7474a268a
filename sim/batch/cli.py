"""The simulator's commands: `agentd sim` (the batch simulator, Monte Carlo), `agentd
bench-plant` (plant speed), `agentd retime` (a mission on another clock) and `agentd scenarios`."""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from agentd.errors import UsageError, dump_json as _dump

__all__ = ["add_parsers"]


def _plant_spec(args: argparse.Namespace):
    from agentd.control.errors import InvalidSettings
    from sim.plants import DEFAULT_RATE_HZ, PlantSpec

    rate = args.plant_rate if args.plant_rate is not None else DEFAULT_RATE_HZ.get(args.plant, DEFAULT_RATE_HZ["dynamic"])
    if not (rate > 0):
        raise UsageError("--plant-rate must be > 0")
    try:
        spec = PlantSpec(kind=args.plant, vehicle=args.vehicle, rate_hz=rate)
        if spec.kind == "dynamic":
            from sim.plants.dynamic import DynamicPlant, vehicle_params

            DynamicPlant(vehicle_params(spec.vehicle), rate_hz=rate)  # validates the vehicle and the rate
        elif spec.kind == "rotorpy":
            import sim.plants.rotorpy_plant  # noqa: F401  (a clear error now when the extra is missing)
    except InvalidSettings as e:
        raise UsageError(f"--plant {args.plant}: {e}") from None
    return spec


def cmd_sim(args: argparse.Namespace) -> int:
    from agentd.config.mission import load_mission, mission_to_dict
    from sim.batch.trial import run_trial, trial_summary
    from sim.batch.montecarlo import aggregate, run_trials

    if args.trials < 1:
        raise UsageError("--trials must be >= 1")
    if args.jobs is not None and args.jobs < 1:
        raise UsageError("--jobs must be >= 1")
    if args.seed is not None and args.seed < 0:
        raise UsageError("--seed must be >= 0")
    if args.settle_steps is not None and args.settle_steps < 0:
        raise UsageError("--settle-steps must be >= 0")
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise UsageError(f"--out {args.out}: exists and is not a directory")
    mission = load_mission(args.mission, args.set or ())
    seed = mission.sim.seed if args.seed is None else args.seed
    plant = _plant_spec(args)
    t0 = time.perf_counter()
    result = None
    if args.trials == 1:
        from tqdm import tqdm

        with tqdm(total=mission.sim.max_steps, desc=mission.name, unit="step", file=sys.stderr, disable=args.quiet, leave=False) as bar:

            def on_step(k: int, err: float) -> None:
                bar.update()
                if k % 20 == 0:
                    bar.set_postfix(formation_error_m=f"{err:.3f}")

            result = run_trial(mission, seed, settle_steps=args.settle_steps, plant=plant, on_step=on_step)
        summaries = [trial_summary(result, seed)]
    else:
        summaries = run_trials(mission, args.trials, seed, args.jobs, progress=not args.quiet, plant=plant)
    elapsed = time.perf_counter() - t0
    out = {"mission": mission.name, "source": str(args.mission), "seed": seed,
           "plant": {"kind": plant.kind} | ({"vehicle": plant.vehicle, "rate_hz": plant.rate_hz} if plant.kind == "dynamic"
                                            else {"rate_hz": plant.rate_hz} if plant.kind == "rotorpy" else {})}
    out.update(aggregate(summaries))
    out["elapsed_s"] = round(elapsed, 3)
    if result is not None and elapsed > 0:
        # simulated time over wall time (the whole closed loop: controllers and plants)
        out["real_time_factor"] = round(result.steps * mission.mpc.controller.T / elapsed, 2)
    if result is not None:
        import numpy as np

        ticks_ms = result.tick_time_s[:, list(result.controlled)] * 1e3  # (K, controlled agents)
        out["tick_ms"] = {
            "median": float(np.median(ticks_ms)) if ticks_ms.size else None,
            "p99": float(np.percentile(ticks_ms, 99)) if ticks_ms.size else None,
        }
        out["steps"] = result.steps
    out["parameters"] = mission_to_dict(mission)
    if out.get("horizon_caveat"):
        print(f"agentd sim: warning: {out['horizon_caveat']}", file=sys.stderr)
    text = _dump(out)
    if args.out:
        d = Path(args.out)
        d.mkdir(parents=True, exist_ok=True)
        (d / "summary.json").write_text(text + "\n")
        if args.trials > 1:
            (d / "trials.json").write_text(_dump(summaries) + "\n")
        if result is not None:
            from sim.batch.plots import write_trial_plots

            c = mission.mpc.controller
            files = write_trial_plots(result, d, u_min=c.u_min, u_max=c.u_max)
            print(f"wrote {d / 'summary.json'} and {len(files)} plots in {d}", file=sys.stderr)
        else:
            print(f"wrote {d / 'summary.json'} and {d / 'trials.json'}", file=sys.stderr)
    print(text)
    return 0


def cmd_bench_plant(args: argparse.Namespace) -> int:
    from sim.batch.bench_plant import run_plant_bench

    if args.agents < 1:
        raise UsageError("--agents must be >= 1")
    if not (args.seconds > 0 and args.period > 0 and args.period <= args.seconds):
        raise UsageError("--seconds and --period must be > 0, with --period <= --seconds")
    spec = _plant_spec(args)
    from tqdm import tqdm

    ticks = int(round(args.seconds / args.period))
    with tqdm(total=ticks, desc=f"{args.plant} x{args.agents}", unit="tick", file=sys.stderr, disable=args.quiet, leave=False) as bar:
        out = run_plant_bench(spec, args.agents, args.seconds, args.period, progress=lambda k: bar.update() if k % 50 == 0 or k == ticks else None)
    print(_dump(out))
    return 0


def cmd_retime(args: argparse.Namespace) -> int:
    from agentd.config.mission import load_mission, retime_overrides

    if not (math.isfinite(args.period) and 0 < args.period <= 10):
        raise UsageError("--period must be in (0, 10] s")
    m = load_mission(args.mission, args.set or ())
    print(" ".join(f"--set {ov}" for ov in retime_overrides(m, args.period)))
    return 0


def add_parsers(sub) -> None:
    """Register `sim`, `bench-plant`, `retime` and `scenarios` on the sub-parsers of `agentd`."""
    s = sub.add_parser("sim", help="run a mission in the in-process batch simulator (Monte Carlo with --trials)")
    s.add_argument("mission", type=Path, help="mission file (TOML), e.g. deploy/missions/formation-4-post.toml")
    s.add_argument("--trials", type=int, default=1, help="number of seeded trials (default 1)")
    s.add_argument("--seed", type=int, default=None, help="seed of the first trial (default: the mission's sim.seed)")
    s.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores)")
    s.add_argument("--out", type=Path, default=None, help="directory for summary.json (and plots for a single trial)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a mission key, e.g. avoidance.mode=soft (repeatable)")
    s.add_argument("--settle-steps", type=int, default=None,
                   help="single trial: steps to keep flying after the formation is reached (default: sim.settle_s of the mission)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--plant", choices=("kinematic", "dynamic", "rotorpy"), default="kinematic",
                   help="what the agents fly: the thesis's point model (default), the 12-state quadrotor with its "
                        "feedback-linearising velocity controller, or rotorpy's multirotor (extra [rotorpy])")
    s.add_argument("--vehicle", choices=("generic_1kg", "bebop2"), default="generic_1kg",
                   help="--plant dynamic: the parameter set (default generic_1kg)")
    s.add_argument("--plant-rate", type=float, default=None, metavar="HZ",
                   help="internal step rate of the dynamic plant (default 1000) or of rotorpy (default 200)")
    s.set_defaults(func=cmd_sim)

    bp = sub.add_parser("bench-plant", help="how fast the simulated plants run (no controllers): the real-time factor of N plants")
    bp.add_argument("--plant", choices=("kinematic", "dynamic", "rotorpy"), default="dynamic", help="which plant (default dynamic)")
    bp.add_argument("--vehicle", choices=("generic_1kg", "bebop2"), default="generic_1kg", help="--plant dynamic: the parameter set")
    bp.add_argument("--plant-rate", type=float, default=None, metavar="HZ", help="internal rate (default 1000 dynamic, 200 rotorpy)")
    bp.add_argument("--agents", type=int, default=4, help="plants stepped together (default 4)")
    bp.add_argument("--seconds", type=float, default=10.0, help="simulated seconds (default 10)")
    bp.add_argument("--period", type=float, default=0.01, help="the MPC period each step covers (s, default 0.01)")
    bp.add_argument("--quiet", action="store_true", help="no progress bar")
    bp.set_defaults(func=cmd_bench_plant)

    rt = sub.add_parser("retime", help="print the --set overrides that fly a mission on another clock with the same per-tick problem")
    rt.add_argument("mission", type=Path, help="mission file (TOML)")
    rt.add_argument("--period", type=float, required=True, help="the new control period T in s")
    rt.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a mission key first (repeatable)")
    rt.set_defaults(func=cmd_retime)
    from sim.batch.scenarios import add_parser as add_scenarios_parser  # numpy only when it runs

    add_scenarios_parser(sub)
