"""The 12-state quadrotor of the thesis (chapter 2.1, after [Sab15]), as pure math.

State (2.1), world ENU (x east, y north, z up), SI units::

    s = (x, y, z, vx, vy, vz, phi, theta, psi, wx, wy, wz)

``phi, theta, psi`` are Z-Y-X Euler angles (R = Rz(psi) Ry(theta) Rx(phi), body to
world; body x forward, y left, z up), ``wx, wy, wz`` the body angular rates. The inputs
are the total thrust u1 (N) and the body torques u2, u3, u4 (N m)::

    p' = v
    v' = R e3 u1 / m - g e3 - c v                               (2.3, 2.4)
    (phi', theta', psi') = E(phi, theta) w                      Euler kinematics
    I w' = tau - w x (I w)                                      Euler's equations

Where we read the thesis differently (docs/controller/thesis.md):

- (2.4) multiplies u2 and u3 by the arm length d, while the rotor map of 2.1 already
  gives them with d in it: the arm would count twice. Here u2..u4 are torques, w' = I^-1
  (tau - w x I w), and the arm enters once, in the mixer.
- The printed rotor map's third row (+, +, +, -) is not an X layout; the mixer here is
  derived from the rotor positions (X layout, rotors at 45, 135, 225, 315 degrees from
  the nose, diagonal pairs spinning the same way), which gives the thesis's +-sqrt(2)/2 d c_T
  entries.

``c`` is an optional linear drag (1/s), 0 in the thesis's model and in both parameter
sets; the Bebop emulator sets it to its own drag. Rotors: thrust c_T w_i^2, reaction torque -+c_Q w_i^2, speeds limited to
[rotor_speed_min, rotor_speed_max]. The rotor speeds are held over each integration step
(the ESC command of a digital flight controller); :func:`rk4_step` integrates one step.
Everything here is scalar Python floats: at 12 states a tuple is several times faster
than numpy arrays, and this runs a thousand times per simulated second per vehicle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from agentd.control.errors import InvalidSettings

__all__ = ["GRAVITY_M_S2", "Mixer", "QuadrotorParams", "VEHICLES", "derivative", "rk4_step", "rk4_step_generic", "rotation_columns"]

GRAVITY_M_S2 = 9.81

State = tuple  # 12 floats, see the module docstring


@dataclass(frozen=True)
class QuadrotorParams:
    """Physical parameters of one vehicle (SI units). Validated when built."""

    name: str
    mass_kg: float
    arm_m: float  #: d, rotor axis to centre of mass
    inertia_kg_m2: tuple[float, float, float]  #: (Ix, Iy, Iz), the diagonal of the inertia matrix
    thrust_coeff_n_s2: float  #: c_T: rotor thrust = c_T w^2 (N / (rad/s)^2)
    drag_coeff_n_m_s2: float  #: c_Q: rotor reaction torque = c_Q w^2 (N m / (rad/s)^2)
    rotor_speed_min_rad_s: float  #: idle speed of a running rotor
    rotor_speed_max_rad_s: float
    linear_drag_1_s: float = 0.0  #: c: v' gets -c v (1/s); 0 in the thesis's model
    gravity_m_s2: float = GRAVITY_M_S2

    def __post_init__(self) -> None:
        def positive(key: str, v) -> None:
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
                raise InvalidSettings(f"vehicle {self.name}: {key}", f"must be a finite number > 0; got {v!r}")

        positive("mass_kg", self.mass_kg)
        positive("arm_m", self.arm_m)
        if len(self.inertia_kg_m2) != 3:
            raise InvalidSettings(f"vehicle {self.name}: inertia_kg_m2", "must be three numbers (Ix, Iy, Iz)")
        for k, v in zip(("Ix", "Iy", "Iz"), self.inertia_kg_m2):
            positive(f"inertia_kg_m2.{k}", v)
        positive("thrust_coeff_n_s2", self.thrust_coeff_n_s2)
        positive("drag_coeff_n_m_s2", self.drag_coeff_n_m_s2)
        positive("rotor_speed_max_rad_s", self.rotor_speed_max_rad_s)
        positive("gravity_m_s2", self.gravity_m_s2)
        c = self.linear_drag_1_s
        if not (isinstance(c, (int, float)) and math.isfinite(c) and c >= 0):
            raise InvalidSettings(f"vehicle {self.name}: linear_drag_1_s", f"must be a finite number >= 0; got {c!r}")
        lo = self.rotor_speed_min_rad_s
        if not (isinstance(lo, (int, float)) and math.isfinite(lo) and 0 <= lo < self.rotor_speed_max_rad_s):
            raise InvalidSettings(f"vehicle {self.name}: rotor_speed_min_rad_s", f"must be in [0, rotor_speed_max_rad_s); got {lo!r}")
        if self.max_thrust_n <= self.mass_kg * self.gravity_m_s2:
            raise InvalidSettings(f"vehicle {self.name}: rotor_speed_max_rad_s", "the rotors cannot lift the vehicle (4 c_T w_max^2 <= m g)")

    @property
    def max_thrust_n(self) -> float:
        return 4.0 * self.thrust_coeff_n_s2 * self.rotor_speed_max_rad_s**2

    @property
    def min_thrust_n(self) -> float:
        return 4.0 * self.thrust_coeff_n_s2 * self.rotor_speed_min_rad_s**2

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        return math.sqrt(self.mass_kg * self.gravity_m_s2 / (4.0 * self.thrust_coeff_n_s2))


#: Parameter sets, by name. Neither is an identified vehicle: they are plausible values
#: for the class (mass and size from the makers' data, inertia of a cross of point
#: masses plus a body, rotor coefficients chosen for the stated hover speed).
VEHICLES: dict[str, QuadrotorParams] = {
    # Parrot Bebop 2: 0.50 kg, about 0.33 m diagonal; hover near 60 % of the top speed,
    # thrust/weight about 2.8.
    "bebop2": QuadrotorParams(
        name="bebop2",
        mass_kg=0.50,
        arm_m=0.12,
        inertia_kg_m2=(2.2e-3, 2.9e-3, 4.8e-3),
        thrust_coeff_n_s2=2.6e-6,
        drag_coeff_n_m_s2=4.2e-8,
        rotor_speed_min_rad_s=100.0,
        rotor_speed_max_rad_s=1150.0,
    ),
    # A generic 1 kg quadrotor (450 mm class): hover near 58 % of the top speed,
    # thrust/weight about 2.9.
    "generic_1kg": QuadrotorParams(
        name="generic_1kg",
        mass_kg=1.0,
        arm_m=0.225,
        inertia_kg_m2=(1.1e-2, 1.1e-2, 2.1e-2),
        thrust_coeff_n_s2=1.1e-5,
        drag_coeff_n_m_s2=1.6e-7,
        rotor_speed_min_rad_s=80.0,
        rotor_speed_max_rad_s=810.0,
    ),
}


class Mixer:
    """Rotor speeds <-> (thrust, torques) for the X layout, with the speed limits.

    Rotor i sits at angle a_i = 45 + 90 (i - 1) degrees from the nose, at distance d;
    rotors 1 and 3 spin counter-clockwise (seen from above), 2 and 4 clockwise. Then
    u1 = c_T sum w^2, tau_x = d c_T sum sin(a_i) w_i^2, tau_y = -d c_T sum cos(a_i) w_i^2,
    tau_z = c_Q (-w1^2 + w2^2 - w3^2 + w4^2)."""

    def __init__(self, p: QuadrotorParams):
        h = math.sqrt(0.5) * p.arm_m * p.thrust_coeff_n_s2
        ct, cq = p.thrust_coeff_n_s2, p.drag_coeff_n_m_s2
        #  sin a = (+, +, -, -), cos a = (+, -, -, +) for a = 45, 135, 225, 315 degrees
        self.forward = (
            (ct, ct, ct, ct),
            (h, h, -h, -h),
            (-h, h, h, -h),
            (-cq, cq, -cq, cq),
        )
        # The inverse has the same pattern: w^2 = 1/4 (u1/ct + tx/h - ty/h - tz/cq) ...
        self._ct, self._h, self._cq = ct, h, cq
        self._w2_min = p.rotor_speed_min_rad_s**2
        self._w2_max = p.rotor_speed_max_rad_s**2

    def rotor_squares(self, u1: float, tx: float, ty: float, tz: float) -> tuple[float, float, float, float]:
        """The squared rotor speeds that give exactly (u1, tau), unclamped."""
        a, b, c, d = u1 / self._ct, tx / self._h, ty / self._h, tz / self._cq
        return (0.25 * (a + b - c - d), 0.25 * (a + b + c + d), 0.25 * (a - b + c - d), 0.25 * (a - b - c + d))

    def saturate(self, u1: float, tx: float, ty: float, tz: float) -> tuple[tuple[float, float, float, float], bool]:
        """What the rotors can give of (u1, tau): the squared speeds, clamped to the limits.

        Priority: thrust and roll/pitch torque first; when a rotor would leave its range
        the yaw torque is dropped before anything is clamped. Returns (u1, tx, ty, tz) as
        applied and whether any limit was hit."""
        lo, hi = self._w2_min, self._w2_max
        w = self.rotor_squares(u1, tx, ty, tz)
        if min(w) >= lo and max(w) <= hi:
            return (u1, tx, ty, tz), False
        w = self.rotor_squares(u1, tx, ty, 0.0)
        w = tuple(min(hi, max(lo, x)) for x in w)
        return self.apply(w), True

    def apply(self, w2: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        """(u1, tx, ty, tz) of these squared rotor speeds."""
        f = self.forward
        return tuple(f[r][0] * w2[0] + f[r][1] * w2[1] + f[r][2] * w2[2] + f[r][3] * w2[3] for r in range(4))


def rotation_columns(phi: float, theta: float, psi: float):
    """The columns r1, r2, r3 of R = Rz(psi) Ry(theta) Rx(phi) (body axes in the world)."""
    sph, cph = math.sin(phi), math.cos(phi)
    sth, cth = math.sin(theta), math.cos(theta)
    sps, cps = math.sin(psi), math.cos(psi)
    r1 = (cps * cth, sps * cth, -sth)
    r2 = (cps * sth * sph - sps * cph, sps * sth * sph + cps * cph, cth * sph)
    r3 = (cps * sth * cph + sps * sph, sps * sth * cph - cps * sph, cth * cph)
    return r1, r2, r3


def derivative(s: State, u: tuple[float, float, float, float], p: QuadrotorParams) -> State:
    """ds/dt of (2.2) at state ``s`` with inputs ``u = (u1, tx, ty, tz)``."""
    _, _, _, vx, vy, vz, ph, th, ps, wx, wy, wz = s
    u1, tx, ty, tz = u
    ix, iy, iz = p.inertia_kg_m2
    sph, cph = math.sin(ph), math.cos(ph)
    sth, cth = math.sin(th), math.cos(th)
    sps, cps = math.sin(ps), math.cos(ps)
    a = u1 / p.mass_kg
    c = p.linear_drag_1_s
    tth = sth / cth
    return (
        vx,
        vy,
        vz,
        a * (cps * sth * cph + sps * sph) - c * vx,
        a * (sps * sth * cph - cps * sph) - c * vy,
        a * cth * cph - p.gravity_m_s2 - c * vz,
        wx + (sph * wy + cph * wz) * tth,
        cph * wy - sph * wz,
        (sph * wy + cph * wz) / cth,
        ((iy - iz) * wy * wz + tx) / ix,
        ((iz - ix) * wx * wz + ty) / iy,
        ((ix - iy) * wx * wy + tz) / iz,
    )


def rk4_step(s: State, u: tuple[float, float, float, float], h: float, p: QuadrotorParams) -> State:
    """One classic Runge-Kutta 4 step of length ``h`` (s) with ``u`` held.

    The same arithmetic as four :func:`derivative` calls, written out: the positions do
    not feed back, so their stages are the stage velocities (a test checks this against
    the generic form); about twice as fast as the generic tuple version."""
    x, y, z, vx, vy, vz, ph, th, ps, wx, wy, wz = s
    u1, tx, ty, tz = u
    ix, iy, iz = p.inertia_kg_m2
    a = u1 / p.mass_kg
    c = p.linear_drag_1_s
    g = p.gravity_m_s2
    kx, ky, kz = (iy - iz) / ix, (iz - ix) / iy, (ix - iy) / iz
    bx, by, bz = tx / ix, ty / iy, tz / iz
    sin, cos = math.sin, math.cos

    def f(vx, vy, vz, ph, th, ps, wx, wy, wz):
        sph, cph = sin(ph), cos(ph)
        sth, cth = sin(th), cos(th)
        sps, cps = sin(ps), cos(ps)
        q = sph * wy + cph * wz
        return (
            a * (cps * sth * cph + sps * sph) - c * vx,
            a * (sps * sth * cph - cps * sph) - c * vy,
            a * cth * cph - g - c * vz,
            wx + q * sth / cth,
            cph * wy - sph * wz,
            q / cth,
            kx * wy * wz + bx,
            ky * wx * wz + by,
            kz * wx * wy + bz,
        )

    hh = 0.5 * h
    a1 = f(vx, vy, vz, ph, th, ps, wx, wy, wz)
    v2 = (vx + hh * a1[0], vy + hh * a1[1], vz + hh * a1[2])
    a2 = f(*v2, ph + hh * a1[3], th + hh * a1[4], ps + hh * a1[5], wx + hh * a1[6], wy + hh * a1[7], wz + hh * a1[8])
    v3 = (vx + hh * a2[0], vy + hh * a2[1], vz + hh * a2[2])
    a3 = f(*v3, ph + hh * a2[3], th + hh * a2[4], ps + hh * a2[5], wx + hh * a2[6], wy + hh * a2[7], wz + hh * a2[8])
    v4 = (vx + h * a3[0], vy + h * a3[1], vz + h * a3[2])
    a4 = f(*v4, ph + h * a3[3], th + h * a3[4], ps + h * a3[5], wx + h * a3[6], wy + h * a3[7], wz + h * a3[8])
    h6 = h / 6.0
    return (
        x + h6 * (vx + 2.0 * (v2[0] + v3[0]) + v4[0]),
        y + h6 * (vy + 2.0 * (v2[1] + v3[1]) + v4[1]),
        z + h6 * (vz + 2.0 * (v2[2] + v3[2]) + v4[2]),
        vx + h6 * (a1[0] + 2.0 * (a2[0] + a3[0]) + a4[0]),
        vy + h6 * (a1[1] + 2.0 * (a2[1] + a3[1]) + a4[1]),
        vz + h6 * (a1[2] + 2.0 * (a2[2] + a3[2]) + a4[2]),
        ph + h6 * (a1[3] + 2.0 * (a2[3] + a3[3]) + a4[3]),
        th + h6 * (a1[4] + 2.0 * (a2[4] + a3[4]) + a4[4]),
        ps + h6 * (a1[5] + 2.0 * (a2[5] + a3[5]) + a4[5]),
        wx + h6 * (a1[6] + 2.0 * (a2[6] + a3[6]) + a4[6]),
        wy + h6 * (a1[7] + 2.0 * (a2[7] + a3[7]) + a4[7]),
        wz + h6 * (a1[8] + 2.0 * (a2[8] + a3[8]) + a4[8]),
    )


def rk4_step_generic(s: State, u: tuple[float, float, float, float], h: float, p: QuadrotorParams) -> State:
    """The textbook form of :func:`rk4_step` on :func:`derivative` (the reference for tests)."""
    k1 = derivative(s, u, p)
    hh = 0.5 * h
    k2 = derivative(tuple(x + hh * d for x, d in zip(s, k1)), u, p)
    k3 = derivative(tuple(x + hh * d for x, d in zip(s, k2)), u, p)
    k4 = derivative(tuple(x + h * d for x, d in zip(s, k3)), u, p)
    h6 = h / 6.0
    return tuple(x + h6 * (a + 2.0 * b + 2.0 * c + d) for x, a, b, c, d in zip(s, k1, k2, k3, k4))
