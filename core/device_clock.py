"""The device is the clock, and the host checks it.

Each STATE carries the device's seq (+1 per period) and ``device_time_us`` (its own
clock). From them the host knows the device's period by its own clock: the slope of
``device_time_us`` against seq (a least-squares fit: a jittery clock's errors average
out, and lost STATEs are gaps, not errors), which must be the session's period.
``measured_period_s`` decides at the start (``core.link``: over the first STATEs,
answered with IDLE).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from core.protocol import PERIOD_RANGE_S

PERIOD_TOLERANCE = 0.02
"""The device's period (by its clock) may be this far from the session's, as a share
(2 %)."""


def measured_period_s(periods: Sequence[int], times_us: Sequence[int]) -> float:
    """The device's period by its clock, s: the least-squares slope of ``times_us``
    against ``periods`` (each STATE's seq counted from the first one's)."""
    k = np.asarray(periods, dtype=float)
    t = np.asarray(times_us, dtype=float)
    k = k - k.mean()
    return float(np.dot(k, t - t.mean()) / np.dot(k, k)) * 1e-6


def _ms(period_s: float) -> str:
    return f"{period_s * 1e3:.3g} ms"


def period_mismatch(device_s: float, session_s: float, tolerance: float) -> str | None:
    """None if the device's period is the session's within ``tolerance``; else the one
    line that says so."""
    if abs(device_s - session_s) <= tolerance * session_s:
        return None
    if not device_s > 0.0:
        return "the device's clock does not advance (device_time_us stays put from seq to seq)"
    low, high = PERIOD_RANGE_S
    fix = (
        f"pass --period-ms {device_s * 1e3:.3g}"
        if low <= device_s <= high
        else f"the console runs at {low * 1e3:g}-{high * 1e3:g} ms"
    )
    return (
        f"the device's period is {_ms(device_s)} but the session's is {_ms(session_s)} "
        f"(more than {tolerance * 100:g} % apart): {fix}"
    )
