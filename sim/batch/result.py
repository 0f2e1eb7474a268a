"""What one simulated trial produced: trajectories, commands and safety figures.

Arrays are indexed by step k (0 = initial state) and agent n in the mission's order.
Everything is world ENU, metres and seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agentd.control.settings import Obstacle, Workspace


def pairwise_horizontal_distances(positions_m: np.ndarray) -> np.ndarray:
    """Horizontal (x, y) distance of every agent pair.

    positions_m: (K, N, 3) -> (K, N, N), symmetric with zeros on the diagonal.
    """
    xy = positions_m[..., :2]
    diff = xy[:, :, None, :] - xy[:, None, :, :]
    return np.linalg.norm(diff, axis=-1)


def pairwise_distances_3d(positions_m: np.ndarray) -> np.ndarray:
    """Full 3D distance of every agent pair: (K, N, 3) -> (K, N, N)."""
    diff = positions_m[:, :, None, :] - positions_m[:, None, :, :]
    return np.linalg.norm(diff, axis=-1)


def obstacle_clearances(positions_m: np.ndarray, obstacles: tuple[Obstacle, ...]) -> np.ndarray:
    """Horizontal distance from each agent to each cylinder's surface: (K, N, 3) -> (K, N, M)."""
    if not obstacles:
        return np.zeros(positions_m.shape[:2] + (0,))
    centers = np.array([o.center_xy_m for o in obstacles])  # (M, 2)
    radii = np.array([o.radius_m for o in obstacles])  # (M,)
    d = np.linalg.norm(positions_m[:, :, None, :2] - centers[None, None], axis=-1)
    return d - radii


def formation_errors(positions_m: np.ndarray, offsets_m: np.ndarray) -> np.ndarray:
    """Largest pairwise distance between virtual agents z_i = x_i - d_i at each step.

    positions_m: (K, N, 3), offsets_m: (N, 3), or (K, N, 3) for offsets that turn with a
    moving formation's heading -> (K,). Zero exactly when the agents are in formation (up
    to a common translation).
    """
    z = positions_m - (offsets_m[None] if offsets_m.ndim == 2 else offsets_m)
    if z.shape[1] < 2:
        return np.zeros(z.shape[0])
    return pairwise_distances_3d(z).max(axis=(1, 2))


@dataclass
class TrialResult:
    """One run of a mission in the batch simulator."""

    mission: str
    ids: tuple[str, ...]
    T_s: float  #: sampling period (s)
    positions_m: np.ndarray  #: (K+1, N, 3) true positions, world ENU
    commands_m_s: np.ndarray  #: (K, N, 3) velocity commands applied
    offsets_m: np.ndarray  #: (N, 3) formation offsets d_i
    listens_to: tuple[tuple[int, ...], ...]  #: for each agent, the indices it listens to
    controlled: tuple[bool, ...]
    obstacles: tuple[Obstacle, ...]
    D_m: float  #: safety distance
    E_m: float | None  #: connectivity distance, None when connectivity is off
    tolerance_m: float  #: formation error below which the formation counts as reached
    formation_error_m: np.ndarray  #: (K+1,)
    reached_step: int | None  #: first step with formation error <= tolerance
    fallbacks: np.ndarray  #: (K, N) bool, the controller braked instead of using a solve
    slack_active: np.ndarray  #: (K, N) bool, some safety row needed its slack
    tick_time_s: np.ndarray  #: (K, N) controller time per tick (assemble + solve)
    solve_time_s: np.ndarray  #: (K, N) OSQP's own run time
    velocities_m_s: np.ndarray | None = None  #: (K+1, N, 3) true velocities, world ENU
    plant: str = "kinematic"  #: what the agents flew (sim.plants.PLANTS)
    fault_end_step: int = 0  #: the step the mission's last timed fault ends at; the formation counts from there
    messages_sent: int | None = None  #: neighbour messages offered to the faulty links (None: no faults)
    messages_dropped: int | None = None  #: of those, dropped by loss or partition
    workspace: Workspace | None = None  #: the room the agents must stay in (None: open)
    settle_steps: int = 0  #: steps flown on after first reaching the formation (they count)
    start_step: int = 0  #: the step the flight starts at (a recording's idle ticks before it); steps count from there
    pair_min_between_m: np.ndarray | None = None  #: (K,) closest horizontal pair over [k, k+1], true motion
    clearance_min_between_m: np.ndarray | None = None  #: (K,) closest approach to a post's surface over [k, k+1]
    excursion_between_m: np.ndarray | None = None  #: (K,) farthest outside the workspace over [k, k+1] (0 inside)
    reference_m: np.ndarray | None = None  #: (K+1, 3) the moving formation reference p(k), world ENU (None: no path)
    heading_rad: np.ndarray | None = None  #: (K+1,) its heading theta(k), the offsets turned about z by it
    moving: np.ndarray | None = None  #: (K+1,) bool: the reference moves at step k
    path_trackers: tuple[bool, ...] = ()  #: per agent: its consensus tracks the path (a leader)
    #: (K+1, N, 3) the offsets of each step, turned by the heading, when they change along the path (None: offsets_m)
    offsets_by_step_m: np.ndarray | None = None
    held_step: int | None = None  #: a path-tracking agent could not follow: the fleet held from this step on
    held_reason: str | None = None  #: and why
    #: what a controller told at the end: its plans too short for the model it learned
    #: (agentd.control.mpc.AgentController.horizon_caveat; the first agent's that has one)
    horizon_caveat: str | None = None

    def slots_m(self) -> np.ndarray | None:
        """(K+1, N, 3): each agent's slot p(k) + R(theta(k)) d_i on the moving reference (None: no path)."""
        if self.reference_m is None:
            return None
        if self.offsets_by_step_m is not None:
            return self.reference_m[:, None, :] + self.offsets_by_step_m
        from agentd.control.path import rotate_offsets

        return self.reference_m[:, None, :] + rotate_offsets(self.offsets_m, self.heading_rad[:, None])

    @property
    def steps(self) -> int:
        return int(self.commands_m_s.shape[0])

    def pair_distances_m(self) -> np.ndarray:
        """(K+1, N, N) horizontal pairwise distances (the avoidance metric)."""
        return pairwise_horizontal_distances(self.positions_m)

    def obstacle_clearances_m(self) -> np.ndarray:
        """(K+1, N, M) horizontal distance to each obstacle's surface."""
        return obstacle_clearances(self.positions_m, self.obstacles)

    def min_pair_distance_m(self) -> float:
        n = len(self.ids)
        if n < 2:
            return float("inf")
        d = self.pair_distances_m()
        iu = np.triu_indices(n, 1)
        return float(d[:, iu[0], iu[1]].min())

    def min_obstacle_clearance_m(self) -> float:
        c = self.obstacle_clearances_m()
        return float(c.min()) if c.size else float("inf")

    def violation_steps(self) -> int:
        """Ticks where some pair is closer than D or some agent is within D of an obstacle."""
        return int(self.violation_mask().sum())

    def violation_mask(self) -> np.ndarray:
        """(K+1,) bool: at tick k some pair is closer than D or some agent within D of a post."""
        n = len(self.ids)
        bad = np.zeros(self.positions_m.shape[0], dtype=bool)
        if n >= 2:
            d = self.pair_distances_m()
            iu = np.triu_indices(n, 1)
            bad |= (d[:, iu[0], iu[1]] < self.D_m).any(axis=1)
        c = self.obstacle_clearances_m()
        if c.size:
            bad |= (c < self.D_m).reshape(c.shape[0], -1).any(axis=1)
        return bad

    # ---- the referee's figures on the true motion between ticks (None: not judged)
    def continuous_violation_mask(self) -> np.ndarray | None:
        """(K,) bool: over [k, k+1] some pair came closer than D, or an agent within D of a post."""
        if self.pair_min_between_m is None:
            return None
        return (self.pair_min_between_m < self.D_m) | (self.clearance_min_between_m < self.D_m)

    def min_pair_distance_continuous_m(self) -> float | None:
        if self.pair_min_between_m is None:
            return None
        return float(self.pair_min_between_m.min()) if self.pair_min_between_m.size else float("inf")

    def min_obstacle_clearance_continuous_m(self) -> float | None:
        if self.clearance_min_between_m is None:
            return None
        return float(self.clearance_min_between_m.min()) if self.clearance_min_between_m.size else float("inf")

    def violation_steps_continuous(self) -> int | None:
        """Intervals [k, k+1] in which the true motion came closer than D (pairs or posts)."""
        m = self.continuous_violation_mask()
        return None if m is None else int(m.sum())

    def workspace_excursion_m(self) -> float:
        """Farthest (m) an agent was outside the workspace at a tick (0 inside or open room)."""
        if self.workspace is None:
            return 0.0
        lo = np.asarray(self.workspace.min_m, float)
        hi = np.asarray(self.workspace.max_m, float)
        return float(np.maximum(np.maximum(lo - self.positions_m, self.positions_m - hi), 0.0).max())

    def workspace_excursion_continuous_m(self) -> float | None:
        if self.excursion_between_m is None:
            return None
        return float(self.excursion_between_m.max()) if self.excursion_between_m.size else 0.0

    def violation_steps_after_formation(self) -> int | None:
        """Violations (ticks, or intervals on the true motion where judged) after the formation
        was first reached: the settle period. None when it was never reached."""
        if self.reached_step is None:
            return None
        m = self.continuous_violation_mask()
        if m is None:
            m = self.violation_mask()
        return int(m[self.reached_step:].sum())

    def connectivity_violation_steps(self) -> int:
        """Steps where some graph edge is longer than E (3D); 0 when connectivity is off."""
        if self.E_m is None:
            return 0
        d = pairwise_distances_3d(self.positions_m)
        bad = np.zeros(d.shape[0], dtype=bool)
        for i, nbrs in enumerate(self.listens_to):
            for j in nbrs:
                bad |= d[:, i, j] > self.E_m
        return int(bad.sum())
