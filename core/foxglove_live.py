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
import queue
import threading
import time
from typing import TYPE_CHECKING

from amadeo_console.core.recording import EVENTS, PERIODIC, SCHEMAS, encode_step

if TYPE_CHECKING:
    from amadeo_console.core.step_record import StepRecord

QUEUE_SIZE = 4096
_STOP = object()


def foxglove_available() -> str | None:
    """None if foxglove-sdk loads, else why not, in one line."""
    try:
        import foxglove  # noqa: F401
    except Exception as exc:  # noqa: BLE001 - ImportError, or its native library's
        return f"--foxglove needs foxglove-sdk (pip install 'amadeo-console[foxglove]'): {exc}"
    return None


class FoxgloveLive:
    """A Foxglove WebSocket server of one session's topics (``Session.streams``)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765) -> None:
        import foxglove

        self._foxglove = foxglove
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
        self.dropped = 0
        self.failure: str | None = None
        self._queue: queue.Queue[object] = queue.Queue(QUEUE_SIZE)
        self._thread = threading.Thread(target=self._serve, name="amadeo-foxglove", daemon=True)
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
        if self._thread.is_alive():
            try:
                self._queue.put(_STOP, timeout=1.0)
            except queue.Full:
                self.dropped += 1
            self._thread.join(timeout=2.0)
        self.server.stop()

    def _put(self, item: object) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    # -- the server's thread ----------------------------------------------------------
    def _serve(self) -> None:
        try:
            while True:
                item = self._queue.get()
                if item is _STOP:
                    return
                self._send(item)
        except Exception as exc:  # noqa: BLE001 - reported in the summary, never raised
            self.failure = f"Foxglove stopped: {type(exc).__name__}: {exc}"

    def _send(self, item: object) -> None:
        kind, *rest = item  # type: ignore[misc]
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
