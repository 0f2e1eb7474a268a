"""The `agentd` command line: sim, bench (and, later, the daemon's commands).

User mistakes (a bad mission file, a bad flag value) end with one clear line on
stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(o):
    """Replace non-finite floats by None so the output is strict JSON."""
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    return o


def _dump(obj) -> str:
    return json.dumps(_clean(obj), indent=2, default=_json_default)


class UsageError(Exception):
    """A mistake on the command line; printed as one line, exit status 2."""


def cmd_sim(args: argparse.Namespace) -> int:
    from agentd.mission import load_mission, mission_to_dict
    from sim.batch import run_trial, trial_summary
    from sim.montecarlo import aggregate, run_trials

    if args.trials < 1:
        raise UsageError("--trials must be >= 1")
    if args.jobs is not None and args.jobs < 1:
        raise UsageError("--jobs must be >= 1")
    if args.seed is not None and args.seed < 0:
        raise UsageError("--seed must be >= 0")
    if args.settle_steps < 0:
        raise UsageError("--settle-steps must be >= 0")
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise UsageError(f"--out {args.out}: exists and is not a directory")
    mission = load_mission(args.mission, args.set or ())
    seed = mission.sim.seed if args.seed is None else args.seed
    t0 = time.perf_counter()
    result = None
    if args.trials == 1:
        from tqdm import tqdm

        with tqdm(total=mission.sim.max_steps, desc=mission.name, unit="step", file=sys.stderr, disable=args.quiet, leave=False) as bar:

            def on_step(k: int, err: float) -> None:
                bar.update()
                if k % 20 == 0:
                    bar.set_postfix(formation_error_m=f"{err:.3f}")

            result = run_trial(mission, seed, settle_steps=args.settle_steps, on_step=on_step)
        summaries = [trial_summary(result, seed)]
    else:
        summaries = run_trials(mission, args.trials, seed, args.jobs, progress=not args.quiet)
    out = {"mission": mission.name, "source": str(args.mission), "seed": seed}
    out.update(aggregate(summaries))
    out["elapsed_s"] = round(time.perf_counter() - t0, 3)
    if result is not None:
        import numpy as np

        ticks_ms = result.tick_time_s[:, list(result.controlled)] * 1e3  # (K, controlled agents)
        out["tick_ms"] = {
            "median": float(np.median(ticks_ms)) if ticks_ms.size else None,
            "p99": float(np.percentile(ticks_ms, 99)) if ticks_ms.size else None,
        }
        out["steps"] = result.steps
    out["parameters"] = mission_to_dict(mission)
    text = _dump(out)
    if args.out:
        d = Path(args.out)
        d.mkdir(parents=True, exist_ok=True)
        (d / "summary.json").write_text(text + "\n")
        if args.trials > 1:
            (d / "trials.json").write_text(_dump(summaries) + "\n")
        if result is not None:
            from sim.plots import write_trial_plots

            c = mission.mpc.controller
            files = write_trial_plots(result, d, u_min=c.u_min, u_max=c.u_max)
            print(f"wrote {d / 'summary.json'} and {len(files)} plots in {d}", file=sys.stderr)
        else:
            print(f"wrote {d / 'summary.json'} and {d / 'trials.json'}", file=sys.stderr)
    print(text)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from agentd.bench import run_bench

    if args.neighbors < 1:
        raise UsageError("--neighbors must be >= 1")
    if args.ticks < 1:
        raise UsageError("--ticks must be >= 1")
    print(_dump(run_bench(args.neighbors, args.ticks, args.hard_form)))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="agentd", description="Distributed MPC formation control for quadrotor fleets.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("sim", help="run a mission in the in-process batch simulator (Monte Carlo with --trials)")
    s.add_argument("mission", type=Path, help="mission file (TOML), e.g. deploy/missions/formation-4-post.toml")
    s.add_argument("--trials", type=int, default=1, help="number of seeded trials (default 1)")
    s.add_argument("--seed", type=int, default=None, help="seed of the first trial (default: the mission's sim.seed)")
    s.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores)")
    s.add_argument("--out", type=Path, default=None, help="directory for summary.json (and plots for a single trial)")
    s.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a mission key, e.g. avoidance.mode=soft (repeatable)")
    s.add_argument("--settle-steps", type=int, default=50, help="single trial: steps to keep flying after the formation is reached (default 50)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_sim)

    b = sub.add_parser("bench", help="per-tick controller latency in a live swap of N+1 agents")
    b.add_argument("--neighbors", type=int, default=3, help="neighbours per agent (default 3)")
    b.add_argument("--ticks", type=int, default=300, help="ticks per agent (default 300)")
    b.add_argument("--hard-form", choices=("per_step", "average"), default="per_step", help="hard avoidance rows (default per_step, the mission default)")
    b.set_defaults(func=cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    from agentd.control.errors import ControlError
    from agentd.mission import MissionError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (MissionError, UsageError, ControlError) as e:
        print(f"agentd {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # an output path that cannot be written, a full disk
        print(f"agentd {args.command}: error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"agentd {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
