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
same, as far as the loop stays stable: the per-sample loop gain, ``kp`` times the
servo's stiffness, is 0.4 at 10 ms and would reach 1 at 25 ms, where a loop with one
period's latency oscillates without end. It is kept to ``max_loop_gain`` (the
integral's gain by the square of the same factor): at 50 ms (tyroS's 20 Hz) the loop
is then 5 times slower in seconds, not unstable. The derivative passes a first-order
low-pass filter. Anti-windup: the offset is clamped to ``output_limit_mm``, the
integral to ``integral_limit_mm``, and neither grows further into a clamped offset;
the engine also hands back the offset the safety stage let through (``limit``). Two
optional masks act on chosen loops for one sample: ``hold`` rests them (their offset
stays, their integral clears), ``freeze`` keeps their integral where it was
(conditional integration).

The per-period update is inside the controller's kernel (``core.kernels``); this
class holds the gains and the loops' state (rows of one block: the controller's state
block when a controller owns the PID, ``core.state_rows``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from amadeo_console.core.blocks import PID_ROWS
from amadeo_console.core.layout import names
from amadeo_console.core.state_rows import own_or_given, row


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
    max_loop_gain: float = 0.6
    """The largest per-sample loop gain (``kp`` times the servo's stiffness, N/mm). At
    50 ms the linear rescale gives 2.0: every controller then swings its offset
    against the safety stage's force limit (pid: 2683 clamps in 60 s, rlnn 1504);
    capped at 0.6, none (``docs/results.md``)."""

    def __post_init__(self) -> None:
        if min(self.kp_um_per_n, self.ki_um_per_n_sample, self.kd_um_per_n_per_sample) < 0:
            raise ValueError("PID gains must be >= 0")
        if not 0.0 <= self.derivative_filter < 1.0:
            raise ValueError("derivative_filter must be in [0, 1)")
        if not (self.integral_limit_mm > 0 and self.output_limit_mm > 0):
            raise ValueError("PID limits must be > 0")
        if not 0.0 < self.max_loop_gain < 1.0:
            raise ValueError("max_loop_gain must be in (0, 1)")


class PID:
    """The state of ``n`` independent admittance PID loops (``offset`` is their output,
    mm) and their per-sample gains. The state is the rows of ``rows`` (``FIELDS``' order,
    (5, n)): a caller's block, or a new one."""

    FIELDS = names(PID_ROWS)
    integral = row(PID_ROWS.integral, "Per loop: the integral term's accumulated offset rate, mm.")
    derivative = row(
        PID_ROWS.derivative, "Per loop: the filtered derivative of the measurement, N."
    )
    prev_measured = row(
        PID_ROWS.prev_measured, "Per loop: last sample's measurement, N (NaN: none)."
    )
    offset = row(PID_ROWS.offset, "Per loop: the output, the setpoint's offset, mm.")
    rate = row(PID_ROWS.rate, "Per loop: last sample's change of the offset, mm.")

    def __init__(
        self,
        cfg: PIDConfig,
        n: int,
        period_s: float,
        rows: np.ndarray | None = None,
        servo_stiffness_n_per_mm: float = 2.0,
    ) -> None:
        self.cfg = cfg
        scale = period_s / cfg.nominal_period_s
        # The offset's rate per N must stay the same in mm/s: per-sample gains scale,
        # as far as the loop gain allows.
        loop_gain = cfg.kp_um_per_n * 1e-3 * scale * servo_stiffness_n_per_mm
        if loop_gain > cfg.max_loop_gain:
            scale *= cfg.max_loop_gain / loop_gain
        self.kp = cfg.kp_um_per_n * 1e-3 * scale
        self.ki = cfg.ki_um_per_n_sample * 1e-3 * scale * scale
        self.kd = cfg.kd_um_per_n_per_sample * 1e-3
        self._rows = own_or_given(rows, len(self.FIELDS), n)
        self._rows[...] = 0.0
        self.prev_measured = np.nan

    def reset(self, mask: np.ndarray | None = None) -> None:
        m = slice(None) if mask is None else mask
        self._rows[:, m] = 0.0
        self.prev_measured[m] = np.nan
