"""The scalar helpers that compiled kernels outside ``core`` call, each bit for bit its
numpy counterpart: ``maximum`` (``np.maximum``: NaN if either is), ``minimum``
(``np.minimum``) and ``sign`` (``np.sign``: 0.0 for both zeros, NaN for NaN).

They are ``core.kernels``' own compiled functions (inlined where they are called), under
the names other packages may rely on.
"""

from __future__ import annotations

from core.kernels import _max as maximum
from core.kernels import _min as minimum
from core.kernels import _sign as sign

__all__ = ["maximum", "minimum", "sign"]
