"""The in-process N-agent simulator: the daemon's controllers, a plant, no network.

Information flow follows the architectures of the thesis. At tick k agent i knows, of
every other agent j, the message j published at tick k-1 (one tick late): j's position
(plus seeded Gaussian noise on what i perceives, when the mission asks for it), j's
offset d_j and, in the distributed architecture only, j's planned inputs. Graph
neighbours (``listens_to``) enter the consensus; every agent heard is avoided unless
the mission says graph neighbours only.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agentd.control.mpc import uncontrolled_result
from agentd.control.types import NeighborInfo, SolveStatus
from agentd.agent.build import build_controllers
from agentd.config.mission import Mission

from sim.plants import PlantSpec, make_plant
from sim.batch.result import TrialResult, formation_errors


@dataclass
class _Message:
    position_m: np.ndarray
    plan_u_m_s: np.ndarray | None
    tick: int = 0


class _Links:
    """Perfect links: at tick k every agent has every other's message of tick k-1 (at
    tick 0, the initial states, age 0)."""

    def __init__(self, first: list[_Message]):
        self._last = first
        self._next: list[_Message | None] = [None] * len(first)

    def heard(self, i: int, j: int, k: int) -> tuple[_Message, int] | None:
        m = self._last[j]
        return (m, k - m.tick) if k > 0 else (m, 0)

    def publish(self, j: int, msg: _Message) -> None:
        self._next[j] = msg

    def end_tick(self) -> None:
        self._last = [m if m is not None else last for m, last in zip(self._next, self._last)]
        self._next = [None] * len(self._last)


class _FaultyLinks(_Links):
    """The links of a mission's ``[faults]`` (agentd.config.faults): per receiver, loss, delay and
    jitter, partitions, and the clock offsets, as the daemons apply them. A message of
    tick n from j is usable by i from tick n + max(1, ceil((delay + offset_i - offset_j) / T)):
    the tick at which it has arrived on i's clock; the newest usable one is taken."""

    def __init__(self, first: list[_Message], mission: Mission):
        super().__init__(first)
        from agentd.config.faults import LinkFaults

        f = mission.faults
        self.T = mission.mpc.controller.T
        self.ids = mission.ids
        self.off = [f.clock_offset_s(a) for a in self.ids]
        self.faults = [LinkFaults(f, a, i) for i, a in enumerate(self.ids)]
        n = len(first)
        self.best: list[list[_Message]] = [[first[j] for j in range(n)] for _ in range(n)]
        self.pending: list[list[list[tuple[int, _Message]]]] = [[[] for _ in range(n)] for _ in range(n)]
        self.sent = 0
        self.dropped = 0

    def heard(self, i: int, j: int, k: int) -> tuple[_Message, int] | None:
        q = self.pending[i][j]
        if q:
            ready = [m for t, m in q if t <= k]
            if ready:
                newest = max(ready, key=lambda m: m.tick)
                if newest.tick > self.best[i][j].tick or k == 0:
                    self.best[i][j] = newest
                self.pending[i][j] = [(t, m) for t, m in q if t > k]
        m = self.best[i][j]
        return m, (k - m.tick if k > 0 else 0)

    def publish(self, j: int, msg: _Message) -> None:
        t_s = msg.tick * self.T
        for i in range(len(self.ids)):
            if i == j:
                continue
            self.sent += 1
            verdict, d = self.faults[i].admit(self.ids[j], t_s)
            if verdict == "drop":
                self.dropped += 1
                continue
            wait = max(1, math.ceil((d + self.off[i] - self.off[j]) / self.T - 1e-9))
            self.pending[i][j].append((msg.tick + wait, msg))

    def end_tick(self) -> None:
        pass


def run_trial(
    mission: Mission,
    seed: int,
    *,
    settle_steps: int | None = None,
    tau_s: float = 0.0,
    plant: PlantSpec | None = None,
    daemon=None,
    vehicle_timeout_s: float | None = None,
    on_step: Callable[[int, float], None] | None = None,
    on_controllers: Callable[[list], None] | None = None,
) -> TrialResult:
    """Fly the mission once. Stops ``settle_steps`` (default: ``mission.sim.settle_s``)
    after the formation is first reached, or after ``mission.sim.max_steps`` steps without
    it; what happens in the settle period counts (a violation there is a violation).
    ``on_step(k, formation_error_m)`` is called after every step (for a progress bar);
    ``on_controllers(controllers)`` once with the controllers built, before the first step
    (agentd.tools.bench_qp wraps their QP solvers to capture the QPs).
    ``plant`` picks what the agents fly (default: the kinematic point model with
    ``tau_s``); the controllers see only positions. ``daemon`` (an
    :class:`agentd.config.machine_settings.DaemonSettings`, default its defaults) gives the
    neighbour policies (:func:`agentd.agent.neighbors.judge_neighbour`, the daemon's own) applied
    when the mission's faults make messages old or daemons crash. ``vehicle_timeout_s``
    (default: the simulated drivers' ``command_timeout_s``) is how long a vehicle whose
    daemon crashed or lost its driver flies on, blind, on its last command before its own
    watchdog brakes it.

    The referee (:class:`agentd.agent.referee.Referee`) judges the true motion between ticks at
    the plant's own resolution (:meth:`sim.plants.PlantSpec.substeps`): for the kinematic
    plant the exact closest approach of straight segments, for the dynamic plants every
    internal step."""
    from agentd.config.machine_settings import DaemonSettings
    from agentd.agent.neighbors import aged_m_per_tick, judge_neighbour, plan_known
    from agentd.agent.referee import Referee

    rng = np.random.default_rng(seed)
    agents = mission.agents
    n = len(agents)
    c = mission.mpc.controller
    index = {a.id: i for i, a in enumerate(agents)}
    listens = [tuple(index[j] for j in a.listens_to) for a in agents]
    offsets = np.array([a.offset_m for a in agents], float)
    controllers = build_controllers(mission)
    if on_controllers is not None:
        on_controllers(controllers)
    spec = plant if plant is not None else PlantSpec(kind="kinematic", tau_s=tau_s)
    plants = [make_plant(spec, a.start_m) for a in agents]
    distributed = c.architecture == "distributed"
    sigma = mission.sim.neighbor_noise_std_m
    tol = mission.sim.formation_tolerance_m
    settle = settle_steps if settle_steps is not None else int(math.ceil(mission.sim.settle_s / c.T - 1e-9))
    if settle < 0:
        raise ValueError(f"settle_steps must be >= 0; got {settle}")
    workspace = mission.mpc.workspace if mission.mpc.workspace.bounded else None
    referee = Referee(n, mission.mpc.avoidance.D, tuple(mission.mpc.obstacles), workspace)
    n_sub = spec.substeps(c.T)
    h_s = c.T / n_sub

    K = mission.sim.max_steps
    cap = K + settle  # a trial that reaches the formation at step K still flies its settle period
    pos = np.zeros((cap + 1, n, 3))
    vel = np.zeros((cap + 1, n, 3))
    cmd = np.zeros((cap, n, 3))
    fallbacks = np.zeros((cap, n), bool)
    slack = np.zeros((cap, n), bool)
    tick_t = np.zeros((cap, n))
    solve_t = np.zeros((cap, n))
    pair_between = np.full(cap, np.inf)  # (K,) closest pair over [k, k+1] on the true motion
    clear_between = np.full(cap, np.inf)  # (K,) closest approach to a post's surface over [k, k+1]
    out_between = np.zeros(cap)  # (K,) farthest outside the workspace over [k, k+1]
    pos[0] = [p.position_m for p in plants]
    vel[0] = [p.velocity_m_s for p in plants]
    # Before the first tick every agent has heard every other's initial state (age 0).
    first = [_Message(pos[0, j].copy(), None, 0) for j in range(n)]
    faults = mission.faults
    links = _FaultyLinks(first, mission) if faults.any else _Links(first)
    ids = mission.ids
    daemon = daemon if daemon is not None else DaemonSettings()  # the daemon's own policies
    after = int(math.ceil(faults.last_end_s() / c.T - 1e-9))  # the formation counts from here
    aged = aged_m_per_tick(c)
    err0 = formation_errors(pos[:1], offsets)[0]
    reached = 0 if err0 <= tol and after == 0 else None
    stop_at = K if reached is None else min(cap, settle)
    down = [False] * n  # crashed (batch simulator's stand-in for a SIGKILLed daemon)
    landing = [False] * n  # a neighbour policy landed it (lost_policy = "land"), for good
    if vehicle_timeout_s is None:
        from drivers.kinematic import KinematicDriverSettings

        vehicle_timeout_s = KinematicDriverSettings().command_timeout_s
    last_cmd = np.zeros((n, 3))  # (n, 3) m/s world ENU: what each vehicle was last told (its watchdog's view)
    last_cmd_k = [0] * n  # and the step it was told at
    sub = np.zeros((n_sub + 1, n, 3))  # (n_sub+1, N, 3) m world ENU: the true path over one tick
    k = 0
    while k < stop_at:
        t_s = k * c.T
        for i in range(n):
            ctl = controllers[i]
            x_i = plants[i].position_m
            crashed = faults.crashed(ids[i], t_s)
            if crashed or faults.driver_out(ids[i], t_s):
                # Nobody commands the vehicle: it flies on its last command until its own
                # watchdog brakes it. Nobody publishes where it is either: a crashed daemon
                # is silent (its token vanishes: lost_policy); one whose driver is out
                # withholds its state (the neighbours age the last one: stale_policy).
                down[i] = down[i] or crashed
                blind_s = (k - last_cmd_k[i]) * c.T
                cmd[k, i] = last_cmd[i] if blind_s < vehicle_timeout_s - 1e-9 else 0.0
                continue
            if down[i]:  # restarted: a new daemon, no plan of its own yet
                down[i] = False
                if ctl is not None:
                    ctl.reset()
            if landing[i]:
                cmd[k, i] = _land_command(x_i, c.T)
                last_cmd[i], last_cmd_k[i] = cmd[k, i], k
                links.publish(i, _Message(x_i.copy(), None, k))
                continue
            if ctl is None:
                res = uncontrolled_result(x_i, c.Hu, c.Hp)
            else:
                nbrs = []
                hold = False
                for j in range(n):
                    if j == i:
                        continue
                    msg, age = links.heard(i, j, k)
                    # a crashed daemon's token vanishes at once: lost; old data: stale
                    v = judge_neighbour(down[j], age, daemon, aged, c.T)
                    if not v.avoid:
                        hold = True  # "hold": hover until every neighbour is fresh; "land": for good
                        landing[i] = landing[i] or v.policy == "land"
                        continue
                    p = msg.position_m
                    if sigma > 0:
                        p = p + rng.normal(0.0, sigma, 3)
                    nbrs.append(
                        NeighborInfo(
                            id=agents[j].id,
                            position_m=p,
                            offset_m=offsets[j],
                            plan_u_m_s=msg.plan_u_m_s if (distributed and v.use_plan) else None,
                            age_ticks=age,
                            consensus=j in listens[i],
                            clearance_m=v.clearance_m,
                            # a message here carries its sender's plan whole (None: it holds, at rest)
                            known=plan_known(v, distributed, age, plan_heard=True),
                        )
                    )
                if hold:
                    cmd[k, i] = _land_command(x_i, c.T) if landing[i] else 0.0
                    last_cmd[i], last_cmd_k[i] = cmd[k, i], k
                    links.publish(i, _Message(x_i.copy(), None, k))
                    ctl.reset()  # as the daemon: it holds where it is, and its old plan is nobody's
                    continue
                res = ctl.step(k, x_i, nbrs, plants[i].velocity_m_s)
            cmd[k, i] = res.command_m_s
            last_cmd[i], last_cmd_k[i] = res.command_m_s, k
            fallbacks[k, i] = res.status is SolveStatus.FALLBACK
            slack[k, i] = res.slack_active
            tick_t[k, i] = res.tick_time_s
            solve_t[k, i] = res.solve_time_s
            links.publish(i, _Message(x_i.copy(), res.plan_u_m_s if distributed else None, k))
        sub[0] = pos[k]
        for s in range(n_sub):
            for i in range(n):
                plants[i].step(cmd[k, i], h_s)
                sub[s + 1, i] = plants[i].position_m
        pair_between[k], clear_between[k] = referee.observe(sub)
        if workspace is not None:
            out_between[k] = referee.last_excursion_m
        pos[k + 1] = sub[-1]
        vel[k + 1] = [p.velocity_m_s for p in plants]
        links.end_tick()
        k += 1
        err = formation_errors(pos[k : k + 1], offsets)[0]
        if on_step is not None:
            on_step(k, float(err))
        if reached is None and err <= tol and k >= after:
            reached = k
            stop_at = min(cap, k + settle)

    steps = k
    return TrialResult(
        mission=mission.name,
        ids=tuple(a.id for a in agents),
        T_s=c.T,
        positions_m=pos[: steps + 1],
        commands_m_s=cmd[:steps],
        velocities_m_s=vel[: steps + 1],
        plant=spec.kind,
        fault_end_step=after,
        messages_sent=getattr(links, "sent", None),
        messages_dropped=getattr(links, "dropped", None),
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
        workspace=workspace,
        settle_steps=settle,
        pair_min_between_m=pair_between[:steps],
        clearance_min_between_m=clear_between[:steps],
        excursion_between_m=out_between[:steps],
    )


def _land_command(x_m: np.ndarray, T_s: float) -> np.ndarray:
    """The velocity (m/s, world ENU) of a simulated driver's land(): straight down at its
    descent speed, reaching z = 0 exactly, then nothing."""
    from drivers.plant_driver import LAND_SPEED_M_S

    return np.array([0.0, 0.0, -min(LAND_SPEED_M_S, max(0.0, float(x_m[2])) / T_s)])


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
        # the referee on the true motion between ticks, and the settle period after the formation
        "min_distance_continuous_m": r.min_pair_distance_continuous_m(),
        "min_obstacle_clearance_continuous_m": r.min_obstacle_clearance_continuous_m(),
        "violation_steps_continuous": r.violation_steps_continuous(),
        "workspace_excursion_m": r.workspace_excursion_m(),
        "workspace_excursion_continuous_m": r.workspace_excursion_continuous_m(),
        "settle_steps": r.settle_steps,
        "violation_steps_after_formation": r.violation_steps_after_formation(),
        "settle_max_formation_error_m": (None if r.reached_step is None
                                         else float(r.formation_error_m[r.reached_step:].max())),
    }
