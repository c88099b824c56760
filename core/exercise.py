"""Exercise trajectories: what the patient is asked to do, per finger.

* ``grasp_release``: smooth grasp/release cycles between the ends of the configured
  range of motion at the configured pace (ACTIVE mode).
* ``cpm``: the continuous-passive-motion profile of PASSIVE mode, the slide moved at a
  constant speed between the ends of the range.

Positions in mm (0 = extension end, 100 = grasp end), velocities in mm/s. Before
``t = 0`` the target rests at the extension end of the range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.fastnp import count_nonzero as _count

_ZERO = np.array(0.0)
_ONE = np.array(1.0)
_TWO = np.array(2.0)
_HALF = np.array(0.5)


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


class GraspRelease:
    """Cosine grasp/release cycles: starts at the extension end, grasps, releases."""

    elementwise = True
    """Each time maps to its target on its own (whatever its place in the array)."""

    def __init__(self, cfg: ExerciseConfig) -> None:
        self.cfg = cfg
        self.lo = cfg.rom_min_mm
        self.span = cfg.rom_max_mm - cfg.rom_min_mm
        self.omega = 2.0 * np.pi / cfg.cycle_s
        # Constants as 0-d arrays (numpy combines them faster than Python floats).
        self._k_lo = np.array(self.lo)
        self._k_half_span = np.array(0.5 * self.span)
        self._k_peak_speed = np.array(0.5 * self.span * self.omega)
        self._k_omega = np.array(self.omega)

    def __call__(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        t = np.maximum(np.asarray(t, dtype=float), _ZERO)
        phase = self._k_omega * t
        x = self._k_lo + self._k_half_span * (_ONE - np.cos(phase))
        v = self._k_peak_speed * np.sin(phase)
        return x, v


class ContinuousPassiveMotion:
    """Constant-speed sweeps between the ends of the range (a triangle wave)."""

    elementwise = True
    """Each time maps to its target on its own (whatever its place in the array)."""

    def __init__(self, cfg: ExerciseConfig) -> None:
        self.cfg = cfg
        self.lo = cfg.rom_min_mm
        self.span = cfg.rom_max_mm - cfg.rom_min_mm
        self.speed = cfg.cpm_speed_mm_s
        self.period = 2.0 * self.span / self.speed
        # Constants as 0-d arrays (numpy combines them faster than Python floats).
        self._k_period = np.array(self.period)
        self._k_lo = np.array(self.lo)
        self._k_span = np.array(self.span)

    def __call__(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        t = np.maximum(np.asarray(t, dtype=float), _ZERO)
        phase = np.mod(t, self._k_period) / self._k_period
        rising = phase < _HALF
        count = _count(rising)
        if count == rising.size:
            frac = _TWO * phase
            v = np.full(rising.shape, self.speed)
        elif count == 0:
            frac = _TWO - _TWO * phase
            v = np.full(rising.shape, -self.speed)
        else:
            frac = np.where(rising, _TWO * phase, _TWO - _TWO * phase)
            v = np.where(rising, self.speed, -self.speed)
        x = self._k_lo + self._k_span * frac
        return x, v
