"""Small plane geometry shared by the controller and the referee. Pure math."""

from __future__ import annotations

import numpy as np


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
