"""The paper's cylindrical bounded function σ (eqs. 2–4). Pure math, any thread."""

from __future__ import annotations

import math

import numpy as np

_NAN = math.nan


def sigma_cyl_xyz(x: float, y: float, z: float, b_xy: float, b_z: float) -> tuple[float, float, float]:
    """:func:`sigma_cyl` on plain floats (the inner loops' form), returns ``(x, y, z)``.

    Every finite input lands inside the cylinder, also one whose horizontal norm overflows a
    float. An infinite component saturates in its direction: ``(inf, 3)`` gives ``(b_xy, 0)``,
    ``(inf, -inf)`` gives ``b_xy (1, -1) / √2``, ``z = ±inf`` gives ``±b_z``. NaN is passed on,
    never turned into a number: NaN in ``x`` or ``y`` makes both horizontal outputs NaN, NaN in
    ``z`` makes the vertical output NaN (the daemon refuses a non-finite setpoint before sending;
    see ``flightd/vehicle/control_step.py``).
    """
    n = math.hypot(x, y)
    if n > b_xy:
        if n == math.inf:
            x, y = _direction_xy(x, y)
            n = 1.0
        s = b_xy / n
        x *= s
        y *= s
    elif n != n:  # NaN in x or y, neither infinite
        x = y = _NAN
    if z > b_z:
        z = b_z
    elif z < -b_z:
        z = -b_z
    return x, y, z


def _direction_xy(x: float, y: float) -> tuple[float, float]:
    """Unit vector along (x, y) when its norm is infinite: an infinite component, or finite
    components whose norm overflows. NaN in either gives NaN in both."""
    if x != x or y != y:
        return _NAN, _NAN
    ix, iy = math.isinf(x), math.isinf(y)
    if ix or iy:
        # the infinite components dominate; two of them point along the diagonal
        x = math.copysign(1.0, x) if ix else 0.0
        y = math.copysign(1.0, y) if iy else 0.0
    else:
        # divide by the larger magnitude first, so the norm fits
        m = max(abs(x), abs(y))
        x, y = x / m, y / m
    n = math.hypot(x, y)
    return x / n, y / n


def sigma_cyl(a: np.ndarray, b_xy: float, b_z: float) -> np.ndarray:
    """Bound the 3-vector ``a`` inside a cylinder of radius ``b_xy`` and half-height ``b_z``.

    The horizontal part keeps its direction and is scaled onto the disc when it is longer than
    ``b_xy`` (eq. 3); the vertical part is clipped to ``±b_z`` (eq. 4). Identity inside the
    cylinder, continuous everywhere. Units are those of ``a``. Returns a new array, shape (3,).
    Infinite and NaN components as in :func:`sigma_cyl_xyz`.
    """
    x, y, z = a.tolist() if isinstance(a, np.ndarray) else (float(a[0]), float(a[1]), float(a[2]))
    return np.array(sigma_cyl_xyz(x, y, z, b_xy, b_z))
