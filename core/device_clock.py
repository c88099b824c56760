"""The device is the clock, and the host checks it.

Each STATE carries the device's seq (+1 per period) and ``device_time_us`` (its own
clock). From them the host knows:

* the device's period by its own clock: the slope of ``device_time_us`` against seq
  (a least-squares fit: a jittery clock's errors average out, and lost STATEs are
  gaps, not errors), which must be the session's period;
* the device clock's rate against the host's monotonic clock: how the offset between
  a STATE's arrival (host time) and its ``device_time_us`` moves. Arrivals are late by
  the link's delay, never early, and a busy host reads some of them late: the least
  offset of each window (its least delayed STATE) is the one compared.

``measured_period_s`` decides at the start (``core.link``: over the first STATEs,
answered with IDLE); ``ClockWatch`` follows both figures during the session, over
windows of about 1 s, and reports when one goes out of tolerance and when both are
back.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from amadeo_console.core.protocol import PERIOD_RANGE_S

PERIOD_TOLERANCE = 0.02
"""The device's period (by its clock) and its clock's rate against the host's may be
this far from the session's, as a share (2 %)."""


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


@dataclass(frozen=True)
class ClockReading:
    """One window's figures."""

    period_s: float
    """The device's period by its own clock over the window, s."""
    rate: float | None
    """Device seconds per host second over the last two windows (None after the first
    window of a run of STATEs)."""


class ClockWatch:
    """The device's period and clock rate over windows of ``window_periods`` periods.

    ``add`` takes each accepted STATE (its period number, counted from the first
    STATE's seq, its ``device_time_us`` and the host's time when it was read) and
    returns an event, (kind, detail), when the figures go out of ``tolerance``
    (``clock_drift``) or are both back within it (``clock_recovered``); else None.
    ``restart`` forgets the windows (after a link loss, whose gap says nothing of the
    clock)."""

    def __init__(self, period_s: float, window_periods: int, tolerance: float) -> None:
        self.period_s = period_s
        self.window_periods = max(2, window_periods)
        self.tolerance = tolerance
        self.out = False
        """Is a figure out of tolerance (since the last event)?"""
        self.last: ClockReading | None = None
        self._first: tuple[int, int] | None = None
        """The window's first STATE: (period number, device_time_us)."""
        self._last_us = 0
        self._least_offset = 0.0
        self._previous: tuple[float, float] | None = None
        """The previous window's least offset and its middle (device time), s."""

    def restart(self) -> None:
        self._first = None
        self._previous = None

    def add(self, period: int, device_us: int, host_s: float) -> tuple[str, str] | None:
        offset = host_s - device_us * 1e-6
        if self._first is None or device_us < self._last_us:
            self.restart()  # the first STATE, or a device clock that went back
            self._open(period, device_us, offset)
            return None
        self._last_us = device_us
        self._least_offset = min(self._least_offset, offset)
        first_period, first_us = self._first
        if period - first_period < self.window_periods:
            return None
        middle = (first_us + device_us) * 0.5e-6
        rate = None
        if self._previous is not None and middle > self._previous[1]:
            previous_offset, previous_middle = self._previous
            span = middle - previous_middle
            host_per_device = 1.0 + (self._least_offset - previous_offset) / span
            rate = 1.0 / host_per_device if host_per_device > 0.0 else float("inf")
        self._previous = (self._least_offset, middle)
        reading = ClockReading((device_us - first_us) * 1e-6 / (period - first_period), rate)
        self.last = reading
        self._open(period, device_us, offset)  # the next window starts at this STATE
        return self._judge(reading)

    def _open(self, period: int, device_us: int, offset: float) -> None:
        self._first = (period, device_us)
        self._last_us = device_us
        self._least_offset = offset

    def _judge(self, r: ClockReading) -> tuple[str, str] | None:
        tol = self.tolerance
        period_off = abs(r.period_s / self.period_s - 1.0) > tol
        rate_off = r.rate is not None and abs(r.rate - 1.0) > tol
        out = period_off or rate_off
        if out == self.out or (self.out and r.rate is None):
            return None  # (back only once both figures are known again)
        self.out = out
        if out:
            return "clock_drift", f"{self.describe(r)}: more than {tol * 100:g} % off"
        return "clock_recovered", f"{self.describe(r)}: within {tol * 100:g} % again"

    def describe(self, r: ClockReading) -> str:
        """The figures of a reading, in words."""
        text = (
            f"the device's period is {r.period_s * 1e3:.3f} ms by its clock, the "
            f"session's {_ms(self.period_s)} ({(r.period_s / self.period_s - 1) * 100:+.1f} %)"
        )
        if r.rate is not None and abs(r.rate - 1.0) < 0.0005:
            text += "; its clock keeps the host's"
        elif r.rate is not None:
            pace = "fast" if r.rate > 1.0 else "slow"
            text += f"; its clock runs {abs(r.rate - 1) * 100:.1f} % {pace} against the host's"
        window = self.window_periods * self.period_s
        return f"{text} (over {window:.2g} s)"
