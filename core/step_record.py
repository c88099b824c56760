"""``StepRecord``: what one control period leaves behind, for the recorder and the UI."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from core.protocol import Command, State

if TYPE_CHECKING:
    # For the annotation only: the controllers load the compiled kernels, which a reader
    # of recordings does not need.
    from core.controllers import Internals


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
