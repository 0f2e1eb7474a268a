"""The low-level velocity + yaw controller of chapter 2.2: feedback linearisation with a
dynamic extension, then pole placement on the linear system (2.19).

Outputs y = (vx, vy, vz, psi). The thrust gets a double integrator (u1 = zeta,
zeta' = eps, eps' = u1bar), which makes the relative degrees (3, 3, 3, 2) and the system
of 11 states (2.13) fully linearisable. Differentiating the outputs::

    v'   = r3 zeta / m - g e3                   (- c v with the optional drag: then
    v''  = (r3' zeta + r3 eps) / m,             each derivative gets - c times the
                                                previous one; Delta is unchanged)
                                                r3' = wy r1 - wx r2
    v''' = b_v + [r3 / m, -zeta r2 / (m Ix), zeta r1 / (m Iy), 0] (u1bar, tx, ty, tz)
    psi'' = b_psi + [0, 0, sin(phi) / (cos(theta) Iy), cos(phi) / (cos(theta) Iz)] (...)

which is (2.10) with the decoupling matrix Delta of (2.17) (r_k are the columns of R).
Two entries of the printed (2.17) differ from this derivation (docs/controller/thesis.md, "Where we
differ"): row 1 column 3 should read cos(psi) cos(theta), row 3 column 2
sin(phi) cos(theta) (the r1 and r2 entries); :func:`decoupling` is checked against
numerical differentiation in the tests. The factor d of (2.17) is absent because u2, u3
are torques here (see :mod:`sim.plants.quadrotor`).

Delta's first three rows are R times a permutation with scales (1/m, zeta/(m Iy),
-zeta/(m Ix)), so the inverse is closed-form: with c = R^T (nu_v - b_v) in the body
frame, u1bar = m c_z, ty = m Iy c_x / zeta, tx = -m Ix c_y / zeta; then tz from the yaw
row. det Delta = zeta^2 cos(phi) / (m^3 Ix Iy Iz cos(theta)): singular at zero thrust
and at 90 degrees of roll or pitch.

The linear law on (2.19), per velocity axis (error e = v - v_ref, the reference held
between commands so its derivatives are zero)::

    nu = -k2 v'' - k1 v' - k0 sat(e),     s^3 + k2 s^2 + k1 s + k0 = (s + p1)(s + p2)(s + p3)

and for the heading nu_psi = psi_ref'' - c1 (psi' - psi_ref') - c0 wrap(psi - psi_ref).

Poles (defaults; :class:`FblGains`): a triple real pole at -6 rad/s for the velocity and a
double pole at -3 rad/s for the heading. Real poles: a velocity step has no overshoot in
the linear region. 6 rad/s gives a 10-90 % rise time of 4.2/6 = 0.70 s, about what a small
quadrotor's velocity loop does; faster poles ask for more tilt per m/s of error and
reach the rotor limits on the 5 m/s steps the thesis's missions command. Yaw torque comes
from the rotor drag only (c_Q << d c_T), so the heading gets slower poles.

Saturation (the envelope): the horizontal velocity error is scaled down to a norm of at
most k1 / k0 * g tan(max_tilt) and the vertical one to k1 / k0 * max_vertical_accel. In
saturation the chain settles at v' = -k0/k1 sat(e), so that bounds the acceleration,
hence the tilt; when the error re-enters the linear region the triple-pole solution
from there has only positive coefficients: still no overshoot.

Guard (the singularities): zeta is clamped to [rotor thrust minimum, maximum] (with
eps reset at a limit, anti-windup) and divided by max(zeta, min_thrust_fraction m g);
cos(phi) and cos(theta) are divided by at least cos(guard_tilt). Inside the guard
values the law is the exact linearisation; outside it saturates instead of dividing by
zero, and :attr:`VelocityController.guard_active` says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agentd.control.errors import InvalidSettings

from sim.plants.quadrotor import QuadrotorParams, rotation_columns

__all__ = ["FblGains", "VelocityController", "decoupling", "wrap_pi"]


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class FblGains:
    """Poles and limits of the low-level controller (see the module docstring)."""

    velocity_poles_rad_s: tuple[float, float, float] = (10.0, 10.0, 10.0)  #: p1..p3 > 0: closed-loop poles -p_k of each velocity axis
    yaw_poles_rad_s: tuple[float, float] = (3.0, 3.0)  #: the heading's two closed-loop poles (> 0)
    max_tilt_rad: float = math.radians(30.0)  #: the horizontal error saturation keeps the cruise tilt below this
    max_vertical_accel_m_s2: float = 4.0  #: the vertical error saturation keeps |vz'| below this
    min_thrust_fraction: float = 0.2  #: the guard divides by at least this fraction of m g
    guard_tilt_rad: float = math.radians(75.0)  #: the guard divides by at least cos(this)

    def __post_init__(self) -> None:
        for key, poles, n in (("velocity_poles_rad_s", self.velocity_poles_rad_s, 3), ("yaw_poles_rad_s", self.yaw_poles_rad_s, 2)):
            if len(poles) != n or not all(isinstance(p, (int, float)) and math.isfinite(p) and p > 0 for p in poles):
                raise InvalidSettings(key, f"must be {n} finite numbers > 0 (the poles are at minus these); got {poles!r}")
        if not 0 < self.max_tilt_rad < self.guard_tilt_rad < math.pi / 2:
            raise InvalidSettings("max_tilt_rad", "need 0 < max_tilt_rad < guard_tilt_rad < pi/2")
        if not (math.isfinite(self.max_vertical_accel_m_s2) and self.max_vertical_accel_m_s2 > 0):
            raise InvalidSettings("max_vertical_accel_m_s2", "must be a finite number > 0")
        if not 0 < self.min_thrust_fraction < 1:
            raise InvalidSettings("min_thrust_fraction", "must be in (0, 1)")

    def velocity_coefficients(self) -> tuple[float, float, float]:
        """(k2, k1, k0) of (s + p1)(s + p2)(s + p3) = s^3 + k2 s^2 + k1 s + k0."""
        p1, p2, p3 = self.velocity_poles_rad_s
        return p1 + p2 + p3, p1 * p2 + p1 * p3 + p2 * p3, p1 * p2 * p3

    def yaw_coefficients(self) -> tuple[float, float]:
        """(c1, c0) of (s + q1)(s + q2) = s^2 + c1 s + c0."""
        q1, q2 = self.yaw_poles_rad_s
        return q1 + q2, q1 * q2


def decoupling(s, zeta: float, eps: float, p: QuadrotorParams) -> tuple[np.ndarray, np.ndarray]:
    """(Delta (4, 4), b (4,)) of (2.10) for the extended system at plant state ``s`` (12)
    and thrust state (zeta, eps): (v''', psi'') = b + Delta (u1bar, tx, ty, tz). Exact,
    no guard: for analysis and tests (the controller uses the closed-form inverse)."""
    _, _, _, vx, vy, vz, ph, th, ps, wx, wy, wz = s
    m = p.mass_kg
    c = p.linear_drag_1_s
    ix, iy, iz = p.inertia_kg_m2
    r1, r2, r3 = (np.array(k) for k in rotation_columns(ph, th, ps))
    w0 = np.array([(iy - iz) * wy * wz / ix, (iz - ix) * wx * wz / iy, (ix - iy) * wx * wy / iz])  # w' without torque
    sph, cph, cth, tth = math.sin(ph), math.cos(ph), math.cos(th), math.tan(th)
    b_v = (zeta * (w0[1] * r1 - w0[0] * r2) + zeta * (wz * wx * r1 + wz * wy * r2 - (wx * wx + wy * wy) * r3)
           + 2.0 * eps * (wy * r1 - wx * r2)) / m
    if c:  # v' = r3 zeta/m - g e3 - c v: each derivative gets -c times the one before
        acc = r3 * zeta / m - np.array([0.0, 0.0, p.gravity_m_s2]) - c * np.array([vx, vy, vz])
        jerk = ((wy * r1 - wx * r2) * zeta + r3 * eps) / m - c * acc
        b_v = b_v - c * jerk
    phid = wx + (sph * wy + cph * wz) * tth
    thd = cph * wy - sph * wz
    psid = (sph * wy + cph * wz) / cth
    b_psi = thd * phid / cth + psid * tth * thd + (sph * w0[1] + cph * w0[2]) / cth
    delta = np.zeros((4, 4))
    delta[:3, 0] = r3 / m
    delta[:3, 1] = -zeta * r2 / (m * ix)
    delta[:3, 2] = zeta * r1 / (m * iy)
    delta[3, 2] = sph / (cth * iy)
    delta[3, 3] = cph / (cth * iz)
    return delta, np.concatenate([b_v, [b_psi]])


class VelocityController:
    """Feedback-linearising velocity + heading controller of one vehicle, run at a fixed
    rate. It owns the dynamic extension's states (zeta, eps) and the heading reference."""

    def __init__(self, params: QuadrotorParams, gains: FblGains | None = None):
        self.p = params
        self.gains = gains or FblGains()
        g = params.gravity_m_s2
        self._k2, self._k1, self._k0 = self.gains.velocity_coefficients()
        self._c1, self._c0 = self.gains.yaw_coefficients()
        ratio = self._k1 / self._k0
        self._e_max_xy = ratio * g * math.tan(self.gains.max_tilt_rad)
        self._e_max_z = ratio * self.gains.max_vertical_accel_m_s2
        self._zeta_floor = self.gains.min_thrust_fraction * params.mass_kg * g
        self._cos_guard = math.cos(self.gains.guard_tilt_rad)
        self.zeta = params.mass_kg * g  #: thrust state u1 (N)
        self.eps = 0.0  #: its rate (N/s)
        self.yaw_ref_rad = 0.0
        self.guard_active = False  #: the last update saturated at a singularity guard
        self.guard_updates = 0  #: how many updates the guard engaged in

    def reset(self, s) -> None:
        """Start from state ``s`` in (quasi-)hover: the thrust that holds the height, heading kept."""
        ph, th = s[6], s[7]
        c = max(self._cos_guard, math.cos(ph) * math.cos(th))
        self.zeta = min(self.p.max_thrust_n, self.p.mass_kg * self.p.gravity_m_s2 / c)
        self.eps = 0.0
        self.yaw_ref_rad = s[8]

    def update(self, s, v_ref_m_s, yaw_rate_ref_rad_s: float, h: float) -> tuple[float, float, float, float]:
        """The inputs (u1, tx, ty, tz) to hold for the next ``h`` seconds at plant state
        ``s``; advances (zeta, eps) and the heading reference by ``h``."""
        p = self.p
        m = p.mass_kg
        ix, iy, iz = p.inertia_kg_m2
        _, _, _, vx, vy, vz, ph, th, ps, wx, wy, wz = s
        sph, cph = math.sin(ph), math.cos(ph)
        sth, cth = math.sin(th), math.cos(th)
        sps, cps = math.sin(ps), math.cos(ps)
        r1x, r1y, r1z = cps * cth, sps * cth, -sth
        r2x, r2y, r2z = cps * sth * sph - sps * cph, sps * sth * sph + cps * cph, cth * sph
        r3x, r3y, r3z = cps * sth * cph + sps * sph, sps * sth * cph - cps * sph, cth * cph
        zeta, eps = self.zeta, self.eps
        guard = False
        zd = zeta
        if zd < self._zeta_floor:
            zd, guard = self._zeta_floor, True
        # outputs and their derivatives (lambda of 2.18)
        a = zeta / m
        c = p.linear_drag_1_s
        ax, ay, az = a * r3x - c * vx, a * r3y - c * vy, a * r3z - p.gravity_m_s2 - c * vz
        # r3' = wy r1 - wx r2
        d3x, d3y, d3z = wy * r1x - wx * r2x, wy * r1y - wx * r2y, wy * r1z - wx * r2z
        jx = (d3x * zeta + r3x * eps) / m - c * ax
        jy = (d3y * zeta + r3y * eps) / m - c * ay
        jz = (d3z * zeta + r3z * eps) / m - c * az
        # saturated velocity errors
        ex, ey, ez = vx - v_ref_m_s[0], vy - v_ref_m_s[1], vz - v_ref_m_s[2]
        nxy = math.hypot(ex, ey)
        if nxy > self._e_max_xy:
            k = self._e_max_xy / nxy
            ex, ey = ex * k, ey * k
        if ez > self._e_max_z:
            ez = self._e_max_z
        elif ez < -self._e_max_z:
            ez = -self._e_max_z
        k2, k1, k0 = self._k2, self._k1, self._k0
        nux = -k2 * jx - k1 * ax - k0 * ex
        nuy = -k2 * jy - k1 * ay - k0 * ey
        nuz = -k2 * jz - k1 * az - k0 * ez
        # drift b_v
        w0x, w0y, w0z = (iy - iz) * wy * wz / ix, (iz - ix) * wx * wz / iy, (ix - iy) * wx * wy / iz
        c1r1 = zeta * (w0y + wz * wx) + 2.0 * eps * wy  # coefficient of r1
        c1r2 = zeta * (-w0x + wz * wy) - 2.0 * eps * wx  # of r2
        c1r3 = -zeta * (wx * wx + wy * wy)  # of r3
        bx = (c1r1 * r1x + c1r2 * r2x + c1r3 * r3x) / m - c * jx
        by = (c1r1 * r1y + c1r2 * r2y + c1r3 * r3y) / m - c * jy
        bz = (c1r1 * r1z + c1r2 * r2z + c1r3 * r3z) / m - c * jz
        qx, qy, qz = nux - bx, nuy - by, nuz - bz
        # body-frame c = R^T q
        cx = r1x * qx + r1y * qy + r1z * qz
        cy = r2x * qx + r2y * qy + r2z * qz
        cz = r3x * qx + r3y * qy + r3z * qz
        u1bar = m * cz
        tx = -m * ix * cy / zd
        ty = m * iy * cx / zd
        # heading: psi'' = b_psi + (sph ty / Iy + cph tz / Iz) / cth
        ct_g = cth if cth > self._cos_guard else self._cos_guard
        cp_g = cph
        if abs(cph) < self._cos_guard:
            cp_g, guard = math.copysign(self._cos_guard, cph if cph != 0.0 else 1.0), True
        if cth < self._cos_guard:
            guard = True
        tth = sth / ct_g
        phid = wx + (sph * wy + cph * wz) * tth
        thd = cph * wy - sph * wz
        psid = (sph * wy + cph * wz) / ct_g
        b_psi = thd * phid / ct_g + psid * tth * thd + (sph * w0y + cph * w0z) / ct_g
        c1, c0 = self._c1, self._c0
        nu_psi = -c1 * (psid - yaw_rate_ref_rad_s) - c0 * wrap_pi(ps - self.yaw_ref_rad)
        tz = (ct_g * (nu_psi - b_psi) - sph * ty / iy) * iz / cp_g
        # the dynamic extension, integrated exactly with u1bar held; anti-windup at the rotor limits
        self.zeta = zeta + eps * h + 0.5 * u1bar * h * h
        self.eps = eps + u1bar * h
        lo, hi = p.min_thrust_n, p.max_thrust_n
        if self.zeta > hi:
            self.zeta, self.eps = hi, min(self.eps, 0.0)
        elif self.zeta < lo:
            self.zeta, self.eps = lo, max(self.eps, 0.0)
        self.yaw_ref_rad = wrap_pi(self.yaw_ref_rad + yaw_rate_ref_rad_s * h)
        self.guard_active = guard
        if guard:
            self.guard_updates += 1
        return zeta, tx, ty, tz
