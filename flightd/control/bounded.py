"""The paper's cylindrical bounded function σ (eqs. 2–4)."""

from __future__ import annotations

import math

import numpy as np


def sigma_cyl_xyz(x: float, y: float, z: float, b_xy: float, b_z: float) -> tuple[float, float, float]:
    """:func:`sigma_cyl` on plain floats (the inner loops' form), returns ``(x, y, z)``."""
    n = math.hypot(x, y)
    if n > b_xy:
        s = b_xy / n
        x *= s
        y *= s
    if z > b_z:
        z = b_z
    elif z < -b_z:
        z = -b_z
    return x, y, z


def sigma_cyl(a: np.ndarray, b_xy: float, b_z: float) -> np.ndarray:
    """Bound the 3-vector ``a`` inside a cylinder of radius ``b_xy`` and half-height ``b_z``.

    The horizontal part keeps its direction and is scaled onto the disc when it is longer than
    ``b_xy`` (eq. 3); the vertical part is clipped to ``±b_z`` (eq. 4). Identity inside the
    cylinder, continuous everywhere. Units are those of ``a``. Returns a new array, shape (3,).
    """
    x, y, z = a.tolist() if isinstance(a, np.ndarray) else (float(a[0]), float(a[1]), float(a[2]))
    return np.array(sigma_cyl_xyz(x, y, z, b_xy, b_z))
