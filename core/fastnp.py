"""numpy entry points for the per-period hot path, in one place.

On arrays of five values numpy's Python dispatch costs as much as the arithmetic, so
the numpy code left around the compiled kernels (``core.kernels``) counts with the C
function behind np.count_nonzero directly. Public numpy is the fallback where the
private name does not exist.
"""

from __future__ import annotations

import numpy as np

try:  # the C function behind np.count_nonzero, without its Python dispatch layer
    from numpy._core.multiarray import count_nonzero
except ImportError:  # pragma: no cover - numpy < 2
    count_nonzero = np.count_nonzero


__all__ = ["count_nonzero"]
