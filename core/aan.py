"""Assist-as-needed logic (the paper's section II), vectorised over fingers.

For each finger the direction of the exercise (grasp + or extension -) and the force
needed to follow it are compared with the force the patient applies (measured, or as
predicted by the RLNN):

* ``TRACK``: the slide moves under the patient's force: help only with the deficit;
* ``SUPPLY``: force but no motion: supply the force still missing;
* ``FRICTION``: no helping force: only friction compensation (about 2 N), plus the
  passive resistance of the hand and the tracking term that keeps the exercise going;
* ``ADEQUATE``: the patient's force is enough: no assistance.

The force needed to follow the exercise is friction plus the slide's damping at the
target speed, plus a spring-damper toward the target that acts only outside a
tolerance tunnel around it. A patient who keeps up (lags the target by less than the
tunnel) gets no assistance at all: the help ramps in over ``ramp_mm`` before the
tunnel's edge, so the patient always has the chance to move the slide first. Each
finger's sensitivity (0-1) scales its assistance.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from core.fastnp import count_nonzero as _count


class AANCase(IntEnum):
    TRACK = 0
    SUPPLY = 1
    FRICTION = 2
    ADEQUATE = 3


@dataclass(frozen=True)
class AANConfig:
    friction_compensation_n: float = 2.0
    """Coulomb friction of the slide the assistance compensates, N."""
    slide_damping_n_s_per_mm: float = 0.005
    tunnel_mm: float = 3.0
    """A patient lagging the target by less than this gets no assistance, mm."""
    ramp_mm: float = 1.0
    """Assistance ramps in over this distance before the tunnel's edge, mm."""
    tracking_stiffness_n_per_mm: float = 1.0
    tracking_damping_n_s_per_mm: float = 0.02
    force_threshold_n: float = 0.3
    motion_threshold_mm_s: float = 2.0

    def __post_init__(self) -> None:
        if (
            min(
                self.friction_compensation_n,
                self.tunnel_mm,
                self.tracking_stiffness_n_per_mm,
                self.force_threshold_n,
                self.motion_threshold_mm_s,
            )
            < 0
        ):
            raise ValueError("AAN parameters must be >= 0")


class _Constants:
    """An AANConfig's numbers as 0-d arrays: numpy combines those with (n,) arrays
    faster than Python floats, with the same results."""

    def __init__(self, cfg: AANConfig) -> None:
        self.friction = np.array(cfg.friction_compensation_n)
        self.slide_damping = np.array(cfg.slide_damping_n_s_per_mm)
        self.tunnel = np.array(cfg.tunnel_mm)
        self.ramp = np.array(cfg.ramp_mm)
        self.stiffness = np.array(cfg.tracking_stiffness_n_per_mm)
        self.damping = np.array(cfg.tracking_damping_n_s_per_mm)
        self.force_threshold = np.array(cfg.force_threshold_n)
        self.motion_threshold = np.array(cfg.motion_threshold_mm_s)
        # x * 1.0 and x / 1.0 are x: those operations are skipped.
        self.unit_stiffness = cfg.tracking_stiffness_n_per_mm == 1.0
        self.unit_ramp = cfg.ramp_mm == 1.0


_ZERO = np.array(0.0)
_ONE = np.array(1.0)
_CONSTANTS: dict[int, tuple[AANConfig, _Constants]] = {}
_FRICTION = np.int8(2)
_ADEQUATE = np.int8(3)
assert (AANCase.TRACK, AANCase.SUPPLY, _FRICTION, _ADEQUATE) == (0, 1, 2, 3)


def _constants(cfg: AANConfig) -> _Constants:
    entry = _CONSTANTS.get(id(cfg))
    if entry is None or entry[0] is not cfg:
        if len(_CONSTANTS) > 256:
            _CONSTANTS.clear()
        entry = _CONSTANTS[id(cfg)] = (cfg, _Constants(cfg))
    return entry[1]


def motion_direction(
    x: np.ndarray, x_ref: np.ndarray, v_ref: np.ndarray, cfg: AANConfig
) -> np.ndarray:
    """+1 toward grasp, -1 toward extension: the target's direction, or toward the target."""
    return _direction(x_ref - x, v_ref, _constants(cfg))


def direction_from_error(error: np.ndarray, v_ref: np.ndarray, cfg: AANConfig) -> np.ndarray:
    """``motion_direction`` from the tracking error ``x_ref - x`` (the caller has it)."""
    return _direction(error, v_ref, _constants(cfg))


def _direction(error: np.ndarray, v_ref: np.ndarray, k: _Constants) -> np.ndarray:
    """``motion_direction`` from the tracking error ``x_ref - x``."""
    moving = np.abs(v_ref) > k.motion_threshold
    count = _count(moving)
    if count == moving.size:
        return np.sign(v_ref)
    if count == 0:
        return np.sign(error)
    return np.where(moving, np.sign(v_ref), np.sign(error))


def dead_band(e: np.ndarray, width: float) -> np.ndarray:
    return np.sign(e) * np.maximum(0.0, np.abs(e) - width)


def required_force(
    x: np.ndarray,
    v: np.ndarray,
    x_ref: np.ndarray,
    v_ref: np.ndarray,
    direction: np.ndarray,
    cfg: AANConfig,
) -> np.ndarray:
    """Signed force (N) the slide needs in total to follow the exercise."""
    error = x_ref - x
    return _required(error, np.abs(error), v, v_ref, direction, _constants(cfg))


def _required(
    error: np.ndarray,
    abs_error: np.ndarray,
    v: np.ndarray,
    v_ref: np.ndarray,
    direction: np.ndarray,
    k: _Constants,
) -> np.ndarray:
    """``required_force`` from the tracking error and its magnitude."""
    lag = np.sign(error) * np.maximum(_ZERO, abs_error - k.tunnel)  # dead_band
    in_tunnel = abs_error <= k.tunnel
    inside = _count(in_tunnel)
    spring = lag if k.unit_stiffness else k.stiffness * lag
    need = k.friction * direction + k.slide_damping * v_ref + spring
    if inside == in_tunnel.size:
        need += _ZERO  # no damping term anywhere (kept: it turns -0.0 into 0.0, as before)
    elif inside == 0:
        need += k.damping * (v_ref - v)
    else:
        need += np.where(in_tunnel, 0.0, k.damping * (v_ref - v))
    return need


def assist(
    x: np.ndarray,
    v: np.ndarray,
    x_ref: np.ndarray,
    v_ref: np.ndarray,
    patient_force: np.ndarray,
    sensitivity: np.ndarray,
    cfg: AANConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Desired robot assistance (N, signed) and the AAN case of each finger."""
    return assist_from_error(x_ref - x, v, v_ref, patient_force, sensitivity, cfg)


def assist_from_error(
    error: np.ndarray,
    v: np.ndarray,
    v_ref: np.ndarray,
    patient_force: np.ndarray,
    sensitivity: np.ndarray,
    cfg: AANConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """``assist`` given the tracking error ``x_ref - x`` (the caller has it already)."""
    k = _constants(cfg)
    abs_error = np.abs(error)
    direction = _direction(error, v_ref, k)
    need = _required(error, abs_error, v, v_ref, direction, k)
    deficit = (need - patient_force) * direction
    # Inside the tunnel the patient is keeping up: no help. Help ramps in at its edge.
    lag = error * direction
    # np.clip((lag - tunnel) / ramp + 1, 0, 1), bit for bit.
    edge = lag - k.tunnel
    if not k.unit_ramp:
        edge = edge / k.ramp
    gate = np.minimum(_ONE, np.maximum(_ZERO, edge + _ONE))
    help_ = np.maximum(_ZERO, deficit) * gate * direction * sensitivity
    effort = patient_force * direction
    moving = np.abs(v) > k.motion_threshold
    # ADEQUATE > FRICTION > SUPPLY > TRACK in precedence and in value: the largest wins.
    adequate = (deficit <= _ZERO) | (gate <= _ZERO)
    friction = effort < k.force_threshold
    case = (~moving).view(np.int8)  # SUPPLY (1) or TRACK (0)
    case = np.maximum(case, friction.view(np.int8) * _FRICTION)
    case = np.maximum(case, adequate.view(np.int8) * _ADEQUATE)
    return help_, case
