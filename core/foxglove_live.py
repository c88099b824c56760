"""Foxglove live (``--foxglove``): the recording's topics, with its schemas, served over
Foxglove's WebSocket protocol while the session runs (``foxglove-sdk``).

The same messages as the MCAP file (``core.recording.encode_step``, the events as
``foxglove.Log``), so a Foxglove layout opens the live session and its recording alike
(``examples/foxglove-layout.json``). The server starts when the stream is made (its port
is known at once: a port of 0 picks a free one); messages are encoded and sent from a
thread of its own, fed through a bounded queue that never waits (a full queue drops and
counts). Without ``foxglove-sdk`` (the ``[foxglove]`` extra), ``--foxglove`` is refused.
"""

from __future__ import annotations

import json
import time
from typing import TYPE_CHECKING

from amadeo_console.core.recording import EVENTS, PERIODIC, SCHEMAS, encode_step
from amadeo_console.core.streams import QueuedStream

if TYPE_CHECKING:
    from amadeo_console.core.step_record import StepRecord


def foxglove_available() -> str | None:
    """None if foxglove-sdk loads, else why not, in one line."""
    try:
        import foxglove  # noqa: F401
    except Exception as exc:  # noqa: BLE001 - ImportError, or its native library's
        return f"--foxglove needs foxglove-sdk (pip install 'amadeo-console[foxglove]'): {exc}"
    return None


class FoxgloveLive(QueuedStream):
    """A Foxglove WebSocket server of one session's topics (``Session.streams``)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765) -> None:
        import foxglove

        super().__init__("amadeo-foxglove")
        self._context = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                host=host, port=port, context=self._context, name="amadeo"
            )
        except Exception as exc:  # noqa: BLE001 - the SDK's error for a taken port
            raise OSError(f"cannot serve Foxglove on {host}:{port}: {exc}") from None
        self.address = (host, self.server.port)
        self.channels = {}
        for topic, (name, schema) in SCHEMAS.items():
            data = json.dumps(schema).encode()
            self.channels[topic] = foxglove.Channel(
                topic,
                schema=foxglove.Schema(name=name, encoding="jsonschema", data=data),
                message_encoding="json",
                context=self._context,
            )
        self.sent = 0
        self._thread.start()

    @property
    def url(self) -> str:
        return f"ws://{self.address[0]}:{self.address[1]}"

    # -- the engine's side (never waits) ----------------------------------------------
    def step(self, record: StepRecord) -> None:
        self._put(("step", record, time.time_ns()))

    def event(self, t: float, level: int, text: str) -> None:
        self._put(("event", level, text, time.time_ns()))

    def close(self) -> None:
        self._stop_thread()
        self.server.stop()

    # -- the server's thread ----------------------------------------------------------
    def _send_all(self) -> None:
        for item in self._items():
            self._send(*item)

    def _send(self, kind: object, *rest: object) -> None:
        if kind == "step":
            record, now = rest
            _, *messages = encode_step(record)
            for topic, message in zip(PERIODIC, messages, strict=True):
                self.channels[topic].log(message, log_time=now)
            self.sent += 1
        else:
            level, text, now = rest
            log = {
                "timestamp": {"sec": now // 1_000_000_000, "nsec": now % 1_000_000_000},
                "level": level,
                "message": text,
                "name": "amadeo",
                "file": "",
                "line": 0,
            }
            self.channels[EVENTS].log(json.dumps(log).encode(), log_time=now)

    def stats(self) -> dict[str, object]:
        return {
            "url": self.url,
            "periods": self.sent,
            "dropped": self.dropped,
            "failure": self.failure,
        }
