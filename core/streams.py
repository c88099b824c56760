"""What a session's live streams share (``Session.streams``: ``core.lsl``,
``core.foxglove_live``): the engine hands each period's record and every event to a
bounded queue without waiting (a full queue drops and counts), and a thread of the
stream's own takes them from it; what stops that thread is its ``failure``, reported,
never raised. Closing never waits more than about 3 s, whatever the thread's state."""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator

QUEUE_SIZE = 4096
_STOP = object()


class QueuedStream:
    """A stream's queue and thread; a subclass sends in ``_send_all``."""

    def __init__(self, thread_name: str) -> None:
        self.dropped = 0
        self.failure: str | None = None
        self._queue: queue.Queue[object] = queue.Queue(QUEUE_SIZE)
        self._thread = threading.Thread(target=self._run, name=thread_name, daemon=True)

    def _put(self, item: object) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def _items(self) -> Iterator[tuple[object, ...]]:
        """What the engine queued, in order, until the stream stops."""
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            yield item  # type: ignore[misc]

    def _stop_thread(self) -> None:
        if self._thread.is_alive():
            try:
                self._queue.put(_STOP, timeout=1.0)
            except queue.Full:
                self.dropped += 1
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        try:
            self._send_all()
        except Exception as exc:  # noqa: BLE001 - reported in the summary, never raised
            self.failure = f"{type(exc).__name__}: {exc}"

    def _send_all(self) -> None:
        raise NotImplementedError
