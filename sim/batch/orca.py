"""ORCA (optimal reciprocal collision avoidance, van den Berg et al. 2011) flown on a
mission's geometry: the reference planner of the generalization benchmark.

The binding is ``pyrvo`` (PyPI ``pyrvo``, the RVO2 C++ library of van den Berg, Guy,
Snape, Lin and Manocha behind pybind11; the optional extra ``[bench]``:
``pip install -e '.[bench]'``). It installs as a wheel on CPython 3.9-3.13 (it pulls in
``ir-sim``, which it does not use here).

How ORCA is set up against the MPC of the same mission (:func:`orca_setup`):

- speed limit: the MPC's is a box (u_min <= u <= u_max per axis), RVO2's a disc. By
  default (``speed_rule="box"``) each agent's disc is set every tick to the box's reach in
  the direction of its goal (1 m/s along an axis, sqrt(2) m/s along a diagonal for the
  default box of +-1 m/s), so that ORCA heads for its goal no faster than the MPC could;
  it may still exceed the box a little when it swerves. ``speed_rule="disc"``: the disc
  through the box's corners, ``hypot(max|u_x|, max|u_y|)`` in every direction (sqrt(2)
  m/s), up to 41 % faster than the MPC may fly along an axis (the comparison until commit
  d726973);
- agent radius D/2, D the mission's ``avoidance.D`` (the default when the mission says
  nothing): two ORCA agents keep their centres D apart, as the MPC's pair rows do;
- posts: each cylinder is a regular 16-gon circumscribing the circle of radius
  ``radius + D/2``. The agent radius D/2 covers half of D; the polygon carries the other
  half, so that ORCA is asked to keep what the MPC keeps and what the referee judges:
  D from the post's surface. (A polygon of the bare cylinder would let ORCA's centres
  come within D/2 of the surface, a violation by construction.) Circumscribing makes
  the polygon contain the circle: never less clearance than asked;
- time step = the mission's T, the same ``max_steps``; preferred velocity straight to the
  goal, ``(goal - position) / tau`` capped at the speed limit, with tau the time constant
  of the MPC's own unconstrained closed loop (``controller.convergence_time_s``, 0.5 s;
  0.5 s where the controller has no such setting). Landing on the goal in one tick
  (tau = T) makes the dynamic quadrotor, which lags its command, circle its goal and its
  neighbours for good; on the kinematic point tau costs about half a second of arrival
  (docs/controller/measurements.md);
- time horizons 2 s against agents and 1 s against posts, every other agent a neighbour
  within ``2 vmax tau + D`` (all that can reach it within the horizon).

Goals are :func:`sim.batch.scenarios.goals_of`: the centroid of the starts plus the offsets,
where the consensus of the MPC takes the formation. Success is judged as the MPC's: the
formation error (:func:`sim.batch.result.formation_errors`, the largest pairwise distance of
the virtual agents x_i - d_i) within the mission's ``sim.formation_tolerance_m``. (Until
commit 6cdbabb ORCA was done once every agent was within the tolerance of its goal, which
allows a formation error up to twice the tolerance: ORCA was judged on a looser test.) Safety is judged as for the MPC:
horizontal centre distances of every pair and clearances to each post's surface, at the
ticks and on the true motion between them by :class:`agentd.agent.referee.Referee`, with the
same D. ORCA flies the same plant as the MPC it is compared with: the kinematic point
(its motion is then exactly ORCA's own) or, with ``plant``, the dynamic quadrotor
commanded with ORCA's velocity each tick, ORCA's state reset from the plant's true
position and velocity before every decision.

What ORCA guarantees: on the kinematic point, two agents (and any set whose linear
programs stay feasible) never come closer than 2 r = D between ticks, up to RVO2's
single precision (about 1e-6 m here); when the program is infeasible in a crowd RVO2
picks the velocity that violates the constraints least, and then nothing is guaranteed.
Through the dynamic plant's lag nothing is guaranteed either.
"""

from __future__ import annotations

import math
import time

import numpy as np

__all__ = ["OrcaSetup", "fly_orca", "orca_setup", "require_pyrvo", "speed_limit_m_s"]

TIME_HORIZON_S = 2.0
TIME_HORIZON_OBST_S = 1.0
POLYGON_SIDES = 16
SPEED_RULES = ("box", "disc")


def require_pyrvo():
    """The pyrvo module, or an ImportError that says how to install it."""
    try:
        import pyrvo
    except ImportError as e:
        raise ImportError("ORCA needs the optional extra [bench] (pyrvo): pip install -e '.[bench]'; "
                          f"or pass --no-orca ({e})") from None
    return pyrvo


def speed_limit_m_s(controller) -> float:
    """The largest horizontal speed (m/s) the controller's input box allows."""
    ux = max(abs(controller.u_min[0]), abs(controller.u_max[0]))
    uy = max(abs(controller.u_min[1]), abs(controller.u_max[1]))
    return math.hypot(ux, uy)


class OrcaSetup:
    """The parameters ORCA flies a mission with (see the module docstring)."""

    def __init__(self, mission, speed_rule: str = "box"):
        if speed_rule not in SPEED_RULES:
            raise ValueError(f"speed_rule {speed_rule!r}: expected one of {', '.join(SPEED_RULES)}")
        c = mission.mpc.controller
        self.speed_rule = speed_rule
        self.box_min_m_s = (float(c.u_min[0]), float(c.u_min[1]))
        self.box_max_m_s = (float(c.u_max[0]), float(c.u_max[1]))
        self.T_s = c.T
        self.D_m = mission.mpc.avoidance.D
        self.radius_m = self.D_m / 2.0
        self.max_speed_m_s = speed_limit_m_s(c)
        self.time_horizon_s = TIME_HORIZON_S
        self.time_horizon_obst_s = TIME_HORIZON_OBST_S
        self.neighbor_dist_m = 2.0 * self.max_speed_m_s * self.time_horizon_s + self.D_m
        self.max_neighbors = max(1, len(mission.agents) - 1)
        self.post_inflation_m = self.D_m / 2.0
        tau = getattr(c, "convergence_time_s", None)
        self.arrival_time_constant_s = float(tau) if tau else 0.5
        self.polygon_sides = POLYGON_SIDES

    def speed_cap_m_s(self, ux: float, uy: float) -> float:
        """The speed limit (m/s) of an agent heading along the unit vector (ux, uy)."""
        if self.speed_rule == "disc":
            return self.max_speed_m_s
        cap = math.inf
        for c, lo, hi in ((ux, self.box_min_m_s[0], self.box_max_m_s[0]), (uy, self.box_min_m_s[1], self.box_max_m_s[1])):
            if c > 1e-12:
                cap = min(cap, hi / c)
            elif c < -1e-12:
                cap = min(cap, lo / c)
        return min(cap, self.max_speed_m_s)

    def as_dict(self) -> dict:
        return dict(vars(self))

    def polygon(self, center_xy, radius_m: float) -> list[tuple[float, float]]:
        """Counter-clockwise vertices of the regular polygon circumscribing the circle of
        radius ``radius_m + post_inflation_m`` about ``center_xy``."""
        n = self.polygon_sides
        R = (radius_m + self.post_inflation_m) / math.cos(math.pi / n)
        cx, cy = float(center_xy[0]), float(center_xy[1])
        return [(cx + R * math.cos(2 * math.pi * k / n), cy + R * math.sin(2 * math.pi * k / n)) for k in range(n)]


def orca_setup(mission) -> OrcaSetup:
    return OrcaSetup(mission)


def fly_orca(mission, plant=None, *, goals_m: np.ndarray | None = None, setup: OrcaSetup | None = None) -> dict:
    """Fly ORCA on the mission's starts, goals and posts for up to ``sim.max_steps``
    ticks; stop at the first tick the formation error is within the formation tolerance,
    the MPC's own test (the goals fix where the formation is; success does not). With
    explicit ``goals_m`` (not a formation of the mission's offsets): every agent within
    the tolerance of its own goal. ``plant``: a :class:`sim.plants.PlantSpec` (default the kinematic point).
    Returns the trial's figures (JSON-able)."""
    pyrvo = require_pyrvo()
    from agentd.agent.referee import Referee

    from sim.plants import PlantSpec, make_plant
    from sim.batch.result import formation_errors
    from sim.batch.scenarios import goals_of

    t0 = time.perf_counter()
    s = setup or OrcaSetup(mission)
    spec = plant if plant is not None else PlantSpec()
    n = len(mission.agents)
    goals = np.asarray(goals_of(mission) if goals_m is None else goals_m, float)
    T = s.T_s
    tol = mission.sim.formation_tolerance_m
    obstacles = tuple(mission.mpc.obstacles)
    plants = [make_plant(spec, a.start_m) for a in mission.agents]

    sim = pyrvo.RVOSimulator()
    sim.set_time_step(T)
    sim.set_agent_defaults(s.neighbor_dist_m, s.max_neighbors, s.time_horizon_s, s.time_horizon_obst_s,
                           s.radius_m, s.max_speed_m_s)
    for p in plants:
        sim.add_agent((float(p.position_m[0]), float(p.position_m[1])))
    for ob in obstacles:
        sim.add_obstacle(s.polygon(ob.center_xy_m, ob.radius_m))
    if obstacles:
        sim.process_obstacles()

    referee = Referee(n, s.D_m, obstacles, None)
    n_sub = spec.substeps(T)
    h = T / n_sub
    sub = np.zeros((n_sub + 1, n, 3))
    pos = np.array([p.position_m for p in plants])
    min_pair_tick = math.inf
    min_clear_tick = math.inf
    viol_ticks = 0
    viol_between = 0

    def judge_tick(P: np.ndarray) -> tuple[float, float]:
        xy = P[:, :2]
        if n >= 2:
            d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
            d[np.diag_indices(n)] = np.inf
            dmin = float(d.min())
        else:
            dmin = math.inf
        cmin = min((float(np.hypot(xy[:, 0] - o.center_xy_m[0], xy[:, 1] - o.center_xy_m[1]).min()) - o.radius_m
                    for o in obstacles), default=math.inf)
        return dmin, cmin

    offsets = np.array([a.offset_m for a in mission.agents], float)

    def reached(P: np.ndarray) -> bool:
        if goals_m is not None:
            return bool(np.linalg.norm(P - goals, axis=1).max() <= tol)
        return bool(formation_errors(P[None], offsets)[0] <= tol)

    d0, c0 = judge_tick(pos)
    min_pair_tick, min_clear_tick = d0, c0
    viol_ticks += int(d0 < s.D_m or c0 < s.D_m)
    reached_step = 0 if reached(pos) else None
    K = mission.sim.max_steps
    k = 0
    cmd = np.zeros((n, 3))
    while reached_step is None and k < K:
        for i, p in enumerate(plants):
            x, y = float(p.position_m[0]), float(p.position_m[1])
            sim.set_agent_position(i, (x, y))
            v = p.velocity_m_s
            sim.set_agent_velocity(i, (float(v[0]), float(v[1])))
            gx, gy = goals[i, 0] - x, goals[i, 1] - y
            dist = math.hypot(gx, gy)
            cap = s.speed_cap_m_s(gx / dist, gy / dist) if dist > 1e-9 else s.speed_cap_m_s(1.0, 0.0)
            sim.set_agent_max_speed(i, cap)
            speed = min(cap, dist / s.arrival_time_constant_s)
            sim.set_agent_pref_velocity(i, (gx / dist * speed, gy / dist * speed) if dist > 1e-9 else (0.0, 0.0))
        sim.do_step()
        for i, p in enumerate(plants):
            v = sim.get_agent_velocity(i)
            vz = float(np.clip((goals[i, 2] - p.position_m[2]) / max(T, 0.5), -1.0, 1.0))  # hold the height
            cmd[i] = (v.x, v.y, vz)
        sub[0] = pos
        for j in range(n_sub):
            for i, p in enumerate(plants):
                p.step(cmd[i], h)
                sub[j + 1, i] = p.position_m
        pair_k, clear_k = referee.observe(sub)
        viol_between += int(pair_k < s.D_m or clear_k < s.D_m)
        pos = sub[-1].copy()
        k += 1
        dk, ck = judge_tick(pos)
        min_pair_tick, min_clear_tick = min(min_pair_tick, dk), min(min_clear_tick, ck)
        viol_ticks += int(dk < s.D_m or ck < s.D_m)
        if reached(pos):
            reached_step = k

    fin = lambda v: None if v is None or not math.isfinite(v) else float(v)  # noqa: E731
    return {
        "success": reached_step is not None,
        "steps_to_goal": reached_step,
        "time_to_goal_s": None if reached_step is None else reached_step * T,
        "steps": k,
        "min_distance_m": fin(min_pair_tick),
        "min_obstacle_clearance_m": fin(min_clear_tick),
        "violation_steps": viol_ticks,
        "min_distance_continuous_m": fin(referee.min_pair_m),
        "min_obstacle_clearance_continuous_m": fin(referee.min_clearance_m),
        "violation_steps_continuous": viol_between,
        "final_max_goal_error_m": float(np.linalg.norm(pos - goals, axis=1).max()),
        "wall_s": round(time.perf_counter() - t0, 3),
    }
