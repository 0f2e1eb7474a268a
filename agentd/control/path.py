"""A formation reference that moves: the path of the formation's reference point.

The formation's slots are ``p(k) + R(theta(k)) d_i``: a reference point p and a heading
theta (a rotation about z of every offset d_i) that follow a path through the world. The
path is a function of the tick alone, k counted from the fleet's start (every daemon derives
the same k = 0 from the start command's stamp), so every agent that knows the path computes
the same reference at the same tick with no message at all (docs/controller/moving.md).

A path is waypoints with a speed (constant along the polyline) or with arrival times (a
timed trajectory), optionally a heading per waypoint (interpolated linearly in time), a wait
at the first waypoint (``hold_s``: form up first) and a number of laps. Before its start and
after its end the reference rests at the first and the last waypoint.

:class:`PathSettings` is the mission's ``[path]`` table; :class:`FormationPath` the path
itself, built from it (or from an operator's ``goto``/``path`` command, which continues the
path in force from where its reference is at the command's tick).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Annotated

import numpy as np

from .errors import InvalidSettings
from .keys import Float, Floats, Int, Kind, Str, Vec3, key, settings

__all__ = ["FormationPath", "PathFormation", "PathSettings", "check_timing", "offsets_at", "path_problem", "rotate_offsets"]

Points = Annotated[tuple[Vec3, ...], Kind("array of [x, y, z]", "an array of points [x, y, z]")]
Ids = Annotated[tuple[Str, ...], Kind("array of agent ids", "an array of agent ids (strings)")]


@settings("path.formations")
class PathFormation:
    """One formation change along the path: from ``at_s`` on, the agents fly these offsets."""

    at_s: Float = key(ge=0, le=86400, unit="s", doc="when, from the fleet's start (hold_s included)")
    offsets_m: Points = key(alias="offsets", unit="m", doc="the new offset d_i of every agent, in the order of [[agents]]")


@settings("path")
class PathSettings:
    """Table ``[path]``: where the formation's reference point goes (none: it stays where the fleet forms)."""

    waypoints_m: Points = key((), alias="waypoints", unit="m",
                              doc="world ENU points the reference passes, the first one where it starts")
    speed_m_s: Float = key(0.0, ge=0, alias="speed", unit="m/s",
                           doc="speed along the polyline; 0 when times gives the timing")
    times_s: Floats = key((), alias="times", unit="s",
                          doc="arrival time at each waypoint, from the end of hold_s (instead of speed)")
    headings_deg: Floats = key((), alias="headings", unit="deg",
                               doc="formation heading at each waypoint: the offsets turned about z (empty: 0)")
    hold_s: Float = key(0.0, ge=0, le=3600, unit="s", doc="the reference waits at the first waypoint this long after start")
    laps: Int = key(1, ge=1, le=1000, doc="times the waypoints are flown in a row (a closed path ends where it starts)")
    agents: Ids | None = key(None, doc="the agents whose consensus tracks the path (leaders); default: every controlled agent")
    max_lag_m: Float = key(0.0, ge=0, unit="m",
                           doc="a tracking agent farther than this from its moving slot for 1 s holds the fleet; 0: 2 D")
    formations: tuple[PathFormation, ...] = key((), doc="formation changes while the fleet flies the path")

    def __post_init__(self) -> None:
        n = len(self.waypoints_m)
        if n == 0:
            if self.times_s or self.headings_deg:
                raise InvalidSettings("waypoints", "times and headings need waypoints")
            return
        if self.times_s and self.speed_m_s > 0:
            raise InvalidSettings("times", "give either speed or times, not both")
        if n > 1 and not self.times_s and self.speed_m_s <= 0:
            raise InvalidSettings("speed", "must be > 0 (m/s) for a path of several waypoints, unless times are given")
        if self.times_s and self.times_s[0] != 0.0:
            raise InvalidSettings("times", f"the first waypoint's time must be 0 s; found {self.times_s[0]:g}")
        check_timing(self.waypoints_m, self.times_s, self.headings_deg)
        for i in range(1, len(self.formations)):
            if self.formations[i].at_s <= self.formations[i - 1].at_s:
                raise InvalidSettings(f"formations[{i}].at_s", f"must come after formations[{i - 1}].at_s "
                                                               f"({self.formations[i - 1].at_s:g} s)")
        if self.laps > 1 and self.waypoints_m[-1] != self.waypoints_m[0]:
            raise InvalidSettings("laps", f"{self.laps} laps need a closed path: its last waypoint {list(self.waypoints_m[-1])} "
                                          f"must be its first {list(self.waypoints_m[0])}")

    @property
    def moves(self) -> bool:
        return len(self.waypoints_m) > 0


def check_timing(waypoints_m, times_s, headings_deg) -> None:
    """What a mission's path and a path command both ask of their waypoints (the keys named
    relative to their table): one time per waypoint, increasing, one heading per waypoint,
    no waypoint repeated at a speed (it would take no time)."""
    n = len(waypoints_m)
    if times_s:
        if len(times_s) != n:
            raise InvalidSettings("times", f"needs one time per waypoint ({n}); found {len(times_s)}")
        for i in range(1, n):
            if times_s[i] <= times_s[i - 1]:
                raise InvalidSettings("times", f"must increase: waypoint {i} at {times_s[i]:g} s "
                                               f"after waypoint {i - 1} at {times_s[i - 1]:g} s")
    if headings_deg and len(headings_deg) != n:
        raise InvalidSettings("headings", f"needs one heading per waypoint ({n}); found {len(headings_deg)}")
    for i in range(1, n):
        if waypoints_m[i] == waypoints_m[i - 1] and not times_s:
            raise InvalidSettings("waypoints", f"waypoint {i} repeats waypoint {i - 1}: at a speed it takes no time "
                                               "(give times to wait there)")


def rotate_offsets(offsets_m, theta_rad) -> np.ndarray:
    """Offsets (..., 3) m turned about z (world ENU, counter-clockwise) by headings (rad),
    broadcast as numpy does against the offsets' leading shape: offsets (3,) and headings
    (n,) give (n, 3); offsets (N, 3) and headings (K, 1) give (K, N, 3)."""
    d = np.asarray(offsets_m, float)
    th = np.asarray(theta_rad, float)
    c, s = np.cos(th), np.sin(th)
    shape = np.broadcast_shapes(th.shape, d.shape[:-1])
    out = np.empty(shape + (3,))
    out[..., 0] = c * d[..., 0] - s * d[..., 1]
    out[..., 1] = s * d[..., 0] + c * d[..., 1]
    out[..., 2] = d[..., 2]
    return out


class FormationPath:
    """The reference point p(k) (m, world ENU) and heading theta(k) (rad) of a formation at tick k.

    ``points`` (N, 3) and ``times_s`` (N,) increasing from 0: p is linear between them in
    time; ``headings_rad`` (N,) likewise. The path starts moving at tick ``start_k`` (the
    reference rests at points[0] before it and at points[-1] after the last time)."""

    def __init__(self, T: float, points_m: np.ndarray, times_s: np.ndarray, headings_rad: np.ndarray, start_k: float = 0.0):
        self.T = float(T)
        self.points_m = np.asarray(points_m, float).reshape(-1, 3)
        self.times_s = np.asarray(times_s, float).reshape(-1)
        self.headings_rad = np.asarray(headings_rad, float).reshape(-1)
        if not (len(self.points_m) == len(self.times_s) == len(self.headings_rad) >= 1):
            raise ValueError("a path needs as many times and headings as points, at least one")
        if np.any(np.diff(self.times_s) <= 0):
            raise ValueError("a path's times must increase")
        self.start_k = float(start_k)

    # ----------------------------------------------------------------- building
    @classmethod
    def from_settings(cls, ps: PathSettings, T: float, start_k: float = 0.0) -> FormationPath:
        """The mission's path, its hold at the first waypoint included, laps unrolled."""
        pts = np.asarray(ps.waypoints_m, float).reshape(-1, 3)
        hd = np.radians(np.asarray(ps.headings_deg, float)) if ps.headings_deg else np.zeros(len(pts))
        if ps.times_s:
            t = np.asarray(ps.times_s, float)
        else:
            seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            t = np.concatenate([[0.0], np.cumsum(seg) / ps.speed_m_s]) if len(pts) > 1 else np.zeros(1)
        if ps.laps > 1 and len(pts) > 1:
            lap_t = t[-1]
            pts = np.concatenate([pts] + [pts[1:]] * (ps.laps - 1))
            hd = np.concatenate([hd] + [hd[1:]] * (ps.laps - 1))
            t = np.concatenate([t] + [t[1:] + lap * lap_t for lap in range(1, ps.laps)])
        if ps.hold_s > 0:
            pts, hd, t = np.concatenate([pts[:1], pts]), np.concatenate([hd[:1], hd]), np.concatenate([[0.0], t + ps.hold_s])
        return cls(T, pts, t, hd, start_k)

    @classmethod
    def resting(cls, T: float, point_m: Sequence[float], heading_rad: float = 0.0) -> FormationPath:
        return cls(T, np.asarray(point_m, float)[None, :], np.zeros(1), np.array([heading_rad]))

    def then(self, k: float, points_m: np.ndarray, *, speed_m_s: float = 0.0, times_s: np.ndarray | None = None,
             headings_rad: np.ndarray | None = None) -> FormationPath:
        """A new path from where this one's reference is at tick ``k`` (its point and
        heading), through ``points_m`` (M, 3) at ``speed_m_s`` or arriving at ``times_s``
        (M,) after k; headings (M,) default to the heading at k."""
        p0, th0 = self.frame(k, 1)
        pts = np.concatenate([p0, np.asarray(points_m, float).reshape(-1, 3)])
        hd = np.concatenate([th0, np.full(len(pts) - 1, th0[0]) if headings_rad is None else np.asarray(headings_rad, float)])
        if times_s is None:
            if speed_m_s <= 0:
                raise ValueError("a path continued at a speed needs speed > 0")
            seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            t = np.concatenate([[0.0], np.cumsum(seg) / speed_m_s])
        else:
            t = np.concatenate([[0.0], np.asarray(times_s, float)])
        keep = np.concatenate([[True], np.diff(t) > 0])  # a goto to where the reference is already: no segment
        return FormationPath(self.T, pts[keep], t[keep], hd[keep], k)

    # ----------------------------------------------------------------- reading
    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1])

    @property
    def end_k(self) -> float:
        """The tick the reference arrives at the last waypoint."""
        return self.start_k + self.duration_s / self.T

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.points_m, axis=0), axis=1).sum())

    def moving_at(self, k: float) -> bool:
        """Does the reference move at tick k (between the end of any hold and the last waypoint)?"""
        t = (k - self.start_k) * self.T
        if not (0.0 <= t < self.duration_s):
            return False
        i = int(np.searchsorted(self.times_s, t, side="right")) - 1
        return bool(np.any(self.points_m[i + 1] != self.points_m[i]))

    def frame(self, k: float, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The reference at ticks k, k+1, ..., k+n-1: points (n, 3) m and headings (n,) rad."""
        t = (k - self.start_k + np.arange(n)) * self.T
        tp = self.times_s
        if len(tp) == 1:
            return np.repeat(self.points_m, n, axis=0), np.full(n, self.headings_rad[0])
        p = np.stack([np.interp(t, tp, self.points_m[:, a]) for a in range(3)], axis=1)
        return p, np.interp(t, tp, self.headings_rad)

    def velocity(self, k: float) -> np.ndarray:
        """The reference's velocity at tick k (m/s): the slope of the segment it is on."""
        t = (k - self.start_k) * self.T
        if len(self.times_s) == 1 or not (0.0 <= t < self.duration_s):
            return np.zeros(3)
        i = int(np.searchsorted(self.times_s, t, side="right")) - 1
        return (self.points_m[i + 1] - self.points_m[i]) / (self.times_s[i + 1] - self.times_s[i])

    def peak_speed_m_s(self) -> float:
        if len(self.times_s) == 1:
            return 0.0
        return float((np.linalg.norm(np.diff(self.points_m, axis=0), axis=1) / np.diff(self.times_s)).max())

    def peak_turn_rate_rad_s(self) -> float:
        if len(self.times_s) == 1:
            return 0.0
        return float((np.abs(np.diff(self.headings_rad)) / np.diff(self.times_s)).max())

    def polyline(self, step_m: float = 0.1) -> np.ndarray:
        """The path as points (n, 3) at most ``step_m`` apart (for drawing and checks)."""
        out = [self.points_m[:1]]
        for a, b in zip(self.points_m[:-1], self.points_m[1:]):
            n = max(1, int(math.ceil(np.linalg.norm(b - a) / step_m)))
            out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
        return np.concatenate(out)


def offsets_at(ps: PathSettings, offsets_m: np.ndarray, t_s: float) -> np.ndarray:
    """The fleet's offsets (N, 3) at ``t_s`` from its start: the mission's, or those of the
    last of ``ps.formations`` begun by then."""
    out = np.asarray(offsets_m, float)
    for f in ps.formations:
        if f.at_s <= t_s + 1e-9:
            out = np.asarray(f.offsets_m, float)
    return out


def path_problem(path: FormationPath, offsets_m, mpc, waypoint_names: Sequence[str],
                 first: int = 0) -> tuple[str, str] | None:
    """The first reason ``path`` cannot be flown by a formation of ``offsets_m`` (N, 3) under
    ``mpc`` (an MpcSettings), as (the waypoint's name, why), or None.

    ``waypoint_names`` name ``path.points_m[first:]`` for the error (the points before are
    where the path starts from, not given by the user). Refused: a waypoint within D of a
    post's surface (the post grown by D); a slot p + R(theta) d_i outside the workspace
    anywhere along the path (sampled every 5 cm); a slot whose speed (the reference's
    velocity plus the turn's, per axis) exceeds the input bounds."""
    c, av, ws = mpc.controller, mpc.avoidance, mpc.workspace
    D = av.D
    pts, names = path.points_m, list(waypoint_names)

    def name(i: int) -> str:
        j = i - first
        return names[j] if 0 <= j < len(names) else (names[-1] if names else "path")

    for i in range(first, len(pts)):
        for o, ob in enumerate(mpc.obstacles):
            gap = math.dist(pts[i][:2], ob.center_xy_m) - ob.radius_m
            if gap < D - 1e-9:
                return name(i), (f"{_fmt(pts[i])} is {max(gap, 0.0):.3f} m from the surface of obstacles[{o}] "
                                 f"(centre {_fmt(ob.center_xy_m)}, radius {ob.radius_m:g} m): inside the post grown by D = {D:g} m")
    at = offsets_m if callable(offsets_m) else (lambda _t, d=np.asarray(offsets_m, float).reshape(-1, 3): d)
    d = np.asarray(at(0.0), float).reshape(-1, 3)
    if ws.bounded and len(d):
        lo, hi = np.asarray(ws.min_m, float), np.asarray(ws.max_m, float)
        for i in range(max(first - 1, 0), len(pts)):
            if i == 0:
                P, th, ts = pts[:1], path.headings_rad[:1], path.times_s[:1]
            else:
                L = float(np.linalg.norm(pts[i] - pts[i - 1]))
                n = max(2, int(math.ceil(L / 0.05)) + 1)
                w = np.linspace(0.0, 1.0, n)[:, None]
                P = pts[i - 1][None, :] * (1 - w) + pts[i][None, :] * w
                th = path.headings_rad[i - 1] * (1 - w[:, 0]) + path.headings_rad[i] * w[:, 0]
                ts = path.times_s[i - 1] * (1 - w[:, 0]) + path.times_s[i] * w[:, 0]
            offs = np.stack([np.asarray(at(float(t)), float).reshape(-1, 3) for t in ts])  # (n, N, 3)
            slots = P[:, None, :] + rotate_offsets(offs, th[:, None])  # (n, N, 3) m
            out = (slots < lo - 1e-9) | (slots > hi + 1e-9)
            if out.any():
                s_i, a_i, ax = (int(v[0]) for v in np.nonzero(out))
                where = "on the way to " if i > 0 and s_i < len(P) - 1 else "at "
                return name(i), (f"the formation leaves the workspace {where}{_fmt(pts[i])}: agent {a_i}'s slot "
                                 f"{_fmt(slots[s_i, a_i])} is outside {'xyz'[ax]} in [{lo[ax]:g}, {hi[ax]:g}] m")
    bound = np.minimum(np.abs(np.asarray(c.u_min, float)), np.abs(np.asarray(c.u_max, float)))
    for i in range(max(first, 1), len(pts)):
        d = np.asarray(at(float(path.times_s[i - 1])), float).reshape(-1, 3)
        r = float(np.hypot(d[:, 0], d[:, 1]).max()) if len(d) else 0.0
        dt = path.times_s[i] - path.times_s[i - 1]
        v = np.abs(pts[i] - pts[i - 1]) / dt
        w = abs(path.headings_rad[i] - path.headings_rad[i - 1]) / dt * r
        need = v + np.array([w, w, 0.0])
        over = np.flatnonzero(need > bound + 1e-9)
        if over.size:
            a = int(over[0])
            return name(i), (f"reaching {_fmt(pts[i])} asks {need[a]:.3f} m/s along {'xyz'[a]} (the reference's speed"
                             f"{' and the turn' if w > 0 else ''}), above the input bound {bound[a]:g} m/s "
                             "(controller.u_min / u_max): give a lower speed or later times")
    return None


def _fmt(v) -> str:
    return "[" + ", ".join(f"{float(x):g}" for x in v) + "]"
