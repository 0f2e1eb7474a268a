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
from dataclasses import dataclass, replace

import numpy as np

from agentd.control.mpc import uncontrolled_result
from agentd.control.types import SolveStatus
from agentd.agent.build import build_controllers, formation_path
from agentd.agent.moving import BlockedWatch, ConstantVelocity, lag_limit_m
from agentd.agent.neighbors import aged_m_per_tick, neighbour_input
from agentd.agent.referee import Referee
from agentd.config.machine_settings import DaemonSettings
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
    neighbour policies (:func:`agentd.agent.neighbors.neighbour_input`, the daemon's own) applied
    when the mission's faults make messages old or daemons crash. ``vehicle_timeout_s``
    (default: the simulated drivers' ``command_timeout_s``) is how long a vehicle whose
    daemon crashed or lost its driver flies on, blind, on its last command before its own
    watchdog brakes it.

    The referee (:class:`agentd.agent.referee.Referee`) judges the true motion between ticks at
    the plant's own resolution (:meth:`sim.plants.PlantSpec.substeps`): for the kinematic
    plant the exact closest approach of straight segments, for the dynamic plants every
    internal step."""
    trial = _Trial(mission, seed, settle_steps, plant if plant is not None else PlantSpec(kind="kinematic", tau_s=tau_s),
                   daemon, vehicle_timeout_s)
    if on_controllers is not None:
        on_controllers(trial.controllers)
    k = 0
    while k < trial.stop_at:
        for i in range(trial.n):
            trial.agent_tick(k, i)
        err = trial.advance(k)
        k += 1
        if on_step is not None:
            on_step(k, float(err))
        trial.judge(k, err)
    return trial.result(k)


class _Trial:
    """One batch trial's state: the controllers, the plants, the links between the agents,
    the referee and the arrays the result is made of."""

    def __init__(self, mission: Mission, seed: int, settle_steps: int | None, spec: PlantSpec, daemon,
                 vehicle_timeout_s: float | None):
        self.mission, self.spec = mission, spec
        self.rng = np.random.default_rng(seed)
        self.agents = agents = mission.agents
        self.n = n = len(agents)
        self.c = c = mission.mpc.controller
        index = {a.id: i for i, a in enumerate(agents)}
        self.listens = [tuple(index[j] for j in a.listens_to) for a in agents]
        self.offsets = np.array([a.offset_m for a in agents], float)
        self.controllers = build_controllers(mission)
        self.plants = [make_plant(spec, a.start_m) for a in agents]
        self.distributed = c.architecture == "distributed"
        self.sigma = mission.sim.neighbor_noise_std_m
        self.tol = mission.sim.formation_tolerance_m
        self.settle = settle_steps if settle_steps is not None else int(math.ceil(mission.sim.settle_s / c.T - 1e-9))
        if self.settle < 0:
            raise ValueError(f"settle_steps must be >= 0; got {self.settle}")
        self.workspace = mission.mpc.workspace if mission.mpc.workspace.bounded else None
        self.referee = Referee(n, mission.mpc.avoidance.D, tuple(mission.mpc.obstacles), self.workspace)
        self.n_sub = spec.substeps(c.T)
        self.h_s = c.T / self.n_sub

        K = mission.sim.max_steps
        self.cap = cap = K + self.settle  # a trial that reaches the formation at step K still flies its settle period
        self.pos = np.zeros((cap + 1, n, 3))
        self.vel = np.zeros((cap + 1, n, 3))
        self.cmd = np.zeros((cap, n, 3))
        self.fallbacks = np.zeros((cap, n), bool)
        self.slack = np.zeros((cap, n), bool)
        self.tick_t = np.zeros((cap, n))
        self.solve_t = np.zeros((cap, n))
        self.pair_between = np.full(cap, np.inf)  # (K,) closest pair over [k, k+1] on the true motion
        self.clear_between = np.full(cap, np.inf)  # (K,) closest approach to a post's surface over [k, k+1]
        self.out_between = np.zeros(cap)  # (K,) farthest outside the workspace over [k, k+1]
        self.pos[0] = [p.position_m for p in self.plants]
        self.vel[0] = [p.velocity_m_s for p in self.plants]
        # Before the first tick every agent has heard every other's initial state (age 0).
        first = [_Message(self.pos[0, j].copy(), None, 0) for j in range(n)]
        self.faults = mission.faults
        self.links = _FaultyLinks(first, mission) if self.faults.any else _Links(first)
        self.ids = mission.ids
        self.daemon = daemon if daemon is not None else DaemonSettings()  # the daemon's own policies
        self.after = int(math.ceil(self.faults.last_end_s() / c.T - 1e-9))  # the formation counts from here
        self.path = formation_path(mission)
        self.turned = self.offsets  # (N, 3), or (cap+1, N, 3) offsets turned with a moving formation's heading
        self.schedule = None  # (cap+1, N, 3): the offsets of each step when the path changes the formation
        if self.path is not None:
            self.after = max(self.after, int(math.ceil(self.path.end_k - 1e-9)))  # formed where the path ends
            self.ref, self.heading = self.path.frame(0, cap + 1)
            if mission.path.formations:
                from agentd.control.path import offsets_at

                self.schedule = np.stack([offsets_at(mission.path, self.offsets, j * c.T) for j in range(cap + 1)])
            if np.any(self.heading != 0.0) or self.schedule is not None:
                from agentd.control.path import rotate_offsets

                base = self.schedule if self.schedule is not None else self.offsets
                self.turned = rotate_offsets(base, self.heading[:, None])  # (cap+1, N, 3) m
        self.aged = aged_m_per_tick(c)
        err0 = formation_errors(self.pos[:1], self._offsets(0, 1))[0]
        self.reached = 0 if err0 <= self.tol and self.after == 0 else None
        self.stop_at = K if self.reached is None else min(cap, self.settle)
        self.down = [False] * n  # crashed (batch simulator's stand-in for a SIGKILLed daemon)
        self.landing = [False] * n  # a neighbour policy landed it (lost_policy = "land"), for good
        if vehicle_timeout_s is None:
            from drivers.kinematic import KinematicDriverSettings

            vehicle_timeout_s = KinematicDriverSettings().command_timeout_s
        self.vehicle_timeout_s = vehicle_timeout_s
        self.last_cmd = np.zeros((n, 3))  # (n, 3) m/s world ENU: what each vehicle was last told (its watchdog's view)
        self.last_cmd_k = [0] * n  # and the step it was told at
        #: each agent's plan in force: (the step it was made for, the commands it flies from
        #: there, (L, 3) m/s); a fleet hold flies it on to its rest, as the daemons do
        self.flown: list[tuple[int, np.ndarray] | None] = [None] * n
        self.sub = np.zeros((self.n_sub + 1, n, 3))  # (n_sub+1, N, 3) m world ENU: the true path over one tick
        # agents whose plan is not told (anchors, shares_plan = false): a constant-velocity plan from their states
        self.cv = [ConstantVelocity(c.T) if (not a.controlled or not a.shares_plan) else None for a in agents]
        # a path-tracking agent that cannot follow holds the fleet, as the daemons do
        self.blocked = [BlockedWatch(c.T, lag_limit_m(mission)) if a.id in mission.path_trackers else None for a in agents]
        self.held: tuple[int, str] | None = None  # (step, why) the fleet held at

    def _told(self, k: int, i: int, command) -> None:
        """Agent i's vehicle is told ``command`` ((3,) m/s world ENU, or a scalar for all axes) at step k."""
        self.cmd[k, i] = command
        self.last_cmd[i], self.last_cmd_k[i] = self.cmd[k, i], k

    def agent_tick(self, k: int, i: int) -> None:
        """Agent i's tick at step k, as its daemon would do it: a crashed daemon or a driver
        that is out commands nothing; a landing one lands; one whose neighbour policy says
        hold holds; else its controller (or, for an anchor, nothing) decides."""
        c, ctl = self.c, self.controllers[i]
        x_i = self.plants[i].position_m
        t_s = k * c.T
        crashed = self.faults.crashed(self.ids[i], t_s)
        if crashed or self.faults.driver_out(self.ids[i], t_s):
            # Nobody commands the vehicle: it flies on its last command until its own
            # watchdog brakes it. Nobody publishes where it is either: a crashed daemon
            # is silent (its token vanishes: lost_policy); one whose driver is out
            # withholds its state (the neighbours age the last one: stale_policy).
            self.down[i] = self.down[i] or crashed
            blind_s = (k - self.last_cmd_k[i]) * c.T
            self.cmd[k, i] = self.last_cmd[i] if blind_s < self.vehicle_timeout_s - 1e-9 else 0.0
            return
        if self.down[i]:  # restarted: a new daemon, no plan of its own yet
            self.down[i] = False
            self.flown[i] = None
            if ctl is not None:
                ctl.reset()
        if self.held is not None and ctl is not None:
            # the fleet holds: with the planes the plan in force flies on to its rest (it ends
            # at rest, inside every plane and wall), then the vehicle hovers; else it brakes here
            f = self.flown[i] if ctl.settings.avoidance.planes else None
            step = -1 if f is None else k - f[0]
            u = f[1][step] if 0 <= step < len(f[1]) else 0.0
            self._told(k, i, u)
            self.links.publish(i, _Message(x_i.copy(), None, k))
            return
        if self.landing[i]:
            self._told(k, i, _land_command(x_i, c.T))
            self.links.publish(i, _Message(x_i.copy(), None, k))
            return
        if self.schedule is not None and k > 0 and np.any(self.schedule[k, i] != self.schedule[k - 1, i]):
            self.offsets[i] = self.schedule[k, i]  # a formation change along the path: told from this tick on
            if ctl is not None:
                ctl.set_offset(self.offsets[i])
            if self.blocked[i] is not None:
                self.blocked[i].reset()
        v_cv = None if self.cv[i] is None else self.cv[i].add(k, x_i)
        if ctl is None:
            res = uncontrolled_result(x_i, c.Hu, c.Hp, v_cv, c.T)
        else:
            nbrs, hold = self._neighbours(k, i)
            if hold:
                self._told(k, i, _land_command(x_i, c.T) if self.landing[i] else 0.0)
                self.links.publish(i, _Message(x_i.copy(), None, k))
                ctl.reset()  # as the daemon: it holds where it is, and its old plan is nobody's
                self.flown[i] = None
                return
            res = ctl.step(k, x_i, nbrs, self.plants[i].velocity_m_s)
            if self.blocked[i] is not None and self.path is not None and self.path.moving_at(k):
                why = self.blocked[i].update(k, res.path_lag_m, res.slot_lag_m,
                                             float(np.linalg.norm(self.path.velocity(k))), self.ids[i])
                if why is not None and self.held is None:
                    self.held = (k, why)  # the others hold from their next tick on; this one flies this tick's plan
                    self.stop_at = min(self.stop_at, k + self.settle)
        self._told(k, i, res.command_m_s)
        if ctl is not None:
            self.flown[i] = (k, np.asarray(res.flown_m_s, float))
        self.fallbacks[k, i] = res.status is SolveStatus.FALLBACK
        self.slack[k, i] = res.slack_active
        self.tick_t[k, i] = res.tick_time_s
        self.solve_t[k, i] = res.solve_time_s
        # an agent that does not share its plan tells the constant-velocity one (an anchor's result is that already)
        told = res.plan_u_m_s if v_cv is None or ctl is None else uncontrolled_result(x_i, c.Hu, c.Hp, v_cv, c.T).plan_u_m_s
        self.links.publish(i, _Message(x_i.copy(), told if self.distributed else None, k))

    def _neighbours(self, k: int, i: int) -> tuple[list, bool]:
        """What agent i heard, as controller inputs, and whether a neighbour policy holds it."""
        nbrs, hold = [], False
        for j in range(self.n):
            if j == i:
                continue
            msg, age = self.links.heard(i, j, k)
            # a crashed daemon's token vanishes at once: lost; old data: stale. A
            # message here carries its sender's plan whole (None: it holds, at rest)
            v, info = neighbour_input(self.agents[j].id, msg.position_m, self.offsets[j], msg.plan_u_m_s, age,
                                      lost=self.down[j], daemon=self.daemon, m_per_tick=self.aged, T_s=self.c.T,
                                      distributed=self.distributed, consensus=j in self.listens[i],
                                      controlled=self.agents[j].controlled)
            if info is None:
                hold = True  # "hold": hover until every neighbour is fresh; "land": for good
                self.landing[i] = self.landing[i] or v.policy == "land"
                continue
            if self.sigma > 0:  # the perceived position: what a real vehicle's estimate would be
                info = replace(info, position_m=msg.position_m + self.rng.normal(0.0, self.sigma, 3))
            nbrs.append(info)
        return nbrs, hold

    def advance(self, k: int) -> float:
        """Fly every plant over step k in its substeps, judged by the referee; returns the
        formation error at k + 1."""
        sub, plants, cmd = self.sub, self.plants, self.cmd
        sub[0] = self.pos[k]
        for s in range(self.n_sub):
            for i in range(self.n):
                plants[i].step(cmd[k, i], self.h_s)
                sub[s + 1, i] = plants[i].position_m
        self.pair_between[k], self.clear_between[k] = self.referee.observe(sub)
        if self.workspace is not None:
            self.out_between[k] = self.referee.last_excursion_m
        self.pos[k + 1] = sub[-1]
        self.vel[k + 1] = [p.velocity_m_s for p in plants]
        self.links.end_tick()
        return formation_errors(self.pos[k + 1 : k + 2], self._offsets(k + 1, k + 2))[0]

    def _offsets(self, a: int, b: int) -> np.ndarray:
        """The formation's offsets at steps a..b-1 ((N, 3) when they do not turn)."""
        return self.turned if self.turned.ndim == 2 else self.turned[a:b]

    def judge(self, k: int, err: float) -> None:
        """The formation first reached at step k (after the faults): fly the settle period, then stop."""
        if self.reached is None and err <= self.tol and k >= self.after:
            self.reached = k
            self.stop_at = min(self.cap, k + self.settle)

    def result(self, steps: int) -> TrialResult:
        mission, pos = self.mission, self.pos
        return TrialResult(
            mission=mission.name,
            ids=tuple(a.id for a in self.agents),
            T_s=self.c.T,
            positions_m=pos[: steps + 1],
            commands_m_s=self.cmd[:steps],
            velocities_m_s=self.vel[: steps + 1],
            plant=self.spec.kind,
            fault_end_step=self.after,
            messages_sent=getattr(self.links, "sent", None),
            messages_dropped=getattr(self.links, "dropped", None),
            offsets_m=self.offsets,
            listens_to=tuple(self.listens),
            controlled=tuple(a.controlled for a in self.agents),
            obstacles=mission.mpc.obstacles,
            D_m=mission.mpc.avoidance.D,
            E_m=mission.mpc.connectivity.E if mission.mpc.connectivity.mode != "none" else None,
            tolerance_m=self.tol,
            formation_error_m=formation_errors(pos[: steps + 1], self._offsets(0, steps + 1)),
            reached_step=self.reached,
            fallbacks=self.fallbacks[:steps],
            slack_active=self.slack[:steps],
            tick_time_s=self.tick_t[:steps],
            solve_time_s=self.solve_t[:steps],
            workspace=self.workspace,
            settle_steps=self.settle,
            pair_min_between_m=self.pair_between[:steps],
            clearance_min_between_m=self.clear_between[:steps],
            excursion_between_m=self.out_between[:steps],
            reference_m=None if self.path is None else self.ref[: steps + 1],
            heading_rad=None if self.path is None else self.heading[: steps + 1],
            moving=None if self.path is None else np.array([self.path.moving_at(j) for j in range(steps + 1)]),
            path_trackers=tuple(a.id in mission.path_trackers for a in self.agents),
            offsets_by_step_m=None if self.turned.ndim == 2 else self.turned[: steps + 1],
            held_step=None if self.held is None else self.held[0],
            held_reason=None if self.held is None else self.held[1],
            horizon_caveat=next((w for w in (c.horizon_caveat() for c in self.controllers if c is not None)
                                 if w is not None), None),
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
        "horizon_caveat": r.horizon_caveat,
    }
