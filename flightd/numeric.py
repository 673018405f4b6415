"""NumPy helpers shared by the pure core and the simulator's batched loops. No I/O."""

from __future__ import annotations

import numpy as np


def ufunc_clip():
    """The clip ufunc (positional ``out``, without np.clip's Python wrapper, which costs more
    than the clip itself on small arrays); np.clip where NumPy does not expose it."""
    for mod in ("numpy._core.umath", "numpy.core.umath"):
        try:
            return __import__(mod, fromlist=["clip"]).clip
        except (ImportError, AttributeError):
            continue
    return lambda a, lo, hi, out: np.clip(a, lo, hi, out=out)
