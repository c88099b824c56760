"""Exercise trajectories: what the patient is asked to do, per finger.

* ``GraspRelease`` (``grasp_at``): smooth grasp/release cycles between the ends of
  the configured range of motion at the configured pace (ACTIVE mode).
* ``ContinuousPassiveMotion`` (``cpm_at``): the continuous-passive-motion profile of
  PASSIVE mode, the slide moved at a constant speed between the ends of the range.

Positions in mm (0 = extension end, 100 = grasp end), velocities in mm/s. Before
``t = 0`` the target rests at the extension end of the range. Each formula is one
compiled function (``grasp_at``, ``cpm_at``) that every path calls: the classes here,
a real-time period and the closed loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from amadeo_console.core.kernels import kernel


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


def within_speed(cfg: ExerciseConfig, max_speed_mm_s: float, margin: float = 0.9) -> ExerciseConfig:
    """``cfg`` slowed, if need be, so no target moves faster than ``margin`` times a
    device's ``max_speed_mm_s``: the grasp's peak speed is pi times its range over its
    cycle, so the cycle stretches; the CPM speed is capped."""
    limit = margin * max_speed_mm_s
    cycle = max(cfg.cycle_s, math.pi * (cfg.rom_max_mm - cfg.rom_min_mm) / limit)
    return replace(cfg, cycle_s=cycle, cpm_speed_mm_s=min(cfg.cpm_speed_mm_s, limit))


@kernel()
def grasp_at(t: float, lo: float, half_span: float, peak_speed: float, omega: float):
    """The grasp/release target at ``t``: ``x = lo + span / 2 (1 - cos(w t))``,
    ``v = span / 2 w sin(w t)``, resting at the extension end before ``t = 0``."""
    phase = omega * (t if t > 0.0 else 0.0)
    return lo + half_span * (1.0 - math.cos(phase)), peak_speed * math.sin(phase)


@kernel()
def cpm_at(t: float, lo: float, span: float, speed: float, period: float):
    """The CPM target at ``t``: a triangle wave from ``lo`` over ``span`` and back at
    ``speed``, one sweep there and back each ``period``; at ``lo`` before ``t = 0``."""
    phase = ((t if t > 0.0 else 0.0) % period) / period
    if phase < 0.5:
        return lo + span * (2.0 * phase), speed
    return lo + span * (2.0 - 2.0 * phase), -speed


@kernel()
def _grasp_many(t, lo, half_span, peak_speed, omega, x_out, v_out):
    for i in range(t.shape[0]):
        x_out[i], v_out[i] = grasp_at(t[i], lo, half_span, peak_speed, omega)


@kernel()
def _cpm_many(t, lo, span, speed, period, x_out, v_out):
    for i in range(t.shape[0]):
        x_out[i], v_out[i] = cpm_at(t[i], lo, span, speed, period)


def _evaluate(
    many: object, t: np.ndarray | float, *constants: float
) -> tuple[np.ndarray, np.ndarray]:
    """An exercise's targets at ``t`` (any shape): position and velocity, same shape
    (numpy scalars for a scalar ``t``)."""
    times = np.asarray(t, dtype=float)
    flat = times.reshape(-1)
    x = np.empty(flat.shape)
    v = np.empty(flat.shape)
    many(flat, *constants, x, v)  # type: ignore[operator]
    if times.ndim == 0:
        return x[0], v[0]
    return x.reshape(times.shape), v.reshape(times.shape)


class GraspRelease:
    """Cosine grasp/release cycles: starts at the extension end, grasps, releases.

    ``x = lo + span / 2 (1 - cos(w t))``, ``v = span / 2 w sin(w t)`` with ``w = 2 pi /
    cycle`` (``grasp_at``)."""

    elementwise = True
    """Each time maps to its target on its own (whatever its place in the array)."""

    def __init__(self, cfg: ExerciseConfig) -> None:
        self.cfg = cfg
        self.lo = cfg.rom_min_mm
        self.span = cfg.rom_max_mm - cfg.rom_min_mm
        self.omega = 2.0 * np.pi / cfg.cycle_s
        self.constants = (self.lo, 0.5 * self.span, 0.5 * self.span * self.omega, self.omega)
        """``grasp_at``'s constants after ``t``."""

    def __call__(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        return _evaluate(_grasp_many, t, *self.constants)

    def at(self, t: float) -> tuple[float, float]:
        """The target at one time."""
        return grasp_at(t, *self.constants)  # type: ignore[no-any-return]


class ContinuousPassiveMotion:
    """Constant-speed sweeps between the ends of the range (a triangle wave,
    ``cpm_at``)."""

    elementwise = True
    """Each time maps to its target on its own (whatever its place in the array)."""

    def __init__(self, cfg: ExerciseConfig) -> None:
        self.cfg = cfg
        self.lo = cfg.rom_min_mm
        self.span = cfg.rom_max_mm - cfg.rom_min_mm
        self.speed = cfg.cpm_speed_mm_s
        self.period = 2.0 * self.span / self.speed
        self.constants = (self.lo, self.span, self.speed, self.period)
        """``cpm_at``'s constants after ``t``."""

    def __call__(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        return _evaluate(_cpm_many, t, *self.constants)

    def at(self, t: float) -> tuple[float, float]:
        """The target at one time."""
        return cpm_at(t, *self.constants)  # type: ignore[no-any-return]
