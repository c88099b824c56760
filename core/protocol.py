"""Amadeo host link, protocol version 1: modes, flags, status bits and the two messages.

``../shared/protocol.md`` is the contract. The messages here carry exactly its fields
and units; the byte codec lives beside them (added with the UDP link).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

N_FINGERS = 5
FINGERS = ("thumb", "index", "middle", "ring", "little")

POSITION_MIN_MM = 0.0
POSITION_MAX_MM = 100.0
VELOCITY_MAX_CM_S = 10.0
FORCE_LIMIT_N = 40.0
MEASURED_POSITION_RANGE_MM = (-5.0, 105.0)
DEFAULT_PERIOD_S = 0.010
PERIOD_RANGE_S = (0.001, 0.050)


class Mode(IntEnum):
    IDLE = 0
    PASSIVE = 1
    ACTIVE = 2


class Flag(IntEnum):
    STOP = 1 << 0
    RESET = 1 << 1


class Status(IntEnum):
    SAFE = 1 << 0
    STOPPED = 1 << 1
    FAULT = 1 << 2


END_STOP_SHIFT = 3  # bits 3..7: finger 1..5 at an end stop


def end_stop_bits(at_stop: np.ndarray) -> int:
    """Status bits 3-7 from a boolean array of five fingers."""
    weights = 1 << (END_STOP_SHIFT + np.arange(N_FINGERS))
    return int(np.sum(weights[np.asarray(at_stop, dtype=bool)]))


@dataclass(frozen=True)
class Command:
    """COMMAND, host -> device. Arrays have shape (5,): thumb .. little.

    Only ``core.safety.SafetyStage`` builds the commands a session sends; building
    one by hand with values outside the protocol's ranges raises ValueError.
    """

    seq: int
    ack: int
    mode: Mode
    flags: int
    position_setpoint: np.ndarray  # mm, 0..100
    velocity_setpoint: np.ndarray  # cm/s, 0..10

    def __post_init__(self) -> None:
        p, v = self.position_setpoint, self.velocity_setpoint
        if p.shape != (N_FINGERS,) or v.shape != (N_FINGERS,):
            raise ValueError("setpoints need five values")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            raise ValueError("setpoints must be finite")
        if np.any(p < POSITION_MIN_MM) or np.any(p > POSITION_MAX_MM):
            raise ValueError("position setpoint outside 0..100 mm")
        if np.any(v < 0.0) or np.any(v > VELOCITY_MAX_CM_S):
            raise ValueError("velocity setpoint outside 0..10 cm/s")
        if self.flags & ~(Flag.STOP | Flag.RESET):
            raise ValueError("undefined flag bits set")

    @property
    def stop(self) -> bool:
        return bool(self.flags & Flag.STOP)

    @property
    def reset(self) -> bool:
        return bool(self.flags & Flag.RESET)


@dataclass(frozen=True)
class State:
    """STATE, device -> host. Arrays have shape (5,): thumb .. little."""

    seq: int
    ack: int
    device_time_us: int
    status: int
    mode: Mode
    position: np.ndarray  # mm
    force: np.ndarray  # N, + = grasping

    @property
    def safe(self) -> bool:
        return bool(self.status & Status.SAFE)

    @property
    def stopped(self) -> bool:
        return bool(self.status & Status.STOPPED)

    @property
    def at_end_stop(self) -> np.ndarray:
        return (self.status >> (END_STOP_SHIFT + np.arange(N_FINGERS))) & 1 == 1
