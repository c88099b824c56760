"""The emulator behind a tyroS data interface: TCP, one client, a sample each period.

``TyrosServer`` serves one emulated Amadeo (``Emulator`` with one session, its period
the samples', 50 ms for tyroS's 20 Hz) the way ``core.tyros`` describes tyroS:

* it listens on TCP and serves **one** client at a time: a second one is accepted and
  closed at once (counted, ``refused``);
* every period it sends a sample line (positions in au by its ROM, forces with tyroS's
  sign, decimal commas), whether or not the client commands anything;
* ``<requestROM/>`` is answered with its ROM (``EMULATED_ROM``, not the whole
  mechanical range, so a host that ignores the ROM maps positions wrongly);
* ``<targetPos>`` and ``<velocity>`` are position control: the slides' servo goes to
  the target no faster than the velocity (au/s), from the next period on, as the UDP
  server applies a COMMAND. Until a client's first target the motors are off (the
  slides free); when a client leaves they hold where they are (velocity 0);
* a record that breaks a rule is counted by reason and changes nothing.

The patient waits for each client's first target, then starts the exercise.
"""

from __future__ import annotations

import select
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from amadeo_console.core.protocol import Mode
from amadeo_console.core.tyros import (
    DEFAULT_PORT,
    N_FINGERS,
    Framer,
    Reject,
    RequestRom,
    Rom,
    Target,
    Velocity,
    format_rom,
    format_sample,
    parse_record,
)
from amadeo_console.emulator.robot import Emulator, warm_up

EMULATED_ROM = Rom(
    np.array([-0.04, -0.05, -0.05, -0.06, -0.07]),
    np.array([-0.93, -0.95, -0.96, -0.94, -0.90]),
)
"""The ROM the emulated tyroS reports (and maps its slides' mm by)."""
_RECV_BYTES = 65536


@dataclass
class TyrosServerStats:
    samples_sent: int = 0
    clients: int = 0
    refused: int = 0
    """Clients turned away while another was connected."""
    rom_requests: int = 0
    targets: int = 0
    velocities: int = 0
    rejects: Counter[str] = field(default_factory=Counter)
    missed_ticks: int = 0


def listening_socket(bind: tuple[str, int]) -> socket.socket:
    """A TCP socket listening on ``bind``; a one-line OSError if it cannot."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(bind)
        sock.listen(4)
    except OSError as exc:
        sock.close()
        raise OSError(f"cannot listen on {bind[0]}:{bind[1]}: {exc.strerror or exc}") from exc
    sock.setblocking(False)
    return sock


class TyrosServer:
    """One emulated Amadeo behind a tyroS-like data interface; ``start`` serves it in a
    thread until ``stop``."""

    def __init__(
        self,
        emulator: Emulator,
        bind: tuple[str, int] = ("127.0.0.1", DEFAULT_PORT),
        *,
        rom: Rom = EMULATED_ROM,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if emulator.n_sessions != 1:
            raise ValueError("a TyrosServer serves exactly one emulated device")
        warm_up(emulator)
        self.emulator = emulator
        self.period_s = emulator.period_s
        self.rom = rom
        self.clock = clock
        self.listener = listening_socket(bind)
        self.address: tuple[str, int] = self.listener.getsockname()
        self.stats = TyrosServerStats()
        self.client: socket.socket | None = None
        self._framer = Framer()
        self._target_mm = np.zeros(N_FINGERS)
        self._speed_cm_s = np.zeros(N_FINGERS)
        self._driving = False
        self._start = clock()
        self._tick_index = 0
        self.failure: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        emulator.hold_exercise()

    # -- running ----------------------------------------------------------------------
    def start(self) -> TyrosServer:
        self._thread = threading.Thread(target=self.serve, name="amadeo-tyros", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        if self.client is not None:
            self.client.close()
            self.client = None
        self.listener.close()

    def serve(self) -> None:
        try:
            self._serve()
        except Exception as exc:  # noqa: BLE001 - reported, never silent
            self.failure = f"the emulator stopped: {type(exc).__name__}: {exc}"
            raise

    def _serve(self) -> None:
        while not self._stop.is_set():
            deadline = self._start + self._tick_index * self.period_s
            timeout = max(0.0, min(0.1, deadline - self.clock()))
            readers = [self.listener] + ([self.client] if self.client is not None else [])
            readable, _, _ = select.select(readers, [], [], timeout)
            if self.listener in readable:
                self._accept()
            if self.client is not None and self.client in readable:
                self._read()
            now = self.clock()
            if now >= deadline:
                self._tick(now, deadline)

    # -- clients ----------------------------------------------------------------------
    def _accept(self) -> None:
        try:
            conn, _ = self.listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        if self.client is not None:
            self.stats.refused += 1  # tyroS serves one client
            conn.close()
            return
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.client = conn
        self._framer = Framer()
        self.stats.clients += 1
        self._driving = False
        self.emulator.hold_exercise()

    def _drop_client(self) -> None:
        if self.client is not None:
            self.client.close()
        self.client = None
        # The slides hold where they are once the client is gone.
        self._speed_cm_s = np.zeros(N_FINGERS)
        self._command()

    def _read(self) -> None:
        assert self.client is not None
        try:
            data = self.client.recv(_RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop_client()
            return
        if not data:
            self._drop_client()
            return
        for text in self._framer.feed(data):
            record = text if isinstance(text, Reject) else parse_record(text)
            self.handle(record)

    def handle(self, record: object) -> None:
        """One record from the client."""
        stats = self.stats
        if isinstance(record, Reject):
            stats.rejects[record] += 1
        elif isinstance(record, RequestRom):
            stats.rom_requests += 1
            self._send(format_rom(self.rom))
        elif isinstance(record, Velocity):
            stats.velocities += 1
            mm_s = record.velocity_au_s / self.rom.span_au * 100.0
            self._speed_cm_s = mm_s / 10.0
            self._command()
        elif isinstance(record, Target):
            stats.targets += 1
            self._target_mm = np.clip(self.rom.to_mm(record.position_au), 0.0, 100.0)
            if not self._driving:
                self._driving = True
                self.emulator.begin_exercise()
            self._command()
        else:
            stats.rejects["unexpected"] += 1  # a sample or a ROM, from the client

    def _command(self) -> None:
        """The newest target and velocity, applied from the next period."""
        mode = Mode.ACTIVE if self._driving else Mode.IDLE
        self.emulator.receive(
            np.array([int(mode)]), np.array([0]), self._target_mm.copy(), self._speed_cm_s.copy()
        )

    def _send(self, payload: bytes) -> None:
        if self.client is None:
            return
        try:
            self.client.sendall(payload)
        except OSError:
            self._drop_client()

    # -- time -------------------------------------------------------------------------
    def _tick(self, now: float, deadline: float) -> None:
        em = self.emulator
        behind = int((now - deadline) // self.period_s)
        for _ in range(behind):
            em.apply_pending()
            em.integrate()
        self.stats.missed_ticks += behind
        self._tick_index += behind + 1
        em.apply_pending()
        if self.client is not None:
            position_mm, force = em.measured()
            clock = time.strftime("%H:%M:%S", time.gmtime(em.t))
            self._send(format_sample(clock, self.rom.to_au(position_mm), -force))
            self.stats.samples_sent += 1
        em.integrate()

    def status_line(self) -> str:
        s = self.stats
        who = "connected" if self.client is not None else "none"
        rejects = sum(s.rejects.values())
        return (
            f"t {self.emulator.t:8.2f} s  client {who}  samples {s.samples_sent}  "
            f"clients {s.clients}  refused {s.refused}  rejects {rejects}"
        )
