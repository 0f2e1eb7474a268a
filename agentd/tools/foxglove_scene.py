"""The fleet as Foxglove sees it: a 3D scene, poses, plottable series and log lines,
derived from the bus messages (``agentd export --foxglove``, ``agentd record
--foxglove``, ``agentd view``).

Our bus speaks msgpack, which Foxglove lists but cannot decode. :class:`FleetScene` takes
the decoded messages of one fleet in arrival order and turns each control tick into
messages Foxglove decodes with nothing to configure:

=====================  ===============================  ===================================
topic                  schema (encoding)                what
=====================  ===============================  ===================================
``/scene``             foxglove.SceneUpdate (protobuf)  per agent: a cylinder of diameter
                                                        D around it (coloured by mode), its
                                                        id, its planned path, its formation
                                                        slot, its velocity command as an
                                                        arrow; the connectivity edges
``/scene/static``      foxglove.SceneUpdate (protobuf)  the posts, the workspace box and the
                                                        mission's path, again every second
                                                        (so a seek finds them)
``/tf``                foxglove.FrameTransforms         ``world`` -> ``<agent id>``
``/poses``             foxglove.PosesInFrame            every agent's pose, in mission order
``/fleet/metrics``     agentd.FleetMetrics (json)       formation error, closest pair,
                                                        clearance to the posts, agents flying
``/agent/<id>/metrics`` agentd.AgentMetrics (json)      mode, plan status, solve time,
                                                        iterations, tick work, slack, speed, command, own
                                                        formation error, nearest neighbour
``/log``               foxglove.Log (protobuf)          mode changes, plan fallbacks and
                                                        kept plans, lost neighbours, fleet
                                                        commands, the mission's faults at
                                                        their flight times
=====================  ===============================  ===================================

A mission with a ``[path]`` (a moving formation, docs/controller/moving.md) adds, on
``/scene``, the moving reference point with its heading and its trail as flown (entity
``reference``), and draws each slot on it, p + R(theta) d_i; the reference is the one the
agents publish in their state when they do, else the mission's path from the start command.

One tick is one frame. A frame is emitted when the first state of a later tick arrives
(or at :meth:`FleetScene.flush`), with every agent's latest state and plan at that
time; its log time is the latest log time of the tick's states. Distances follow the
replay report: pairs and posts horizontal (x-y, the avoidance's metric), the formation
error the largest 3-D distance between the agents' formation points x_i - d_i.

World frame ENU, metres, as everywhere in agentd. Nothing here does I/O: the caller feeds messages and writes what comes out
(:mod:`agentd.tools.export` to MCAP, :mod:`agentd.tools.view` to a live WebSocket server).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agentd.agent.build import formation_path
from agentd.config.mission import Mission
from agentd.bus.wire import CmdMsg, PlanMsg, StateMsg
from agentd.control.path import rotate_offsets

__all__ = ["AGENT_METRICS_SCHEMA", "FLEET_METRICS_SCHEMA", "Derived", "FleetScene", "Topic", "agent_metrics_topic"]

MODE_CODES = {"idle": 0, "flying": 1, "hold": 2, "land": 3, "fallback": 4}  #: plottable mode
STATUS_CODES = {"solved": 0, "solved_inaccurate": 1, "kept": 2, "fallback": 3, "uncontrolled": 4}
_MODE_RGBA = {
    "idle": (0.6, 0.6, 0.6, 0.5),
    "flying": (0.1, 0.7, 0.3, 0.5),
    "hold": (0.95, 0.75, 0.1, 0.6),
    "land": (0.2, 0.45, 0.95, 0.5),
    "fallback": (0.9, 0.1, 0.1, 0.7),
}
EDGE_WARN = 0.85  #: an edge longer than this fraction of E is drawn amber
EDGE_ALERT = 0.95  #: and longer than this fraction, red
STATIC_PERIOD_S = 1.0  #: the posts and the workspace are sent again this often
BODY_HEIGHT_M = 0.15  #: height of the D-cylinder drawn around each agent
POST_HEIGHT_M = 2.5  #: height the posts are drawn (they are infinite for the controller)
TRAIL_POINTS = 3000  #: the moving reference's trail keeps this many frames


def _num(desc: str) -> dict:
    return {"type": "number", "description": desc}


def _num_or_null(desc: str) -> dict:
    return {"type": ["number", "null"], "description": desc}


FLEET_METRICS_SCHEMA = {
    "title": "agentd.FleetMetrics",
    "type": "object",
    "properties": {
        "tick": {"type": "integer", "description": "grid tick index round(t / T)"},
        "step": {"type": "integer", "description": "ticks since the first frame"},
        "formation_error_m": _num("largest 3-D distance between two formation points x_i - d_i (m)"),
        "closest_pair_m": _num_or_null("smallest horizontal distance between two agents (m); null for one agent"),
        "closest_pair": {"type": "string", "description": "the two agents of closest_pair_m, 'a-b'"},
        "closest_post_m": _num_or_null("smallest horizontal distance from an agent to a post's surface (m); null without posts"),
        "D_m": _num("avoidance.D (m)"),
        "reference_m": {"type": ["array", "null"], "items": {"type": "number"},
                        "description": "the moving formation reference p, world ENU (m); null without a path"},
        "slot_error_rms_m": _num_or_null("RMS over the agents of the distance to the slot on the moving reference (m); null without a path"),
        "agents_flying": {"type": "integer", "description": "agents whose mode is flying"},
        "agents_heard": {"type": "integer", "description": "agents with a state in this frame"},
    },
}
AGENT_METRICS_SCHEMA = {
    "title": "agentd.AgentMetrics",
    "type": "object",
    "properties": {
        "tick": {"type": "integer", "description": "grid tick of the agent's latest state"},
        "mode": {"type": "string", "enum": list(MODE_CODES)},
        "mode_code": {"type": "integer", "description": "mode as a number: " + ", ".join(f"{v} {k}" for k, v in MODE_CODES.items())},
        "plan_status": {"type": "string", "enum": list(STATUS_CODES)},
        "plan_status_code": {"type": "integer", "description": ", ".join(f"{v} {k}" for k, v in STATUS_CODES.items())},
        "solve_time_ms": _num("the QP backend's solve time of the latest plan (ms)"),
        "iterations": {"type": "integer", "description": "the QP backend's iterations of the latest plan"},
        "tick_work_ms": _num("the daemon's work on the latest plan's tick up to publishing it (ms); 0 for a kept plan"),
        "slack": _num("the largest slack the latest plan used on a safety row (0: every hard row held)"),
        "speed_m_s": _num("horizontal speed (m/s)"),
        "command_m_s": {"type": "array", "items": {"type": "number"}, "description": "u(k|k) of the latest plan, world ENU (m/s)"},
        "slot_error_m": _num("distance from the agent to its formation slot: on the moving reference p + R d_i with a path, "
                             "else the fleet's mean formation point + its offset (m)"),
        "nearest_m": _num_or_null("horizontal distance to the nearest other agent (m)"),
        "age_ms": _num("log time of the frame minus the state's own stamp (ms): how old the state is when shown"),
    },
}


@dataclass(frozen=True)
class Topic:
    """One derived channel: its topic, message encoding and schema (name, encoding, bytes)."""

    topic: str
    message_encoding: str  #: "protobuf" or "json"
    schema_name: str
    schema_encoding: str  #: "protobuf" (a FileDescriptorSet) or "jsonschema"
    schema_data: bytes


@dataclass(frozen=True)
class Derived:
    """One derived message: its channel, its payload and its log time (ns since the epoch)."""

    topic: Topic
    data: bytes
    log_ns: int


def _proto_topic(name: str, cls) -> Topic:
    s = cls.get_schema()
    return Topic(name, "protobuf", s.name, s.encoding, bytes(s.data))


def _json_topic(name: str, schema: dict) -> Topic:
    return Topic(name, "json", schema["title"], "jsonschema", json.dumps(schema, sort_keys=True).encode())


def _fm():
    import foxglove.messages as fm  # imported where it is used: the CLI builds its parser without it

    return fm


def _topics() -> dict[str, Topic]:
    fm = _fm()
    return {
        "scene": _proto_topic("/scene", fm.SceneUpdate),
        "static": _proto_topic("/scene/static", fm.SceneUpdate),
        "tf": _proto_topic("/tf", fm.FrameTransforms),
        "poses": _proto_topic("/poses", fm.PosesInFrame),
        "log": _proto_topic("/log", fm.Log),
        "fleet": _json_topic("/fleet/metrics", FLEET_METRICS_SCHEMA),
    }


def agent_metrics_topic(agent_id: str) -> str:
    return f"/agent/{agent_id}/metrics"


def _quat_x_to(v: np.ndarray):
    """The rotation (x, y, z, w) that turns +x onto the direction of v (3,)."""
    n = float(np.linalg.norm(v))
    if n < 1e-9:
        return (0.0, 0.0, 0.0, 1.0)
    d = v / n
    w = 1.0 + d[0]
    if w < 1e-9:  # v along -x: half a turn about z
        return (0.0, 0.0, 1.0, 0.0)
    q = np.array([0.0, -d[2], d[1], w])
    q /= np.linalg.norm(q)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def _ts(log_ns: int):
    return _fm().Timestamp(log_ns // 1_000_000_000, log_ns % 1_000_000_000)


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _fault_events(m: Mission) -> list[tuple[float, int, str]]:
    """The mission's [faults] as log lines at their flight times (agentd/config/faults.py)."""
    f = m.faults
    ev: list[tuple[float, int, str]] = []
    if f.drop_rate > 0 or f.delay_s > 0:
        what = f"loss {f.drop_rate:g}, delay {f.delay_s:g} s +- {f.jitter_s:g} s on every state and plan link"
        ev.append((f.start_s, 3, what + " begins"))
        if f.duration_s > 0:
            ev.append((f.start_s + f.duration_s, 2, what + " ends"))
    for p in f.partitions:
        ev += [(p.start_s, 3, f"link {p.a} - {p.b} cut"), (p.start_s + p.duration_s, 2, f"link {p.a} - {p.b} restored")]
    for o in f.driver_dropouts:
        ev += [(o.start_s, 3, f"{o.agent}: driver drops out"), (o.start_s + o.duration_s, 2, f"{o.agent}: driver back")]
    for o in f.crashes:
        ev += [(o.start_s, 4, f"{o.agent}: crash"), (o.start_s + o.duration_s, 2, f"{o.agent}: restarted")]
    ev += [(0.0, 3, f"{c.agent}: clock runs {c.offset_s:+g} s off") for c in f.clock_offsets if c.offset_s]
    return sorted(ev, key=lambda e: e[0])


@dataclass
class _Agent:
    state: StateMsg | None = None
    plan: PlanMsg | None = None
    mode: str | None = None
    status: str | None = None


@dataclass
class FleetScene:
    """Turns one fleet's decoded messages into Foxglove messages (see the module text).

    ``mission`` gives D, E, the posts, the workspace, the listening graph and the agents'
    order; agents heard that it does not list are drawn too, after them."""

    mission: Mission
    _agents: dict[str, _Agent] = field(default_factory=dict, init=False)
    _frame_tick: int | None = field(default=None, init=False)
    _frame_ns: int = field(default=0, init=False)
    _first_tick: int | None = field(default=None, init=False)
    _static_ns: int | None = field(default=None, init=False)
    _topics: dict[str, Topic] = field(default_factory=dict, init=False)
    frames: int = field(default=0, init=False)  #: frames emitted so far

    def __post_init__(self) -> None:
        self._topics = _topics()
        for a in self.mission.agents:
            self._agents[a.id] = _Agent()
        m = self.mission
        self._D = float(m.mpc.avoidance.D)
        self._E = float(m.mpc.connectivity.E)
        self._edges = sorted({tuple(sorted((a.id, j))) for a in m.agents for j in a.listens_to})
        self._post_xy = np.array([o.center_xy_m for o in m.mpc.obstacles], float).reshape(-1, 2)  # (P, 2) m, world ENU
        self._post_r = np.array([o.radius_m for o in m.mpc.obstacles], float)  # (P,) m
        self._faults = _fault_events(m)  # (flight time s, level, text), in time order
        self._flight_ns: int | None = None  # log time of the first flying state: flight time 0
        self._path = formation_path(m)  # the mission's moving reference (None: a formation that stays)
        self._start_tick: int | None = None  # tick 0 of the path: from the start command's stamp, as the daemons
        self._trail: list[np.ndarray] = []  # (3,) m: the reference as flown, one point per frame

    # ------------------------------------------------------------------ intake
    def topics(self) -> list[Topic]:
        """Every channel this scene can write (the per-agent metrics of the agents known now)."""
        return [*self._topics.values(), *(self._agent_topic(i) for i in self._agents)]

    def _agent_topic(self, agent_id: str) -> Topic:
        key = "agent:" + agent_id
        t = self._topics.get(key)
        if t is None:
            t = _json_topic(agent_metrics_topic(agent_id), AGENT_METRICS_SCHEMA)
            self._topics[key] = t
        return t

    def take_state(self, msg: StateMsg, log_ns: int) -> list[Derived]:
        """A valid state message and the plan it carries; returns the frame it completes
        (empty, or one frame's messages) and the plan's log lines."""
        out: list[Derived] = []
        if self._frame_tick is not None and msg.tick > self._frame_tick:
            out = self._frame()
        a = self._agents.setdefault(msg.sender, _Agent())
        if a.mode is not None and msg.mode != a.mode:
            out.append(self._log(log_ns, 2 if msg.mode != "fallback" else 4, f"{msg.sender}: mode {a.mode} -> {msg.mode}"))
        a.mode = msg.mode
        a.state = msg
        if self._flight_ns is None and msg.mode == "flying":
            self._flight_ns = log_ns
        if self._frame_tick is None or msg.tick > self._frame_tick:
            self._frame_tick = msg.tick
            if self._first_tick is None:
                self._first_tick = msg.tick
        self._frame_ns = max(self._frame_ns, log_ns)
        return out + self._take_plan(msg.plan, log_ns)

    def _take_plan(self, msg: PlanMsg, log_ns: int) -> list[Derived]:
        a = self._agents.setdefault(msg.sender, _Agent())
        out = []
        if msg.status != a.status and (msg.status in ("fallback", "kept") or a.status in ("fallback", "kept")):
            level = 4 if msg.status == "fallback" else 3 if msg.status == "kept" else 2
            out.append(self._log(log_ns, level, f"{msg.sender}: plan {a.status or 'none'} -> {msg.status} (tick {msg.tick})"))
        a.status = msg.status
        a.plan = msg
        return out

    def take_cmd(self, msg: CmdMsg, log_ns: int) -> list[Derived]:
        if msg.command == "start" and self._start_tick is None:  # every daemon's tick 0, from the stamp
            self._start_tick = int(math.ceil(msg.stamp_s / self.mission.mpc.controller.T - 1e-9))
        what = msg.command
        if msg.offsets:
            what += " (" + ", ".join(f"{k} {np.round(v, 3).tolist()}" for k, v in sorted(msg.offsets.items())) + ")"
        return [self._log(log_ns, 2, f"fleet command {what} from {msg.sender}")]

    def take_alive(self, agent_id: str, alive: bool, log_ns: int) -> list[Derived]:
        return [self._log(log_ns, 2 if alive else 3, f"{agent_id}: {'alive' if alive else 'LOST (liveliness token gone)'}")]

    def flush(self) -> list[Derived]:
        """The last, incomplete frame (call at the end of a recording)."""
        return self._frame() if self._frame_tick is not None else []

    # ------------------------------------------------------------------ output
    def _log(self, log_ns: int, level: int, text: str) -> Derived:
        """A Log line; level 1 debug, 2 info, 3 warning, 4 error (foxglove.LogLevel)."""
        fm = _fm()
        lv = {1: fm.LogLevel.Debug, 2: fm.LogLevel.Info, 3: fm.LogLevel.Warning, 4: fm.LogLevel.Error}[level]
        msg = fm.Log(timestamp=_ts(log_ns), level=lv, message=text, name="agentd")
        return Derived(self._topics["log"], msg.encode(), log_ns)

    def _order(self) -> list[str]:
        known = [a.id for a in self.mission.agents]
        return [i for i in known + sorted(set(self._agents) - set(known)) if self._agents[i].state is not None]

    def _frame(self) -> list[Derived]:
        fm = _fm()
        ns, tick = self._frame_ns, int(self._frame_tick)
        ts = _ts(ns)
        ids = self._order()
        self.frames += 1
        out: list[Derived] = []
        while self._faults and self._flight_ns is not None and self._flight_ns + self._faults[0][0] * 1e9 <= ns:
            t_s, level, text = self._faults.pop(0)
            out.append(self._log(self._flight_ns + int(t_s * 1e9), level, f"fault at {t_s:g} s of flight: {text}"))
        if self._static_ns is None or ns - self._static_ns >= STATIC_PERIOD_S * 1e9:
            out.append(Derived(self._topics["static"], self._static_scene(ts).encode(), ns))
            self._static_ns = ns
        if not ids:
            return out
        st = [self._agents[i].state for i in ids]
        pos = np.array([s.position_m for s in st])  # (N, 3)
        off = np.array([s.offset_m for s in st])
        z = pos - off
        centre = z.mean(axis=0)
        n = len(ids)
        if n > 1:
            dxy = pos[:, None, :2] - pos[None, :, :2]
            pair = np.sqrt((dxy * dxy).sum(axis=2))
            np.fill_diagonal(pair, np.inf)
            i0, j0 = np.unravel_index(int(np.argmin(pair)), pair.shape)
            closest = float(pair[i0, j0])
            dz = z[:, None, :] - z[None, :, :]
            ferr = float(np.sqrt((dz * dz).sum(axis=2)).max())
            nearest = pair.min(axis=1)
        else:
            i0 = j0 = 0
            closest, ferr, nearest = math.inf, 0.0, np.full(1, math.inf)
        post = math.inf
        if len(self._post_r):
            d = np.linalg.norm(pos[:, None, :2] - self._post_xy[None], axis=2) - self._post_r[None]
            post = float(d.min())
        index = {i: k for k, i in enumerate(ids)}
        ref = self._reference(st, tick)  # (p (3,), theta) or None
        slots = centre + off if ref is None else ref[0][None, :] + rotate_offsets(off, ref[1])

        entities = []
        for k, i in enumerate(ids):
            a = self._agents[i]
            entities.append(self._agent_entity(fm, ts, i, a, pos[k], slots[k]))
        if ref is not None:
            entities.append(self._reference_entity(fm, ts, ref))
        if self._edges:
            entities.append(self._edge_entity(fm, ts, pos, index))
        out.append(Derived(self._topics["scene"], fm.SceneUpdate(entities=entities).encode(), ns))
        ident = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        tfs = [fm.FrameTransform(timestamp=ts, parent_frame_id="world", child_frame_id=i,
                                 translation=fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])), rotation=ident)
               for i, p in zip(ids, pos)]
        out.append(Derived(self._topics["tf"], fm.FrameTransforms(transforms=tfs).encode(), ns))
        poses = [fm.Pose(position=fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])), orientation=ident) for p in pos]
        out.append(Derived(self._topics["poses"], fm.PosesInFrame(timestamp=ts, frame_id="world", poses=poses).encode(), ns))
        fleet = {
            "tick": tick, "step": tick - int(self._first_tick), "formation_error_m": ferr,
            "closest_pair_m": _finite_or_none(closest), "closest_pair": f"{ids[i0]}-{ids[j0]}" if n > 1 else "",
            "closest_post_m": _finite_or_none(post), "D_m": self._D,
            "agents_flying": sum(1 for s in st if s.mode == "flying"), "agents_heard": n,
            "reference_m": None if ref is None else [float(c) for c in ref[0]],
            "slot_error_rms_m": None if ref is None else float(np.sqrt((np.linalg.norm(pos - slots, axis=1) ** 2).mean())),
        }
        out.append(Derived(self._topics["fleet"], json.dumps(fleet).encode(), ns))
        slot_err = np.linalg.norm(pos - slots, axis=1).tolist()
        for k, i in enumerate(ids):
            a = self._agents[i]
            s, p = a.state, a.plan
            u0 = p.plan_u_m_s[0] if p is not None else np.zeros(3)
            rec: dict[str, Any] = {
                "tick": s.tick, "mode": s.mode, "mode_code": MODE_CODES[s.mode],
                "speed_m_s": float(math.hypot(s.velocity_m_s[0], s.velocity_m_s[1])),
                "command_m_s": [float(c) for c in u0],
                "slot_error_m": slot_err[k],
                "nearest_m": _finite_or_none(float(nearest[k])),
                "age_ms": (ns / 1e9 - s.stamp_s) * 1e3,
            }
            if p is not None:
                rec.update(plan_status=p.status, plan_status_code=STATUS_CODES.get(p.status, -1),
                           solve_time_ms=p.solve_time_s * 1e3, iterations=p.iterations, tick_work_ms=p.work_s * 1e3,
                           slack=p.slack_max)
            out.append(Derived(self._agent_topic(i), json.dumps(rec).encode(), ns))
        self._frame_ns = 0
        return out

    def _reference(self, states: list[StateMsg], tick: int) -> tuple[np.ndarray, float] | None:
        """The moving reference of this frame: as the agents publish it (the first state
        that carries one), else the mission's path at the tick counted from the start
        command; None without a path (or before the start is heard)."""
        for s in states:
            r = getattr(s, "reference_m", None)
            if r is not None and getattr(s, "path_seq", -1) >= 0:
                return np.asarray(r, float), float(getattr(s, "heading_rad", 0.0))
        if self._path is None or self._start_tick is None:
            return None
        P, th = self._path.frame(tick - self._start_tick, 1)
        return P[0], float(th[0])

    def _reference_entity(self, fm, ts, ref: tuple[np.ndarray, float]):
        p, theta = ref
        self._trail.append(p.copy())
        del self._trail[:-TRAIL_POINTS]
        ident = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        pos = fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))
        mark = fm.SpherePrimitive(pose=fm.Pose(position=pos, orientation=ident), size=fm.Vector3(x=0.2, y=0.2, z=0.2),
                                  color=fm.Color(r=0.95, g=0.3, b=0.9, a=0.9))
        half = 0.5 * theta  # the heading: an arrow along +x turned about z
        head = fm.ArrowPrimitive(pose=fm.Pose(position=pos, orientation=fm.Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))),
                                 shaft_length=0.4, shaft_diameter=0.03, head_length=0.1, head_diameter=0.09,
                                 color=fm.Color(r=0.95, g=0.3, b=0.9, a=1.0))
        lines = []
        if len(self._trail) > 1:
            lines.append(fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.02, scale_invariant=False,
                                          points=[fm.Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in self._trail],
                                          color=fm.Color(r=0.95, g=0.3, b=0.9, a=0.6)))
        return fm.SceneEntity(timestamp=ts, frame_id="world", id="reference", spheres=[mark], arrows=[head], lines=lines)

    def _agent_entity(self, fm, ts, agent_id: str, a: _Agent, p: np.ndarray, slot: np.ndarray):
        s, plan = a.state, a.plan
        r, g, b, al = _MODE_RGBA.get(s.mode, _MODE_RGBA["idle"])
        ident = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)

        def v3(x):
            return fm.Vector3(x=float(x[0]), y=float(x[1]), z=float(x[2]))

        cyl = fm.CylinderPrimitive(pose=fm.Pose(position=v3(p), orientation=ident),
                                   size=fm.Vector3(x=self._D, y=self._D, z=BODY_HEIGHT_M),
                                   bottom_scale=1.0, top_scale=1.0, color=fm.Color(r=r, g=g, b=b, a=al))
        label = fm.TextPrimitive(pose=fm.Pose(position=v3(p + np.array([0.0, 0.0, 0.25])), orientation=ident), billboard=True,
                                 font_size=14.0, scale_invariant=True, color=fm.Color(r=1.0, g=1.0, b=1.0, a=1.0), text=agent_id)
        slot_mark = fm.SpherePrimitive(pose=fm.Pose(position=v3(slot), orientation=ident), size=fm.Vector3(x=0.12, y=0.12, z=0.12),
                                       color=fm.Color(r=0.2, g=0.6, b=1.0, a=0.6))
        lines, arrows = [], []
        if plan is not None and len(plan.predicted_m):
            path = np.vstack([p[None, :], plan.predicted_m]).tolist()
            lines.append(fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.03, scale_invariant=False,
                                          points=[fm.Point3(x=x, y=y, z=z) for x, y, z in path], color=fm.Color(r=r, g=g, b=b, a=0.9)))
            u0 = plan.plan_u_m_s[0]
            speed = math.sqrt(float(u0 @ u0))
            if speed > 1e-3:
                x, y, z, w = _quat_x_to(u0)
                arrows.append(fm.ArrowPrimitive(pose=fm.Pose(position=v3(p), orientation=fm.Quaternion(x=x, y=y, z=z, w=w)),
                                                shaft_length=max(speed, 0.05), shaft_diameter=0.03, head_length=0.08,
                                                head_diameter=0.08, color=fm.Color(r=1.0, g=0.5, b=0.0, a=1.0)))
        return fm.SceneEntity(timestamp=ts, frame_id="world", id=f"agent/{agent_id}", cylinders=[cyl], texts=[label],
                              spheres=[slot_mark], lines=lines, arrows=arrows,
                              metadata=[fm.KeyValuePair(key="mode", value=s.mode)])

    def _edge_entity(self, fm, ts, pos: np.ndarray, index: dict[str, int]):
        pairs = [(index[a], index[b]) for a, b in self._edges if a in index and b in index]
        lines = []
        if pairs:
            ij = np.array(pairs)  # (P, 2)
            frac = np.linalg.norm(pos[ij[:, 0]] - pos[ij[:, 1]], axis=1) / self._E if self._E > 0 else np.zeros(len(ij))
            grey, amber, red = (fm.Color(r=0.5, g=0.5, b=0.5, a=0.4), fm.Color(r=1.0, g=0.65, b=0.0, a=1.0),
                                fm.Color(r=0.9, g=0.1, b=0.1, a=1.0))
            pts = [fm.Point3(x=x, y=y, z=z) for x, y, z in pos[ij.ravel()].tolist()]
            cols = [red if f >= EDGE_ALERT else amber if f >= EDGE_WARN else grey for f in frac.tolist() for _ in (0, 1)]
            lines = [fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.015, points=pts, colors=cols)]
        return fm.SceneEntity(timestamp=ts, frame_id="world", id="edges", lines=lines)

    def _static_scene(self, ts):
        fm = _fm()
        ident = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        posts = [fm.CylinderPrimitive(pose=fm.Pose(position=fm.Vector3(x=float(c[0]), y=float(c[1]), z=POST_HEIGHT_M / 2), orientation=ident),
                                      size=fm.Vector3(x=2 * float(r), y=2 * float(r), z=POST_HEIGHT_M), bottom_scale=1.0, top_scale=1.0,
                                      color=fm.Color(r=0.45, g=0.45, b=0.5, a=0.9))
                 for c, r in zip(self._post_xy, self._post_r)]
        entities = [fm.SceneEntity(timestamp=ts, frame_id="world", id="posts", cylinders=posts)]
        if self._path is not None:  # the mission's path as written (a goto or path command shows in the reference's trail)
            pts = [fm.Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in self._path.polyline(0.25)]
            entities.append(fm.SceneEntity(timestamp=ts, frame_id="world", id="path",
                                           lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.02,
                                                                   points=pts, color=fm.Color(r=0.6, g=0.4, b=0.9, a=0.7))]))
        ws = self.mission.mpc.workspace
        lo, hi = np.asarray(ws.min_m, float), np.asarray(ws.max_m, float)
        if ws.bounded:
            # a box's 12 edges; an unbounded axis is drawn over the posts' and the starts' span
            span = np.array([a.start_m for a in self.mission.agents] + [[c[0], c[1], 0.0] for c in self._post_xy], float)
            lo = np.where(np.isfinite(lo), lo, span.min(axis=0) - 1.0)
            hi = np.where(np.isfinite(hi), hi, span.max(axis=0) + 1.0)
            corners = [np.array([x, y, z]) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
            edges = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]
            pts = [fm.Point3(x=float(c[0]), y=float(c[1]), z=float(c[2])) for e in edges for c in (corners[e[0]], corners[e[1]])]
            entities.append(fm.SceneEntity(timestamp=ts, frame_id="world", id="workspace",
                                           lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.02, points=pts,
                                                                   color=fm.Color(r=0.8, g=0.8, b=0.2, a=0.8))]))
        return fm.SceneUpdate(entities=entities)
