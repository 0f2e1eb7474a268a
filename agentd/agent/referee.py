"""The referee's geometry: how close vehicles came, judged on their true motion between
samples, not only at the controller's ticks. Pure numpy, no I/O, no clock.

Safety is judged as the controller states it: horizontal (x, y) distance between every
pair of vehicles (the agents are vertical cylinders of diameter D), horizontal clearance
to each post's surface, and the workspace box on every axis.

Between two samples a vehicle is taken to move in a straight line. For the kinematic
plant with no lag that *is* its motion over a tick, so the minimum below is exact; for
the dynamic plants (1 kHz) and the vehicle processes' truth stream (>= 100 Hz) the
samples are close enough that the chord's error is below a millimetre at flight speeds
(a vehicle turning at 2 m/s with 5 m/s^2 strays at most a dt^2 / 8 = 6 mm from its chord
over 0.01 s, and 0.6 um over 1 ms).

With both vehicles on straight segments their relative position r(s) = r0 + s (r1 - r0)
is linear in s in [0, 1] too, so the closest approach is at
s* = clip(-r0 . dr / |dr|^2, 0, 1): exact, no sampling. The same holds for a vehicle and
a post's axis (a fixed point). A box is convex, so a straight segment leaves it by no
more than its farther end does: the samples decide the workspace.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agentd.control.geometry import closest_on_segments, pair_indices

__all__ = ["Referee", "StreamReferee", "closest_on_segments", "path_minima", "workspace_excursion_m"]


def path_minima(path_m: np.ndarray, obstacles=()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The closest approaches along a sampled path of the whole fleet.

    path_m: (S+1, N, 3) world ENU positions of N vehicles at S+1 common instants, each
    vehicle straight between consecutive instants. ``obstacles``: agentd.control.settings
    Obstacle-like items (``center_xy_m``, ``radius_m``).

    Returns ``(pair (N, N), clearance (N, M), worst (S,))``: the smallest horizontal
    distance of every pair over the whole path (inf on the diagonal), the smallest
    horizontal distance of every vehicle to every post's surface, and per piece s the
    smallest of all those (pairs and posts) over it."""
    p = np.asarray(path_m, float)
    n = p.shape[1]
    xy = p[..., :2]
    if p.shape[0] == 1:
        xy = np.concatenate([xy, xy])
    a, b = xy[:-1], xy[1:]  # (S, N, 2) segment ends
    worst = np.full(a.shape[0], np.inf)
    pair = np.full((n, n), np.inf)
    if n >= 2:
        iu, ju = pair_indices(n)
        seg = closest_on_segments(a[:, iu] - a[:, ju], b[:, iu] - b[:, ju])  # (S, P)
        worst = np.minimum(worst, seg.min(axis=1))
        m = seg.min(axis=0)
        pair[iu, ju] = m
        pair[ju, iu] = m
    obs = list(obstacles)
    clear = np.full((n, len(obs)), np.inf)
    for j, o in enumerate(obs):
        c = np.asarray(o.center_xy_m, float)
        seg = closest_on_segments(a - c, b - c) - float(o.radius_m)  # (S, N)
        worst = np.minimum(worst, seg.min(axis=1))
        clear[:, j] = seg.min(axis=0)
    return pair, clear, worst


def workspace_excursion_m(path_m: np.ndarray, workspace) -> np.ndarray:
    """How far (m) each vehicle's sampled path went outside the box (0 inside).

    path_m: (S+1, N, 3); ``workspace``: ``min_m``/``max_m`` (inf for an open side) ->
    (N,). A straight segment between samples leaves a convex box no farther than its ends."""
    p = np.asarray(path_m, float)
    lo = np.asarray(workspace.min_m, float)
    hi = np.asarray(workspace.max_m, float)
    over = np.maximum(np.maximum(lo - p, p - hi), 0.0)  # (S+1, N, 3)
    return over.max(axis=(0, 2)) if p.size else np.zeros(p.shape[1])


@dataclass
class Referee:
    """Accumulates the fleet's closest approaches over consecutive pieces of its true path.

    Feed it :meth:`observe` with each new piece (the first row of a piece should be the
    last row of the previous one, so no interval between pieces goes unjudged). ``D_m``
    is the safety distance: an interval in which a pair, or a vehicle and a post, came
    closer than D counts as a violation."""

    n: int  #: vehicles
    D_m: float
    obstacles: tuple = ()
    workspace: object | None = None  #: a Workspace, or None when the room is open
    min_pair_m: float = float("inf")  #: closest horizontal pair distance seen
    min_clearance_m: float = float("inf")  #: closest horizontal distance to a post's surface
    max_excursion_m: float = 0.0  #: farthest any vehicle went outside the workspace
    violations: int = 0  #: observed pieces in which a pair or a vehicle and a post came closer than D
    violation_segments: int = 0  #: straight segments (sample to sample) with such an approach
    closest_pair: tuple[int, int] | None = None  #: indices of the pair at min_pair_m
    last_excursion_m: float = 0.0  #: how far outside the workspace the last piece went
    pair_min_m: np.ndarray = field(init=False)  #: (N, N) per-pair minimum so far

    def __post_init__(self) -> None:
        self.pair_min_m = np.full((self.n, self.n), np.inf)

    def observe(self, path_m: np.ndarray) -> tuple[float, float]:
        """Judge one piece of path, (S+1, N, 3). Returns this piece's (closest pair,
        closest post clearance), inf where there is none."""
        pair, clear, worst = path_minima(path_m, self.obstacles)
        self.violation_segments += int((worst < self.D_m).sum())
        self.pair_min_m = np.minimum(self.pair_min_m, pair)
        dmin = float(pair.min()) if self.n >= 2 else float("inf")
        cmin = float(clear.min()) if clear.size else float("inf")
        if dmin < self.min_pair_m:
            self.min_pair_m = dmin
            i, j = np.unravel_index(int(np.argmin(pair)), pair.shape)
            self.closest_pair = (int(min(i, j)), int(max(i, j)))
        self.min_clearance_m = min(self.min_clearance_m, cmin)
        if self.workspace is not None:
            self.last_excursion_m = float(workspace_excursion_m(path_m, self.workspace).max())
            self.max_excursion_m = max(self.max_excursion_m, self.last_excursion_m)
        if dmin < self.D_m or cmin < self.D_m:
            self.violations += 1
        return dmin, cmin


class StreamReferee:
    """The referee of a live fleet: judges the vehicles' own truth streams (each vehicle
    process publishes its true pose at >= 100 Hz, unsynchronised), not what the daemons
    publish.

    Each vehicle's samples are joined by straight lines and read off on one common grid of
    ``grid_s``; consecutive grid rows are judged by :class:`Referee` (exact closest
    approach of straight pieces). A grid finer than the samples adds nothing the lines do
    not hold; one of 5 ms under 100 Hz samples keeps every sample's corner within a
    grid step. The grid advances to the oldest newest sample of the vehicles that are
    streaming: nothing is judged before every vehicle has said where it was. A vehicle
    whose stream falls more than ``gap_s`` behind the others is judged at its last sample
    meanwhile and counted in :attr:`gaps` (the referee's own view has a hole there).

    Only the flight is judged: from ``start_s`` (None: the first instant every vehicle has
    a sample; ``math.inf``: not yet, until :attr:`start_s` is set) to ``end_s`` (the
    vehicles standing on the ground before take-off, or landing after the stop, are below a
    room's floor and under no controller of ours)."""

    def __init__(self, ids, D_m: float, obstacles=(), workspace=None, *, grid_s: float = 0.005, gap_s: float = 0.5,
                 start_s: float | None = None):
        self.start_s = start_s  #: wall time (s) the judged flight begins (None: the first common sample)
        self.end_s = math.inf  #: wall time (s) it ends
        self.ids = list(ids)
        self._index = {a: i for i, a in enumerate(self.ids)}
        self.grid_s = grid_s
        self.gap_s = gap_s
        self.referee = Referee(len(self.ids), D_m, tuple(obstacles), workspace)
        self._t: list[list[float]] = [[] for _ in self.ids]  # per vehicle, sample times (s, wall clock)
        self._p: list[list[np.ndarray]] = [[] for _ in self.ids]  # and positions (3,) m world ENU
        self._next_s: float | None = None  # the next grid instant to judge
        self._last_row: np.ndarray | None = None  # (N, 3): the grid row judged last
        self.judged_s = 0.0  #: seconds of fleet motion judged so far
        self.samples = 0  #: truth samples taken
        self.gaps: dict[str, int] = {}  #: vehicle -> grid steps it was judged at a stale sample
        self.first_s: float | None = None  #: wall time of the first judged instant

    @property
    def started(self) -> bool:
        return self._next_s is not None

    def silent(self) -> list[str]:
        """Vehicles of which no truth sample has come yet."""
        return [a for a, t in zip(self.ids, self._t) if not t]

    def add(self, agent: str, t_s: float, position_m) -> None:
        i = self._index.get(agent)
        if i is None or not math.isfinite(t_s):
            return
        ts = self._t[i]
        if ts and t_s <= ts[-1]:
            return  # out of order or repeated: the stream is monotonic per vehicle
        ts.append(float(t_s))
        self._p[i].append(np.asarray(position_m, float))
        self.samples += 1

    def advance(self) -> None:
        """Judge every grid instant of the flight that all streaming vehicles have passed."""
        if any(not t for t in self._t):
            return
        if self.start_s is not None and not math.isfinite(self.start_s):  # not flying yet: keep the newest samples only
            for ts, ps in zip(self._t, self._p):
                del ts[:-2]
                del ps[:-2]
            return
        newest = max(t[-1] for t in self._t)
        live = [t[-1] for t in self._t if newest - t[-1] <= self.gap_s]
        ready = min(min(live), self.end_s)
        if self._next_s is None:
            self._next_s = max(max(t[0] for t in self._t), self.start_s or -math.inf)
            self.first_s = self._next_s
        if ready < self._next_s:
            return
        m = int(math.floor((ready - self._next_s) / self.grid_s + 1e-9)) + 1
        grid = self._next_s + self.grid_s * np.arange(m)
        rows = np.empty((m, len(self.ids), 3))
        for i, (ts, ps) in enumerate(zip(self._t, self._p)):
            t = np.asarray(ts)
            p = np.asarray(ps)
            late = grid > t[-1]
            if late.any():
                self.gaps[self.ids[i]] = self.gaps.get(self.ids[i], 0) + int(late.sum())
            for ax in range(3):
                rows[:, i, ax] = np.interp(grid, t, p[:, ax])  # held at the ends
        path = rows if self._last_row is None else np.concatenate([self._last_row[None], rows])
        self.referee.observe(path)
        self._last_row = rows[-1]
        self.judged_s = float(grid[-1] - self.first_s)
        self._next_s = float(grid[-1] + self.grid_s)
        for i, ts in enumerate(self._t):  # keep what the next piece needs: samples from the last judged instant on
            keep = max(0, int(np.searchsorted(ts, grid[-1], side="right")) - 1)
            if keep:
                del ts[:keep]
                del self._p[i][:keep]

    def snapshot(self) -> dict:
        r = self.referee
        fin = lambda v: None if not math.isfinite(v) else round(v, 4)  # noqa: E731 - JSON has no infinity
        pair = None if r.closest_pair is None else [self.ids[r.closest_pair[0]], self.ids[r.closest_pair[1]]]
        return {
            "truth_judged_s": round(self.judged_s, 3),
            "truth_samples": self.samples,
            "min_distance_continuous_m": fin(r.min_pair_m) if self.started else None,
            "closest_pair_continuous": pair,
            "min_obstacle_clearance_continuous_m": fin(r.min_clearance_m) if self.started else None,
            "workspace_excursion_continuous_m": round(r.max_excursion_m, 4) if self.started else None,
            "violation_s_continuous": round(r.violation_segments * self.grid_s, 3),
            "truth_silent": self.silent(),
            "truth_gap_steps": dict(self.gaps),
        }
