"""Monte Carlo runs of a mission on all cores, and their aggregate figures."""

from __future__ import annotations

import multiprocessing as mp
import os
import statistics
import sys
from collections.abc import Sequence

from agentd.config.mission import Mission

from sim.batch.trial import run_trial, trial_summary
from sim.plants import PlantSpec


def _one(args: tuple[Mission, int, PlantSpec | None]) -> dict:
    mission, seed, plant = args
    return trial_summary(run_trial(mission, seed, plant=plant), seed)


def run_trials(mission: Mission, trials: int, seed: int, jobs: int | None = None, *, progress: bool = True,
               plant: PlantSpec | None = None) -> list[dict]:
    """Run ``trials`` seeded trials (seeds seed, seed+1, ...) on ``jobs`` processes.

    Returns one summary dict per trial, in seed order. A progress bar goes to stderr.
    """
    from tqdm import tqdm

    jobs = max(1, min(jobs or os.cpu_count() or 1, trials))
    work = [(mission, seed + t, plant) for t in range(trials)]
    bar = tqdm(total=trials, desc=mission.name, unit="trial", file=sys.stderr, disable=not progress, leave=False)
    out: list[dict] = []
    try:
        if jobs == 1:
            for w in work:
                out.append(_one(w))
                bar.update()
        else:
            ctx = mp.get_context("fork" if sys.platform.startswith("linux") else "spawn")
            with ctx.Pool(jobs) as pool:
                for r in pool.imap_unordered(_one, work, chunksize=max(1, min(8, trials // (4 * jobs)))):
                    out.append(r)
                    bar.update()
    finally:
        bar.close()
    return sorted(out, key=lambda r: r["seed"])


def aggregate(summaries: Sequence[dict]) -> dict:
    """The figures `agentd sim` prints for a set of trials."""
    n = len(summaries)
    ok = [s for s in summaries if s["success"]]
    its = [s["iterations_to_formation"] for s in ok]
    finite = lambda v: v if v != float("inf") else None  # noqa: E731 - JSON has no infinity
    return {
        "trials": n,
        "successes": len(ok),
        "success_rate": len(ok) / n if n else 0.0,
        # at the ticks (what the controller sees) ...
        "trials_with_violation": sum(1 for s in summaries if s["violation_steps"] > 0),
        "violation_steps": sum(s["violation_steps"] for s in summaries),
        "min_distance_m": finite(min((s["min_distance_m"] for s in summaries), default=float("inf"))),
        "min_obstacle_clearance_m": finite(min((s["min_obstacle_clearance_m"] for s in summaries), default=float("inf"))),
        # ... and on the true motion between ticks (the referee), settle period included
        "trials_with_violation_continuous": sum(1 for s in summaries if (s["violation_steps_continuous"] or 0) > 0),
        "min_distance_continuous_m": finite(min((s["min_distance_continuous_m"] for s in summaries
                                                 if s["min_distance_continuous_m"] is not None), default=float("inf"))),
        "min_obstacle_clearance_continuous_m": finite(min((s["min_obstacle_clearance_continuous_m"] for s in summaries
                                                           if s["min_obstacle_clearance_continuous_m"] is not None),
                                                          default=float("inf"))),
        "workspace_excursion_continuous_m": max((s["workspace_excursion_continuous_m"] or 0.0 for s in summaries), default=0.0),
        "trials_with_violation_after_formation": sum(1 for s in summaries if (s["violation_steps_after_formation"] or 0) > 0),
        "iterations_to_formation": {
            "median": statistics.median(its) if its else None,
            "max": max(its) if its else None,
            "min": min(its) if its else None,
        },
        "trials_with_connectivity_violation": sum(1 for s in summaries if s["connectivity_violation_steps"] > 0),
        "trials_with_slack": sum(1 for s in summaries if s["slack_steps"] > 0),
        "fallbacks": sum(s["fallbacks"] for s in summaries),
        # which trials to fly again (`agentd sim --seed S`): the seeds that did not form, or came below D
        "seeds_not_formed": [s["seed"] for s in summaries if not s["success"]],
        "seeds_below_D": [s["seed"] for s in summaries
                          if s["violation_steps"] > 0 or (s["violation_steps_continuous"] or 0) > 0],
        # the controllers' plans too short for the vehicle's lag (the first trial's that says so)
        "horizon_caveat": next((s["horizon_caveat"] for s in summaries if s.get("horizon_caveat")), None),
    }
