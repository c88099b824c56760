"""A seeded network-impairment proxy for UDP, in user space (no netem needed).

It sits between a host and a device: the host sends to the proxy's ``address``, the
proxy forwards to the device from a socket of its own and sends the device's answers
back to the host. Each datagram, in each direction, independently:

1. is dropped with probability ``loss``;
2. is sent twice with probability ``duplicate`` (each copy with its own delay);
3. is held back with probability ``reorder`` and sent just after the next datagram in
   the same direction (or after 50 ms, if none comes);
4. is delayed by ``delay_ms`` plus a uniform draw in ``[-jitter_ms, +jitter_ms]``
   (never below zero).

``cut(seconds)`` drops everything both ways for a while (a pulled cable), and
``inject_to_host`` / ``inject_to_device`` send arbitrary bytes from the proxy's own
sockets, which is to say from the address each side trusts: for fuzzing.
"""

from __future__ import annotations

import contextlib
import heapq
import random
import select
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from amadeo_console.core.protocol import local_address_for

UP = "to_device"
DOWN = "to_host"
_HOLD_MAX_S = 0.050
_RECV_BYTES = 65536


@dataclass(frozen=True)
class Impairment:
    """Probabilities are fractions 0-1; times are ms."""

    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be a fraction within 0-1, got {value}")
        if not (0.0 <= self.delay_ms <= 10_000 and 0.0 <= self.jitter_ms <= 10_000):
            raise ValueError("delay and jitter must be within 0-10000 ms")


class ImpairmentProxy:
    """Forwards UDP between one host and ``target``, impaired; serves in a thread."""

    def __init__(
        self,
        target: tuple[str, int],
        impairment: Impairment | None = None,
        *,
        listen: tuple[str, int] = ("127.0.0.1", 0),
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.impairment = impairment or Impairment()
        try:
            self.target = (socket.gethostbyname(target[0]), target[1])
            local = local_address_for(*self.target)
        except OSError as exc:
            raise OSError(f"cannot reach {target[0]}:{target[1]}: {exc.strerror or exc}") from exc
        self.clock = clock
        self.rng = random.Random(seed)
        self.host_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.device_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.host_sock.bind(listen)
            self.device_sock.bind((local, 0))
        except OSError as exc:
            self._close_sockets()
            raise OSError(
                f"cannot listen on {listen[0]}:{listen[1]}: {exc.strerror or exc}"
            ) from exc
        for s in (self.host_sock, self.device_sock):
            s.setblocking(False)
        self.address: tuple[str, int] = self.host_sock.getsockname()
        self.client: tuple[str, int] | None = None
        self.stats = {UP: Counter[str](), DOWN: Counter[str]()}
        self._queue: list[tuple[float, int, str, bytes]] = []
        self._order = 0
        self._held: dict[str, tuple[float, bytes, int] | None] = {UP: None, DOWN: None}
        self._cut_until = -1.0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- control ----------------------------------------------------------------------
    def start(self) -> ImpairmentProxy:
        self._thread = threading.Thread(target=self.serve, name="amadeo-proxy", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._close_sockets()

    def cut(self, seconds: float) -> None:
        """Drop every datagram, both ways, for ``seconds`` from now."""
        self._cut_until = self.clock() + seconds

    def inject_to_host(self, data: bytes) -> None:
        """Send ``data`` to the host from the address it takes for the device."""
        if self.client is not None:
            self._sendto(self.host_sock, data, self.client)

    def inject_to_device(self, data: bytes) -> None:
        """Send ``data`` to the device from the address it takes for the host."""
        self._sendto(self.device_sock, data, self.target)

    # -- the loop ---------------------------------------------------------------------
    def serve(self) -> None:
        direction_of = {self.host_sock: UP, self.device_sock: DOWN}
        sockets = list(direction_of)
        while not self._stop.is_set():
            now = self.clock()
            wake = now + 0.05
            with self._lock:
                if self._queue:
                    wake = min(wake, self._queue[0][0])
                for held in self._held.values():
                    if held is not None:
                        wake = min(wake, held[0] + _HOLD_MAX_S)
            # select() waits to the microsecond (epoll rounds its timeout up to 1 ms).
            readable, _, _ = select.select(sockets, [], [], max(0.0, wake - now))
            for sock in readable:
                self._drain(sock, direction_of[sock])
            self._flush(self.clock())

    def _drain(self, sock: socket.socket, direction: str) -> None:
        while True:
            try:
                data, addr = sock.recvfrom(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            if direction == UP:
                self.client = addr
            elif addr != self.target:
                continue  # only the device's answers go back to the host
            self._impair(direction, data, self.clock())

    def _impair(self, direction: str, data: bytes, now: float) -> None:
        imp, rng, stats = self.impairment, self.rng, self.stats[direction]
        stats["received"] += 1
        if now < self._cut_until:
            stats["cut"] += 1
            return
        if rng.random() < imp.loss:
            stats["dropped"] += 1
            return
        copies = 1
        if rng.random() < imp.duplicate:
            stats["duplicated"] += 1
            copies = 2
        with self._lock:
            if rng.random() < imp.reorder and self._held[direction] is None:
                stats["reordered"] += 1
                self._held[direction] = (now, data, copies)
                return
            due = now
            for _ in range(copies):
                due = max(due, now + self._delay())
                self._schedule(due, direction, data)
            held = self._held[direction]
            if held is not None:
                # The held datagram (and its copy) goes just after this one.
                self._held[direction] = None
                for i in range(held[2]):
                    self._schedule(due + (i + 1) * 1e-6, direction, held[1])

    def _delay(self) -> float:
        imp = self.impairment
        jitter = self.rng.uniform(-imp.jitter_ms, imp.jitter_ms) if imp.jitter_ms else 0.0
        return max(0.0, imp.delay_ms + jitter) * 1e-3

    def _schedule(self, due: float, direction: str, data: bytes) -> None:
        self._order += 1
        heapq.heappush(self._queue, (due, self._order, direction, data))

    def _flush(self, now: float) -> None:
        with self._lock:
            for direction, held in self._held.items():
                if held is not None and now >= held[0] + _HOLD_MAX_S:
                    self._held[direction] = None
                    for _ in range(held[2]):
                        self._schedule(now, direction, held[1])
            ready = []
            while self._queue and self._queue[0][0] <= now:
                ready.append(heapq.heappop(self._queue))
        for _, _, direction, data in ready:
            if direction == UP:
                self._sendto(self.device_sock, data, self.target)
            elif self.client is not None:
                self._sendto(self.host_sock, data, self.client)
            else:
                continue
            self.stats[direction]["forwarded"] += 1

    @staticmethod
    def _sendto(sock: socket.socket, data: bytes, addr: tuple[str, int]) -> None:
        with contextlib.suppress(OSError):  # the peer is gone: as if lost on the wire
            sock.sendto(data, addr)

    def _close_sockets(self) -> None:
        self.host_sock.close()
        self.device_sock.close()
