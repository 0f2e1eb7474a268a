"""The agent daemon: one quadrotor's control loop on a fixed clock.

Ticks are aligned to wall-clock multiples of T (plus ``daemon.tick_offset_s``), so that
daemons on different machines with synchronised clocks tick together.

One tick ahead
--------------
The plan for grid time m is made during the period before it, from what is known at
grid time m - 1, and is flown from grid time m on. So what the vehicle flies is exactly
the plan it published (for the kinematic point; a lagging vehicle's stray is the tube's),
however long the tick took within its period, and every neighbour drew its own plan for m
from the same data: every agent's tick-(m - 1) message. The loop, at grid time m - 1:

1. sends the command for grid time m - 1: the input of the plan in force for it (the
   plan made for m - 1, when that tick was on time);
2. reads the vehicle state (the latest cached one; never blocks) and predicts where the
   vehicle will be at grid time m under that command (:meth:`AgentController.advance`):
   the start of the plan for m;
3. takes the fleet commands that arrived and the neighbours' latest state and plan. A
   neighbour within reach whose tick-(m - 1) message has not arrived is waited for, up to
   ``daemon.neighbor_wait`` T into the period; one still missing then is *unknown*: its
   plan in force is not known, and the controller keeps clear of everything it can fly
   since its last plan heard, or keeps the plan in force (status "kept"). A neighbour
   older than ``stale_limit_ticks`` is stale, one whose liveliness token vanished is lost,
   and each is handled by its configured policy;
4. solves this agent's MPC for grid time m (:class:`agentd.control.mpc.AgentController`);
5. puts the plan in force for grid time m and publishes it as tick m's state (the plan's
   start), which carries the plan, if that is still before ``daemon.publish_lead`` T ahead of grid time m
   (the publication deadline). A later answer is late: neither flown nor published, and
   the controller is rolled back to before it (:meth:`AgentController.restore`).

One publication per tick
------------------------
Every tick m has exactly one state message while flying, which carries the plan: the
plan made for it, or, when none was made by the publication deadline, the plan in force rolled on to m
(status "kept"; :meth:`Daemon._publish_kept`). A watchdog thread (:meth:`Daemon._watchdog`)
wakes at every publication deadline to publish the kept plan when the loop has not
(:meth:`Daemon.on_deadline`), and at every grid time to send the plan in force's input
when the loop still works on an older tick (:meth:`Daemon.on_grid`, counted as
``plan_steps``). So the neighbours always know, by grid time m, what this vehicle flies
from m on, and they draw their planes against it (docs/safety.md, "Ticks that miss their
deadline"). Past the plan's end (more grid times without a plan made than it has steps)
its last input is held if it is at rest (|u| <= :data:`REST_M_S` per axis: plans end at
rest in the default formulation); otherwise the vehicle brakes to zero (``plan_brakes``),
and the kept plans say so (zeros past its end). In the thesis's formulations (not the
planes), whose plans nothing makes safe to fly on open loop, a grid time without a plan
of its own brakes at once, and the kept plan is the vehicle at rest (:meth:`_brake_locked`).

A tick whose work ends after the next grid time is a deadline miss: it is counted and
logged, and the next tick starts on the next grid time still ahead (no catch-up burst).

Counted besides: ``starved_grid_times``, grid times that passed with no command at all
(the watchdog itself got the CPU too late), and the plan steps' lateness after their grid
time (``plan_step_lag_ms``): the watchdog needs the GIL, which a tick computing in Python
hands over only every ``sys.getswitchinterval()`` (5 ms). (Lowering that interval to T / 50
made it worse in the overloaded fleet of tests/test_overload.py: the daemons' ticks took
twice as long, their neighbours went stale five times as often.) A command sent late
leaves the previous one in force that much longer: the vehicle is then off its published
plan by the lateness times the change of input, which no software on a starved host can
prevent.

A lock (``_cmd_lock``) serialises every command to the driver (velocity, hold, land), the
bookkeeping of which grid time was last commanded and which tick was last published, so
the watchdog and the loop never both command one grid time nor both publish one tick.
Holding, landing, a withheld state (the plan made is then neither flown nor published; the
neighbours age the last one) and the shutdown are respected: hold and land clear the plan
in force, after which the watchdog sends nothing. The drivers' command methods take their
own locks (drivers/base.py); the watchdog never reads the state.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from agentd.bus import wire
from agentd.bus.fleet import FleetBus, Heard
from agentd.agent.build import build_controller, formation_path
from agentd.agent.moving import BlockedWatch, ConstantVelocity, lag_limit_m
from agentd.agent.steering import command_tick, continued_path, formation_point, path_check, waypoint_names
from agentd.control.path import FormationPath
from agentd.control.mpc import TUBE_MAX_FRACTION_OF_D, AgentController, uncontrolled_result
from agentd.control.prediction import preload, rollout_plan
from agentd.control.types import ControlResult, NeighborInfo, SolveStatus
from agentd.config.machine_settings import MachineConfig
from agentd.runtime.collector import IdleCollector
from agentd.runtime.signals import StopSignals
from agentd.agent.neighbors import aged_m_per_tick, judge_neighbour, neighbour_input, plan_known
from agentd.config.mission import mission_to_dict
from drivers.base import Driver, StartCancelled, VehicleState

__all__ = ["REST_M_S", "Daemon", "TickStats", "at_rest", "flown_inputs", "grid_after", "kept_hint"]

log = logging.getLogger("agentd.daemon")

CONFIG_PERIOD_S = 5.0  #: how often the config message is repeated (late recorders still get it)
WINDOW = 1000  #: ticks (and neighbour uses) the status message's percentiles cover
_MISS_LOG_EVERY_S = 5.0
#: this long (s) of ticks failing in a row, at least 3 of them: the daemon lands (a bug that
#: does not go away leaves the vehicle no better than held where it is, and a hold needs a tick)
FAILED_TICKS_LAND_S = 1.0
#: a plan's last input at most this large on every axis (m/s) is at rest: held past the plan's end
REST_M_S = 1e-3
#: grid index of a time that far (in ticks) before a grid time counts as that grid time (float rounding)
_GRID_EPS = 1e-4


def kept_hint(kept: int, ticks: int, ages: list[int], T_s: float) -> str:
    """What to say when most ticks keep their plan because neighbours' plans come late:
    ``kept`` of the last ``ticks`` did, the late neighbours' data being ``ages`` ticks old.
    "" while it is the exception."""
    if ticks <= 0 or kept < 0.5 * ticks or not ages:
        return ""
    late = f"{min(ages)}" if min(ages) == max(ages) else f"{min(ages)}-{max(ages)}"
    return (f"; {kept} of the last {ticks} ticks kept their plan: the neighbours' data comes {late} "
            f"ticks late, and a new plan needs their plans of the tick before (docs/safety.md, \"An unknown neighbour\"). "
            f"The fleet may not move at all over this link: it needs one that delivers within T = {T_s * 1e3:.0f} ms, or a longer T "
            "(agentd retime)")


def grid_after(t_s: float, T_s: float, offset_s: float = 0.0) -> float:
    """The first grid time ``n T + offset`` strictly after ``t_s``."""
    return (math.floor((t_s - offset_s) / T_s) + 1) * T_s + offset_s


def at_rest(u_m_s: np.ndarray) -> bool:
    """A velocity (3,) m/s at rest: at most REST_M_S on every axis."""
    return float(np.abs(u_m_s).max()) <= REST_M_S


def flown_inputs(plan_m_s: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) m/s: the commands a plan in force (L, 3) gives its grid times from its first
    on: its own inputs, then past its end its last input if that is at rest, else zero (the
    vehicle is braked; module docstring)."""
    L = len(plan_m_s)
    if n <= L:
        return plan_m_s[:n]
    tail = plan_m_s[-1] if at_rest(plan_m_s[-1]) else np.zeros(3)
    return np.concatenate([plan_m_s, np.repeat(tail[None, :], n - L, axis=0)])


#: samples kept per timing series: the summary's percentiles cover the newest ones, so a
#: daemon that runs for days holds bounded memory (an hour at T = 0.02 is 180 000 ticks)
KEEP_SAMPLES = 200_000


def _series() -> deque:
    return deque(maxlen=KEEP_SAMPLES)


@dataclass
class TickStats:
    """The ticks' timing (s): the newest :data:`KEEP_SAMPLES` values of each series; the
    counters cover the whole run."""

    lag_s: deque = field(default_factory=_series)  #: tick start minus its grid time
    work_s: deque = field(default_factory=_series)  #: tick start to the end of its publishing
    solve_s: deque = field(default_factory=_series)  #: the controller's own tick time
    age_s: deque = field(default_factory=_series)  #: neighbour state age at use: use time - its publish stamp
    step_lag_s: deque = field(default_factory=_series)  #: plan steps: time sent minus their grid time
    ticks: int = 0
    deadline_misses: int = 0
    fallbacks: int = 0
    slack_ticks: int = 0
    skipped_ticks: int = 0  #: grid times passed over after misses
    ahead_uses: int = 0  #: neighbour uses whose every state was of this tick or later (a clock ahead)
    plan_steps: int = 0  #: grid times without a tick of their own, flown on the published plan's input
    plan_brakes: int = 0  #: plan steps past the plan's end whose last input was not at rest: braked to zero
    late_results: int = 0  #: ticks whose answer came after their grid time: neither flown nor published
    unknown_ticks: int = 0  #: ticks that kept the plan in force: a neighbour's plan in force was not known, and it was in the way
    kept_published: int = 0  #: grid times without a plan of their own whose plan in force was published as kept
    waits: int = 0  #: ticks that waited for a neighbour's data of the tick before (daemon.neighbor_wait)
    #: grid times that passed with no command at all while a plan was in force, and no tick of
    #: their own either (the watchdog itself woke too late): the vehicle flew the command
    #: before them that much longer. (A late tick's own grid time also has no command: it is
    #: counted in late_results, not here.)
    starved_grid_times: int = 0
    failed_ticks: int = 0  #: ticks that raised (a bug): held instead, and landed after FAILED_TICKS_LAND_S of them in a row

    def percentiles(self, values, window: int | None = None) -> dict[str, float | None]:
        """Median, p99 and max of the newest ``window`` values (all kept values if None)."""
        if window and len(values) > window:
            values = itertools.islice(reversed(values), window)  # the newest, without walking the rest
        v = np.fromiter(values, float)
        if v.size == 0:
            return {"median": None, "p99": None, "max": None}
        return {"median": float(np.median(v)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}

    def summary(self) -> dict:
        ms = lambda d: {k: (None if x is None else round(x * 1e3, 4)) for k, x in d.items()}  # noqa: E731
        return {
            "ticks": self.ticks,
            "deadline_misses": self.deadline_misses,
            "failed_ticks": self.failed_ticks,
            "skipped_ticks": self.skipped_ticks,
            "ahead_uses": self.ahead_uses,
            "fallbacks": self.fallbacks,
            "slack_ticks": self.slack_ticks,
            "plan_steps": self.plan_steps,
            "plan_brakes": self.plan_brakes,
            "late_results": self.late_results,
            "unknown_ticks": self.unknown_ticks,
            "waits": self.waits,
            "kept_published": self.kept_published,
            "starved_grid_times": self.starved_grid_times,
            "plan_step_lag_ms": ms(self.percentiles(self.step_lag_s)),
            "tick_lag_ms": ms(self.percentiles(self.lag_s)),
            "tick_work_ms": ms(self.percentiles(self.work_s)),
            "controller_ms": ms(self.percentiles(self.solve_s)),
            "state_age_ms": ms(self.percentiles(self.age_s)),
        }


class Daemon:
    """One agent. ``run(stop)`` ticks until ``stop`` is set, then lands/holds and returns.

    The bus and the driver are opened (and closed) by the caller; see :func:`run_daemon`."""

    def __init__(self, cfg: MachineConfig, driver: Driver, bus: FleetBus, *, clock=time.time):
        self.cfg = cfg
        self.mission = m = cfg.mission
        self.me = cfg.agent_id
        self.spec = m.agents[m.index(self.me)]
        self.T = m.mpc.controller.T
        self.offset_s = cfg.daemon.tick_offset_s % self.T
        self.driver = driver
        self.bus = bus
        self.clock = clock
        self.distributed = m.mpc.controller.architecture == "distributed"
        self.controller: AgentController | None = None
        if self.spec.controlled:
            self.controller = build_controller(_with_time_limit(m, cfg.daemon.solve_budget), self.me)
            if self.controller.may_take_a_command_lag:
                # now, before the first tick, rather than in the tick that learns the lag (or on
                # a thread, which on a starved core would compete with the first ticks of flight)
                preload()
        self.offset_m = np.asarray(self.spec.offset_m, float)
        self._index = m.index(self.me)
        self._ids = {a.id: i for i, a in enumerate(m.agents)}
        self._init_path(m)
        self.listens = frozenset(self.spec.listens_to)
        self.peers = [a.id for a in m.agents if a.id != self.me]
        self.mode = "flying" if cfg.daemon.start == "now" else "idle"
        self.start_tick: int | None = None
        self.stats = TickStats()
        self.collector = IdleCollector(self.T)  # the cyclic GC between ticks, not inside them
        # the loop and the watchdog (a kept plan) both publish: next() of a count is atomic
        self._seq = {k: itertools.count() for k in ("state", "status", "config")}
        self._next_status_s = 0.0
        self._next_config_s = 0.0
        self._last_miss_log_s = -1e9
        self._failing = 0  # ticks failed in a row
        self._last_fail_log_s = -1e9
        self._reasons: dict[str, str] = {}  # active hold/land reasons, for logging transitions
        self._mission_dict = mission_to_dict(m)
        self._driver_ok = True
        self._ahead_warned: set[str] = set()
        self._aged_m_per_tick = aged_m_per_tick(m.mpc.controller)
        c = m.mpc.controller
        # two agents each moving at most _aged_m_per_tick per axis per tick meet within the
        # horizon only from closer than this (on the larger horizontal axis)
        av = m.mpc.avoidance
        self._reach_m = av.D * (1.0 + 2.0 * TUBE_MAX_FRACTION_OF_D) + 2.0 * av.buffer_m + 2.0 * c.Hp * self._aged_m_per_tick
        self._last_unknown_log_s = -1e9
        self._kept_log_mark = (0, 0)  # (stats.ticks, stats.unknown_ticks) at the last line about kept ticks
        #: a grid time without a plan of its own flies the plan in force on (the planes: their
        #: argument covers it), or brakes (the thesis's formulations: nothing does)
        self._fly_on = bool(m.mpc.avoidance.planes)
        self._published_stamp_s = -math.inf  # measurement time of the newest state published
        self._withheld = False  # the vehicle's measurement is too old to publish (logged on change)
        self._tick_t0: float | None = None  # the start of the tick under way (daemon clock)
        # The commands to the driver, from the loop and the plan watchdog (module docstring):
        # one at a time, and one per grid time. The lock guards the fields below and the stats' plan counters.
        self._cmd_lock = threading.RLock()
        self._busy_tick: int | None = None  # the grid tick the loop works on (None between ticks)
        self._commanded_tick: int | None = None  # the newest grid tick a velocity command was sent for
        # (k_pub, plan (L, 3) m/s, its start (3,) m) the vehicle flies from grid time k_pub on; None: hold/land/idle
        self._in_force: tuple[int, np.ndarray, np.ndarray] | None = None
        #: (L, 3) m/s: the commands of the plan in force, when they differ from the plan told
        #: (a model that lags: the plan told is its predicted velocities); None: the plan itself
        self._in_force_cmds: np.ndarray | None = None
        self._pub_stamp: int | None = None  # the newest tick whose state and plan were published (made or kept)
        self._last_sent_u: np.ndarray | None = None  # the last velocity command sent by a tick or the watchdog (m/s)
        self._ran_out_of: int | None = None  # k_pub of the plan whose end was met last
        self._last_step_log_s = -1e9
        self._last_runout_log_s = -1e9
        self._last_watch_error_s = -1e9
        caveat = avoidance_caveat(m)
        if caveat is not None:
            log.warning("%s", caveat)
        self._horizon_told = False  # said once: its plans are too short for the vehicle
        if m.faults.network:  # fault injection: this daemon's receiving side of the links
            from agentd.config.faults import LinkFaults

            bus.inject(LinkFaults(m.faults, self.me, m.index(self.me)), self.flight_time_s)
            log.warning("fault injection on: %s", _describe_network_faults(m.faults))

    def _init_path(self, m) -> None:
        """The formation's path (module docstring of agentd/agent/steering.py): the mission's,
        the formation changes along it, and what a path command and the hold when blocked need."""
        #: (the path in force, its number): the mission's is 0, none -1, a command's path_seq_of(cmd).
        #: Ticks k of the path count from the fleet's start (start_tick); replaced whole (the watchdog reads it)
        path = formation_path(m)
        self._path: tuple = (path, 0 if path is not None else -1)
        self._path_from_k = -math.inf  # the tick (from the start) the path in force was given from
        self._held_k: int | None = None  # the tick (from the start) a fleet hold stopped the path at
        #: this agent's consensus tracks the path (a leader): the mission's path.agents, else every
        #: controlled agent (also for the path of a command to a fleet whose mission has none)
        self._tracks = (self.me in m.path_trackers) if m.path.moves else self.spec.controlled
        self._fleet_offsets = np.array([a.offset_m for a in m.agents], float)  # (N, 3): every agent's, as commanded
        self._formations = list(m.path.formations)  # the changes along the mission's path still to come
        #: a path-tracking agent that cannot follow holds the fleet, as the batch simulator's do
        self._watch = BlockedWatch(self.T, lag_limit_m(m)) if self._tracks else None
        self._hold_next: str | None = None  # blocked: the reason this agent holds with from its next tick on
        #: a fleet hold flies the plan in force on to its rest (the planes' plans end at rest, inside
        #: the walls and their planes): the grid index (tick) from which it is at rest, when the
        #: driver holds; None: no such hold under way
        self._hold_fly_until: int | None = None
        # an anchor and an agent that does not share its plan publish a constant-velocity plan
        # from their recent states instead (as the batch simulator tells its neighbours)
        self._cv = ConstantVelocity(self.T) if (not self.spec.controlled or not self.spec.shares_plan) else None
        self._cv_v = np.zeros(3)  # its newest estimate (m/s), for the kept plans of the watchdog
        self._own: deque = deque(maxlen=16)  # (tick, position (3,) m) of the states published

    @property
    def path_seq(self) -> int:
        return self._path[1]

    def reference(self, tick: int, position_m) -> tuple[np.ndarray, float, int]:
        """(reference point (3,) m, heading rad, path_seq) at grid tick ``tick``: the path's,
        or ``position_m`` and 0 without a path (before the start the path rests at its first point)."""
        path, seq = self._path
        if path is None:
            return np.asarray(position_m, float), 0.0, seq
        k = 0 if self.start_tick is None else tick - self.start_tick
        p, th = path.frame(k, 1)
        return p[0], float(th[0]), seq

    def flight_time_s(self) -> float | None:
        """Seconds since the fleet was started (grid time of k = 0), None before; the
        clock of the mission's fault schedule."""
        k0 = self.start_tick
        return None if k0 is None else self.clock() - (k0 * self.T + self.offset_s)

    # ----------------------------------------------------------------- loop
    def run(self, stop: threading.Event, *, max_ticks: int | None = None) -> TickStats:
        log.info(
            "agent %s of fleet %s: T=%.3f s, driver %s, %s, start %s",
            self.me, self.mission.fleet, self.T, self.driver.name,
            "controlled" if self.controller else "anchor (never moves)", self.cfg.daemon.start,
        )
        done = threading.Event()
        watchdog = None
        if self.controller is not None:  # an anchor never commands its vehicle
            watchdog = threading.Thread(target=self._watchdog, args=(stop, done), name="plan-watchdog", daemon=True)
            watchdog.start()
        self.collector.start()
        try:
            self._loop(stop, max_ticks)
        finally:
            self.collector.stop()
            done.set()
            if watchdog is not None:
                watchdog.join(timeout=2.0)
                if watchdog.is_alive():
                    log.error("the plan watchdog did not stop within 2 s; landing anyway (the lock keeps it out)")
            self._shutdown()
        return self.stats

    def _loop(self, stop: threading.Event, max_ticks: int | None) -> None:
        grid = grid_after(self.clock(), self.T, self.offset_s)
        while not stop.is_set():
            wait = grid - self.clock()
            if wait > 0 and stop.wait(wait):
                break
            t0 = self.clock()
            tick = int(round((grid - self.offset_s) / self.T))
            with self._cmd_lock:
                # this grid time's command: the plan in force's input for it (the plan the
                # last tick made for it, when that tick was on time)
                self._fly_plan_locked(tick)
                self._busy_tick = tick
            self.stats.lag_s.append(t0 - grid)
            try:
                self._tick(tick + 1, t0, grid + self.T)
                self._failing = 0
            except Exception:  # a bug in one tick must not take the vehicle down with it
                self._tick_failed(tick)
            nxt = grid + self.T
            with self._cmd_lock:
                self._busy_tick = None
                t1 = self.clock()
                # late: past the next grid time, or the watchdog already flew it (it woke while we were busy)
                late = t1 > nxt or (self._commanded_tick is not None and self._commanded_tick > tick)
                if late:  # the grid time under way gets no tick of its own: its plan input, unless it has it
                    self._fly_plan_locked(self._grid_index(t1))
            self.stats.work_s.append(t1 - t0)
            self.stats.ticks += 1
            if late:
                self.stats.deadline_misses += 1
                later = grid_after(max(t1, nxt), self.T, self.offset_s)
                self.stats.skipped_ticks += int(round((later - nxt) / self.T))
                if t1 - self._last_miss_log_s > _MISS_LOG_EVERY_S:
                    st = self.stats
                    kept = st.plan_steps / max(1, st.ticks + st.skipped_ticks)
                    log.warning(
                        "deadline miss at tick %d: started %.2f ms late, worked %.2f ms (T = %.1f ms); %d misses, "
                        "%d grid times flown on the published plan so far%s",
                        tick, (t0 - grid) * 1e3, (t1 - t0) * 1e3, self.T * 1e3, st.deadline_misses, st.plan_steps,
                        "" if kept < 0.5 else
                        f"; {kept:.0%} of the grid times had no plan of their own: this machine cannot plan every "
                        f"T = {self.T * 1e3:.0f} ms (fewer daemons on it, or a longer T: agentd retime)",
                    )
                    self._last_miss_log_s = t1
                nxt = later
            self.collector.collect(nxt - self.clock())  # the tick has published: its spare time, if any
            self._check_horizon()
            grid = nxt
            if max_ticks is not None and self.stats.ticks >= max_ticks:
                break

    def _check_horizon(self) -> None:
        """Say once, after a tick, that the plans are too short for the model (set, or learned
        in flight): AgentController.horizon_caveat, judged by the controller when its model
        changes."""
        ctl = self.controller
        if ctl is None or self._horizon_told:
            return
        caveat = ctl.horizon_caveat()
        if caveat is not None:
            log.warning("%s", caveat)
            self._horizon_told = True

    # ----------------------------------------------------------------- one command per grid time
    def _grid_index(self, t_s: float) -> int:
        """The grid tick under way at ``t_s`` (on this daemon's clock)."""
        return int(math.floor((t_s - self.offset_s) / self.T + _GRID_EPS))

    def _watchdog(self, stop: threading.Event, done: threading.Event) -> None:
        """Thread: wake at every tick's publication deadline (``daemon.publish_lead`` T
        before its grid time), to publish the plan in force as kept if no plan was made for
        it (:meth:`on_deadline`), and at every grid time, to fly the plan in force's input if
        the loop still works on an older tick (:meth:`on_grid`). Never reads the driver's state."""
        lead = self.cfg.daemon.publish_lead * self.T
        while not (stop.is_set() or done.is_set()):
            g = grid_after(self.clock() + lead, self.T, self.offset_s)  # the next grid time whose deadline is ahead
            k = int(round((g - self.offset_s) / self.T))
            for at, act, what in ((g - lead, self.on_deadline, "kept plan"), (g, self.on_grid, "plan step")):
                for _ in range(1000):  # an Event's wait can return a hair before the time on this clock
                    dt = at - self.clock()
                    if dt <= 0:
                        break
                    if done.wait(dt):
                        return
                if stop.is_set():
                    return
                try:
                    act(k)
                except Exception as e:  # a driver error: say so (at most every 5 s), keep watching
                    now = self.clock()
                    if now - self._last_watch_error_s > _MISS_LOG_EVERY_S:
                        self._last_watch_error_s = now
                        log.error("%s for tick %d not sent: %s: %s", what, k, type(e).__name__, e)

    def on_deadline(self, k: int) -> bool:
        """What the watchdog does at tick ``k``'s publication deadline: if no plan was made
        for grid time ``k`` in time, publish the plan in force as the plan of tick ``k``
        (kept), so that the neighbours hear by grid time ``k`` what this vehicle flies from
        then on; a plan for ``k`` that comes later is then late. True if published."""
        with self._cmd_lock:
            f = self._in_force
            if f is None or f[0] >= k or (self._pub_stamp is not None and self._pub_stamp >= k):
                return False
            if self.mode != "flying" or self._withheld:
                return False
            if not self._fly_on and f[1].any():  # the thesis's formulations brake (_brake_locked)
                return self._brake_locked(k)
            return self._publish_kept(k, k - f[0])

    def _brake_locked(self, k: int) -> bool:
        """The thesis's formulations: no plan of theirs is known safe to fly on open loop
        (nothing in their rows covers a plan flown on: docs/controller/measurements.md), so a
        grid time without a plan of its own brakes. The plan in force becomes the vehicle at rest from
        grid time ``k`` on, where the plan before put it, and is published as tick ``k``'s
        (kept) unless that tick was published (True if it was now). The caller holds ``_cmd_lock``."""
        k_pub, plan, start = self._in_force
        i = k - k_pub
        at = start + self.T * flown_inputs(plan, i).sum(axis=0)  # (3,) m, where the plan put it at k
        self._in_force = (k, np.zeros_like(plan), at)
        self._in_force_cmds = None
        self.stats.plan_brakes += 1
        return self._publish_kept(k, 0)

    def on_grid(self, k: int) -> bool:
        """What the watchdog does at grid time ``k``: if the loop is busy with an older tick,
        send the plan in force's input for the grid time under way (``k``, or a later one if
        the watchdog woke late), unless it has its command. True if a command was sent."""
        with self._cmd_lock:
            if self._hold_fly_until is not None:  # a hold flying the plan in force on to its rest
                return self._hold_step_locked(max(k, self._grid_index(self.clock())))
            busy = self._busy_tick
            if busy is None or busy >= k:
                return False
            return self._fly_plan_locked(max(k, self._grid_index(self.clock())))

    def _command_tick(self, stamp: int, plan: np.ndarray, start_m: np.ndarray, commands: np.ndarray | None = None) -> bool:
        """Put the tick's ``plan`` (its inputs from grid time ``stamp`` on, flown from
        ``start_m``) in force, if grid time ``stamp`` has not begun and nothing newer is in
        force or was commanded: it is then flown from that grid time on. Otherwise the
        answer is late: not flown, and the caller does not publish it. True if in force.
        ``commands``: what the vehicle is sent, when it differs from the plan told (a model
        that lags: ControlResult.commands_m_s)."""
        with self._cmd_lock:
            now_k = self._grid_index(self.clock())
            if (now_k < stamp and (self._commanded_tick is None or self._commanded_tick < stamp)
                    and (self._pub_stamp is None or self._pub_stamp < stamp)):  # not kept already
                self._in_force = (stamp, np.array(plan, dtype=float), np.array(start_m, dtype=float))
                self._in_force_cmds = None if commands is None else np.array(commands, dtype=float)
                return True
            self.stats.late_results += 1
            self._fly_plan_locked(now_k)
            return False

    def _count_starved(self, k: int) -> None:
        """Grid times between the last one commanded and ``k`` that got no command although a
        plan was in force (caller holds ``_cmd_lock``)."""
        c = self._commanded_tick
        if self._in_force is not None and c is not None and k - c > 1:
            self.stats.starved_grid_times += k - c - 1

    def _fly_plan_locked(self, k: int) -> bool:
        """Command grid time ``k`` from the plan in force, unless it (or a later one) was
        commanded or no plan is in force; the caller holds ``_cmd_lock``. True if sent."""
        if self._in_force is None or (self._commanded_tick is not None and self._commanded_tick >= k):
            return False
        k_pub, plan, start = self._in_force
        i = k - k_pub
        if i < 0:  # a plan for a later grid time: nothing for this one (cannot happen: it is made during k)
            return False
        if i > 0 and not self._fly_on and plan.any():
            self._brake_locked(k)
            k_pub, plan, start = self._in_force
            i = 0
        braked = False
        # the vehicle is sent the plan's commands (a model that lags: they lead the velocities told)
        u = flown_inputs(self._commands_in_force_locked(), i + 1)[i]
        if i >= len(plan):  # the plan ran out: its last input is held only if it is at rest
            last = plan[-1]
            braked = not at_rest(last)
            now = self.clock()
            if self._ran_out_of != k_pub and now - self._last_runout_log_s > _MISS_LOG_EVERY_S:
                self._last_runout_log_s = now
                if not braked:
                    log.warning("the plan of tick %d ran out at tick %d (%d steps, no new tick since): holding its "
                                "last input, at rest", k_pub, k, len(plan))
                else:
                    log.warning("the plan of tick %d ran out at tick %d (%d steps, no new tick since) and its last "
                                "input %s m/s is not at rest: braking to zero (as the kept plans tell); "
                                "%d plan steps braked so far", k_pub, k, len(plan), np.round(last, 3).tolist(),
                                self.stats.plan_brakes + 1)
            self._ran_out_of = k_pub
        self.driver.send_velocity(u)
        self._last_sent_u = np.array(u, dtype=float)
        now = self.clock()
        self._count_starved(k)
        self._commanded_tick = k
        if i == 0:  # the plan made for this grid time (or, braking, the rest taken at it): its own command
            return True
        self.stats.plan_steps += 1
        self.stats.plan_brakes += braked
        self._publish_kept(k, i)
        self.stats.step_lag_s.append(now - (k * self.T + self.offset_s))
        if now - self._last_step_log_s > _MISS_LOG_EVERY_S:
            self._last_step_log_s = now
            log.warning("tick %d has no command of its own in time (the loop is on an older tick): flying step %d of "
                        "the plan of tick %d, %s m/s; %d plan steps so far", k, i, k_pub,
                        np.round(u, 3).tolist(), self.stats.plan_steps)
        return True

    # ----------------------------------------------------------------- one tick
    def _tick(self, tick: int, t0: float, deadline_s: float) -> None:
        """The plan for grid time ``tick`` (the next one), made during the grid time before
        it, which began at most a moment ago at ``t0``; it must be in force by
        ``deadline_s``, the grid time of ``tick``."""
        self._tick_t0 = t0  # the plan published says how long its tick worked
        vs = self.driver.state()
        if self._hold_next is not None:  # blocked on the tick before, whose plan it flew: it holds now
            why, self._hold_next = self._hold_next, None
            if self.mode == "flying":
                self._set_mode("hold", why)
                if self.controller is not None:
                    self.controller.reset()
        for cmd in self.bus.take_commands():
            self._command(cmd, tick)
        self._check_driver(vs)
        fresh = self._fresh(vs)  # published this tick? (else the plan published last stays in force)
        # where the plan starts: the vehicle one period on, flying the command just sent
        start_m, start_v = vs.position_m, vs.velocity_m_s
        with self._cmd_lock:
            flying_plan = self._in_force is not None and self._last_sent_u is not None
            u_now = self._last_sent_u
        if self.controller is not None and flying_plan:
            start_m, v1 = self.controller.advance(tick - 1, vs.position_m, vs.velocity_m_s, u_now)
            start_v = u_now if v1 is None else v1

        holding: list[str] = []
        result: ControlResult | None = None
        mode = self.mode
        if self.controller is None:  # an anchor publishes where it is and never moves
            self._apply_formations(tick)
            result = uncontrolled_result(vs.position_m, self.mission.mpc.controller.Hu, self.mission.mpc.controller.Hp)
        elif self.mode == "flying" and not self._driver_ok:
            mode = "hold"  # the unhealthy policy was applied when it happened
        elif self.mode == "flying":
            snap = self.bus.snapshot()
            missing = self._missing(tick, start_m, snap)
            if missing:  # wait (bounded) for the data of the tick before from the neighbours in reach
                self.stats.waits += 1
                until = deadline_s - (1.0 - self.cfg.daemon.neighbor_wait) * self.T
                self.bus.wait_for(missing, tick - 1, until)
                snap = self.bus.snapshot()
            now = self.clock()
            nbrs = self._neighbors(tick, now, snap, holding)
            c = self.mission.mpc.controller
            if self.mode != "flying":  # a neighbour policy landed us
                mode = self.mode
            elif holding:
                # brake where we are, stay under our control; publish a plan at rest
                if not self._command_tick(tick, np.zeros((c.Hu, 3)), start_m):
                    fresh = False  # late: the plan in force flies on, so nothing is published
                self.controller.reset()  # its fallback must not fly on a plan older than the one at rest just published
                mode = "hold"
                result = uncontrolled_result(start_m, c.Hu, c.Hp)
            else:
                if self.start_tick is None:
                    self.start_tick = tick
                self._apply_formations(tick)
                cp = self.controller.checkpoint()
                result = self.controller.step(max(tick - self.start_tick, 0), start_m, nbrs, start_v)
                blocked = self._blocked(tick, result)
                if blocked is not None:  # it cannot follow the moving reference: the fleet holds
                    self._hold_fleet(blocked)  # (this tick's plan is flown, as in the batch simulator)
                if not fresh:
                    # withheld: nobody would know this plan, so it is not flown either; the
                    # plan in force flies on (the neighbours age its last publication)
                    self.controller.restore(cp, self._last_sent_u)
                elif not self._command_tick(tick, result.plan_u_m_s, start_m, result.commands_m_s):
                    # late: neither flown nor published (what the vehicle flies is the plan in
                    # force, which the neighbours hold); the controller forgets the tick
                    self.controller.restore(cp, self._last_sent_u)
                    fresh = False
                self.stats.solve_s.append(result.tick_time_s)
                if result.status is SolveStatus.KEPT:  # a neighbour's plan in force unknown: the plan in force flies on
                    self.stats.unknown_ticks += 1
                    now = self.clock()
                    if now - self._last_unknown_log_s > _MISS_LOG_EVERY_S:
                        self._last_unknown_log_s = now
                        ticks_then, kept_then = self._kept_log_mark
                        self._kept_log_mark = (self.stats.ticks, self.stats.unknown_ticks)
                        log.warning("tick %d: %s; %d such ticks so far (waited up to %.0f ms for the data of tick %d)%s",
                                    tick, result.solver_status, self.stats.unknown_ticks,
                                    self.cfg.daemon.neighbor_wait * self.T * 1e3, tick - 1,
                                    kept_hint(self.stats.unknown_ticks - kept_then, self.stats.ticks - ticks_then,
                                              [n.age_ticks for n in nbrs if not n.known], self.T))
                if result.fallback:
                    self.stats.fallbacks += 1
                    mode = "fallback"
                if result.slack_active:
                    self.stats.slack_ticks += 1
        self._note_reasons(holding)
        if self._hold_fly_until is not None and fresh:
            with self._cmd_lock:  # a hold flying the plan in force on: the neighbours are told that plan, kept
                f = self._in_force
                if self._hold_fly_until is not None and f is not None and tick >= f[0]:
                    self._publish_kept(tick, tick - f[0])
        self._publish(tick, vs, start_m, start_v, mode, result, fresh)

    def _missing(self, tick: int, start_m: np.ndarray, snap: dict[str, Heard]) -> list[str]:
        """The neighbours whose plan in force at grid time ``tick`` - 1 this daemon does not
        know (no state and plan of that tick yet), and which could come within D of this
        agent within the horizon (docs/safety.md, "Ticks that miss their deadline"). Lost
        and stale neighbours are the policies' (``lost_policy``, ``stale_policy``)."""
        if not self.distributed:
            return []
        d = self.cfg.daemon
        out = []
        for pid in self.peers:
            h = snap[pid]
            if h.lost_at_s is not None:
                continue
            st, plan = h.pair(tick)
            if st is None or not st.controlled:  # an anchor never moves: where it is, is its plan
                continue
            age = tick - st.tick
            v = judge_neighbour(False, age, d, self._aged_m_per_tick, self.T)
            if not v.use_plan or plan_known(v, True, age, plan is not None):  # stale: the policy's
                continue
            # where the neighbour can be, from its last known plan rolled on to now, against
            # where this agent can be: each at most mpt (m per tick, per axis) per tick
            # from there, the neighbour also up to 2 mpt per tick of age since its last plan
            where = st.position_m if plan is None else rollout_plan(st.position_m, plan.plan_u_m_s, self.T, age, 1)[0]
            gap = float(np.abs(np.asarray(where[:2]) - start_m[:2]).max())
            if gap <= self._reach_m + 2.0 * (age - 1) * self._aged_m_per_tick:
                out.append(pid)
        return out

    def _neighbors(self, tick: int, now: float, snap: dict[str, Heard], holding: list[str]) -> list[NeighborInfo]:
        d = self.cfg.daemon
        out: list[NeighborInfo] = []
        for pid in self.peers:
            h = snap[pid]
            st, plan = h.pair(None if d.same_tick else tick)
            if st is None and h.state is not None:
                # every state held is of this tick or later: its clock runs ahead of ours (or
                # we are late). It must never vanish from avoidance: use its newest state, as
                # of now, without its plan (whose steps are not aligned with ours).
                st, plan = h.state, None
                self.stats.ahead_uses += 1
                if pid not in self._ahead_warned:
                    self._ahead_warned.add(pid)
                    log.warning("neighbour %s publishes tick %d while this daemon is at tick %d: its clock runs ahead "
                                "(check the clock sync); using its newest position without its plan", pid, st.tick, tick)
            if st is None:
                continue
            age = max(0, tick - st.tick)
            # its plan in force at the tick before is known when its message of that tick came
            # (a daemon publishes every tick: a plan made, or the plan in force kept)
            v, info = neighbour_input(pid, st.position_m, st.offset_m, plan.plan_u_m_s if plan is not None else None, age,
                                      lost=h.lost_at_s is not None, daemon=d, m_per_tick=self._aged_m_per_tick, T_s=self.T,
                                      distributed=self.distributed, consensus=pid in self.listens,
                                      controlled=st.controlled, plan_heard=plan is not None, path_seq=st.path_seq)
            if info is None:
                what = ("its daemon is gone (its liveliness token vanished)" if v.reason == "lost" else
                        f"its newest state is more than stale_limit_ticks = {d.stale_limit_ticks} ticks old")
                holding.append(f"neighbour {pid} {v.reason}: {what}, {v.reason}_policy = {v.policy}")
                if v.policy == "land":
                    self._set_mode("land", f"neighbour {pid} {v.reason} ({v.reason}_policy = land)")
                continue
            if v.use_plan:
                self.stats.age_s.append(now - st.stamp_s)
            out.append(info)
        return out

    # ----------------------------------------------------------------- commands and policies
    def _command(self, cmd: wire.CmdMsg, tick: int) -> None:
        c = cmd.command
        if c == "start":
            if self.mode in ("idle", "hold"):
                if self.start_tick is None:
                    # every daemon derives the same k = 0 from the command's stamp
                    self.start_tick = int(math.ceil((cmd.stamp_s - self.offset_s) / self.T - 1e-9))
                elif self.mode == "hold":
                    self._resume_path(cmd)
                self._set_mode("flying", f"start from {cmd.sender}")
            elif self.mode == "land":
                log.warning("start from %s refused: landed or landing (restart the daemon to fly again)", cmd.sender)
        elif c == "hold":
            if self.mode in ("flying", "idle"):
                if cmd.reason:  # a daemon holding its fleet (or an operator) says why: every daemon logs it
                    log.warning("holding: %s (hold from %s)", cmd.reason, cmd.sender)
                self._set_mode("hold", f"hold from {cmd.sender}" + (f": {cmd.reason}" if cmd.reason else ""))
                if self.controller is not None:
                    self.controller.reset()  # the old plan is stale when we fly on
                if self._path[0] is not None and self.start_tick is not None and self._held_k is None:
                    # the path stops where its reference is at the hold's tick, the same on every daemon
                    self._held_k = command_tick(cmd.stamp_s, self.T, self.offset_s) - self.start_tick
        elif c == "land":
            if cmd.reason and self.mode != "land":
                log.warning("landing: %s (land from %s)", cmd.reason, cmd.sender)
            self._set_mode("land", f"land from {cmd.sender}" + (f": {cmd.reason}" if cmd.reason else ""))
        elif c == "formation":
            for aid, off in cmd.offsets.items():
                if aid in self._ids:
                    self._fleet_offsets[self._ids[aid]] = off
            self._end_formations(f"the formation change from {cmd.sender}")
            new = cmd.offsets.get(self.me)
            if new is None:
                log.info("formation change from %s does not name %s; keeping offset %s", cmd.sender, self.me, self.offset_m.tolist())
                return
            self.offset_m = np.array(new, float)
            if self.controller is not None:
                self.controller.set_offset(self.offset_m)
                self.controller.reset()
            if self._watch is not None:
                self._watch.reset()
            log.info("formation change from %s: offset now %s%s", cmd.sender, np.round(self.offset_m, 3).tolist(),
                     "" if self._path[0] is None else " (the formation's path goes on)")
        elif c in wire.PATH_COMMANDS:
            self._path_command(cmd, tick)

    # ----------------------------------------------------------------- the formation's path
    def _resume_path(self, cmd: wire.CmdMsg) -> None:
        """A start after a fleet hold: the path goes on from where its reference was at the
        hold's tick, later by the time the fleet held (rather than from where it has flown
        on to meanwhile). Every daemon that heard the hold and the start shifts it alike, by
        the ticks between the two commands' stamps, and numbers it from the start command."""
        held, self._held_k = self._held_k, None
        path = self._path[0]
        if held is None or path is None:
            return
        k = command_tick(cmd.stamp_s, self.T, self.offset_s) - self.start_tick
        shift = k - held
        if shift <= 0 or not held < path.end_k:
            return
        new = FormationPath(self.T, path.points_m, path.times_s, path.headings_rad, path.start_k + shift)
        seq = wire.path_seq_of(cmd)
        self._path = (new, seq)
        self._path_from_k = float(k)
        if self._watch is not None:
            self._watch.reset()
        if self.controller is not None:
            self.controller.set_path(new, seq=seq)
        p0, _ = new.frame(k, 1)
        log.info("start from %s after a hold: the path goes on from %s, where its reference was at the hold %.1f s ago "
                 "(path %d)", cmd.sender, np.round(p0[0], 3).tolist(), shift * self.T, seq)

    def _path_command(self, cmd: wire.CmdMsg, tick: int) -> None:
        """A "goto" or "path": every daemon derives the same tick k from the command's stamp
        (as for the start), continues the path in force from where its reference is at k (or,
        without one, from where the formation is), and checks it against the mission and the
        fleet's offsets. It flies it from tick k on (also when the command came later: the
        path is a function of time), or refuses it in one log line naming the waypoint (the
        fleet keeps its path). Its number (wire.path_seq_of) is the same on every daemon."""
        who = f"{cmd.command} from {cmd.sender}"
        seq = wire.path_seq_of(cmd)
        path, cur = self._path
        if seq == cur:
            return  # this one, again
        keeps = "the fleet keeps its path (" + ("none" if cur < 0 else "the mission's" if cur == 0 else f"path {cur}") + ")"
        if self.start_tick is None or self.mode == "land":
            why = "the fleet has not started (send start first)" if self.mode != "land" else "landed or landing"
            log.warning("%s refused: %s; %s", who, why, keeps)
            return
        T = self.T
        k_cmd = command_tick(cmd.stamp_s, T, self.offset_s)
        k = k_cmd - self.start_tick  # on the path's clock: ticks from the fleet's start
        if k < self._path_from_k:
            log.warning("%s refused: its tick %d is before that of the path in force (%d): commands sent within a tick "
                        "of each other fly in the order of their stamps; %s", who, k_cmd, int(self._path_from_k + self.start_tick),
                        keeps)
            return
        rest = None
        if path is None:
            rest = self._formation_point(k_cmd)
        new = continued_path(path, k, rest, T, cmd.points_m, speed_m_s=cmd.speed_m_s, times_s=cmd.times_s,
                             headings_deg=cmd.headings_deg)
        n = len(cmd.points_m)
        problem = path_check(new, self.mission, self._fleet_offsets, waypoint_names(cmd.command, n), len(new.points_m) - n)
        if problem is not None:
            log.warning("%s refused: %s: %s; %s", who, problem[0], problem[1], keeps)
            return
        self._path = (new, seq)
        self._path_from_k = float(k)
        if self._watch is not None:
            self._watch.reset()  # judged afresh on the new path
        self._end_formations(f"the {who}")
        if self.controller is not None:
            # without a path in the mission nobody tracked one: every controlled agent does now
            self.controller.set_path(new, tracks=None if self.mission.path.moves else self._tracks, seq=seq)
        p0, th0 = new.frame(k, 1)
        late = tick - 1 - k_cmd
        log.info("%s: path %d from tick %d%s, from %s (heading %.0f deg) through %s, %.1f s, %.1f m%s", who, seq, k_cmd,
                 f" ({late} ticks ago)" if late > 0 else "", np.round(p0[0], 3).tolist(), math.degrees(th0[0]),
                 np.round(cmd.points_m, 3).tolist(), new.duration_s, new.length_m,
                 "" if self.mode == "flying" else f"; the fleet is in {self.mode}: it flies it after a start")

    def _formation_point(self, k_cmd: int) -> np.ndarray:
        """Where the formation is before tick ``k_cmd`` when no path is in force: the mean of
        the controlled agents' x_j - d_j, each from its newest state of a tick before k_cmd
        (the same data on every daemon that heard them all; this daemon's own from what it
        published)."""
        snap = self.bus.snapshot()
        xs, ds = [], []
        for a in self.mission.agents:
            if not a.controlled:
                continue
            if a.id == self.me:
                mine = [(t, x) for t, x in list(self._own) if t < k_cmd] or list(self._own)[-1:]
                if mine:
                    xs.append(max(mine, key=lambda e: e[0])[1])
                    ds.append(self.offset_m)
                continue
            st, _ = snap[a.id].pair(before_tick=k_cmd)
            st = st or snap[a.id].state
            if st is not None:
                xs.append(st.position_m)
                ds.append(st.offset_m)
        if not xs:  # nobody heard, nothing published yet: where this agent's slot would put it
            return np.asarray(self.spec.start_m, float) - self.offset_m
        return formation_point(xs, ds)

    def _apply_formations(self, tick: int) -> None:
        """The mission's [[path.formations]]: from its at_s on (from the fleet's start), the
        fleet flies the new offsets; this agent's is told to its controller and published from
        that tick on, as the batch simulator does."""
        if not self._formations or self.start_tick is None:
            return
        t = (tick - self.start_tick) * self.T
        done = None
        while self._formations and self._formations[0].at_s <= t + 1e-9:
            done = self._formations.pop(0)
        if done is None:
            return
        self._fleet_offsets = np.array(done.offsets_m, float)
        new = self._fleet_offsets[self._index]
        if np.array_equal(new, self.offset_m):
            return
        self.offset_m = new.copy()
        if self.controller is not None:
            self.controller.set_offset(self.offset_m)
        if self._watch is not None:
            self._watch.reset()  # the slots jumped: the lag that follows is the new formation's to make good
        log.info("formation change along the path at %.1f s (tick %d): offset now %s", done.at_s, tick,
                 np.round(self.offset_m, 3).tolist())

    def _end_formations(self, by: str) -> None:
        """An operator's command takes over: the mission's formation changes still to come are dropped."""
        if self._formations:
            log.info("%s ends the mission's %d formation change(s) along its path still to come", by, len(self._formations))
            self._formations = []

    def _blocked(self, tick: int, result: ControlResult) -> str | None:
        """Why the fleet must hold, when this agent tracks the path and cannot follow it
        (:class:`agentd.agent.moving.BlockedWatch`: beyond ``path.max_lag_m``, 0: 2 D, and
        making good less than a quarter of the reference's motion; a post or a neighbour in
        the way), judged on the ticks the reference moves; else None."""
        path = self._path[0]
        if self._watch is None or path is None or self.start_tick is None:
            return None
        k = tick - self.start_tick
        if not path.moving_at(k):
            return None
        return self._watch.update(k, float(result.path_lag_m), float(result.slot_lag_m),
                                  float(np.linalg.norm(path.velocity(k))), self.me)

    def _hold_fleet(self, reason: str) -> None:
        """Tell the fleet to hold, with the reason (every daemon logs it); this agent flies
        this tick's plan and holds from its next tick on."""
        log.warning("holding the fleet: %s", reason)
        self._hold_next = reason
        try:
            self.bus.publish_command(wire.CmdMsg(sender=self.me, seq=time.time_ns() & (2**62 - 1), stamp_s=self.clock(),
                                                 command="hold", reason=reason[: wire.MAX_REASON_LEN]))
        except Exception:
            log.exception("the hold command was not published (this agent holds anyway)")

    def _set_mode(self, mode: str, why: str) -> None:
        if mode == self.mode:
            return
        log.info("mode %s -> %s (%s)", self.mode, mode, why)
        self.mode = mode
        with self._cmd_lock:
            self._hold_fly_until = None
        if mode == "land":
            with self._cmd_lock:
                self._in_force = self._in_force_cmds = None  # the watchdog flies no plan over a landing
                self.driver.land()
        elif mode == "hold":
            self._hold_on_plan()

    def _check_driver(self, vs: VehicleState) -> None:
        ok = bool(vs.healthy)
        if ok == self._driver_ok:
            return
        self._driver_ok = ok
        if ok:
            log.warning("driver %s healthy again", self.driver.name)
            return
        policy = self.cfg.daemon.unhealthy_policy
        log.error("driver %s unhealthy (%s): %s", self.driver.name, vs.detail or "no detail", policy)
        if policy == "land":
            self._set_mode("land", "driver unhealthy (unhealthy_policy = land)")
        else:
            self._safe_hold()

    def _note_reasons(self, holding: list[str]) -> None:
        now = {r.split(":")[0]: r for r in holding}
        for k, r in now.items():
            if k not in self._reasons:
                log.warning("holding: %s", r)
        for k in self._reasons:
            if k not in now:
                log.info("no longer holding for %s", k)
        self._reasons = now

    def _tick_failed(self, tick: int) -> None:
        """A tick raised: hold, count it, say so (the first with its traceback, then at most
        every _MISS_LOG_EVERY_S), and land once the failures in a row cover
        FAILED_TICKS_LAND_S."""
        self.stats.failed_ticks += 1
        self._failing += 1
        now = self.clock()
        if self.stats.failed_ticks == 1:
            log.exception("tick %d failed; holding", tick)
            self._last_fail_log_s = now
        elif now - self._last_fail_log_s > _MISS_LOG_EVERY_S:
            log.error("tick %d failed (%d failed ticks, %d in a row); holding", tick, self.stats.failed_ticks, self._failing)
            self._last_fail_log_s = now
        limit = max(3, math.ceil(FAILED_TICKS_LAND_S / self.T - 1e-9))
        if self._failing >= limit and self.mode != "land":
            self._set_mode("land", f"{self._failing} ticks in a row failed (a bug: see the first traceback above)")
        else:
            self._safe_hold()

    def _hold_on_plan(self) -> None:
        """A fleet hold (commanded, or this agent blocked): with the planes, the plan in force
        flies on to its rest, then the driver holds (docs/safety.md, "Ticks that miss their
        deadline": the plan is one the neighbours know, drawn against their planes and the
        walls, and it ends at rest; a brake where the vehicle is is neither). The thesis's
        formulations, an unhealthy driver or no plan in force: the driver holds at once."""
        with self._cmd_lock:
            if self._fly_on and self._driver_ok and self._in_force is not None and self.controller is not None:
                k_pub, cmds = self._in_force[0], self._commands_in_force_locked()
                last = max((i for i, u in enumerate(cmds) if not at_rest(u)), default=-1)
                end = k_pub + last + 1  # from this grid time on the commands are at rest
                if end > self._grid_index(self.clock()):
                    self._hold_fly_until = end
                    log.info("hold: flying the plan of tick %d on to its rest at tick %d, then holding", k_pub, end)
                    return
        self._safe_hold()

    def _hold_step_locked(self, k: int) -> bool:
        """Grid time ``k`` of a hold that flies the plan in force on: its command, or, once the
        plan is at rest, the driver's hold. The caller holds ``_cmd_lock``. True if sent."""
        f = self._in_force
        if f is None or k >= self._hold_fly_until:  # the plan is at rest: the driver holds
            self._safe_hold()
            return False
        if k < f[0] or (self._commanded_tick is not None and self._commanded_tick >= k):
            return False
        i = k - f[0]
        u = flown_inputs(self._commands_in_force_locked(), i + 1)[i]
        self.driver.send_velocity(u)
        self._last_sent_u = np.array(u, dtype=float)
        self._commanded_tick = k
        return True

    def _commands_in_force_locked(self) -> np.ndarray:
        """(L, 3) m/s: what the plan in force sends the vehicle from its first grid time on (a
        model that lags: the commands that lead the velocities told). Caller holds ``_cmd_lock``."""
        return self._in_force[1] if self._in_force_cmds is None else self._in_force_cmds

    def _safe_hold(self) -> None:
        with self._cmd_lock:
            self._in_force = self._in_force_cmds = None  # the watchdog flies no plan over a hold
            self._hold_fly_until = None
            try:
                self.driver.hold()
            except Exception:
                log.exception("driver hold failed")

    # ----------------------------------------------------------------- publishing
    def _next_seq(self, kind: str) -> int:
        return next(self._seq[kind])

    def _fresh(self, vs: VehicleState) -> bool:
        """Is the vehicle's measurement fit to be published as this tick's state?

        A driver that has lost its vehicle (a link down, a telemetry gap) keeps returning
        its last measurement. Published under the current tick it would tell the
        neighbours the vehicle is still there while it flies on, blind, on its last
        setpoint. So a measurement that is no newer than the one published last and
        older than ``state_max_age_s`` (or no newer at all while the driver is
        unhealthy) is withheld with its plan: the neighbours then age the last one
        (aged clearance, then ``stale_policy``) as they would after a lost message."""
        newer = vs.stamp_s > self._published_stamp_s
        age_s = time.time() - vs.stamp_s  # VehicleState.stamp_s is time.time(), whatever this daemon's clock
        fresh = newer or (vs.healthy and age_s <= self.cfg.daemon.state_max_age_s)
        if fresh == self._withheld:  # a change: say so
            self._withheld = not fresh
            if fresh:
                log.warning("vehicle measurement fresh again: publishing its state")
            else:
                log.warning("vehicle measurement is %.2f s old (%s): withholding the state and plan, "
                            "the neighbours age the last ones", age_s, vs.detail or "no new measurement")
        return fresh

    def _publish(self, tick: int, vs: VehicleState, start_m: np.ndarray, start_v: np.ndarray, mode: str,
                 result: ControlResult | None, fresh: bool) -> None:
        now = self.clock()
        if fresh:
            c = self.mission.mpc.controller
            if result is None:
                result = uncontrolled_result(start_m, c.Hu, c.Hp)
            plan_u, predicted = result.plan_u_m_s, result.predicted_m
            if self._cv is not None:
                # an anchor, or an agent that does not share its plan: its neighbours are told
                # the constant-velocity plan of its recent states (a hold's plan stays at rest)
                self._cv_v = v = self._cv.add(tick, start_m)
                if self.controller is None or result.status is not SolveStatus.UNCONTROLLED:
                    told = uncontrolled_result(start_m, c.Hu, c.Hp, v, c.T)
                    plan_u, predicted = told.plan_u_m_s, told.predicted_m
            self._published_stamp_s = max(self._published_stamp_s, vs.stamp_s)
            slack = float(result.slack_max) if math.isfinite(result.slack_max) else 0.0
            self._publish_state(tick, start_m, start_v, mode, plan_u, predicted, result.status.value,
                                max(0.0, result.solve_time_s), max(0, int(result.iterations)), now,
                                work_s=now - self._tick_t0 if self._tick_t0 is not None else 0.0, slack_max=slack)
        self._publish_periodic(now, mode)

    def _publish_state(self, tick: int, position_m, velocity_m_s, mode: str, plan_u, predicted, status: str,
                       solve_time_s: float, iterations: int, now: float, work_s: float = 0.0, slack_max: float = 0.0) -> bool:
        """The state of ``tick`` (the plan's start) with its plan, in one message; False if
        that tick was published already (kept, by the watchdog): one publication per tick."""
        with self._cmd_lock:
            if self._pub_stamp is not None and self._pub_stamp >= tick:
                return False
            self._pub_stamp = tick
        ref, heading, seq = self.reference(tick, position_m)
        self._own.append((tick, np.array(position_m, float)))
        self.bus.publish_fields(
            "state", sender=self.me, seq=self._next_seq("state"), tick=tick, stamp_s=now,
            position_m=position_m, velocity_m_s=velocity_m_s, offset_m=self.offset_m,
            mode=mode, controlled=self.controller is not None, path_seq=seq, reference_m=ref, heading_rad=heading,
            plan_u_m_s=plan_u, predicted_m=predicted, status=status,
            solve_time_s=solve_time_s, iterations=iterations, work_s=max(0.0, work_s), slack_max=max(0.0, slack_max),
        )
        return True

    def _publish_kept(self, k: int, i: int) -> bool:
        """Grid time ``k`` flies step ``i`` > 0 of the plan in force, and no tick made a plan
        for it: publish that plan as the plan of tick ``k`` (status "kept"), its inputs from
        k on and its start where it puts the vehicle at k. The neighbours' next plans are
        then drawn from what this vehicle flies (docs/safety.md, "Ticks that miss their
        deadline"). Only while flying with a fresh state, and once per tick. The caller holds
        ``_cmd_lock``."""
        if (self.mode != "flying" and self._hold_fly_until is None) or self._withheld:
            return False
        k_pub, plan, start = self._in_force
        c = self.mission.mpc.controller
        steps = flown_inputs(plan, i + max(len(plan), c.Hp))  # (n, 3) m/s from k_pub on, as they are flown
        pos = start + self.T * steps[:i].sum(axis=0)  # (3,) m at grid time k
        rest = steps[i:]
        told = rest[: len(plan)]
        predicted = pos[None, :] + self.T * np.cumsum(rest[: c.Hp], axis=0)
        if self._cv is not None:  # it does not share its plan: the constant-velocity one, kept
            cv = uncontrolled_result(pos, c.Hu, c.Hp, self._cv_v, c.T)
            told, predicted = cv.plan_u_m_s, cv.predicted_m
        try:
            if self._publish_state(k, pos, steps[i - 1] if i > 0 else steps[0], self.mode, told, predicted,
                                   "kept", 0.0, 0, self.clock()):
                self.stats.kept_published += 1
                return True
        except Exception:
            log.exception("kept plan of tick %d not published", k)
        return False

    def _publish_periodic(self, now: float, mode: str) -> None:
        if now >= self._next_status_s:
            self._next_status_s = now + self.cfg.daemon.status_period_s
            self.bus.publish(self.status_msg(now, mode))
        if now >= self._next_config_s:
            self._next_config_s = now + CONFIG_PERIOD_S
            self.bus.publish(
                wire.ConfigMsg(sender=self.me, seq=self._next_seq("config"), stamp_s=now, driver=self.driver.name, mission=self._mission_dict)
            )

    def status_msg(self, now: float, mode: str) -> wire.StatusMsg:
        st = self.stats
        lag = st.percentiles(st.lag_s, WINDOW)["p99"] or 0.0
        age = st.percentiles(st.age_s, WINDOW)
        snap_alive = tuple(p for p, h in self.bus.snapshot().items() if h.alive)
        drops = self.bus.drops.snapshot()["by_reason"]
        return wire.StatusMsg(
            sender=self.me, seq=self._next_seq("status"), stamp_s=now, mode=mode, driver=self.driver.name,
            driver_healthy=self._driver_ok, ticks=st.ticks, deadline_misses=st.deadline_misses, fallbacks=st.fallbacks,
            lag99_s=max(0.0, lag), age50_s=max(0.0, age["median"] or 0.0), age99_s=max(0.0, age["p99"] or 0.0),
            links=self.bus.links(), drops=drops, alive=snap_alive,
        )

    def _shutdown(self) -> None:
        """On stop: a flying vehicle is landed (a simulated one too), then the final
        status goes out so that a recording holds the last counters."""
        with self._cmd_lock:
            self._in_force = self._in_force_cmds = None
            if self.mode != "land":
                log.info("stopping: landing")
                try:
                    self.driver.land()
                except Exception:
                    log.exception("driver land failed")
        try:
            self.bus.publish(self.status_msg(self.clock(), "land"))
        except Exception:
            log.exception("final status not published")

    def summary(self) -> dict:
        """The run's figures (for ``--stats`` and the launcher)."""
        out = {"agent": self.me, "fleet": self.mission.fleet, "driver": self.driver.name, "T_s": self.T, "mode": self.mode}
        out.update(self.stats.summary())
        out["published"] = dict(self.bus.published)
        out["drops"] = self.bus.drops.snapshot()
        out["links"] = {k: list(v) for k, v in self.bus.links().items()}
        out["gc"] = self.collector.summary()
        if self.controller is not None:  # the model flown at the end, and whether its plans were too short for it
            out["model"] = {"tau_cmd_s": self.controller.tau_cmd_s, "tau_s": self.controller.tau_s,
                            "a_scale": self.controller.a_scale, "horizon_caveat": self.controller.horizon_caveat()}
        return out


#: once the vehicle is landed and the stats are written, the rest of the shutdown (the bus,
#: the recording, the Zenoh session) may take this long before the process exits anyway
SHUTDOWN_LIMIT_S = 8.0


class _ShutdownWatchdog:
    """Ends the process if closing the bus, the recording or the session hangs. A safety
    net, not a cure: the one hang we saw at shutdown was the signal deadlock that
    agentd/runtime/signals.py removes, and it came before this point. Everything that matters is
    done before the first stage: the vehicle landed or held (the driver closed) and the
    stats written."""

    def __init__(self, limit_s: float | None):
        self.limit_s = limit_s
        self.what = ""
        self._timer: threading.Timer | None = None

    def stage(self, what: str) -> None:
        self.what = what
        if self._timer is None and self.limit_s is not None:
            self._timer = threading.Timer(self.limit_s, self._expired)
            self._timer.daemon = True
            self._timer.start()

    def done(self) -> None:
        if self._timer is not None:
            self._timer.cancel()

    def _expired(self) -> None:
        log.error("shutdown stuck for %g s while %s: exiting without finishing it (the driver had already "
                  "landed or held the vehicle and closed)", self.limit_s, self.what)
        logging.shutdown()
        os._exit(0)


class _OffsetClock:
    """time.time() plus a fixed offset (fault injection: a clock that is off)."""

    def __init__(self, offset_s: float):
        self.offset_s = offset_s

    def __call__(self) -> float:
        return time.time() + self.offset_s


def avoidance_caveat(mission) -> str | None:
    """What a daemon says at start when its mission's avoidance has no safety argument
    (docs/safety.md): the thesis's rows or the soft field alone, instead of the planes.
    None for the planes, and for a fleet of one (nothing to keep apart)."""
    av = mission.mpc.avoidance
    if av.planes or len(mission.ids) < 2:
        return None
    what = {"none": "avoidance.mode = none: nothing keeps the agents D apart",
            "soft": "avoidance.mode = soft: the potential field alone"}.get(
        av.mode, f"avoidance.hard_form = {av.hard_form}: the thesis's linearised rows, with a slack each")
    return (f"{what}; no guarantee that agents stay D = {av.D:g} m apart (docs/safety.md, \"The thesis's "
            "formulation\"). The default, avoidance.mode = hard with hard_form = planes, carries one")


def _describe_network_faults(f) -> str:
    parts = []
    if f.drop_rate:
        parts.append(f"{100 * f.drop_rate:g} % loss")
    if f.delay_s:
        parts.append(f"{1e3 * f.delay_s:g} +- {1e3 * f.jitter_s:g} ms delay")
    if f.drop_rate or f.delay_s:
        parts[-1] += f" from {f.start_s:g} s" + (f" for {f.duration_s:g} s" if f.duration_s else "")
    parts += [f"link {p.a}-{p.b} cut from {p.start_s:g} s for {p.duration_s:g} s" for p in f.partitions]
    return ", ".join(parts)


def _with_time_limit(mission, budget: float):
    """The mission with OSQP's time limit set to ``budget`` T (or the mission's own limit
    when that is smaller): a real-time daemon cannot wait for a slow solve."""
    from dataclasses import replace

    if budget <= 0:
        return mission
    c = mission.mpc.controller
    limit = budget * c.T
    if 0 < c.solver.time_limit_s < limit:
        return mission
    solver = replace(c.solver, time_limit_s=limit)
    return replace(mission, mpc=replace(mission.mpc, controller=replace(c, solver=solver)))


def write_json_atomic(path: str, data: dict) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2)
        f.write("\n")
    os.replace(tmp, path)


def run_daemon(cfg: MachineConfig, *, stop: threading.Event | None = None, stats_path: str | None = None,
               max_ticks: int | None = None) -> dict:
    """Open the driver, the Zenoh session and the bus, tick until ``stop`` (or SIGTERM /
    SIGINT when called from the main thread), close everything, return the summary.

    Raises :class:`drivers.base.DriverError` or :class:`agentd.bus.transport.TransportError`
    when the driver or the session cannot start (nothing has flown then)."""
    import signal

    stop = stop or threading.Event()
    in_main = threading.current_thread() is threading.main_thread()
    starting: list = []  # the driver, while its start() may still be running

    def cancel_starts() -> None:
        for d in list(starting):
            d.cancel_start()

    # The first SIGTERM/SIGINT stops the loop; later ones are ignored, so that the landing
    # and the final status are not cut short (systemd escalates to SIGKILL). During the
    # driver's start (arming, the climb) it cancels that: the vehicle lands.
    with StopSignals(stop, once=True, then=cancel_starts):
        if in_main:
            import faulthandler
            import sys

            # SIGUSR1 writes every thread's stack to stderr (the log): how a stuck daemon says where
            faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True)
        return _run(cfg, stop, starting, stats_path=stats_path, max_ticks=max_ticks, in_main=in_main)


def _run(cfg: MachineConfig, stop: threading.Event, starting: list, *, stats_path: str | None,
         max_ticks: int | None, in_main: bool) -> dict:
    """run_daemon's work, with its signals in place; ``starting`` gets the driver while
    its start() runs (a signal then cancels that start)."""
    from agentd.bus.transport import open_session
    from drivers.base import driver_class

    driver = driver_class(cfg.driver).from_config(cfg)
    faults = cfg.mission.faults
    offset = faults.clock_offset_s(cfg.agent_id)
    clock = time.time
    if offset:  # fault injection: this daemon's clock runs ahead (or behind) of the others
        log.warning("fault injection on: clock offset %+.3f s", offset)
        clock = _OffsetClock(offset)
    if any(o.agent == cfg.agent_id for o in faults.crashes):
        log.warning("faults.crashes is flown by the batch simulator only: a daemon is crashed from outside (SIGKILL)")
    daemon_ref: list[Daemon] = []
    if any(o.agent == cfg.agent_id for o in faults.driver_dropouts):
        from drivers.faulty import FaultyDriver

        def out() -> bool:
            t = daemon_ref[0].flight_time_s() if daemon_ref else None
            return t is not None and faults.driver_out(cfg.agent_id, t)

        driver = FaultyDriver(driver, out)
        log.warning("fault injection on: driver dropouts %s",
                    ", ".join(f"from {o.start_s:g} s for {o.duration_s:g} s" for o in faults.driver_dropouts if o.agent == cfg.agent_id))
    session = open_session(cfg.zenoh, what=f"agent {cfg.agent_id}")
    watchdog = _ShutdownWatchdog(SHUTDOWN_LIMIT_S if in_main else None)
    rec = rec_subs = None
    try:
        if cfg.log.record:  # this machine keeps its own copy of the fleet's traffic
            from agentd.runtime.recorder import McapRecorder, subscribe_fleet

            rec = McapRecorder(cfg.log.record, metadata={"fleet": cfg.mission.fleet, "tool": f"agentd run {cfg.agent_id}"})
            rec_subs = subscribe_fleet(session, cfg.mission.fleet, rec)
        distributed = cfg.mission.mpc.controller.architecture == "distributed"
        bus = FleetBus(session, cfg.mission.fleet, cfg.agent_id, cfg.mission.ids, plans=distributed, clock=clock).open()
        try:
            driver.attach(session, cfg.mission.fleet, cfg.agent_id)
            starting.append(driver)
            try:
                driver.start()
            except StartCancelled:
                driver.close()  # waits for the landing's acknowledgement
                raise
            finally:
                starting.clear()
            try:
                daemon = Daemon(cfg, driver, bus, clock=clock)
                daemon_ref.append(daemon)
                daemon.run(stop, max_ticks=max_ticks)
                summary = daemon.summary()
            finally:
                driver.close()  # lands a vehicle still flying, within the driver's own bounds
            if stats_path:  # before the bus and the session are closed, which have hung once
                write_json_atomic(stats_path, summary)
        finally:
            watchdog.stage("closing the bus")
            bus.close()
            for sub in rec_subs or ():
                sub.undeclare()
            if rec is not None:
                watchdog.stage("closing the recording")
                rec.close()
    finally:
        watchdog.stage("closing the Zenoh session")
        session.close()
        watchdog.done()
    st = summary
    log.info(
        "stopped after %d ticks: %d deadline misses, %d grid times flown on the published plan (%d braked past its "
        "end), %d fallbacks, tick lag p99 %s ms, state age median %s ms",
        st["ticks"], st["deadline_misses"], st["plan_steps"], st["plan_brakes"], st["fallbacks"],
        st["tick_lag_ms"]["p99"], st["state_age_ms"]["median"],
    )
    return summary
