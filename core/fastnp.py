"""numpy entry points for the per-period hot path, in one place.

On arrays of five values numpy's Python dispatch costs as much as the arithmetic, so
the numpy code left around the compiled kernels (``core.kernels``) counts with the C
function behind np.count_nonzero directly and checks finiteness with one dot product.
Public numpy is the fallback where the private name does not exist.
"""

from __future__ import annotations

import math

import numpy as np

try:  # the C function behind np.count_nonzero, without its Python dispatch layer
    from numpy._core.multiarray import count_nonzero
except ImportError:  # pragma: no cover - numpy < 2
    count_nonzero = np.count_nonzero


def all_finite(a: np.ndarray) -> bool:
    """True if every value of the 1-D float array ``a`` is finite (False may also mean
    values so large their squares overflow: callers then take the exact path)."""
    return math.isfinite(a.dot(a))


__all__ = ["all_finite", "count_nonzero"]
