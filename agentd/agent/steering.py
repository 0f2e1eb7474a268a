"""The operator's "goto" and "path" commands: a new path for a formation in flight, the same
for every daemon and for the operator's tool (`agentd cmd`), so that what the tool checks
before it sends is what the daemons check when it arrives.

A command continues the path in force from where its reference is at the command's tick
(:meth:`agentd.control.path.FormationPath.then`), or, when the formation has no path, from
where it is: the mean of the controlled agents' formation points x_j - d_j
(:func:`formation_point`). The new path is refused, naming the waypoint, when the formation
cannot fly it (:func:`agentd.control.path.path_problem`: a waypoint within D of a post, a
slot outside the workspace anywhere along it, a speed above the input bounds). Pure: no bus,
no clock.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from agentd.config.mission import Mission
from agentd.control.errors import InvalidSettings
from agentd.control.keys import Float, Floats, key, settings
from agentd.control.path import FormationPath, Points, check_timing, path_problem, rotate_offsets

__all__ = ["PathCommandFile", "PathCommandSettings", "command_tick", "continued_path", "formation_point", "path_check",
           "unwrap_headings_rad", "waypoint_names"]


@settings("path")
class PathCommandSettings:
    """The ``[path]`` table of a file for `agentd cmd path`: where the formation goes from where it is."""

    waypoints_m: Points = key(alias="waypoints", unit="m", doc="world ENU points the reference passes, in order")
    speed_m_s: Float = key(0.0, ge=0, le=50, alias="speed", unit="m/s",
                           doc="speed along the polyline from where the reference is; 0 when times gives the timing")
    times_s: Floats = key((), alias="times", unit="s",
                          doc="arrival time at each waypoint, counted from the command (instead of speed)")
    headings_deg: Floats = key((), alias="headings", unit="deg",
                               doc="formation heading at each waypoint (empty: the heading it has)")

    def __post_init__(self) -> None:
        n = len(self.waypoints_m)
        if not 1 <= n <= 64:
            raise InvalidSettings("waypoints", f"needs 1 to 64 waypoints; found {n}")
        if self.times_s and self.speed_m_s > 0:
            raise InvalidSettings("times", "give either speed or times, not both")
        if not self.times_s and self.speed_m_s <= 0:
            raise InvalidSettings("speed", "must be > 0 (m/s), unless times are given")
        if self.times_s:
            if self.times_s[0] <= 0.0:
                raise InvalidSettings("times", f"the first waypoint's time (from the command) must be > 0 s; found {self.times_s[0]:g}")
            if self.times_s[-1] > 86400.0:
                raise InvalidSettings("times", f"at most a day (86400 s) after the command; found {self.times_s[-1]:g}")
        if any(abs(h) > 36000.0 for h in self.headings_deg):
            raise InvalidSettings("headings", "each within +-36000 deg")
        check_timing(self.waypoints_m, self.times_s, self.headings_deg)


@settings()
class PathCommandFile:
    """A file for `agentd cmd path`: one table [path]."""

    path: PathCommandSettings


def command_tick(stamp_s: float, T_s: float, offset_s: float = 0.0) -> int:
    """The grid tick a command takes effect at: the first grid time at or after its stamp
    (on the fleet's grid ``n T + offset``). Every daemon derives the same from the same
    command, as for the start (agentd/runtime/daemon.py)."""
    return int(math.ceil((stamp_s - offset_s) / T_s - 1e-9))


def unwrap_headings_rad(headings_deg: Sequence[float], from_rad: float) -> np.ndarray:
    """Headings (deg) as radians, each turned the short way from the one before (the first
    from ``from_rad``): a formation at 350 deg told 10 deg turns by 20 deg, not by 340."""
    out, prev = [], float(from_rad)
    for h in headings_deg:
        r = math.radians(float(h))
        r = prev + math.remainder(r - prev, 2.0 * math.pi)
        out.append(r)
        prev = r
    return np.asarray(out, float)


def continued_path(current: FormationPath | None, k: float, rest_point_m: Sequence[float] | None, T_s: float,
                   points_m, *, speed_m_s: float = 0.0, times_s: Sequence[float] = (),
                   headings_deg: Sequence[float] = ()) -> FormationPath:
    """The path a goto/path command gives from tick ``k`` (counted from the fleet's start):
    ``current`` continued from where its reference is at k, or, without a path in force, a
    path from ``rest_point_m`` (heading 0). ``speed_m_s`` > 0 or ``times_s`` (arrival times
    after k); ``headings_deg`` empty keeps the heading at k."""
    base = current if current is not None else FormationPath.resting(T_s, np.asarray(rest_point_m, float))
    th0 = float(base.frame(k, 1)[1][0])
    hd = unwrap_headings_rad(headings_deg, th0) if len(headings_deg) else None
    pts = np.asarray(points_m, float).reshape(-1, 3)
    if len(times_s):
        return base.then(k, pts, times_s=np.asarray(times_s, float), headings_rad=hd)
    return base.then(k, pts, speed_m_s=float(speed_m_s), headings_rad=hd)


def waypoint_names(command: str, n: int, prefix: str = "") -> list[str]:
    """What an error calls the waypoints of a command: ``goal`` for a goto, ``waypoints[i]``
    for a path (``prefix`` before them: a file's ``path.``)."""
    if command == "goto":
        return [f"{prefix}goal"]
    return [f"{prefix}waypoints[{i}]" for i in range(n)]


def path_check(path: FormationPath, mission: Mission, offsets_m, names: Sequence[str], first: int = 1) -> tuple[str, str] | None:
    """(waypoint name, why) if ``path`` cannot be flown by the formation of ``offsets_m``
    (N, 3), every agent of the mission in its order (anchors are left out, as the mission's
    own path check does), else None. ``first``: the index of the first point of the path
    that ``names`` names (1: the path starts where the reference was, not named).

    Refused: what :func:`agentd.control.path.path_problem` refuses (a waypoint within D of a
    post, a slot outside the workspace anywhere along the path, a speed above the input
    bounds), and a formation that does not fit where the path ends: a slot within D of a
    post's surface there (on the way the formation flies around a post)."""
    d = np.asarray(offsets_m, float).reshape(-1, 3)
    controlled = [i for i, a in enumerate(mission.agents) if a.controlled]
    found = path_problem(path, d[controlled], mission.mpc, list(names), first)
    if found is not None or not mission.mpc.obstacles:
        return found
    D = mission.mpc.avoidance.D
    end = path.points_m[-1]
    slots = end[None, :] + rotate_offsets(d[controlled], path.headings_rad[-1])  # (n, 3) m where it rests
    for j, i in enumerate(controlled):
        for o, ob in enumerate(mission.mpc.obstacles):
            gap = math.dist(slots[j][:2], ob.center_xy_m) - ob.radius_m
            if gap < D - 1e-9:
                where = names[-1] if names else "path"
                return where, (f"the formation does not fit at {_fmt(end)}: {mission.agents[i].id}'s slot {_fmt(slots[j])} "
                               f"is {max(gap, 0.0):.3f} m from the surface of obstacles[{o}] (centre {_fmt(ob.center_xy_m)}, "
                               f"radius {ob.radius_m:g} m): inside the post grown by D = {D:g} m")
    return None


def _fmt(v) -> str:
    return "[" + ", ".join(f"{float(x):.3g}" for x in v) + "]"


def formation_point(positions_m, offsets_m) -> np.ndarray:
    """(3,) the formation's reference point where the agents are: the mean of their formation
    points x_j - d_j (positions and offsets (n, 3), world ENU, heading 0)."""
    x = np.asarray(positions_m, float).reshape(-1, 3)
    d = np.asarray(offsets_m, float).reshape(-1, 3)
    return (x - d).mean(axis=0)
