"""Numeric helpers shared by the pure core, the daemon and the simulator's batched loops. No I/O.

Pure functions: they run on whichever thread calls them.
"""

from __future__ import annotations

import math

import numpy as np


def all_finite(values) -> bool:
    """Every number of ``values`` (a tuple or list of floats) is finite. A sum with a NaN or an
    infinity in it is not finite, so only a sum that is not (or a finite overflow) needs the
    element check: the usual, finite case costs one sum."""
    return math.isfinite(sum(values)) or all(map(math.isfinite, values))


def ufunc_clip():
    """The clip ufunc (positional ``out``, without np.clip's Python wrapper, which costs more
    than the clip itself on small arrays); np.clip where NumPy does not expose it."""
    for mod in ("numpy._core.umath", "numpy.core.umath"):
        try:
            return __import__(mod, fromlist=["clip"]).clip
        except (ImportError, AttributeError):
            continue
    return lambda a, lo, hi, out: np.clip(a, lo, hi, out=out)
