"""Frame conversions at the driver edge: world ENU (x east, y north, z up) <-> a
vehicle's local NED (x north, y east, z down) with its own origin, and the headings.

Only drivers and emulators use this module; nothing past a driver sees NED.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["enu_to_ned", "ned_to_enu", "vel_enu_to_ned", "vel_ned_to_enu", "yaw_enu_to_ned", "yaw_ned_to_enu", "wrap_pi"]


def enu_to_ned(p_enu_m, origin_enu_m=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A world-ENU position -> the vehicle's local NED, whose origin is ``origin_enu_m``."""
    d = np.asarray(p_enu_m, float) - np.asarray(origin_enu_m, float)
    return np.array([d[1], d[0], -d[2]])


def ned_to_enu(p_ned_m, origin_enu_m=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The vehicle's local NED position -> world ENU (inverse of :func:`enu_to_ned`)."""
    p = np.asarray(p_ned_m, float)
    return np.array([p[1], p[0], -p[2]]) + np.asarray(origin_enu_m, float)


def vel_enu_to_ned(v_enu_m_s) -> np.ndarray:
    v = np.asarray(v_enu_m_s, float)
    return np.array([v[1], v[0], -v[2]])


def vel_ned_to_enu(v_ned_m_s) -> np.ndarray:
    v = np.asarray(v_ned_m_s, float)
    return np.array([v[1], v[0], -v[2]])


def wrap_pi(a_rad: float) -> float:
    """An angle in [-pi, pi)."""
    return (a_rad + math.pi) % (2.0 * math.pi) - math.pi


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """ENU heading (counter-clockwise from east) -> NED heading (clockwise from north)."""
    return wrap_pi(math.pi / 2.0 - yaw_enu_rad)


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    return wrap_pi(math.pi / 2.0 - yaw_ned_rad)
