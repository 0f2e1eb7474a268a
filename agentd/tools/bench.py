"""`agentd bench`: per-tick controller latency measured in a live swap of N+1 agents.

The scene is the thesis's polygon swap with N+1 agents (side 4D, each agent to the
antipodal point) at T = 0.01 s, every agent running the real controller with Hp 15,
Hu 10 and the distributed cost, so the QP sees moving neighbours, changing
linearisations and active constraints, not a frozen problem. ``hard_form`` "planes" flies
the default formulation (separating planes at every step, weights from the convergence
time); "per_step" and "average" fly the thesis's rows with its "both" avoidance. Every
controller tick of every agent is timed: the whole tick (assemble + solve + checks) and
the solver's own run time.
"""

from __future__ import annotations

import math
import os
import platform
import time

import numpy as np

from agentd.control.mpc import PLANE_ROWS_COMPILED
from agentd.control.settings import AvoidanceSettings, ControllerSettings, MpcSettings, SolverSettings
from agentd.config.mission import AgentSpec, Mission, SimSettings


def bench_mission(neighbors: int, ticks: int, hard_form: str = "planes", backend: str = "osqp", slots: int = 0) -> Mission:
    n = neighbors + 1
    D = 0.5
    side = 4 * D
    R = side / (2 * math.sin(math.pi / n)) if n > 2 else side / 2
    agents = []
    for k in range(n):
        ang = 2 * math.pi * k / n
        start = (R * math.cos(ang), R * math.sin(ang), 1.0)
        agents.append(AgentSpec(f"b{k:02d}", start, (-start[0], -start[1], 0.0), tuple(f"b{j:02d}" for j in range(n) if j != k), True))
    solver = SolverSettings(backend=backend)
    if hard_form == "planes":  # the default formulation, as a mission with only the required keys
        mpc = MpcSettings(
            controller=ControllerSettings(T=0.01, Hp=15, Hu=10, u_min=(-5.0,) * 3, u_max=(5.0,) * 3, solver=solver),
            avoidance=AvoidanceSettings(D=D, neighbor_slots=slots),
        )
    else:
        mpc = MpcSettings(
            controller=ControllerSettings(T=0.01, Hp=15, Hu=10, architecture="distributed", beta=300.0, gamma=0.9,
                                          u_min=(-5.0,) * 3, u_max=(5.0,) * 3, solver=solver),
            avoidance=AvoidanceSettings(mode="both", D=D, k_d=10.0, hard_form=hard_form, margin=0.1, swirl_deg=20.0),
        )
    sim = SimSettings(max_steps=ticks, neighbor_noise_std_m=0.0, formation_tolerance_m=1e-9, seed=0)
    return Mission("bench", "bench", "agentd bench scene", mpc, tuple(agents), sim, "<bench>")


def run_bench(neighbors: int, ticks: int, hard_form: str = "planes", backend: str = "osqp", slots: int = 0) -> dict:
    from sim.batch.trial import run_trial

    mission = bench_mission(neighbors, ticks, hard_form, backend, slots)
    ctls: list = []
    t0 = time.perf_counter()
    r = run_trial(mission, seed=0, on_controllers=lambda cs: ctls.extend(c for c in cs if c is not None))
    wall = time.perf_counter() - t0
    # DAQP's slack set (agentd.control.qp.SlackSet): the solves each stage answered, over every
    # agent, or None when the whole QP is solved
    counts = [st for st in (c.slack_set_stages for c in ctls) if st is not None]
    stages = {k: sum(st[k] for st in counts) for k in counts[0]} if counts else None
    tick = r.tick_time_s.ravel() * 1e3
    solve = r.solve_time_s.ravel() * 1e3
    med_tick, med_solve = float(np.median(tick)), float(np.median(solve))
    return {
        "neighbors": neighbors,
        "agents": neighbors + 1,
        "ticks_per_agent": r.steps,
        "samples": int(tick.size),
        "tick_ms": {"median": med_tick, "p99": float(np.percentile(tick, 99)), "max": float(tick.max())},
        "solver_run_time_ms": {"median": med_solve, "p99": float(np.percentile(solve, 99))},
        "tick_to_solve_ratio": med_tick / med_solve if med_solve > 0 else None,
        "fallbacks": int(r.fallbacks.sum()),
        "slack_set_stages": stages,
        "setup": {
            "backend": backend,
            "neighbor_slots": slots,
            "plane_rows": "compiled" if PLANE_ROWS_COMPILED else "numpy",  # agentd/control/_planes.c, or its numpy reference
            "Hp": 15,
            "Hu": 10,
            "architecture": "distributed",
            "T_s": mission.mpc.controller.T,
            "avoidance": {k: getattr(mission.mpc.avoidance, k) for k in ("mode", "hard_form", "hard_steps", "hard_shape", "linearization", "margin", "swirl_deg")},
        },
        "wall_s": wall,
        "machine": {"python": platform.python_version(), "processor": platform.machine(), "cpus": os.cpu_count()},
    }
