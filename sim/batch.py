"""The in-process N-agent simulator: the daemon's controllers, a plant, no network.

Information flow follows the architectures of the thesis. At tick k agent i knows, of
every other agent j, the message j published at tick k-1 (one tick late): j's position
(plus seeded Gaussian noise on what i perceives, when the mission asks for it), j's
offset d_j and, in the distributed architecture only, j's planned inputs. Graph
neighbours (``listens_to``) enter the consensus; every agent heard is avoided unless
the mission says graph neighbours only.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agentd.control.consensus import ConsensusPath
from agentd.control.mpc import AgentController, uncontrolled_result
from agentd.control.types import NeighborInfo, SolveStatus
from agentd.mission import Mission

from .plant import PlantSpec, make_plant
from .result import TrialResult, formation_errors


def build_controllers(mission: Mission) -> list[AgentController | None]:
    """One controller per controlled agent (None for anchors), as the daemon builds them."""
    ids = [a.id for a in mission.agents]
    index = {a: i for i, a in enumerate(ids)}
    path = None
    if mission.mpc.controller.reference == "predefined_path":
        path = ConsensusPath(
            mission.mpc.controller.T,
            np.array([a.start_m for a in mission.agents]),
            np.array([a.offset_m for a in mission.agents]),
            [[index[j] for j in a.listens_to] for a in mission.agents],
        )
    out: list[AgentController | None] = []
    for i, a in enumerate(mission.agents):
        if not a.controlled:
            out.append(None)
            continue
        out.append(AgentController(mission.mpc, a.id, a.offset_m, len(ids) - 1, path=path, agent_index=i))
    return out


@dataclass
class _Message:
    position_m: np.ndarray
    plan_u_m_s: np.ndarray | None


def run_trial(
    mission: Mission,
    seed: int,
    *,
    settle_steps: int = 0,
    tau_s: float = 0.0,
    plant: PlantSpec | None = None,
    on_step: Callable[[int, float], None] | None = None,
) -> TrialResult:
    """Fly the mission once. Stops ``settle_steps`` after the formation is first reached,
    or after ``mission.sim.max_steps`` steps. ``on_step(k, formation_error_m)`` is called
    after every step (for a progress bar). ``plant`` picks what the agents fly (default:
    the kinematic point model with ``tau_s``); the controllers see only positions."""
    rng = np.random.default_rng(seed)
    agents = mission.agents
    n = len(agents)
    c = mission.mpc.controller
    index = {a.id: i for i, a in enumerate(agents)}
    listens = [tuple(index[j] for j in a.listens_to) for a in agents]
    offsets = np.array([a.offset_m for a in agents], float)
    controllers = build_controllers(mission)
    spec = plant if plant is not None else PlantSpec(kind="kinematic", tau_s=tau_s)
    plants = [make_plant(spec, a.start_m) for a in agents]
    distributed = c.architecture == "distributed"
    sigma = mission.sim.neighbor_noise_std_m
    tol = mission.sim.formation_tolerance_m

    K = mission.sim.max_steps
    pos = np.zeros((K + 1, n, 3))
    vel = np.zeros((K + 1, n, 3))
    cmd = np.zeros((K, n, 3))
    fallbacks = np.zeros((K, n), bool)
    slack = np.zeros((K, n), bool)
    tick_t = np.zeros((K, n))
    solve_t = np.zeros((K, n))
    pos[0] = [p.position_m for p in plants]
    # Before the first tick every agent has heard every other's initial state (age 0).
    inbox = [_Message(pos[0, j].copy(), None) for j in range(n)]
    ages = 0
    err0 = formation_errors(pos[:1], offsets)[0]
    reached = 0 if err0 <= tol else None
    stop_at = K if reached is None else min(K, settle_steps)
    k = 0
    while k < stop_at:
        outbox: list[_Message] = []
        for i in range(n):
            ctl = controllers[i]
            x_i = plants[i].position_m
            if ctl is None:
                res = uncontrolled_result(x_i, c.Hu, c.Hp)
            else:
                nbrs = []
                for j in range(n):
                    if j == i:
                        continue
                    msg = inbox[j]
                    p = msg.position_m
                    if sigma > 0:
                        p = p + rng.normal(0.0, sigma, 3)
                    nbrs.append(
                        NeighborInfo(
                            id=agents[j].id,
                            position_m=p,
                            offset_m=offsets[j],
                            plan_u_m_s=msg.plan_u_m_s if distributed else None,
                            age_ticks=ages,
                            consensus=j in listens[i],
                        )
                    )
                res = ctl.step(k, x_i, nbrs)
            cmd[k, i] = res.command_m_s
            fallbacks[k, i] = res.status is SolveStatus.FALLBACK
            slack[k, i] = res.slack_active
            tick_t[k, i] = res.tick_time_s
            solve_t[k, i] = res.solve_time_s
            outbox.append(_Message(x_i.copy(), res.plan_u_m_s if distributed else None))
        for i in range(n):
            plants[i].step(cmd[k, i], c.T)
            pos[k + 1, i] = plants[i].position_m
            vel[k + 1, i] = plants[i].velocity_m_s
        inbox, ages = outbox, 1
        k += 1
        err = formation_errors(pos[k : k + 1], offsets)[0]
        if on_step is not None:
            on_step(k, float(err))
        if reached is None and err <= tol:
            reached = k
            stop_at = min(K, k + settle_steps)

    steps = k
    return TrialResult(
        mission=mission.name,
        ids=tuple(a.id for a in agents),
        T_s=c.T,
        positions_m=pos[: steps + 1],
        commands_m_s=cmd[:steps],
        velocities_m_s=vel[: steps + 1],
        plant=spec.kind,
        offsets_m=offsets,
        listens_to=tuple(listens),
        controlled=tuple(a.controlled for a in agents),
        obstacles=mission.mpc.obstacles,
        D_m=mission.mpc.avoidance.D,
        E_m=mission.mpc.connectivity.E if mission.mpc.connectivity.mode != "none" else None,
        tolerance_m=tol,
        formation_error_m=formation_errors(pos[: steps + 1], offsets),
        reached_step=reached,
        fallbacks=fallbacks[:steps],
        slack_active=slack[:steps],
        tick_time_s=tick_t[:steps],
        solve_time_s=solve_t[:steps],
    )


def trial_summary(r: TrialResult, seed: int) -> dict:
    """The figures of one trial that a Monte Carlo run aggregates (JSON-able)."""
    return {
        "seed": seed,
        "success": r.reached_step is not None,
        "iterations_to_formation": r.reached_step,
        "steps": r.steps,
        "min_distance_m": r.min_pair_distance_m(),
        "min_obstacle_clearance_m": r.min_obstacle_clearance_m(),
        "violation_steps": r.violation_steps(),
        "connectivity_violation_steps": r.connectivity_violation_steps(),
        "fallbacks": int(r.fallbacks.sum()),
        "slack_steps": int(r.slack_active.any(axis=1).sum()),
        "final_formation_error_m": float(r.formation_error_m[-1]),
    }
