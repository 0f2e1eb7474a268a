"""Mission files: one TOML file describes a whole fleet experiment.

A mission names the fleet (``[mission]``), the MPC settings every agent shares
(``[controller]``, ``[avoidance]``, ``[connectivity]``, ``[workspace]``, ``[[obstacles]]``,
declared in :mod:`agentd.control.settings`), the batch simulator's settings (``[sim]``),
fault injection (``[faults]``) and the agents (``[[agents]]``). :class:`MissionFile`
declares the file; :mod:`agentd.config.schema` loads it strictly: every problem is a
:class:`MissionError` naming the file, the dotted key (``controller.Hu``,
``agents[2].listens_to``) and what was expected; bad input never raises anything else.
:func:`load_mission` also refuses a formation that cannot be flown safely (offsets closer
than avoidance.D, a slot at a post or outside the workspace, a required edge longer than
connectivity.E, starts in violation): see :func:`_check_formation`.

Public API: :class:`AgentSpec`, :class:`SimSettings`, :class:`Mission`, :class:`MissionError`,
:func:`load_mission`, :func:`parse_mission`, :func:`apply_overrides`, :func:`mission_to_dict`,
:func:`known_keys`, :func:`retime_overrides`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Annotated, Any

import numpy as np

from agentd.config import schema
from agentd.config.faults import FaultSettings
from agentd.config.schema import NAME_RULE, Name, is_valid_name
from agentd.control.errors import InvalidSettings
from agentd.control.keys import Bool, Float, Int, Kind, Str, Vec3, key, settings, suggest
from agentd.control.path import FormationPath, PathSettings, offsets_at, path_problem
from agentd.control.settings import (HORIZONS_IN_SECONDS, AvoidanceSettings, ConnectivitySettings, ControllerSettings, MpcSettings, Obstacle,
                                     Workspace)

__all__ = ["AgentSpec", "FaultSettings", "Mission", "MissionError", "SimSettings", "apply_overrides", "is_valid_name",
           "known_keys", "load_mission", "mission_to_dict", "parse_mission", "retime_overrides"]

Vec3T = tuple[float, float, float]
Ids = Annotated[tuple[Str, ...], Kind("array of agent ids", "an array of agent ids (strings)")]


class MissionError(schema.ConfigError):
    """A mission file (or an override) is wrong: ``"<file>: <key>: <what was expected, what
    was found>"``; ``key`` is ``""`` for the file as a whole (missing file, TOML syntax)."""

    EXAMPLE = "controller.Hp=20"


@settings("agents")
class AgentSpec:
    """One agent of the fleet."""

    id: Name = key(doc="unique name, also its Zenoh key chunk")
    start_m: Vec3 = key(alias="start", unit="m", doc="world ENU start position")
    offset_m: Vec3 = key(alias="offset", unit="m", doc="formation offset d_i")
    listens_to: Ids | None = key(None, doc="ids whose messages enter its consensus; default: every other agent")
    controlled: Bool = key(True, doc="false = anchor: publishes its state, never moves")
    shares_plan: Bool = key(True, doc="false: its neighbours are told a constant-velocity prediction from its recent "
                                      "states instead of its plan, as for a vehicle flown by someone else")

    def __post_init__(self) -> None:
        for i, j in enumerate(self.listens_to or ()):
            if j == self.id:
                raise InvalidSettings("listens_to", f"agent {self.id!r} cannot listen to itself")
            if j in self.listens_to[:i]:
                raise InvalidSettings("listens_to", f"lists {j!r} twice")


@settings("sim")
class SimSettings:
    """Table ``[sim]``: used by the batch simulator only."""

    max_steps: Int = key(400, ge=1, unit="steps", doc="steps per trial before it counts as failed")
    neighbor_noise_std_m: Float = key(0.0, ge=0, unit="m", doc="std of Gaussian noise on perceived neighbour positions, per axis")
    formation_tolerance_m: Float = key(0.05, gt=0, unit="m", doc="reached when max pairwise ||z_i - z_j|| <= this")
    seed: Int = key(0, ge=0, doc="base seed of trial 0; trial t uses seed + t")
    settle_s: Float = key(2.0, ge=0, le=3600, unit="s", doc="after first reaching the formation a trial flies on this long; "
                                                            "a violation then counts too")


@settings("mission")
class MissionTable:
    """Table ``[mission]``: what the experiment is called."""

    name: Str = key(min_length=1, doc="the mission's name")
    fleet: Name | None = key(None, doc="fleet name (Zenoh key prefix); default: name")
    description: Str = key("", doc="free text")


@settings()
class MissionFile:
    """The tables of a mission file."""

    mission: MissionTable
    controller: ControllerSettings
    avoidance: AvoidanceSettings = key(factory=AvoidanceSettings)
    connectivity: ConnectivitySettings = key(factory=ConnectivitySettings)
    workspace: Workspace = key(factory=Workspace)
    obstacles: tuple[Obstacle, ...] = ()
    path: PathSettings = key(factory=PathSettings)
    sim: SimSettings = key(factory=SimSettings)
    faults: FaultSettings = key(factory=FaultSettings)
    agents: tuple[AgentSpec, ...] = key(min_length=1)


@dataclass(frozen=True)
class Mission:
    """A resolved, validated mission."""

    name: str
    fleet: str  #: fleet name (Zenoh key prefix); defaults to name
    description: str
    mpc: MpcSettings  #: shared by every agent
    agents: tuple[AgentSpec, ...]
    sim: SimSettings = field(default_factory=SimSettings)
    source: str = "<memory>"  #: the file path as given
    faults: FaultSettings = field(default_factory=FaultSettings)  #: fault injection (all off by default)
    path: PathSettings = field(default_factory=PathSettings)  #: the formation's moving reference (none by default)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise InvalidSettings("mission.name", f"must be a non-empty string; got {self.name!r}")
        if not is_valid_name(self.fleet):
            raise InvalidSettings("mission.fleet", f"must be {NAME_RULE} (it is a Zenoh key chunk); got {self.fleet!r}")
        if not self.agents:
            raise InvalidSettings("agents", "at least one agent is required")
        first: dict[str, int] = {}
        for i, a in enumerate(self.agents):
            if a.id in first:
                raise InvalidSettings(f"agents[{i}].id", f"duplicate id {a.id!r} (already agents[{first[a.id]}].id)")
            first[a.id] = i
        ids = ", ".join(first)
        if any(a.listens_to is None for a in self.agents):  # default: every other agent, in file order
            object.__setattr__(self, "agents", tuple(a if a.listens_to is not None else replace(
                a, listens_to=tuple(j for j in first if j != a.id)) for a in self.agents))
        named = [(f"agents[{i}].listens_to", j) for i, a in enumerate(self.agents) for j in a.listens_to]
        for where, j in named + self.faults.agents_named():
            if j not in first:
                raise InvalidSettings(where, f"{j!r} is not an agent id of this mission (ids: {ids}){suggest(j, first)}")
        for j in self.path.agents or ():
            if j not in first:
                raise InvalidSettings("path.agents", f"{j!r} is not an agent id of this mission (ids: {ids}){suggest(j, first)}")
        D = self.mpc.avoidance.D
        for f_i, f in enumerate(self.path.formations):
            where = f"path.formations[{f_i}].offsets"
            if len(f.offsets_m) != len(self.agents):
                raise InvalidSettings(where, f"needs one offset per agent ({len(self.agents)}, in the order of [[agents]]); "
                                             f"found {len(f.offsets_m)}")
            for a in range(len(f.offsets_m)):
                for b in range(a):
                    gap = math.dist(f.offsets_m[a][:2], f.offsets_m[b][:2])
                    if gap < D - 1e-9:
                        raise InvalidSettings(where, f"the offsets of {self.agents[a].id} and {self.agents[b].id} are "
                                                     f"{gap:.3f} m apart (horizontally), closer than avoidance.D = {D:g} m")
        if self.path.formations and not self.path.moves:
            raise InvalidSettings("path.formations", "formation changes along a path need the path's waypoints")
        if self.path.agents and not self.path.moves:
            raise InvalidSettings("path.agents", "names the path's leaders, but the path has no waypoints")
        for i, a in enumerate(self.agents):
            if a.controlled and not a.listens_to and len(self.agents) > 1 and a.id not in self.path_trackers:
                raise InvalidSettings(f"agents[{i}].listens_to", f"controlled agent {a.id!r} listens to nobody, so it can never "
                                      "reach the formation; list at least one id, or set controlled = false to make it an anchor")

    @property
    def path_trackers(self) -> frozenset[str]:
        """The agents whose consensus tracks the moving reference (path.agents, default every controlled agent)."""
        if not self.path.moves:
            return frozenset()
        if self.path.agents is not None:
            return frozenset(self.path.agents)
        return frozenset(a.id for a in self.agents if a.controlled)

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(a.id for a in self.agents)

    def index(self, agent_id: str) -> int:
        """Position of an agent in the mission's order (KeyError if unknown)."""
        for i, a in enumerate(self.agents):
            if a.id == agent_id:
                return i
        raise KeyError(agent_id)

    @property
    def listens_to_indices(self) -> tuple[tuple[int, ...], ...]:
        """For each agent (mission order), the indices of the agents it listens to."""
        pos = {a.id: i for i, a in enumerate(self.agents)}
        return tuple(tuple(pos[j] for j in a.listens_to) for a in self.agents)


def known_keys() -> list[str]:
    """Every key a mission file may hold, dotted (``controller.solver.max_iter``, ``agents[].start``), in file order."""
    return schema.known_keys(MissionFile)


def apply_overrides(data: Mapping[str, Any], overrides: Sequence[str] | str, source: str) -> dict:
    """``dotted.key=value`` overrides applied to a copy of a raw mission dict (see :func:`agentd.config.schema.apply_overrides`)."""
    return schema.apply_overrides(data, overrides, str(source), MissionFile, MissionError)


def parse_mission(data: Mapping[str, Any], source: str = "<memory>", overrides: Sequence[str] = ()) -> Mission:
    """Validate a raw mission dict (as ``tomllib`` returns it) and build the :class:`Mission`.

    ``overrides`` are applied first (see :func:`apply_overrides`); ``data`` is not modified.
    """
    src = str(source)
    try:
        f = schema.validate(MissionFile, apply_overrides(data, overrides, src), src, MissionError)
        if f.mission.fleet is None and not is_valid_name(f.mission.name):
            raise MissionError(src, "mission.fleet", f"defaults to mission.name {f.mission.name!r}, which is not a valid fleet name "
                                                     f"({NAME_RULE}); set fleet")
        try:
            mpc = MpcSettings(f.controller, f.avoidance, f.connectivity, f.workspace, f.obstacles)
            return Mission(f.mission.name, f.mission.fleet or f.mission.name, f.mission.description, mpc, f.agents, f.sim, src,
                           f.faults, f.path)
        except InvalidSettings as e:
            raise MissionError(src, e.field, e.message) from None
    except MissionError as e:
        raise schema.annotate(e, overrides) from None
    except RecursionError:  # absurdly deep in-memory data
        raise MissionError(src, "", "data nested too deeply") from None


def load_mission(path: str | os.PathLike[str], overrides: Sequence[str] = ()) -> Mission:
    """Read, override and validate a mission file. Raises only :class:`MissionError`."""
    src = os.fspath(path) if isinstance(path, os.PathLike) else str(path)
    mission = parse_mission(schema.read_toml(src, MissionError, "mission file"), src, overrides)
    _check_formation(mission, overrides)  # a formation that cannot be flown safely fails here, before anything runs
    _check_path(mission)
    return mission


def _check_path(m: Mission) -> None:
    """Refuse a path the formation cannot fly (agentd.control.path.path_problem), naming the waypoint."""
    ps = m.path
    if not ps.moves:
        return
    if m.mpc.controller.reference == "predefined_path":
        raise MissionError(m.source, "path", "a moving formation reference needs controller.reference = 'local_consensus' "
                                             "(the predefined path is the thesis's static one)")
    one = FormationPath.from_settings(replace(ps, hold_s=0.0, laps=1), m.mpc.controller.T)
    names = [f"path.waypoints[{i}]" for i in range(len(ps.waypoints_m))]
    controlled = [i for i, a in enumerate(m.agents) if a.controlled]
    first = np.array([a.offset_m for a in m.agents], float)
    found = path_problem(one, lambda t: offsets_at(ps, first, t + ps.hold_s)[controlled], m.mpc, names)
    if found is not None:
        raise MissionError(m.source, *found)


def mission_to_dict(m: Mission) -> dict[str, Any]:
    """The resolved mission as plain JSON-able data, in the file's layout.

    Every key is present with its resolved value (defaults filled in, listens_to
    resolved); tuples become lists; the infinite workspace bounds become the strings
    ``"inf"`` / ``"-inf"`` (the only non-finite values a mission holds). ``source`` is
    not included. ``parse_mission(mission_to_dict(m), m.source) == m``. Weights that come
    from ``convergence_time_s`` are written as the file gives them (beta = gamma = 0): the
    controller solves them again for each agent's share of the consensus reference.
    """
    c = m.mpc.controller
    if c.weights_tau_s > 0:  # weights from convergence_time_s: solved per tick, so written as asked
        c = replace(c, beta=0.0, gamma=0.0)
    p = m.mpc
    out = schema.to_dict(MissionFile(MissionTable(m.name, m.fleet, m.description), c, p.avoidance, p.connectivity, p.workspace,
                                     p.obstacles, m.path, m.sim, m.faults, m.agents))
    for steps, secs in HORIZONS_IN_SECONDS:
        out["controller"].pop(steps if getattr(c, secs) > 0 else secs, None)  # one of the two, as a file gives it
    return out


def retime_overrides(m: Mission, period_s: float) -> list[str]:
    """The ``--set`` overrides that put mission ``m`` on a clock of ``period_s`` while
    keeping every tick's problem: with V = T U the displacement per tick, the input
    penalty gamma ||U||^2 is (gamma / T^2) ||V||^2, so gamma scales by (T' / T)^2 and the
    input bounds by T / T'; the tracking and safety terms are in positions and do not
    change. The flight then takes the same ticks, T' / T times longer in real time.
    (Only ``controller.T`` changed instead makes a different problem; at T = 0.05 with
    the T = 0.01 weights the formation-4-post fleet drifts off after forming.) A mission
    whose weights come from ``convergence_time_s`` (no beta, no gamma) needs only the new
    ``controller.T``: its weights are solved for the same behaviour in seconds at any T."""
    if not (isinstance(period_s, (int, float)) and math.isfinite(period_s) and period_s > 0):
        raise ValueError(f"period must be a finite number > 0 s, not {period_s!r}")
    c = m.mpc.controller
    r = period_s / c.T

    def num(x: float) -> str:
        return repr(round(float(x), 12))

    def vec(v) -> str:
        return "[" + ",".join(num(x / r) for x in v) + "]"  # no spaces: one shell word

    if c.weights_tau_s > 0:
        # weights from convergence_time_s are solved at every T for the same behaviour in
        # seconds: the new clock is all there is to change (writing the solved beta and a
        # scaled gamma would turn that off)
        return [f"controller.T={num(period_s)}"]
    out = [f"controller.T={num(period_s)}", f"controller.gamma={num(c.gamma * r * r)}",
           f"controller.u_min={vec(c.u_min)}", f"controller.u_max={vec(c.u_max)}"]
    for _steps, secs in HORIZONS_IN_SECONDS:  # horizons in seconds: keep their steps
        if getattr(c, secs) > 0:
            out.append(f"controller.{secs}={num(getattr(c, secs) * r)}")
    if c.solver.time_limit_s > 0:
        out.append(f"controller.solver.time_limit_s={num(c.solver.time_limit_s * r)}")
    return out


# --------------------------------------------------------------------------- formation check


#: A distance within this of its limit counts as at the limit: offsets exactly D apart
#: (written in decimal, so a rounding error away) are allowed.
_LIMIT_TOL_M = 1e-9
#: Problems of one kind named in full in the error; the rest are counted.
_NAMED = 3


def _num(x: float) -> str:
    """A length for an error text: millimetres, trailing zeros dropped."""
    s = f"{x:.3f}".rstrip("0").rstrip(".")
    return "0" if s in ("", "-0") else s


def _dist(x: float, limit: float) -> str:
    """``x`` for a text that compares it with ``limit``: never rounded onto the limit."""
    s = _num(x)
    return f"{x:.9g}" if s == _num(limit) else s


def _point(v: Sequence[float]) -> str:
    return "(" + ", ".join(_num(c) for c in v) + ")"


def _listing(first: str, rest: list[str], noun: str) -> str:
    """``first; also r1, r2 and K more <noun>`` with at most :data:`_NAMED` named."""
    shown, more = rest[: _NAMED - 1], len(rest) - (_NAMED - 1)
    if not shown:
        return first
    tail = ", ".join(shown)
    if more > 0:
        tail += f" and {more} more {noun}"
    return f"{first}; also {tail}"


def _formation_centres(m: Mission) -> tuple[list[Vec3T | None], str]:
    """Where each agent's formation slot is centred, and how to say it.

    Predefined path: each agent's reference at the path's last step. Local consensus
    with anchors: the anchors' z = start - offset (their mean, said to be expected, if
    they disagree). Local consensus without: the mean of every z_i, an expectation (the
    agents agree on some centre, not necessarily that one), and the text says so. ``None``
    for an agent whose path diverges (the controllers refuse that mission when built)."""
    z = [tuple(s - d for s, d in zip(a.start_m, a.offset_m)) for a in m.agents]
    n = len(m.agents)
    if m.mpc.controller.reference == "predefined_path":
        import inspect

        import numpy as np

        from agentd.control.consensus import ConsensusPath, euler_consensus_stable, laplacian

        graph = m.listens_to_indices
        if not euler_consensus_stable(m.mpc.controller.T, graph)[0]:
            return [None] * n, ""
        steps = inspect.signature(ConsensusPath).parameters["max_steps"].default  # the path holds its value there
        step = np.eye(n) - m.mpc.controller.T * laplacian(graph)
        with np.errstate(all="ignore"):  # huge starts overflow: then no slot is checked (inf/nan compare false)
            final = np.linalg.matrix_power(step, steps) @ np.asarray(z, float)
        return [tuple(float(c) for c in row) for row in final], \
            "the final point of its predefined path (controller.reference = 'predefined_path')"
    anchors = [i for i, a in enumerate(m.agents) if not a.controlled]
    if anchors:
        c = tuple(sum(z[i][k] for i in anchors) / len(anchors) for k in range(3))
        names = ", ".join(m.agents[i].id for i in anchors)
        agree = all(math.dist(z[i], c) <= _LIMIT_TOL_M for i in anchors)
        if agree:
            what = f"the formation centre fixed by anchor{'s' if len(anchors) > 1 else ''} {names} (start - offset)"
        else:
            what = f"the expected formation centre (mean of start - offset of anchors {names})"
        return [c] * n, what
    c = tuple(sum(zi[k] for zi in z) / n for k in range(3))
    return [c] * n, "the expected formation centre (mean of start - offset)"


def _post_clearance(xy: Sequence[float], m: Mission) -> list[tuple[int, float, float]]:
    """The posts whose surface ``xy`` is closer to than avoidance.D: (index, distance to the axis, radius + D)."""
    D = m.mpc.avoidance.D
    out = []
    for k, ob in enumerate(m.mpc.obstacles):
        d = math.hypot(xy[0] - ob.center_xy_m[0], xy[1] - ob.center_xy_m[1])
        if d < ob.radius_m + D - _LIMIT_TOL_M:
            out.append((k, d, ob.radius_m + D))
    return out


def _post_text(m: Mission, k: int, d: float, limit: float) -> str:
    ob = m.mpc.obstacles[k]
    return (f"{_dist(d, limit)} m (x-y) from the axis of post obstacles[{k}] at (obstacles[{k}].center[0], obstacles[{k}].center[1]) "
            f"= {_point(ob.center_xy_m)}, closer than obstacles[{k}].radius + avoidance.D = {_num(ob.radius_m)} + {_num(m.mpc.avoidance.D)} m")


def _pairs_closer_than(points_m, D: float) -> list[tuple[int, int, float]]:
    """Index pairs (i < j) of world-ENU points (m) whose x-y distance is below ``D``, with it."""
    out = []
    for i in range(len(points_m)):
        for j in range(i + 1, len(points_m)):
            d = math.hypot(points_m[i][0] - points_m[j][0], points_m[i][1] - points_m[j][1])
            if d < D - _LIMIT_TOL_M:
                out.append((i, j, d))
    return out


def _formation_problems(m: Mission) -> tuple[str, str] | None:
    """The first kind of problem that makes the formation unsafe to fly: (key, message)."""
    ag, D = m.agents, m.mpc.avoidance.D

    # 0. too few neighbour slots for the safety argument (docs/safety.md, "Neighbour slots")
    from agentd.control.mpc import slot_plan

    try:
        slot_plan(m.mpc, len(ag) - 1)
    except InvalidSettings as e:
        return e.field, f"{e.message} (the fleet has {len(ag)} agents)"

    # 1. offsets closer than D (x-y): the formation itself is a collision
    close = _pairs_closer_than([a.offset_m for a in ag], D)
    if close:
        i, j, d = close[0]
        first = f"agents {ag[i].id} and {ag[j].id}: formation offsets {_dist(d, D)} m apart (x-y), closer than avoidance.D = {_num(D)} m"
        rest = [f"{ag[a].id} and {ag[b].id} ({_dist(e, D)} m)" for a, b, e in close[1:]]
        return f"agents[{j}].offset", _listing(first, rest, "pairs")

    # 2. a required edge longer than connectivity.E (3-D): an agent keeps E from those it listens to
    cn = m.mpc.connectivity
    if cn.mode != "none":
        pos = {a.id: i for i, a in enumerate(ag)}
        far, seen = [], set()
        for i, a in enumerate(ag):
            if not a.controlled:  # an anchor runs no controller: it keeps nobody
                continue
            for jid in a.listens_to:
                j = pos[jid]
                pair = (min(i, j), max(i, j))
                d = math.dist(a.offset_m, ag[j].offset_m)
                if pair not in seen and d > cn.E + _LIMIT_TOL_M:
                    seen.add(pair)
                    far.append((i, j, d))
        if far:
            i, j, d = far[0]
            first = (f"agents {ag[i].id} and {ag[j].id}: formation offsets {_dist(d, cn.E)} m apart, farther than connectivity.E = "
                     f"{_num(cn.E)} m, but {ag[i].id} listens to {ag[j].id} and connectivity (connectivity.mode = {cn.mode!r}) "
                     "keeps them within E")
            rest = [f"{ag[a].id} and {ag[b].id} ({_dist(e, cn.E)} m)" for a, b, e in far[1:]]
            return f"agents[{i}].listens_to", _listing(first, rest, "edges")

    # 3. where the formation will be: every controlled agent's slot clear of the posts and inside the workspace
    centres, what = _formation_centres(m)
    slots = [(i, tuple(c + d for c, d in zip(centres[i], a.offset_m)))
             for i, a in enumerate(ag) if a.controlled and centres[i] is not None]
    hits = [(i, s, k, d, lim) for i, s in slots for k, d, lim in _post_clearance(s, m)]
    if hits:
        i, s, k, d, lim = hits[0]
        first = (f"agent {ag[i].id}: its formation slot {_point(s)} (= {what} {_point(centres[i])} + offset) is "
                 + _post_text(m, k, d, lim))
        rest = [f"{ag[a].id} (obstacles[{b}], {_dist(e, l)} m)" for a, _, b, e, l in hits[1:]]
        return f"agents[{i}].offset", _listing(first, rest, "slots")
    ws = m.mpc.workspace
    out = []
    for i, s in slots:
        sides = []  # (where, how far)
        for k, axis in enumerate("xyz"):
            at = f"{axis} = {_num(s[k])} m"
            if s[k] < ws.min_m[k] - _LIMIT_TOL_M:
                sides.append((at, f"{_dist(ws.min_m[k] - s[k], 0)} m below workspace.min[{k}] = {_num(ws.min_m[k])} m"))
            elif s[k] > ws.max_m[k] + _LIMIT_TOL_M:
                sides.append((at, f"{_dist(s[k] - ws.max_m[k], 0)} m beyond workspace.max[{k}] = {_num(ws.max_m[k])} m"))
        if sides:
            out.append((i, s, sides))
    if out:
        i, s, sides = out[0]
        first = (f"agent {ag[i].id}: its formation slot {_point(s)} (= {what} {_point(centres[i])} + offset) is outside the "
                 f"workspace: {', '.join(f'{at} is {far}' for at, far in sides)}")
        rest = [f"{ag[a].id} ({', '.join(at for at, _ in b)})" for a, _, b in out[1:]]
        return f"agents[{i}].offset", _listing(first, rest, "slots")

    # 4. the starts: the mission would begin in violation
    close = _pairs_closer_than([a.start_m for a in ag], D)
    if close:
        i, j, d = close[0]
        first = (f"agents {ag[i].id} and {ag[j].id}: starts {_dist(d, D)} m apart (x-y), closer than avoidance.D = {_num(D)} m, "
                 "so the mission would start in violation")
        rest = [f"{ag[a].id} and {ag[b].id} ({_dist(e, D)} m)" for a, b, e in close[1:]]
        return f"agents[{j}].start", _listing(first, rest, "pairs")
    hits = [(i, k, d, lim) for i, a in enumerate(ag) for k, d, lim in _post_clearance(a.start_m, m)]
    if hits:
        i, k, d, lim = hits[0]
        first = f"agent {ag[i].id}: its start {_point(ag[i].start_m)} is {_post_text(m, k, d, lim)}, so the mission would start in violation"
        rest = [f"{ag[a].id} (obstacles[{b}], {_dist(e, l)} m)" for a, b, e, l in hits[1:]]
        return f"agents[{i}].start", _listing(first, rest, "starts")
    return None


def _check_formation(m: Mission, overrides: Sequence[str] | str = ()) -> None:
    """Refuse a mission whose formation cannot be flown safely, before anything runs.

    Distances to other agents and to posts are horizontal (x-y), like the avoidance;
    connectivity is 3-D. In this order, the first kind found is a :class:`MissionError`
    naming the agents and the distance (up to three of that kind, then a count):

    1. two formation offsets closer than ``avoidance.D``;
    2. (connectivity on) an agent listens to one whose offset is farther than ``connectivity.E``;
    3. a controlled agent's slot (formation centre + offset) within ``avoidance.D`` of a
       post's surface, or outside the workspace. The centre is the predefined path's
       final point, the anchors' start - offset, or, for local consensus without anchors,
       the mean of start - offset: an expectation, and the text says so;
    4. two starts closer than ``avoidance.D``, or a start within it of a post's surface.

    Limits are inclusive: offsets exactly D apart are allowed.
    """
    found = _formation_problems(m)
    if found is None:
        return
    key, message = found
    for k, ov in schema.override_keys(overrides):
        if key == k or key.startswith(k + ".") or k in message:
            message += f" (set by override {ov!r})"
            break
    raise MissionError(m.source, key, message)


