"""The low-level PID force loop, vectorised over fingers.

Admittance-style force control (the paper's low level): a discrete PID on the force
error (N) sets how fast the position setpoint's offset from the finger moves, so the
offset, and with it the force the device's servo applies, integrates the error. Gains
keep the paper's numbers in these units, at the nominal 10 ms period:

* ``kp_um_per_n``: µm of offset change per sample per N of error;
* ``ki_um_per_n_sample``: the same, per N of error summed over samples (integral);
* ``kd_um_per_n_per_sample``: µm of offset change per (N per sample) of change in the
  measured force (derivative on the measurement: no kick on a target step).

At another period the gains are rescaled so the continuous-time behaviour is the
same. The derivative passes a first-order low-pass filter. Anti-windup: the offset is
clamped to ``output_limit_mm``, the integral to ``integral_limit_mm``, and neither
grows further into a clamped offset; the engine also hands back the offset the safety
stage let through (``limit``). Two optional masks act on chosen loops for one sample:
``hold`` rests them (their offset stays, their integral clears), ``freeze`` keeps their
integral where it was (conditional integration).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.fastnp import all_finite as _finite
from core.fastnp import count_nonzero as _count


@dataclass(frozen=True)
class PIDConfig:
    kp_um_per_n: float = 200.0
    ki_um_per_n_sample: float = 5.0
    kd_um_per_n_per_sample: float = 80.0
    derivative_filter: float = 0.5
    """Pole of the derivative's low-pass filter, 0 (none) to <1 (heavy)."""
    integral_limit_mm: float = 1.0
    """Largest offset change per sample the integral alone may ask for, mm."""
    output_limit_mm: float = 20.0
    """Largest setpoint offset, mm (the safety stage limits it further)."""
    nominal_period_s: float = 0.010

    def __post_init__(self) -> None:
        if min(self.kp_um_per_n, self.ki_um_per_n_sample, self.kd_um_per_n_per_sample) < 0:
            raise ValueError("PID gains must be >= 0")
        if not 0.0 <= self.derivative_filter < 1.0:
            raise ValueError("derivative_filter must be in [0, 1)")
        if not (self.integral_limit_mm > 0 and self.output_limit_mm > 0):
            raise ValueError("PID limits must be > 0")


class PID:
    """``n`` independent admittance PID loops; ``offset`` is their output, mm."""

    def __init__(self, cfg: PIDConfig, n: int, period_s: float) -> None:
        self.cfg = cfg
        scale = period_s / cfg.nominal_period_s
        # The offset's rate per N must stay the same in mm/s: per-sample gains scale.
        self.kp = cfg.kp_um_per_n * 1e-3 * scale
        self.ki = cfg.ki_um_per_n_sample * 1e-3 * scale * scale
        self.kd = cfg.kd_um_per_n_per_sample * 1e-3
        self.integral = np.zeros(n)
        self.derivative = np.zeros(n)
        self.prev_measured = np.full(n, np.nan)
        self.offset = np.zeros(n)
        self.rate = np.zeros(n)
        self._derive()

    def _derive(self) -> None:
        """The settings as 0-d arrays (numpy combines them faster than Python floats)."""
        cfg = self.cfg
        self._k_p = np.array(self.kp)
        self._k_i = np.array(self.ki)
        self._k_d = np.array(self.kd)
        a = cfg.derivative_filter
        self._k_filter = np.array(a)
        self._k_one_minus_filter = np.array(1.0 - a)
        self._k_lim = np.array(cfg.output_limit_mm)
        self._k_neg_lim = np.array(-cfg.output_limit_mm)
        self._k_ilim = np.array(cfg.integral_limit_mm)
        self._k_neg_ilim = np.array(-cfg.integral_limit_mm)

    def update(
        self,
        error: np.ndarray,
        measured: np.ndarray,
        hold: np.ndarray | None = None,
        freeze: np.ndarray | None = None,
    ) -> np.ndarray:
        """One sample: returns the new setpoint offset in mm. Where ``freeze`` (bool)
        the integral keeps its value; where ``hold`` (bool) the offset stays and the
        integral clears: the loop rests."""
        prev = self.prev_measured
        if not _finite(prev):
            prev = np.where(np.isnan(prev), measured, prev)
        self.derivative = self._k_filter * self.derivative + self._k_one_minus_filter * (
            prev - measured
        )
        self.prev_measured = measured
        at_limit = np.abs(self.offset) >= self._k_lim
        prev_integral = self.integral
        grown = np.minimum(
            np.maximum(self.integral + self._k_i * error, self._k_neg_ilim), self._k_ilim
        )
        if _count(at_limit):
            into_clamp = at_limit & (error * self.offset > 0)
            self.integral = np.where(into_clamp, self.integral, grown)
        else:
            self.integral = grown
        if freeze is not None and _count(freeze):
            self.integral = np.where(freeze, prev_integral, self.integral)
        self.rate = self._k_p * error + self.integral + self._k_d * self.derivative
        if hold is not None and _count(hold):
            self.integral = np.where(hold, 0.0, self.integral)
            self.rate = np.where(hold, 0.0, self.rate)
        self.offset = np.minimum(np.maximum(self.offset + self.rate, self._k_neg_lim), self._k_lim)
        return self.offset

    def limit(self, offset: np.ndarray) -> None:
        """The offset actually commanded: where the safety stage cut it, follow it."""
        cut = np.abs(offset) < np.abs(self.offset)
        if not _count(cut):
            self.offset = self.offset.copy()
            return
        self.offset = np.where(cut, offset, self.offset)
        self.integral = np.where(cut & (self.integral * self.offset > 0), 0.0, self.integral)

    def reset(self, mask: np.ndarray | None = None) -> None:
        m = np.ones_like(self.integral, dtype=bool) if mask is None else mask
        self.integral[m] = 0.0
        self.derivative[m] = 0.0
        self.prev_measured[m] = np.nan
        self.offset[m] = 0.0
        self.rate[m] = 0.0
