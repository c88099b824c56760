"""``Runner``: what the console asks of whatever runs (or replays) its session.

``runner.SessionRunner`` (a thread), ``runner.ProcessRunner`` (a process of its own)
and ``replay.ReplayRunner`` (a recording) each satisfy it; the console knows no other.
"""

from __future__ import annotations

from typing import Protocol

from amadeo_console.core.protocol import Mode
from amadeo_console.core.rlnn import RLNNConfig
from amadeo_console.tui.snapshot import Snapshot


class Runner(Protocol):
    """The console's side of a session, called from the UI thread: it reads snapshots
    and asks; the runner decides when (and whether) a request reaches the device."""

    def snapshot(self) -> Snapshot:
        """The session as it is now (called 20 times a second)."""
        ...

    def start(self) -> None:
        """Start the session (again: nothing)."""
        ...

    def stop(self) -> None:
        """End the session: the device IDLE, the recording finished."""
        ...

    def protective_stop(self) -> object:
        """Latch the protective stop at once (the console ignores any answer)."""
        ...

    def reset(self) -> None:
        """Release a protective stop or a SAFE device (no stop asked for since)."""
        ...

    def set_mode(self, mode: Mode) -> None:
        """ACTIVE or PASSIVE, from the next period."""
        ...

    def set_paused(self, paused: bool) -> None:
        """Hold the exercise (the device IDLE) or resume it."""
        ...

    def set_sensitivity(self, finger: int, value: float) -> None:
        """One finger's sensitivity knob, 0 to 1."""
        ...

    def configure(self, patient: str, rlnn: RLNNConfig) -> None:
        """Choose the patient and the RLNN's settings; a refusal is a ValueError, whose
        words the settings screen shows."""
        ...
