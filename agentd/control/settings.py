"""Typed, frozen settings of one agent's MPC, validated when built.

Every field has a unit. The same objects are built by the mission loader for the batch
simulator and for the daemon, so both run the very same controller. Field names here are
the keys of the mission file's tables: ``[controller]``, ``[controller.adaptive_beta]``,
``[controller.solver]``, ``[avoidance]``, ``[connectivity]``, ``[workspace]``,
``[[obstacles]]``. An :class:`InvalidSettings` names the field that is wrong.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

from .backends import BACKEND_MODULES, installed_backends
from .errors import InvalidSettings

Architecture = Literal["decentralized", "distributed"]
Reference = Literal["local_consensus", "predefined_path"]
NeighborPrediction = Literal["shifted_plan", "constant_input"]
Mode = Literal["none", "hard", "soft", "both"]
HardForm = Literal["planes", "average", "per_step"]
HardShape = Literal["squared", "tangent"]
Linearization = Literal["zero", "shifted_plan"]
AvoidWhom = Literal["heard", "neighbors"]

Vec3 = tuple[float, float, float]


def _choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise InvalidSettings(name, f"must be one of {', '.join(allowed)}; got {value!r}")


def _positive(name: str, value: float, *, allow_zero: bool = False) -> None:
    ok = math.isfinite(value) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        raise InvalidSettings(name, f"must be a finite number {'>= 0' if allow_zero else '> 0'}; got {value!r}")


def _vec3(name: str, value: Vec3, *, allow_inf: bool = False) -> None:
    if len(value) != 3:
        raise InvalidSettings(name, f"must have 3 components (x, y, z); got {len(value)}")
    for c in value:
        if math.isnan(c) or (not allow_inf and math.isinf(c)):
            raise InvalidSettings(name, f"components must be finite numbers; got {value!r}")


@dataclass(frozen=True)
class AdaptiveBeta:
    """Adaptive tracking weight (thesis 5.1).

    beta(e) = beta_max - (beta_max - beta_min) * e / e_r for e < e_r, beta_min otherwise,
    where e = ||z_i - q_i|| (m) is the agent's local consensus error at the current tick.
    """

    enabled: bool = False
    beta_min: float = 20.0  #: weight far from the formation (1/m^2 cost units)
    beta_max: float = 100.0  #: weight at the formation
    e_r: float = 3.0  #: error level (m) at and beyond which beta = beta_min

    def __post_init__(self) -> None:
        _positive("controller.adaptive_beta.beta_min", self.beta_min)
        _positive("controller.adaptive_beta.beta_max", self.beta_max)
        _positive("controller.adaptive_beta.e_r", self.e_r)
        if self.beta_max < self.beta_min:
            raise InvalidSettings("controller.adaptive_beta.beta_max", "must be >= beta_min")

    def beta(self, error_m: float) -> float:
        if error_m >= self.e_r:
            return self.beta_min
        return self.beta_max - (self.beta_max - self.beta_min) * error_m / self.e_r


@dataclass(frozen=True)
class SolverSettings:
    """The QP solver, its options, and the exact-penalty weight of the slack variables."""

    eps_abs: float = 1e-4  #: absolute tolerance (OSQP; ProxQP and PIQP take it too)
    eps_rel: float = 1e-4  #: relative tolerance (OSQP; ProxQP and PIQP take it too)
    max_iter: int = 4000  #: iteration limit per solve (in the backend's own iterations)
    check_termination: int = 5  #: OSQP checks convergence every this many iterations
    rho: float = 0.1  #: OSQP's initial ADMM step (adapted during the solve)
    alpha: float = 1.6  #: OSQP's relaxation parameter, in (0, 2)
    time_limit_s: float = 0.0  #: wall-clock limit per solve (s; OSQP and DAQP only); 0 = none
    slack_weight: float = 1e3  #: L1 penalty per unit of slack (rows and cost are normalised)
    accept_inaccurate: bool = True  #: use a "solved inaccurate" result instead of braking
    accept_residual: float = 1e-2  #: use an iteration/time-limited iterate whose primal residual is below this (normalised rows, ~m); else brake
    #: QP solver: osqp (ADMM, sparse), daqp (dual active set, dense), proxsuite (ProxQP,
    #: dense), piqp (proximal interior point, dense); see agentd.control.qp. Must be installed
    backend: str = "daqp"

    def __post_init__(self) -> None:
        installed = installed_backends()
        if not isinstance(self.backend, str) or self.backend not in BACKEND_MODULES:
            raise InvalidSettings("controller.solver.backend",
                                  f"must be one of {', '.join(BACKEND_MODULES)} (installed here: {', '.join(installed)}); got {self.backend!r}")
        if self.backend not in installed:
            raise InvalidSettings("controller.solver.backend",
                                  f"{self.backend!r} is not installed here (pip install {BACKEND_MODULES[self.backend]}); "
                                  f"installed: {', '.join(installed)}")
        _positive("controller.solver.eps_abs", self.eps_abs)
        _positive("controller.solver.eps_rel", self.eps_rel, allow_zero=True)
        if self.max_iter < 1:
            raise InvalidSettings("controller.solver.max_iter", "must be >= 1")
        if self.check_termination < 1:
            raise InvalidSettings("controller.solver.check_termination", "must be >= 1")
        _positive("controller.solver.rho", self.rho)
        if not 0 < self.alpha < 2:
            raise InvalidSettings("controller.solver.alpha", f"must be in (0, 2); got {self.alpha!r}")
        _positive("controller.solver.time_limit_s", self.time_limit_s, allow_zero=True)
        _positive("controller.solver.slack_weight", self.slack_weight)
        _positive("controller.solver.accept_residual", self.accept_residual, allow_zero=True)


@dataclass(frozen=True)
class ControllerSettings:
    """The MPC of one agent: model, horizons, cost and input bounds."""

    T: float = 0.1  #: sampling period (s)
    Hp: int = 15  #: prediction horizon (steps)
    Hu: int = 10  #: control horizon (steps), 1 <= Hu <= Hp
    Hw: int = 1  #: first predicted step entering the tracking cost, 1 <= Hw <= Hp
    architecture: Architecture = "distributed"
    reference: Reference = "local_consensus"
    neighbor_prediction: NeighborPrediction = "shifted_plan"
    beta: float = 0.0  #: tracking weight (used when adaptive_beta is off); 0 with gamma 0 = from convergence_time_s
    gamma: float = 0.0  #: input weight (s^2/m^2 cost units); 0 with beta 0 = from convergence_time_s
    #: with beta = gamma = 0: the time constant (s) of the unconstrained closed loop, u(k) = -e(k)/tau, whatever T, Hp, Hu
    convergence_time_s: float = 0.5
    u_min: Vec3 = (-1.0, -1.0, -1.0)  #: lower input bound, world ENU (m/s)
    u_max: Vec3 = (1.0, 1.0, 1.0)  #: upper input bound, world ENU (m/s)
    #: move suppression: the cost weighs the command's change as the tracking error times
    #: (smoothing_s^2 / T)^2 per step (a continuous-time weight, the same at any T); 0 = none
    smoothing_s: float = 0.3
    a_max: float = 0.0  #: largest change of the input per second on every axis (m/s^2); 0 = none (a kinematic point)
    #: with a_max = 0: the bound used once the prediction model has a velocity lag (set in
    #: velocity_tau_s or learned), the acceleration of the quadrotor class (m/s^2); 0 = none
    vehicle_a_max: float = 5.0
    #: the vehicle's velocity follows the command as a first-order lag of this time constant (s) in the
    #: prediction model; 0 = at once (the thesis's single integrator)
    velocity_tau_s: float = 0.0
    #: learn the vehicle's velocity response online from the measured velocity: two lags in
    #: cascade, the command's (0 .. 0.4 s) and the velocity's (0 .. 1 s), the best of a grid
    #: of candidates over about 5 s (agentd/control/lag.py); velocity_tau_s is the start
    identify_velocity_lag: bool = True
    adaptive_beta: AdaptiveBeta = field(default_factory=AdaptiveBeta)
    solver: SolverSettings = field(default_factory=SolverSettings)
    #: not a mission key: set by :class:`MpcSettings` when beta and gamma came from
    #: convergence_time_s (then the controller solves beta again for its share of the
    #: consensus reference); 0 = the user's own beta and gamma
    weights_tau_s: float = field(default=0.0, metadata={"internal": True})

    def __post_init__(self) -> None:
        _positive("controller.T", self.T)
        for name in ("Hp", "Hu", "Hw"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise InvalidSettings(f"controller.{name}", f"must be an integer >= 1; got {v!r}")
        if self.Hu > self.Hp:
            raise InvalidSettings("controller.Hu", f"must be <= Hp ({self.Hp}); got {self.Hu}")
        if self.Hw > self.Hp:
            raise InvalidSettings("controller.Hw", f"must be <= Hp ({self.Hp}); got {self.Hw}")
        _choice("controller.architecture", self.architecture, ("decentralized", "distributed"))
        _choice("controller.reference", self.reference, ("local_consensus", "predefined_path"))
        _choice("controller.neighbor_prediction", self.neighbor_prediction, ("shifted_plan", "constant_input"))
        _positive("controller.beta", self.beta, allow_zero=True)
        _positive("controller.gamma", self.gamma, allow_zero=True)
        _positive("controller.convergence_time_s", self.convergence_time_s)
        _positive("controller.velocity_tau_s", self.velocity_tau_s, allow_zero=True)
        _positive("controller.a_max", self.a_max, allow_zero=True)
        _positive("controller.vehicle_a_max", self.vehicle_a_max, allow_zero=True)
        _positive("controller.smoothing_s", self.smoothing_s, allow_zero=True)
        if not isinstance(self.identify_velocity_lag, bool):
            raise InvalidSettings("controller.identify_velocity_lag", f"must be true or false; got {self.identify_velocity_lag!r}")
        if (self.beta == 0) != (self.gamma == 0):  # one given: the other keeps its old default, 1
            object.__setattr__(self, "beta" if self.beta == 0 else "gamma", 1.0)
        _vec3("controller.u_min", self.u_min)
        _vec3("controller.u_max", self.u_max)
        for a in range(3):
            if not self.u_min[a] < self.u_max[a]:
                raise InvalidSettings("controller.u_max", f"must be > u_min on every axis; got {self.u_min} .. {self.u_max}")


@dataclass(frozen=True)
class AvoidanceSettings:
    """Collision avoidance among agents and with fixed cylinders, horizontal (x, y)."""

    mode: Mode = "hard"  #: none | hard (constraint rows) | soft (penalty) | both
    D: float = 0.5  #: safety distance (m) between agent centres; to an obstacle's surface
    #: planes: separating half-planes at every step, safe by construction (docs/safety.md);
    #: per_step: the thesis's linearised rows at hard_steps steps; average: one averaged over Hp (thesis)
    hard_form: HardForm = "planes"
    hard_steps: int = 3  #: per_step only: rows at this many horizon steps (geometric spacing); 0 = all Hp
    hard_shape: HardShape = "squared"  #: thesis's linearised squared distance, or tangent half-space
    linearization: Linearization = "shifted_plan"  #: linearise at the shifted previous plan, or U = 0 (thesis)
    k_d: float = 10.0  #: soft penalty gain (thesis k_d)
    quadratic: bool = False  #: add the PSD rank-one part of the penalty's Hessian (4.14/4.34)
    swirl_deg: float = 0.0  #: turn the soft repulsion this many degrees counter-clockwise (pass on the right; breaks symmetric deadlocks)
    gain_eps: float = 0.02  #: distance (m) below which d - D is clamped for the soft gain
    gain_cap: float = 1e4  #: cap on the soft gain k_rho
    avoid: AvoidWhom = "heard"  #: avoid every agent heard on the bus, or graph neighbours only
    margin: float = 0.0  #: extra distance (m) added to D inside the controller only
    #: planes: bound (m) on each agent's position error as the others see it (estimate vs truth, perception noise)
    buffer_m: float = 0.05
    #: planes: turn every separating plane this many degrees counter-clockwise where the pair has room (pass on the right)
    right_hand_deg: float = 20.0
    #: planes: an agent whose error has not fallen by 5 % (or 1 cm) for this long while a plane holds it back
    #: steers for a sub-goal on the right of that plane for as long again (s; 0 = never)
    deadlock_s: float = 1.0
    #: planes: neighbour slots in each agent's QP, filled every step with the nearest neighbours in reach
    #: (0 = one for every other agent). Fewer than the fleet bounds how far a plan may move per tick
    #: (docs/safety.md, "Neighbour slots"); below the fewest D allows, the mission is refused
    neighbor_slots: int = 0

    def __post_init__(self) -> None:
        _choice("avoidance.mode", self.mode, ("none", "hard", "soft", "both"))
        if not isinstance(self.neighbor_slots, int) or isinstance(self.neighbor_slots, bool) or self.neighbor_slots < 0:
            raise InvalidSettings("avoidance.neighbor_slots", f"must be an integer >= 0; got {self.neighbor_slots!r}")
        _positive("avoidance.D", self.D)
        _choice("avoidance.hard_form", self.hard_form, ("planes", "average", "per_step"))
        if not isinstance(self.hard_steps, int) or isinstance(self.hard_steps, bool) or self.hard_steps < 0:
            raise InvalidSettings("avoidance.hard_steps", f"must be an integer >= 0; got {self.hard_steps!r}")
        _choice("avoidance.hard_shape", self.hard_shape, ("squared", "tangent"))
        _choice("avoidance.linearization", self.linearization, ("zero", "shifted_plan"))
        _positive("avoidance.k_d", self.k_d, allow_zero=True)
        if not (math.isfinite(self.swirl_deg) and -90.0 < self.swirl_deg < 90.0):
            raise InvalidSettings("avoidance.swirl_deg", f"must be in (-90, 90) degrees; got {self.swirl_deg!r}")
        _positive("avoidance.gain_eps", self.gain_eps)
        _positive("avoidance.gain_cap", self.gain_cap)
        _choice("avoidance.avoid", self.avoid, ("heard", "neighbors"))
        _positive("avoidance.margin", self.margin, allow_zero=True)
        _positive("avoidance.buffer_m", self.buffer_m, allow_zero=True)
        _positive("avoidance.deadlock_s", self.deadlock_s, allow_zero=True)
        if not (math.isfinite(self.right_hand_deg) and 0.0 <= self.right_hand_deg < 90.0):
            raise InvalidSettings("avoidance.right_hand_deg", f"must be in [0, 90) degrees; got {self.right_hand_deg!r}")

    @property
    def planes(self) -> bool:
        """Separating half-planes (the rows every predicted step must satisfy) are in the problem."""
        return self.hard and self.hard_form == "planes"

    @property
    def hard(self) -> bool:
        return self.mode in ("hard", "both")

    @property
    def soft(self) -> bool:
        return self.mode in ("soft", "both")


@dataclass(frozen=True)
class ConnectivitySettings:
    """Connectivity maintenance between graph neighbours, full 3D distance."""

    mode: Mode = "none"  #: none | hard | soft | both
    E: float = 2.25  #: maximum distance (m) between graph neighbours
    k_c: float = 1.0  #: soft penalty gain (thesis k_c)
    quadratic: bool = False  #: add the PSD rank-one part of the penalty's Hessian (4.19/4.39)
    gain_eps: float = 0.02  #: distance (m) below which E - d is clamped for the soft gain
    gain_cap: float = 1e4  #: cap on |k_tau|

    def __post_init__(self) -> None:
        _choice("connectivity.mode", self.mode, ("none", "hard", "soft", "both"))
        _positive("connectivity.E", self.E)
        _positive("connectivity.k_c", self.k_c, allow_zero=True)
        _positive("connectivity.gain_eps", self.gain_eps)
        _positive("connectivity.gain_cap", self.gain_cap)

    @property
    def hard(self) -> bool:
        return self.mode in ("hard", "both")

    @property
    def soft(self) -> bool:
        return self.mode in ("soft", "both")


@dataclass(frozen=True)
class Workspace:
    """Axis-aligned room (world ENU, m) that every predicted position must stay in.

    Use -inf / inf for an unbounded side. Hard constraint (with a slack, like every
    safety row, so that the QP stays feasible if the agent is already outside).
    """

    min_m: Vec3 = (-math.inf, -math.inf, -math.inf)
    max_m: Vec3 = (math.inf, math.inf, math.inf)

    def __post_init__(self) -> None:
        _vec3("workspace.min", self.min_m, allow_inf=True)
        _vec3("workspace.max", self.max_m, allow_inf=True)
        for a in range(3):
            if not self.min_m[a] < self.max_m[a]:
                raise InvalidSettings("workspace.max", f"must be > workspace.min on every axis; got {self.min_m} .. {self.max_m}")

    @property
    def bounded(self) -> bool:
        return any(math.isfinite(v) for v in (*self.min_m, *self.max_m))


@dataclass(frozen=True)
class Obstacle:
    """A fixed vertical cylinder of infinite height (a post or a column)."""

    center_xy_m: tuple[float, float]
    radius_m: float = 0.0  #: the agent keeps D from the cylinder's surface

    def __post_init__(self) -> None:
        if len(self.center_xy_m) != 2 or not all(math.isfinite(c) for c in self.center_xy_m):
            raise InvalidSettings("obstacles.center", f"must be 2 finite numbers (x, y); got {self.center_xy_m!r}")
        _positive("obstacles.radius", self.radius_m, allow_zero=True)


@dataclass(frozen=True)
class MpcSettings:
    """Everything one agent's controller needs, shared by every agent of a mission."""

    controller: ControllerSettings = field(default_factory=ControllerSettings)
    avoidance: AvoidanceSettings = field(default_factory=AvoidanceSettings)
    connectivity: ConnectivitySettings = field(default_factory=ConnectivitySettings)
    workspace: Workspace = field(default_factory=Workspace)
    obstacles: tuple[Obstacle, ...] = ()

    def __post_init__(self) -> None:
        c = self.controller
        if self.avoidance.planes and c.Hu < 2:
            raise InvalidSettings("controller.Hu", "must be >= 2 with avoidance.hard_form = planes (its plans end at rest)")
        if c.beta == 0 and c.gamma == 0:
            from .tuning import weights_for_time_constant

            beta = weights_for_time_constant(c.T, c.Hp, c.Hu, c.Hw, c.convergence_time_s, at_rest=self.avoidance.planes)
            object.__setattr__(self, "controller", replace(c, beta=beta, gamma=1.0, weights_tau_s=c.convergence_time_s))
        if self.connectivity.mode != "none" and not self.avoidance.D < self.connectivity.E:
            raise InvalidSettings("connectivity.E", f"must be > avoidance.D ({self.avoidance.D}); got {self.connectivity.E}")
