"""When each finger's online error first stays below the preset error: the paper's
"accuracy reached" time (the error under its preset for ``hold_s`` on end)."""

from __future__ import annotations

import math

import numpy as np

from amadeo_console.core.kernels import kernel
from amadeo_console.core.protocol import N_FINGERS


@kernel()
def watch_convergence(
    t: float,
    error: np.ndarray,
    preset: float,
    hold_s: float,
    below_since: np.ndarray,
    first: np.ndarray,
) -> None:
    """One period at time ``t``, per finger, in place: ``below_since`` is when the error
    last went below ``preset`` (NaN while at or above it, a NaN error counting as
    above); ``first`` is, once the error has stayed below for ``hold_s``, when that
    stay began (NaN before; never changed after)."""
    for f in range(error.shape[0]):
        if error[f] < preset:
            if math.isnan(below_since[f]):
                below_since[f] = t
            if t - below_since[f] >= hold_s and math.isnan(first[f]):
                first[f] = below_since[f]
        else:
            below_since[f] = np.nan


class ConvergenceWatch:
    """``watch_convergence``'s state for ``n`` fingers."""

    def __init__(self, n: int, hold_s: float = 1.0) -> None:
        self.below_since = np.full(n, np.nan)
        self.first = np.full(n, np.nan)
        self.hold_s = hold_s

    def update(self, t: float, error: np.ndarray, preset: float) -> None:
        watch_convergence(t, error, preset, self.hold_s, self.below_since, self.first)

    def times(self, session: int = 0) -> list[float | None]:
        """One session's first times per finger, s (None: not yet)."""
        s = self.first[session * N_FINGERS : (session + 1) * N_FINGERS]
        return [None if np.isnan(v) else round(float(v), 3) for v in s]
