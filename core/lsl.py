"""Lab Streaming Layer outlets (``--lsl``): the robot's samples as the lab's tyroS
bridge streams them, and the session's events as markers.

The sample stream is the public tyroS-to-LSL client's layout, so a lab's recordings
(LabRecorder, XDF) take it unchanged: name ``tyroS``, type ``mixed``, 10 float32
channels, ``position_pollex`` ... ``position_minimus`` in a.u. (-1 flexion limit ... 0
extension limit, type ``extension``) then ``force_pollex`` ... ``force_minimus`` in N
(negative toward flexion, type ``force``), at the session's rate. Positions come from
mm through the device's ROM (``core.tyros.Rom``; the whole range for a device without
one); the description holds the ROM and the session. The marker stream (name
``tyroS-markers``, type ``Markers``, one string channel, irregular) carries the start,
the end and every session event (knob and mode changes, stops, alarms, link events).

Nothing here runs on the control thread but ``step`` and ``event``, which only put
into a bounded queue (a full queue drops and counts, never waits); a thread of its own
creates the outlets and pushes. ``pylsl`` is imported there too: without it, ``--lsl``
is refused at the command line.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from amadeo_console.core.streams import QueuedStream
from amadeo_console.core.tyros import FULL_ROM, N_FINGERS, Rom

if TYPE_CHECKING:
    from amadeo_console.core.step_record import StepRecord

STREAM_NAME = "tyroS"
STREAM_TYPE = "mixed"
MARKER_NAME = "tyroS-markers"
FINGER_NAMES = ("pollex", "index", "medius", "anularius", "minimus")
"""The public client's finger names, thumb to little."""
LIBLSL_CONFIG = "[log]\nlevel = -2\n"
"""liblsl's settings: its log at errors only (-2)."""


def channel_labels() -> list[tuple[str, str, str]]:
    """(label, unit, type) of the 10 channels, in order."""
    return [(f"position_{f}", "a.u.", "extension") for f in FINGER_NAMES] + [
        (f"force_{f}", "N", "force") for f in FINGER_NAMES
    ]


def lsl_available() -> str | None:
    """None if pylsl (and its liblsl) loads, else why not, in one line."""
    try:
        import pylsl  # noqa: F401
    except Exception as exc:  # noqa: BLE001 - ImportError, or liblsl's RuntimeError
        return f"--lsl needs pylsl (pip install 'amadeo-console[lsl]'): {exc}"
    return None


class LslOutlet(QueuedStream):
    """The two outlets of one session, fed from the engine (``Session.streams``)."""

    def __init__(
        self,
        rate_hz: float,
        session: dict[str, str],
        rom: Callable[[], Rom | None] = lambda: None,
        source_id: str | None = None,
    ) -> None:
        super().__init__("amadeo-lsl")
        self.rate_hz = rate_hz
        self.session = session
        self._rom = rom
        self.source_id = source_id or f"amadeo-console-{os.getpid()}"
        self.pushed = 0
        self.markers = 0
        import pylsl  # loaded (``lsl_available``) before a session attaches one

        self._clock: Callable[[], float] = pylsl.local_clock
        """LSL's clock: each sample and marker is stamped when the engine hands it over."""
        self._started = False

    # -- the engine's side (never waits) ----------------------------------------------
    def step(self, record: StepRecord) -> None:
        if not self._started:
            self._started = True
            self._put(("open", self._rom() or FULL_ROM))
            self._put(("marker", "session_start", self._clock()))
            self._thread.start()
        position, force = record.state.position.copy(), record.state.force.copy()
        self._put(("sample", position, force, self._clock()))

    def event(self, t: float, level: int, text: str) -> None:
        self._put(("marker", text, self._clock()))

    def close(self) -> None:
        """Send the end marker and what is queued, then stop (never waits more than
        about 3 s, whatever the thread's state)."""
        if not self._started:
            return
        self._put(("marker", "session_end", self._clock()))
        self._stop_thread()

    # -- the outlets' thread ----------------------------------------------------------
    def _send_all(self) -> None:
        import pylsl

        # liblsl logs to stderr from INFO up: under the console that is its screen.
        if hasattr(pylsl, "set_config_content"):
            pylsl.set_config_content(LIBLSL_CONFIG)

        rom = FULL_ROM
        samples = markers = None
        waiting: list[tuple[str, float]] = []
        """Markers from before the outlets opened (the start's events), sent once open."""
        for kind, *rest in self._items():
            if kind == "open":
                rom = rest[0]
                samples, markers = self._outlets(pylsl, rom)
                for text, stamp in waiting:
                    markers.push_sample([text], stamp)
                    self.markers += 1
            elif kind == "sample" and samples is not None:
                position_mm, force_n, stamp = rest
                au = rom.to_au(position_mm)
                samples.push_sample(np.concatenate([au, -force_n]).astype(np.float32), stamp)
                self.pushed += 1
            elif kind == "marker" and markers is None:
                waiting.append((str(rest[0]), rest[1]))
            elif kind == "marker":
                markers.push_sample([str(rest[0])], rest[1])
                self.markers += 1

    def _outlets(self, pylsl: object, rom: Rom) -> tuple[object, object]:
        lsl = pylsl
        info = lsl.StreamInfo(  # type: ignore[attr-defined]
            STREAM_NAME, STREAM_TYPE, 2 * N_FINGERS, self.rate_hz, "float32", self.source_id
        )
        desc = info.desc()
        acq = desc.append_child("acquisition")
        acq.append_child_value("manufacturer", "tyromotion")
        acq.append_child_value("model", "Amadeo")
        acq.append_child_value("software", "amadeo-console")
        acq.append_child_value("compensated_lag", "0")
        channels = desc.append_child("channels")
        for label, unit, kind in channel_labels():
            ch = channels.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("unit", unit)
            ch.append_child_value("type", kind)
        rom_el = desc.append_child("rom")
        for i, name in enumerate(FINGER_NAMES):
            finger = rom_el.append_child(name)
            finger.append_child_value("extension_au", f"{rom.extension_au[i]:.4f}")
            finger.append_child_value("flexion_au", f"{rom.flexion_au[i]:.4f}")
        session_el = desc.append_child("session")
        for key, value in self.session.items():
            session_el.append_child_value(key, value)
        marker_info = lsl.StreamInfo(  # type: ignore[attr-defined]
            MARKER_NAME, "Markers", 1, 0.0, "string", self.source_id + "-markers"
        )
        return lsl.StreamOutlet(info), lsl.StreamOutlet(marker_info)  # type: ignore[attr-defined]

    def stats(self) -> dict[str, object]:
        return {
            "samples": self.pushed,
            "markers": self.markers,
            "dropped": self.dropped,
            "failure": self.failure,
        }
