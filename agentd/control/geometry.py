"""Small plane geometry shared by the controller and the referee. Pure math."""

from __future__ import annotations

import functools

import numpy as np


@functools.lru_cache(maxsize=64)
def pair_indices(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.triu_indices(n, 1)``, read-only and made once per ``n``: the (i < j) pairs of a
    fleet of n, each of shape (n (n - 1) / 2,), which the watcher and the referee index
    every tick."""
    iu, ju = np.triu_indices(n, 1)
    iu.setflags(write=False)
    ju.setflags(write=False)
    return iu, ju


def closest_on_segments(r0: np.ndarray, r1: np.ndarray) -> np.ndarray:
    """Smallest norm of r(s) = r0 + s (r1 - r0) over s in [0, 1].

    r0, r1: (..., 2) (or (..., 3)) relative positions at the two ends -> (...,)."""
    dr = r1 - r0
    dd = np.einsum("...i,...i->...", dr, dr)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(dd > 0, -np.einsum("...i,...i->...", r0, dr) / np.where(dd > 0, dd, 1.0), 0.0)
    s = np.clip(s, 0.0, 1.0)
    closest = r0 + s[..., None] * dr
    return np.linalg.norm(closest, axis=-1)


def packing_bound(radius_m: float, spacing_m: float) -> int:
    """Most points that can lie within ``radius_m`` of a centre point when the centre and
    all of them are pairwise at least ``spacing_m`` apart (the centre not counted).

    Two rigorous bounds, the smaller taken (docs/safety.md, "Neighbour slots"):
    - sectors, for spacing <= radius < 2 spacing: the annulus [spacing, radius] cut into n
      equal sectors of angle phi holds at most one point per sector once every sector's
      diameter, max(2 r sin(phi/2), sqrt(s^2 + r^2 - 2 s r cos(phi)), r - s), is below s;
    - area, for any radius: the disjoint disks of radius s/2 around the points lie in the
      ring between s/2 and r + s/2 around the centre, (2r/s + 1)^2 - 1 of their areas.
    Below the spacing no other point fits: 0."""
    r, s = float(radius_m), float(spacing_m)
    if not (s > 0 and r >= 0):
        raise ValueError("packing_bound needs spacing > 0 and radius >= 0")
    if r < s:
        return 0
    area = int(np.floor((2.0 * r / s + 1.0) ** 2 - 1.0))
    if r >= 2.0 * s:
        return area
    phi_max = min(2.0 * np.arcsin(s / (2.0 * r)), np.arccos(min(1.0, r / (2.0 * s))))
    sectors = int(np.floor(2.0 * np.pi / phi_max + 1e-9)) + 1  # each sector strictly narrower than phi_max
    return min(area, sectors)


def packing_radius(count: int, spacing_m: float, upper_m: float) -> float:
    """The largest radius (m, at most ``upper_m``) whose :func:`packing_bound` at ``spacing_m``
    is at most ``count``; 0 when even the spacing holds more."""
    s = float(spacing_m)
    if packing_bound(upper_m, s) <= count:
        return float(upper_m)
    lo, hi = 0.0, float(upper_m)  # bound(lo) <= count < bound(hi)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if packing_bound(mid, s) <= count:
            lo = mid
        else:
            hi = mid
    return lo
