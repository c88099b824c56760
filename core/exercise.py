"""Exercise trajectories: what the patient is asked to do, per finger.

* ``grasp_release``: smooth grasp/release cycles between the ends of the configured
  range of motion at the configured pace (ACTIVE mode).
* ``cpm``: the continuous-passive-motion profile of PASSIVE mode, the slide moved at a
  constant speed between the ends of the range.

Positions in mm (0 = extension end, 100 = grasp end), velocities in mm/s. Before
``t = 0`` the target rests at the extension end of the range.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from core import kernels


@dataclass(frozen=True)
class ExerciseConfig:
    rom_min_mm: float = 10.0
    """Extension end of the exercised range, mm."""
    rom_max_mm: float = 90.0
    """Grasp end of the exercised range, mm."""
    cycle_s: float = 5.0
    """Duration of one grasp-and-release cycle, s."""
    cpm_speed_mm_s: float = 20.0
    """Slide speed of the PASSIVE (CPM) profile, mm/s."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.rom_min_mm < self.rom_max_mm <= 100.0:
            raise ValueError("exercise range needs 0 <= rom_min_mm < rom_max_mm <= 100")
        if self.cycle_s <= 0.5:
            raise ValueError("cycle_s must be above 0.5 s")
        if not 0.0 < self.cpm_speed_mm_s <= 100.0:
            raise ValueError("cpm_speed_mm_s must be in (0, 100] mm/s")


def _evaluate(
    kernel: Callable[..., None], t: np.ndarray | float, *constants: float
) -> tuple[np.ndarray, np.ndarray]:
    """Run an exercise kernel on ``t`` (any shape): position and velocity, same shape
    (numpy scalars for a scalar ``t``)."""
    times = np.asarray(t, dtype=float)
    flat = times.reshape(-1)
    x = np.empty(flat.shape)
    v = np.empty(flat.shape)
    kernel(flat, *constants, x, v)
    if times.ndim == 0:
        return x[0], v[0]
    return x.reshape(times.shape), v.reshape(times.shape)


class GraspRelease:
    """Cosine grasp/release cycles: starts at the extension end, grasps, releases.

    ``x = lo + span / 2 (1 - cos(w t))``, ``v = span / 2 w sin(w t)`` with ``w = 2 pi /
    cycle`` (``core.kernels.grasp_release``)."""

    elementwise = True
    """Each time maps to its target on its own (whatever its place in the array)."""

    def __init__(self, cfg: ExerciseConfig) -> None:
        self.cfg = cfg
        self.lo = cfg.rom_min_mm
        self.span = cfg.rom_max_mm - cfg.rom_min_mm
        self.omega = 2.0 * np.pi / cfg.cycle_s
        self._constants = (self.lo, 0.5 * self.span, 0.5 * self.span * self.omega, self.omega)

    def __call__(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        return _evaluate(kernels.grasp_release, t, *self._constants)

    def at(self, t: float) -> tuple[float, float]:
        """The target at one time (the kernel's arithmetic, in Python floats)."""
        lo, half_span, peak_speed, omega = self._constants
        phase = omega * (t if t > 0.0 else 0.0)
        return lo + half_span * (1.0 - math.cos(phase)), peak_speed * math.sin(phase)


class ContinuousPassiveMotion:
    """Constant-speed sweeps between the ends of the range (a triangle wave,
    ``core.kernels.cpm``)."""

    elementwise = True
    """Each time maps to its target on its own (whatever its place in the array)."""

    def __init__(self, cfg: ExerciseConfig) -> None:
        self.cfg = cfg
        self.lo = cfg.rom_min_mm
        self.span = cfg.rom_max_mm - cfg.rom_min_mm
        self.speed = cfg.cpm_speed_mm_s
        self.period = 2.0 * self.span / self.speed
        self._constants = (self.lo, self.span, self.speed, self.period)

    def __call__(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        return _evaluate(kernels.cpm, t, *self._constants)

    def at(self, t: float) -> tuple[float, float]:
        """The target at one time (the kernel's arithmetic, in Python floats)."""
        lo, span, speed, period = self._constants
        phase = ((t if t > 0.0 else 0.0) % period) / period
        if phase < 0.5:
            return lo + span * (2.0 * phase), speed
        return lo + span * (2.0 - 2.0 * phase), -speed
