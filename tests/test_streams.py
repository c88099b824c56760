"""A live stream's queue and thread (``core.streams``): the engine's side never waits,
a failed thread is reported, and closing returns even when the thread is dead and the
queue full."""

from __future__ import annotations

import threading

from amadeo_console.core.streams import QUEUE_SIZE, QueuedStream


class Failing(QueuedStream):
    def __init__(self) -> None:
        super().__init__("test-failing")
        self._thread.start()

    def _send_all(self) -> None:
        raise RuntimeError("the outlet broke")


class Collecting(QueuedStream):
    def __init__(self) -> None:
        super().__init__("test-collecting")
        self.got: list[object] = []
        self._thread.start()

    def _send_all(self) -> None:
        for item in self._items():
            self.got.append(item)


def test_a_dead_thread_is_reported_and_closing_still_returns() -> None:
    stream = Failing()
    stream._thread.join(timeout=10.0)  # noqa: SLF001 - it dies at once
    for i in range(QUEUE_SIZE + 10):
        stream._put(("sample", i))  # noqa: SLF001 - what step() does, never waiting
    assert stream.dropped == 10 and stream.failure == "RuntimeError: the outlet broke"
    closer = threading.Thread(target=stream._stop_thread)  # noqa: SLF001
    closer.start()
    closer.join(timeout=10.0)
    assert not closer.is_alive()


def test_a_stream_gets_everything_in_order_then_stops() -> None:
    stream = Collecting()
    for i in range(100):
        stream._put(("sample", i))  # noqa: SLF001
    stream._stop_thread()  # noqa: SLF001
    assert stream.got == [("sample", i) for i in range(100)]
    assert not stream._thread.is_alive() and stream.failure is None  # noqa: SLF001
