"""Read an `agentd record` MCAP back: per-agent series, the flight's metrics and plots
(`agentd replay FILE --report DIR`), or the messages put back on the bus with their
original spacing (`agentd replay FILE --republish`).

Every figure comes from the recording alone: positions and offsets from the state
messages, solver outcomes from the plans, counters and link statistics from each
agent's last status, the mission from the first valid config message (or a mission
file given explicitly). A figure that cannot be computed is null with a note.

The report counts as `agentd launch` does (agentd/tools/launch.py, FleetWatch), so that the
launch's summary and the report of its recording agree on the same flight:

- Tick 0 of the flight (``grid.start_tick``) is the first tick of a mission agent's state
  message in a flight mode (:data:`agentd.bus.wire.FLIGHT_MODES`: flying, hold, fallback): the
  first tick the fleet flew after its start command; the daemons tick idle before it. The
  start command's own grid tick (``grid.start_command_tick``: the first tick at or after
  its stamp, the daemons' k = 0) is usually one earlier, since a daemon plans each tick
  one period ahead and had published that tick's state, idle, when the command came.
- ``fleet.ticks_to_formation`` counts from tick 0 to the first tick, from tick 0 plus
  the mission's last timed fault on, whose formation error is within
  ``sim.formation_tolerance_m``; ``time_to_formation_s`` is that times T. Raw grid ticks
  are in the ``grid`` section only. (A `launch --kill` restart is not in the recording: the
  launch counts the formation from the restart, the report from the mission's faults only.)
- The tick figures (distances, clearances, ticks below D or above E, formation errors)
  cover the ticks from the first at which every agent on the grid had published a state
  (``grid.all_heard_tick``) to the last, as the launch's watcher closes them.
- ``deadline_misses`` sums each daemon's own counter over its whole run: here from its
  last status message (a daemon publishes a final one as it stops), in the launch from
  its stats file. The same counter, so the two agree.
- The true motion (``*_continuous``) is judged from the earliest start command's stamp to
  the stamp of the last state message in a flight mode, as the launch judges it.

The launch decides the formation live, on ticks it closes a few ticks behind the newest
state: a state that came later is in the recording but not in the launch's figures (its
summary counts those in ``late_states``; with none, both have the same tick figures).
"""

from __future__ import annotations

import array
import json
import math
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from agentd.config.machine_settings import ZenohSettings
from agentd.config.mission import Mission, MissionError, mission_to_dict, parse_mission
from agentd.runtime.recorder import MCAP_MAGIC, RecordingError, check_mcap_magic, is_derived_topic, message_kind
from agentd.bus.wire import (FLIGHT_MODES, SCHEMA_VERSION, CmdMsg, ConfigMsg, PlanMsg, StateMsg, StatusMsg, WireError, decode,
                             parse_agent_key, planned_position)

__all__ = ["AgentTrack", "Recording", "build_trial", "load_recording", "report", "republish"]

SLACK_IN_USE = 1e-3  #: a plan used a slack when its largest is above this (ControlResult.slack_active)
#: a report's tick grid may hold at most this many (tick, agent, agent) cells
MAX_GRID_CELLS = 25_000_000
LIVELINESS_NOTE = "liveliness is not replayed: the synthetic alive topic is skipped (tokens cannot be re-declared from a file)"


# --------------------------------------------------------------------------- the loaded recording


@dataclass
class AgentTrack:
    """Everything one agent published, in log-time order (lists of equal length per series)."""

    id: str
    state_ticks: list[int] = field(default_factory=list)
    state_stamps_s: list[float] = field(default_factory=list)
    positions_m: list[np.ndarray] = field(default_factory=list)  #: each (3,)
    velocities_m_s: list[np.ndarray] = field(default_factory=list)  #: each (3,)
    offsets_m: list[np.ndarray] = field(default_factory=list)  #: each (3,)
    predicted_m: list[np.ndarray] = field(default_factory=list)  #: each (P, 3): the state's plan, steps 1..P
    modes: list[str] = field(default_factory=list)
    controlled: list[bool] = field(default_factory=list)
    plan_ticks: list[int] = field(default_factory=list)
    plan_u0_m_s: list[np.ndarray] = field(default_factory=list)  #: each (3,): row 0 of the plan
    plan_status: list[str] = field(default_factory=list)
    plan_solve_time_s: list[float] = field(default_factory=list)
    plan_work_s: list[float] = field(default_factory=list)  #: the daemon's work on each tick (0: a kept plan)
    plan_slack: list[float] = field(default_factory=list)  #: the largest slack of each plan
    plan_iterations: list[int] = field(default_factory=list)
    last_status: StatusMsg | None = None
    status_messages: int = 0
    alive_events: list[tuple[int, bool]] = field(default_factory=list)  #: (log time ns, alive)
    driver: str | None = None  #: from its config (or status) messages
    config_messages: int = 0
    truth_stamps_s: list[float] = field(default_factory=list)  #: its vehicle's truth stream (simulated vehicles)
    truth_positions_m: list[np.ndarray] = field(default_factory=list)  #: each (3,), world ENU

    def states(self) -> dict[str, np.ndarray]:
        """The state series sorted by tick, one entry per tick (the first message of a
        repeated tick): ``tick`` (S,), ``stamp_s`` (S,), ``position_m`` (S, 3),
        ``velocity_m_s`` (S, 3), ``offset_m`` (S, 3), and ``predicted_m`` (S, P, 3), the
        plans' predicted positions at steps 1..P (a shorter plan padded with its last point,
        where it holds)."""
        n = len(self.state_ticks)
        ticks = np.asarray(self.state_ticks, dtype=np.int64)
        uniq, first = np.unique(ticks, return_index=True)

        def rows(xs: list[np.ndarray]) -> np.ndarray:
            return np.asarray(xs, dtype=float).reshape(n, 3)[first]

        plans = [self.predicted_m[i] for i in first]
        P = max((len(p) for p in plans), default=1)
        pred = np.array([p if len(p) == P else np.concatenate([p, np.repeat(p[-1:], P - len(p), axis=0)]) for p in plans],
                        dtype=float).reshape(len(first), P, 3)
        return {"tick": uniq, "stamp_s": np.asarray(self.state_stamps_s, dtype=float)[first],
                "position_m": rows(self.positions_m), "velocity_m_s": rows(self.velocities_m_s), "offset_m": rows(self.offsets_m),
                "predicted_m": pred}


@dataclass
class Recording:
    """A decoded recording. ``agents``: every agent id heard (mission agents first, in the
    mission's order). Times are log times (the recorder's wall clock)."""

    path: str
    mission: Mission
    mission_source: str  #: "config of <id>" or "file <path>"
    agents: dict[str, AgentTrack]
    commands: list[dict[str, Any]]  #: {"log_time_ns", "t_s" (sender stamp), "sender", "command", "offsets"}
    message_counts: dict[str, int]  #: per key, every message of the file
    decode_failures: dict[str, dict[str, int]]  #: key -> {WireError reason: n}
    warnings: list[str]
    metadata: dict[str, dict[str, str]]
    first_log_ns: int | None
    last_log_ns: int | None
    versions: frozenset = frozenset()  #: wire versions of messages refused as bad_version (another agentd's)

    @property
    def duration_s(self) -> float | None:
        if self.first_log_ns is None or self.last_log_ns is None:
            return None
        return (self.last_log_ns - self.first_log_ns) / 1e9

    @property
    def messages(self) -> int:
        return sum(self.message_counts.values())


def _recover_hint(path: str) -> str:
    return f"run `agentd recover {path} OUT.mcap` first and read OUT.mcap"


def open_finished(path: str):
    """Open a finished MCAP (magic at both ends) for reading; RecordingError otherwise."""
    size = check_mcap_magic(path)
    f = open(path, "rb")
    tail = b""
    if size >= 2 * len(MCAP_MAGIC):
        f.seek(-len(MCAP_MAGIC), 2)
        tail = f.read()
    if tail != MCAP_MAGIC:
        f.close()
        raise RecordingError(f"{path}: the recording is truncated (its recorder was killed?): {_recover_hint(path)}")
    f.seek(0)
    return f


class _Loader:
    """Dispatches each recorded message to the series of its agent."""

    def __init__(self) -> None:
        self.agents: dict[str, AgentTrack] = {}
        self.commands: list[dict[str, Any]] = []
        self.counts: dict[str, int] = {}
        self.failures: dict[str, dict[str, int]] = {}
        #: each distinct mission of the valid configs, in order of appearance, with its senders
        self.missions: list[tuple[dict, list[str]]] = []
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        self.derived = 0  #: messages of the derived Foxglove channels, skipped
        self.versions: set = set()  #: the wire versions of the messages refused as bad_version

    def track(self, agent_id: str) -> AgentTrack:
        if agent_id not in self.agents:
            self.agents[agent_id] = AgentTrack(agent_id)
        return self.agents[agent_id]

    def fail(self, key: str, reason: str) -> None:
        per = self.failures.setdefault(key, {})
        per[reason] = per.get(reason, 0) + 1

    def take(self, key: str, data: bytes, log_ns: int) -> None:
        self.counts[key] = self.counts.get(key, 0) + 1
        self.first_ns = log_ns if self.first_ns is None else min(self.first_ns, log_ns)
        self.last_ns = log_ns if self.last_ns is None else max(self.last_ns, log_ns)
        kind = message_kind(key)
        parsed = parse_agent_key(key)
        agent_id = parsed[1] if parsed else None
        try:
            if kind == "state":
                t = self.track(agent_id)  # heard, even when what it sent does not decode
                m = decode(data, "state", agent_id)
                self._state(t, m)
                self._plan(t, m.plan)
            elif kind in ("status", "config"):
                getattr(self, "_" + kind)(self.track(agent_id), decode(data, kind, agent_id))
            elif kind == "cmd":
                self._cmd(decode(data, "cmd", None), log_ns)
            elif kind == "alive":
                self._alive(self.track(agent_id), data, log_ns)
            elif kind == "truth":
                m = decode(data, "truth", agent_id)
                t = self.track(agent_id)
                t.truth_stamps_s.append(m.stamp_s)
                t.truth_positions_m.append(m.position_m)
        except WireError as e:
            self.fail(key, e.reason)
            if e.reason == "bad_version":
                self.versions.add(_version_of(data))

    @staticmethod
    def _state(t: AgentTrack, m: StateMsg) -> None:
        t.state_ticks.append(m.tick)
        t.state_stamps_s.append(m.stamp_s)
        t.positions_m.append(m.position_m)
        t.velocities_m_s.append(m.velocity_m_s)
        t.offsets_m.append(m.offset_m)
        t.predicted_m.append(m.predicted_m)
        t.modes.append(m.mode)
        t.controlled.append(m.controlled)

    @staticmethod
    def _plan(t: AgentTrack, m: PlanMsg) -> None:
        t.plan_ticks.append(m.tick)
        t.plan_u0_m_s.append(m.plan_u_m_s[0])
        t.plan_status.append(m.status)
        t.plan_solve_time_s.append(m.solve_time_s)
        t.plan_work_s.append(m.work_s)
        t.plan_slack.append(m.slack_max)
        t.plan_iterations.append(m.iterations)

    @staticmethod
    def _status(t: AgentTrack, m: StatusMsg) -> None:
        t.last_status = m
        t.status_messages += 1
        t.driver = t.driver or m.driver

    def _config(self, t: AgentTrack, m: ConfigMsg) -> None:
        t.config_messages += 1
        t.driver = m.driver
        raw = dict(m.mission)
        for known, senders in self.missions:
            if known == raw:
                if m.sender not in senders:
                    senders.append(m.sender)
                return
        self.missions.append((raw, [m.sender]))

    def _cmd(self, m: CmdMsg, log_ns: int) -> None:
        offs = {k: v.tolist() for k, v in m.offsets.items()}
        self.commands.append({"log_time_ns": log_ns, "t_s": m.stamp_s, "sender": m.sender, "command": m.command, "offsets": offs})

    @staticmethod
    def _alive(t: AgentTrack, data: bytes, log_ns: int) -> None:
        try:
            d = msgpack.unpackb(data, raw=False)
        except Exception:
            raise WireError("not_msgpack") from None
        if not isinstance(d, dict) or d.get("type") != "alive" or not isinstance(d.get("alive"), bool):
            raise WireError("bad_field", "alive")
        t.alive_events.append((log_ns, d["alive"]))


def _version_of(data: bytes):
    """The "v" of a msgpack map payload, or None."""
    try:
        d = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception:
        return None
    v = d.get("v") if isinstance(d, dict) else None
    return v if isinstance(v, (int, float, str)) and not isinstance(v, bool) else None


def version_text(path: str, versions) -> str:
    """The one line for a recording whose messages are of another wire version."""
    seen = ", ".join(sorted(str(v) for v in versions))
    return (f"{path}: its messages are of wire version {seen}; this agentd reads version {SCHEMA_VERSION}: "
            "read it with the agentd that recorded it")


def _read_all(path: str, loader: _Loader) -> dict[str, dict[str, str]]:
    """Feed every message (log-time order) to ``loader``; returns the metadata records."""
    from mcap.reader import make_reader

    meta: dict[str, dict[str, str]] = {}
    with open_finished(path) as f:
        try:
            reader = make_reader(f)
            for _schema, channel, msg in reader.iter_messages(log_time_order=True):
                if is_derived_topic(channel.topic):  # `record --foxglove`'s channels: made from these, not bus traffic
                    loader.derived += 1
                    continue
                loader.take(channel.topic, msg.data, msg.log_time)
            for m in reader.iter_metadata():
                meta.setdefault(m.name, dict(m.metadata))
        except RecordingError:
            raise
        except Exception as e:  # the mcap reader's errors on a damaged file
            raise RecordingError(f"{path}: the recording is damaged ({type(e).__name__}: {str(e)[:80]}): {_recover_hint(path)}") from None
    return meta


def _normalised(d: Any) -> Any:
    """Mission data as it comes out of msgpack (tuples as lists)."""
    return json.loads(json.dumps(d))


def _pick_mission(path: str, loader: _Loader, mission: Mission | None, warnings: list[str]) -> tuple[Mission, str]:
    """The mission to judge the flight by (``mission``, else the first valid config's),
    and where it came from; every other mission flown is noted in ``warnings``."""
    chosen, source, ref = mission, "", None
    if mission is not None:
        source, ref = f"file {mission.source}", _normalised(mission_to_dict(mission))
    others: list[str] = []
    for raw, senders in loader.missions:
        if chosen is None:
            try:
                chosen = parse_mission(raw, f"{path} (config of {senders[0]})")
            except (MissionError, ValueError, TypeError) as e:
                warnings.append(f"config of {', '.join(senders)}: not a valid mission, ignored: {e}")
                continue
            source, ref = f"config of {senders[0]}", raw
        elif raw != ref:
            others += [s for s in senders if s not in others]
    if chosen is None:
        if loader.versions:
            raise RecordingError(version_text(path, loader.versions))
        raise RecordingError(f"{path}: no valid config message in the recording, so no mission: pass the mission file (--mission FILE)")
    if others:
        warnings.append(f"agent(s) {', '.join(others)} fly a different mission than the one used ({source})")
    return chosen, source


def load_recording(path: str, mission: Mission | None = None) -> Recording:
    """Decode a finished recording. Messages that fail validation are counted per key and
    reason (``decode_failures``), never raised. Raises :class:`RecordingError` for a
    missing, non-MCAP, truncated or damaged file, and for one without a valid config
    message when no ``mission`` is given."""
    path = str(path)
    loader = _Loader()
    meta = _read_all(path, loader)
    warnings: list[str] = []
    chosen, source = _pick_mission(path, loader, mission, warnings)
    ids = [a.id for a in chosen.agents]
    extra = sorted(set(loader.agents) - set(ids))
    if extra:
        warnings.append(f"agents heard that are not in the mission (left out of the figures): {', '.join(extra)}")
    fleets = {k.split("/")[1] for k in loader.counts if k.startswith("dmpc/") and k.count("/") >= 2}
    if fleets and fleets != {chosen.fleet}:
        warnings.append(f"keys of fleet(s) {', '.join(sorted(fleets))}; the mission's fleet is {chosen.fleet}")
    agents = {i: loader.agents[i] for i in ids if i in loader.agents}
    agents.update({i: loader.agents[i] for i in extra})
    return Recording(path=path, mission=chosen, mission_source=source, agents=agents, commands=loader.commands,
                     message_counts=dict(sorted(loader.counts.items())), decode_failures=loader.failures,
                     warnings=warnings, metadata=meta, first_log_ns=loader.first_ns, last_log_ns=loader.last_ns,
                     versions=frozenset(loader.versions))


# --------------------------------------------------------------------------- the tick grid


@dataclass
class Grid:
    """The common tick grid of a report: ticks ``first_tick`` .. ``first_tick + ticks - 1``.
    Indices (``heard``, ``start``, ``formation``) count from ``first_tick``."""

    ids: tuple[str, ...]  #: agents on the grid (mission order, those with state messages)
    missing: tuple[str, ...]  #: mission agents without any valid state message
    first_tick: int
    ticks: int  #: G
    offsets_m: np.ndarray  #: (G, N, 3) each tick's offsets (held like the positions)
    held_ticks: dict[str, int]  #: per agent, grid ticks without its own state message
    lead_ticks: dict[str, int]  #: of those, the ticks before its first state message
    heard: int = 0  #: the first index at which every agent on the grid has published a state
    start: int | None = None  #: tick 0 of the flight: the first state in a flight mode (None: never flew)
    start_command_tick: int | None = None  #: the first tick at or after the earliest start command's stamp
    fault_end_ticks: int = 0  #: the mission's last timed fault ends this many ticks after tick 0
    formation: int | None = None  #: the first index counted as in formation (None: not reached)

    def tick(self, index: int | None) -> int | None:
        """The grid tick of an index (None stays None)."""
        return None if index is None else self.first_tick + index


def _last_known(n: int, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(src, age), each (n,): at each grid index the row of the last known index at or
    before it (before the first known index, the first) and how many ticks after that
    index it lies (0 before the first). idx: (S,) sorted unique grid indices."""
    src = np.full(n, -1, dtype=np.int64)
    src[idx] = np.arange(len(idx))
    src = np.maximum.accumulate(src)
    age = np.where(src < 0, 0, np.arange(n) - idx[np.maximum(src, 0)])
    return np.maximum(src, 0), age


def _hold(n: int, idx: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(n, ...) rows: at each grid index the value of the last known index at or before
    it; before the first known index, the first value. idx: (S,) sorted unique."""
    return values[_last_known(n, idx)[0]]


def _on_plan(n: int, idx: np.ndarray, positions: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """(n, 3) positions (m, world ENU) at each grid index: the state's position where there
    is one, else where the last state's plan puts the agent
    (:func:`agentd.bus.wire.planned_position`, as the launch's watcher places a silent
    agent); before the first state, its position. idx: (S,) sorted unique; positions
    (S, 3); predicted (S, P, 3)."""
    src, age = _last_known(n, idx)
    return planned_position(positions[src], predicted[src], age)


def _plan_arrays(rec: Recording, ids: tuple[str, ...], k0: int, steps: int):
    """commands (K, N, 3) m/s (NaN where no plan), fallbacks (K, N) bool, solve time (K, N) s,
    the daemon's work (K, N) s (NaN where no plan or a kept one) and slack in use (K, N) bool."""
    cmd = np.full((steps, len(ids), 3), np.nan)
    fb = np.zeros((steps, len(ids)), bool)
    solve = np.full((steps, len(ids)), np.nan)
    work = np.full((steps, len(ids)), np.nan)
    slack = np.zeros((steps, len(ids)), bool)
    for n, i in enumerate(ids):
        t = rec.agents[i]
        for tick, u0, st, s, w, sl in zip(t.plan_ticks, t.plan_u0_m_s, t.plan_status, t.plan_solve_time_s, t.plan_work_s, t.plan_slack):
            k = tick - k0
            if 0 <= k < steps:
                cmd[k, n], fb[k, n], solve[k, n], slack[k, n] = u0, st == "fallback", s, sl > SLACK_IN_USE
                if st != "kept":
                    work[k, n] = w
    return cmd, fb, solve, work, slack


def start_command(rec: Recording) -> dict[str, Any] | None:
    """The earliest start command of the recording (by its stamp), or None."""
    starts = [c for c in rec.commands if c.get("command") == "start"]
    return min(starts, key=lambda c: c["t_s"]) if starts else None


def flight_start_tick(rec: Recording, ids) -> int | None:
    """Tick 0 of the flight: the first tick of a state message of one of ``ids`` in a
    flight mode (:data:`agentd.bus.wire.FLIGHT_MODES`), None when none flew."""
    ticks = [k for i in ids for k, mode in zip(rec.agents[i].state_ticks, rec.agents[i].modes) if mode in FLIGHT_MODES]
    return min(ticks) if ticks else None


def build_trial(rec: Recording):
    """The recording on the common tick grid as a :class:`sim.batch.result.TrialResult`
    (positions (G, N, 3); over a missing tick, where the last state's plan puts the agent) and its
    :class:`Grid`. The formation error uses each tick's offsets from the state messages;
    ``offsets_m`` of the result are the last tick's. The result's ``reached_step`` is the
    grid index of the formation tick counted as the module docstring says, and its
    ``start_step`` the grid index of tick 0: the plots' iteration axis starts at the grid's
    first tick, and their "reached" label counts from the start, as ticks_to_formation."""
    from sim.batch.result import TrialResult, pairwise_distances_3d

    m = rec.mission
    series = {a.id: rec.agents[a.id].states() for a in m.agents if a.id in rec.agents and rec.agents[a.id].state_ticks}
    ids = tuple(a.id for a in m.agents if a.id in series)
    if not ids:
        if rec.versions:
            raise RecordingError(version_text(rec.path, rec.versions))
        raise RecordingError(f"{rec.path}: no valid state message of a mission agent: nothing to report")
    k0 = min(int(s["tick"][0]) for s in series.values())
    G = max(int(s["tick"][-1]) for s in series.values()) - k0 + 1
    if G * len(ids) ** 2 > MAX_GRID_CELLS:
        raise RecordingError(f"{rec.path}: {G} ticks x {len(ids)} agents is too long for one report (at most {MAX_GRID_CELLS} tick x agent x agent cells)")
    pos = np.zeros((G, len(ids), 3))
    offs = np.zeros((G, len(ids), 3))
    for n, i in enumerate(ids):
        idx = series[i]["tick"] - k0
        pos[:, n] = _on_plan(G, idx, series[i]["position_m"], series[i]["predicted_m"])
        offs[:, n] = _hold(G, idx, series[i]["offset_m"])
    z = pos - offs
    err = pairwise_distances_3d(z).max(axis=(1, 2)) if len(ids) > 1 else np.zeros(G)
    tol = m.sim.formation_tolerance_m
    lead = {i: int(series[i]["tick"][0]) - k0 for i in ids}
    heard = max(lead.values())
    k_start = flight_start_tick(rec, ids)
    start = None if k_start is None else k_start - k0
    fault_end = int(math.ceil(m.faults.last_end_s() / m.mpc.controller.T - 1e-9))
    formation = None
    if start is not None:
        first = max(start + fault_end, heard)
        hit = np.flatnonzero(err[first:] <= tol)
        formation = first + int(hit[0]) if hit.size else None
    cmd_msg = start_command(rec)
    cmd_tick = None if cmd_msg is None else int(math.ceil(cmd_msg["t_s"] / m.mpc.controller.T - 1e-9))
    cmd, fb, solve, work, slack = _plan_arrays(rec, ids, k0, G - 1)
    index = {i: n for n, i in enumerate(ids)}
    spec = {a.id: a for a in m.agents}
    result = TrialResult(
        mission=m.name, ids=ids, T_s=m.mpc.controller.T, positions_m=pos, commands_m_s=cmd, offsets_m=offs[-1].copy(),
        listens_to=tuple(tuple(index[j] for j in spec[i].listens_to if j in index) for i in ids),
        controlled=tuple(spec[i].controlled for i in ids), obstacles=m.mpc.obstacles, D_m=m.mpc.avoidance.D,
        E_m=m.mpc.connectivity.E if m.mpc.connectivity.mode != "none" else None, tolerance_m=tol,
        formation_error_m=err, reached_step=formation, fallbacks=fb,
        slack_active=slack, tick_time_s=work, solve_time_s=solve, start_step=start or 0,
        workspace=m.mpc.workspace if m.mpc.workspace.bounded else None,
    )
    held = {i: G - len(series[i]["tick"]) for i in ids}
    grid = Grid(ids=ids, missing=tuple(a.id for a in m.agents if a.id not in series), first_tick=k0, ticks=G,
                offsets_m=offs, held_ticks=held, lead_ticks=lead, heard=heard, start=start,
                start_command_tick=cmd_tick, fault_end_ticks=fault_end, formation=formation)
    return result, grid


# --------------------------------------------------------------------------- metrics


def _finite(v: float, notes: list[str], note: str) -> float | None:
    """v as a float, or None (and the note) when it is not finite."""
    if v is None or not math.isfinite(v):
        notes.append(note)
        return None
    return float(v)


def _stats_s(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p99": None, "max": None}
    a = np.asarray(values, float)
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def _links(i: str, status: StatusMsg) -> dict[str, dict[str, Any]]:
    """Loss per link j -> i from i's last status: expected = last_seq - first_seq + 1."""
    out = {}
    for j, (received, first_seq, last_seq) in sorted(status.links.items()):
        expected = last_seq - first_seq + 1
        lost = expected - received
        out[f"{j}->{i}"] = {"from": j, "to": i, "received": received, "first_seq": first_seq, "last_seq": last_seq,
                            "expected": expected, "lost": lost, "loss_ratio": lost / expected if expected > 0 else None}
    return out


def _agent_metrics(rec: Recording, result, grid: Grid, n: int, pair_m: np.ndarray, notes: list[str]) -> dict[str, Any]:
    """One agent's figures; ``pair_m``: (W, N, N) the pair distances of the ticks from
    ``grid.heard`` on."""
    i = grid.ids[n]
    t = rec.agents[i]
    st = t.last_status
    z = result.positions_m[-1] - grid.offsets_m[-1]
    others = np.delete(pair_m[:, n, :], n, axis=1)
    statuses: dict[str, int] = {}
    for s in t.plan_status:
        statuses[s] = statuses.get(s, 0) + 1
    if st is None:
        notes.append(f"agent {i}: no valid status message: its ticks, deadline misses, lag, ages and links are null")
    if grid.held_ticks[i]:
        lead = grid.lead_ticks[i]
        first = f" ({lead} of them before its first message, where its first known position is used)" if lead else ""
        notes.append(f"agent {i}: {grid.held_ticks[i]} of {grid.ticks} grid ticks had no state message; there it was placed where its last state's plan put it, its offset held{first}")
    return {
        "controlled": result.controlled[n], "driver": t.driver, "mode": t.modes[-1],
        "state_messages": len(t.state_ticks), "plan_messages": len(t.plan_ticks), "status_messages": t.status_messages,
        "first_tick": int(min(t.state_ticks)), "last_tick": int(max(t.state_ticks)), "ticks_without_state": grid.held_ticks[i],
        "ticks": st.ticks if st else None, "deadline_misses": st.deadline_misses if st else None,
        "fallbacks": statuses.get("fallback", 0), "status_fallbacks": st.fallbacks if st else None, "plan_statuses": statuses,
        "solve_time_s": _stats_s(t.plan_solve_time_s),
        "tick_work_s": _stats_s([w for w, st in zip(t.plan_work_s, t.plan_status) if st != "kept"]),
        "slack_plans": sum(1 for x in t.plan_slack if x > SLACK_IN_USE),
        "iterations_median": float(np.median(t.plan_iterations)) if t.plan_iterations else None,
        "min_distance_m": _finite(float(others.min()) if others.size else math.inf, notes, f"agent {i}: min distance: no other agent on the grid"),
        "final_consensus_error_m": float(np.linalg.norm(z[n] - z.mean(axis=0))),
        "driver_healthy": st.driver_healthy if st else None,
        "lag99_s": st.lag99_s if st else None, "age50_s": st.age50_s if st else None, "age99_s": st.age99_s if st else None,
        "drops": dict(st.drops) if st else None,
        "alive_events": [{"t_s": (ns - rec.first_log_ns) / 1e9, "alive": a} for ns, a in t.alive_events],
    }


def _truth_metrics(rec: Recording, notes: list[str]) -> dict[str, Any]:
    """Safety on the vehicles' true motion, from their truth streams in the recording (the
    same referee as `agentd launch`'s); nulls when the recording holds none."""
    from agentd.agent.referee import StreamReferee

    m = rec.mission
    ws = m.mpc.workspace
    # the flight: from the earliest start command to the last state of a mission agent in a flight mode
    start = start_command(rec)
    ref = StreamReferee(m.ids, m.mpc.avoidance.D, m.mpc.obstacles, ws if ws.bounded else None,
                        start_s=start["t_s"] if start else None)
    flying = [t for i in m.ids if i in rec.agents
              for t, mode in zip(rec.agents[i].state_stamps_s, rec.agents[i].modes) if mode in FLIGHT_MODES]
    if flying:
        ref.end_s = max(flying)
    for i in m.ids:
        t = rec.agents.get(i)
        for stamp, p in zip(t.truth_stamps_s, t.truth_positions_m) if t is not None else ():
            ref.add(i, stamp, p)
    ref.advance()
    snap = ref.snapshot()
    if not ref.started:
        notes.append("no truth stream of every vehicle in the recording (simulated vehicle processes publish one): "
                     "the *_continuous figures are null")
    keys = ("min_distance_continuous_m", "closest_pair_continuous", "min_obstacle_clearance_continuous_m",
            "workspace_excursion_continuous_m", "violation_s_continuous", "truth_judged_s")
    return {k: snap[k] for k in keys}


def _window_figures(result, grid: Grid, pair_m: np.ndarray) -> dict[str, Any]:
    """The tick figures over the ticks from ``grid.heard`` on (``pair_m``: (W, N, N))."""
    from sim.batch.result import pairwise_distances_3d

    w = grid.heard
    n = len(grid.ids)
    out: dict[str, Any] = {"min_distance_m": math.inf, "closest_pair": None}
    if n >= 2:
        iu = np.triu_indices(n, 1)
        d = pair_m[:, iu[0], iu[1]]  # (W, P): the first smallest, tick by tick, pair by pair
        k = int(np.argmin(d))
        out["min_distance_m"] = float(d.flat[k])
        p = k % d.shape[1]
        out["closest_pair"] = [grid.ids[iu[0][p]], grid.ids[iu[1][p]]]
    clear = result.obstacle_clearances_m()[w:]
    out["min_obstacle_clearance_m"] = float(clear.min()) if clear.size else math.inf
    out["steps_below_D"] = int(result.violation_mask()[w:].sum())
    if result.E_m is None:
        out["steps_above_E"] = None
    else:
        d3 = pairwise_distances_3d(result.positions_m[w:])
        bad = np.zeros(d3.shape[0], dtype=bool)
        for a, nbrs in enumerate(result.listens_to):
            for b in nbrs:
                bad |= d3[:, a, b] > result.E_m
        out["steps_above_E"] = int(bad.sum())
    out["min_formation_error_m"] = float(result.formation_error_m[w:].min())
    return out


def _fleet_metrics(rec: Recording, result, grid: Grid, pair_m: np.ndarray, notes: list[str]) -> dict[str, Any]:
    m = rec.mission
    T = result.T_s
    start, formation = grid.start, grid.formation
    steps = None if start is None or formation is None else formation - start
    partial = bool(grid.missing)
    if partial:
        notes.append(f"mission agents without any state message: {', '.join(grid.missing)}: the formation figures are null, "
                     "the distance figures cover the other agents only")
    elif start is None:
        notes.append(f"no state message of a mission agent in a flight mode ({', '.join(FLIGHT_MODES)}): the fleet never "
                     "flew, so ticks_to_formation and time_to_formation_s are null")
    elif formation is None:
        notes.append("the formation was not reached within the recording: ticks_to_formation and time_to_formation_s are null")
    if start_command(rec) is None:
        notes.append("no start command in the recording: the true motion is judged from the first instant every vehicle has a sample")
    if grid.heard:
        notes.append(f"the tick figures cover the ticks from grid.all_heard_tick on (every agent had published a state), "
                     f"not the first {grid.heard} of the grid")
    statuses = [rec.agents[i].last_status for i in grid.ids]
    misses = [s.deadline_misses for s in statuses if s is not None]
    no_status = [i for i, s in zip(grid.ids, statuses) if s is None]
    if no_status and misses:
        notes.append(f"deadline_misses sums the agents with a status only (none from {', '.join(no_status)})")
    E = result.E_m
    if E is None:
        notes.append("connectivity.mode is none: steps_above_E is null")
    win = _window_figures(result, grid, pair_m)
    return {
        "agents": list(grid.ids), "agents_missing": list(grid.missing),
        "formation_reached": None if partial or start is None else formation is not None,
        "ticks_to_formation": None if partial else steps,
        "time_to_formation_s": None if partial or steps is None else steps * T,
        "fault_end_s": grid.fault_end_ticks * T,
        "time_to_reform_s": None if partial or steps is None else (steps - grid.fault_end_ticks) * T,
        "formation_tolerance_m": m.sim.formation_tolerance_m,
        "final_formation_error_m": None if partial else float(result.formation_error_m[-1]),
        "min_formation_error_m": None if partial else win["min_formation_error_m"],
        "min_distance_m": _finite(win["min_distance_m"], notes, "min_distance_m: fewer than two agents on the grid"),
        "closest_pair": win["closest_pair"],
        "min_obstacle_clearance_m": _finite(win["min_obstacle_clearance_m"], notes, "min_obstacle_clearance_m: the mission has no obstacle"),
        "D_m": result.D_m, "steps_below_D": win["steps_below_D"],
        "E_m": E, "steps_above_E": win["steps_above_E"],
        **_truth_metrics(rec, notes),
        "fallbacks": sum(rec.agents[i].plan_status.count("fallback") for i in grid.ids),
        "plans": sum(len(rec.agents[i].plan_ticks) for i in grid.ids),
        "slack_plans": sum(sum(1 for x in rec.agents[i].plan_slack if x > SLACK_IN_USE) for i in grid.ids),
        "deadline_misses": sum(misses) if misses else None,
        "commands": len(rec.commands),
    }


def _recording_info(rec: Recording) -> dict[str, Any]:
    start = rec.first_log_ns or 0
    return {
        "file": rec.path, "mission": rec.mission.name, "fleet": rec.mission.fleet, "mission_source": rec.mission_source,
        "duration_s": rec.duration_s, "messages": rec.messages, "message_counts": rec.message_counts,
        "decode_failures_total": sum(sum(v.values()) for v in rec.decode_failures.values()),
        "decode_failures": rec.decode_failures,
        "commands": [{"t_s": (c["log_time_ns"] - start) / 1e9, "sender": c["sender"], "command": c["command"], "offsets": c["offsets"]}
                     for c in rec.commands],
        "warnings": list(rec.warnings),
    }


def metrics(rec: Recording, result, grid: Grid) -> dict[str, Any]:
    """The metrics document (JSON-able) of a recording on its grid."""
    notes: list[str] = []
    pair_m = result.pair_distances_m()[grid.heard:]
    if rec.decode_failures:
        notes.append("some messages failed validation and were left out (see recording.decode_failures)")
    notes.append("steps_below_D counts ticks with a pair (horizontal) or an agent and an obstacle's surface closer than D; "
                 "tick_work_s is each daemon's work on a tick up to publishing its plan (kept plans excluded)")
    out = {
        "recording": _recording_info(rec),
        "grid": {"T_s": result.T_s, "first_tick": grid.first_tick, "last_tick": grid.first_tick + grid.ticks - 1,
                 "ticks": grid.ticks, "duration_s": (grid.ticks - 1) * result.T_s,
                 "all_heard_tick": grid.tick(grid.heard), "start_tick": grid.tick(grid.start),
                 "start_command_tick": grid.start_command_tick, "formation_tick": grid.tick(grid.formation)},
        "fleet": _fleet_metrics(rec, result, grid, pair_m, notes),
        "agents": {i: _agent_metrics(rec, result, grid, n, pair_m, notes) for n, i in enumerate(grid.ids)},
        "links": {},
        "notes": notes,
    }
    for i in grid.ids:
        if rec.agents[i].last_status is not None:
            out["links"].update(_links(i, rec.agents[i].last_status))
    return out


def strict_json(o: Any) -> Any:
    """numpy scalars to Python, non-finite floats to None: strict JSON."""
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, Mapping):
        return {str(k): strict_json(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [strict_json(v) for v in o]
    return o


def report(rec: Recording, out_dir: str | Path) -> dict:
    """Write ``metrics.json`` and the four PNG plots of :func:`sim.batch.plots.write_trial_plots`
    into ``out_dir`` (created); returns the metrics."""
    from sim.batch.plots import write_trial_plots

    result, grid = build_trial(rec)
    doc = strict_json(metrics(rec, result, grid))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    c = rec.mission.mpc.controller
    files = write_trial_plots(result, out, u_min=c.u_min, u_max=c.u_max)
    doc["files"] = ["metrics.json"] + [p.name for p in files]
    (out / "metrics.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    return doc


# --------------------------------------------------------------------------- republish


def _fleet_prefixes(topics: list[str]) -> list[str]:
    return sorted({f"dmpc/{t.split('/')[1]}/**" for t in topics if t.startswith("dmpc/") and t.count("/") >= 2 and t.split("/")[1]})


def _wait_matching(session, prefixes: list[str], timeout_s: float, stop: threading.Event | None) -> bool:
    """Wait (at most timeout_s) until some subscriber matches every fleet prefix."""
    pubs = []
    try:
        pubs = [session.declare_publisher(p) for p in prefixes]
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not (stop is not None and stop.is_set()):
            if all(p.matching_status.matching for p in pubs):
                return True
            time.sleep(0.01)
        return False
    except Exception:  # an odd topic: do not wait on it
        return False
    finally:
        for p in pubs:
            p.undeclare()


def _sleep_until(deadline_s: float, stop: threading.Event | None) -> bool:
    """Sleep to an absolute perf_counter deadline in bounded steps; False when stopped."""
    while True:
        if stop is not None and stop.is_set():
            return False
        left_s = deadline_s - time.perf_counter()
        if left_s <= 0:
            return True
        time.sleep(min(left_s, 0.1))


class _Putter:
    """One publisher per key (congestion control BLOCK: nothing dropped locally)."""

    def __init__(self, session):
        import zenoh

        self._session = session
        self._block = zenoh.CongestionControl.BLOCK
        self._pubs: dict[str, Any] = {}
        self.failed: dict[str, int] = {}

    def put(self, key: str, data: bytes) -> bool:
        try:
            pub = self._pubs.get(key)
            if pub is None:
                pub = self._pubs[key] = self._session.declare_publisher(key, congestion_control=self._block)
            pub.put(data)
            return True
        except Exception:  # an invalid key expression in the file
            self.failed[key] = self.failed.get(key, 0) + 1
            return False

    def close(self) -> None:
        for p in self._pubs.values():
            p.undeclare()


def republish(path: str, zenoh: ZenohSettings, *, speed: float = 1.0, stop: threading.Event | None = None,
              progress: bool = True, wait_subscribers_s: float = 2.0) -> dict:
    """Put every recorded message back on its key, in log-time order, spaced as recorded
    divided by ``speed`` (each put sleeps to its absolute deadline: no drift accumulates).

    Liveliness is not replayed: the synthetic alive topic is skipped. Before the first put
    it waits up to ``wait_subscribers_s`` for a subscriber of each fleet's keys. Returns
    ``{"messages", "per_key", "skipped_alive", "failed", "speed", "duration_s",
    "timing_error_p99_s", "timing_error_max_s", "stopped", "liveliness"}``; the timing
    error is each put's lateness against its deadline."""
    from mcap.reader import make_reader

    from agentd.bus.transport import open_session

    if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be a finite number > 0, not {speed!r}")
    counts: dict[str, int] = {}
    late = array.array("d")
    skipped, skipped_derived, stopped = 0, 0, False
    with open_finished(str(path)) as f:
        reader = make_reader(f)
        try:
            summary = reader.get_summary()
        except Exception as e:
            raise RecordingError(f"{path}: the recording is damaged ({type(e).__name__}): {_recover_hint(str(path))}") from None
        topics = [c.topic for c in summary.channels.values()] if summary else []
        session = open_session(zenoh, what="agentd replay")
        putter = _Putter(session)
        t_start = time.perf_counter()
        try:
            _wait_matching(session, _fleet_prefixes(topics), wait_subscribers_s, stop)
            t0_wall, t0_log, last_print = None, 0, time.monotonic()
            for _schema, channel, msg in reader.iter_messages(log_time_order=True):
                if message_kind(channel.topic) == "alive":
                    skipped += 1
                    continue
                if is_derived_topic(channel.topic):  # Foxglove's channels were never on the bus
                    skipped_derived += 1
                    continue
                if t0_wall is None:
                    t0_wall, t0_log = time.perf_counter(), msg.log_time
                deadline = t0_wall + (msg.log_time - t0_log) / 1e9 / speed
                if not _sleep_until(deadline, stop):
                    stopped = True
                    break
                if putter.put(channel.topic, msg.data):
                    late.append(time.perf_counter() - deadline)
                    counts[channel.topic] = counts.get(channel.topic, 0) + 1
                if progress and time.monotonic() - last_print >= 5.0:
                    last_print = time.monotonic()
                    print(f"agentd replay: {sum(counts.values())} messages put", file=sys.stderr, flush=True)
        finally:
            putter.close()
            session.close()
    lateness = np.frombuffer(late, dtype=float) if len(late) else np.zeros(0)
    return {
        "file": str(path), "messages": sum(counts.values()), "per_key": dict(sorted(counts.items())),
        "skipped_alive": skipped, "skipped_foxglove": skipped_derived, "failed": putter.failed, "speed": float(speed),
        "duration_s": round(time.perf_counter() - t_start, 3),
        "timing_error_p99_s": float(np.percentile(lateness, 99)) if lateness.size else None,
        "timing_error_max_s": float(lateness.max()) if lateness.size else None,
        "stopped": stopped, "liveliness": LIVELINESS_NOTE,
    }
