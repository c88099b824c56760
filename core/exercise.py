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

    def __init__(self, cfg: ExerciseConfig) -> None:
        self.cfg = cfg
        self.lo = cfg.rom_min_mm
        self.span = cfg.rom_max_mm - cfg.rom_min_mm
        self.omega = 2.0 * np.pi / cfg.cycle_s

    def __call__(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        t = np.maximum(np.asarray(t, dtype=float), 0.0)
        x = self.lo + 0.5 * self.span * (1.0 - np.cos(self.omega * t))
        v = 0.5 * self.span * self.omega * np.sin(self.omega * t)
        return x, v


class ContinuousPassiveMotion:
    """Constant-speed sweeps between the ends of the range (a triangle wave)."""

    def __init__(self, cfg: ExerciseConfig) -> None:
        self.cfg = cfg
        self.lo = cfg.rom_min_mm
        self.span = cfg.rom_max_mm - cfg.rom_min_mm
        self.speed = cfg.cpm_speed_mm_s
        self.period = 2.0 * self.span / self.speed

    def __call__(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        t = np.maximum(np.asarray(t, dtype=float), 0.0)
        phase = np.mod(t, self.period) / self.period
        rising = phase < 0.5
        frac = np.where(rising, 2.0 * phase, 2.0 - 2.0 * phase)
        x = self.lo + self.span * frac
        v = np.where(rising, self.speed, -self.speed)
        return x, v
