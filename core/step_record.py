"""``StepRecord``: what one control period leaves behind, for the recorder and the UI."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from amadeo_console.core.protocol import Command, State

if TYPE_CHECKING:
    # For the annotation only: the controllers load the compiled kernels, which a reader
    # of recordings does not need.
    from amadeo_console.core.controllers import Internals


@dataclass(frozen=True)
class StepRecord:
    """One period of a session: the device's STATE, the COMMAND sent for it, the
    controller's internals of the period, and the exercise target."""

    t: float
    state: State
    command: Command
    internals: Internals
    target_mm: np.ndarray
    """The exercise target at ``t`` (what tracking is measured against), mm."""


@dataclass(frozen=True)
class PeriodBlock:
    """``K`` consecutive periods of one session, as arrays (a ``sim`` session's closed
    loop hands the recorder a block a simulated second): per period ``t``, the STATE's
    fields, the COMMAND's, the exercise target and the recorded internals
    (``core.recording.CONTROLLER_FIELDS``' order, ``aan_case`` apart)."""

    t: np.ndarray  # (K,)
    device_time_us: np.ndarray  # (K,) int
    seq: np.ndarray  # (K,) int
    ack: np.ndarray  # (K,) int
    status: np.ndarray  # (K,) int
    mode: np.ndarray  # (K,) int
    position: np.ndarray  # (K, 5)
    force: np.ndarray  # (K, 5)
    command_seq: np.ndarray  # (K,) int
    command_ack: np.ndarray  # (K,) int
    command_mode: np.ndarray  # (K,) int
    command_flags: np.ndarray  # (K,) int
    position_setpoint: np.ndarray  # (K, 5)
    velocity_setpoint: np.ndarray  # (K, 5)
    target_mm: np.ndarray  # (K, 5)
    internals: np.ndarray  # (K, recorded fields but aan_case, 5)
    aan_case: np.ndarray  # (K, 5) int

    def __len__(self) -> int:
        return len(self.t)
