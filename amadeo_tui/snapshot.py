"""``Snapshot``: what the console shows at one instant, from a live session or a replay."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from amadeo_console.core.protocol import Mode
from amadeo_console.core.rlnn import RLNNConfig

HISTORY_S = 10.0
"""A snapshot's ``history_*`` arrays span this much of the session, s."""
HISTORY_ROWS = 400
"""At most this many rows of history (a graph is a few dozen columns wide)."""


@dataclass(frozen=True)
class Snapshot:
    """What the console shows, at one instant (arrays of five, thumb .. little)."""

    t: float
    duration_s: float
    state: str
    """preparing (the kernels load, or compile on a first run), ready, running, paused,
    finished; gone (the console's view when the session process has died)."""
    mode: Mode
    position: np.ndarray
    force: np.ndarray
    desired: np.ndarray
    target: np.ndarray
    sensitivity: tuple[float, ...]
    link: str
    """ok, lost, SAFE, STOPPED; gone (no session process)."""
    device: str
    loop_hz: float
    loss_pct: float | None
    round_trip_ms: float | None
    recording: str | None
    recording_bytes: int
    alarms: tuple[str, ...]
    learning_rate: np.ndarray
    online_error: np.ndarray
    history_t: np.ndarray
    """Times of the last ``HISTORY_S`` seconds, shape (k,); the rest are (k, 5)."""
    history_position: np.ndarray
    history_force: np.ndarray
    history_desired: np.ndarray
    history_target: np.ndarray
    history_error: np.ndarray
    """The RLNN's online error (NaN before it has one)."""
    patient: str = ""
    events: tuple[str, ...] = field(default_factory=tuple)
    device_mode: Mode = Mode.IDLE
    """The mode the device says it applies (its newest STATE)."""
    patient_source: str = ""
    """The patient as chosen: a preset name or a patient file's path."""
    rlnn: RLNNConfig = field(default_factory=RLNNConfig)
    """The RLNN's settings now (what the settings screen starts from)."""
    rebuildable: bool = False
    """The patient and the hidden units can still be chosen (not started, and the
    runner knows how to build the session again)."""
