"""A tyroS data interface for the tests, written from its public description alone (the
issue's text), not from ``core.tyros``:

- TCP server, one client at a time (a second one is closed at once);
- about 20 samples a second, each ``<Amadeo>HH:MM:SS\\tp1..p5\\tf1..f5</Amadeo>\\r\\n``,
  decimal commas, positions -1 (flexion limit) ... 0 (extension limit), forces in N,
  negative toward flexion;
- commands ``<AmadeoCmd>...</AmadeoCmd>``: ``<targetPos>`` (five values, -1 ... 0),
  ``<velocity>`` (five values, 0 ... 0.2, taken as au/s here), ``<requestROM/>``
  answered by ``<AmadeoROM>`` with ten values (extension limits, then flexion limits).

The slides go to the target at the velocity. Faults to inject: every line split in
two writes, malformed and out-of-range lines, a closed connection.
"""

from __future__ import annotations

import re
import socket
import threading
import time
from dataclasses import dataclass, field

COMMAND = re.compile(rb"<AmadeoCmd>(.*?)</AmadeoCmd>", re.S)
TARGET = re.compile(r"^<targetPos>([^<]*)</targetPos>$")
VELOCITY = re.compile(r"^<velocity>([^<]*)</velocity>$")


def comma(x: float, decimals: int = 4) -> str:
    return f"{x:.{decimals}f}".replace(".", ",")


@dataclass
class Faults:
    split_lines: bool = False
    """Write every sample line in two pieces, 5 ms apart."""
    malformed_every: int = 0
    """After every n-th sample, a malformed line (0: none)."""
    out_of_range_every: int = 0
    """After every n-th sample, one with a position of -1.5 (0: none)."""
    close_after_s: float | None = None
    """Close the first client's connection this long after it connected."""
    answer_rom: bool = True
    stall_at_s: float | None = None
    """Send no samples from this long after the first client connected..."""
    stall_for_s: float = 1.0
    """...for this long, the connection open (commands still read)."""


@dataclass
class Peer:
    """The peer's state; ``start`` serves it in a thread."""

    faults: Faults = field(default_factory=Faults)
    period_s: float = 0.05
    extension: tuple[float, ...] = (-0.1, -0.1, -0.2, -0.1, -0.1)
    flexion: tuple[float, ...] = (-0.9, -0.9, -0.8, -0.9, -0.9)
    force_n: tuple[float, ...] = (-1.5, -1.0, 0.5, 1.0, 2.0)
    positions: list[float] = field(default_factory=lambda: [-0.15] * 5)
    targets: list[list[float]] = field(default_factory=list)
    velocities: list[list[float]] = field(default_factory=list)
    received_at: list[tuple[float, str]] = field(default_factory=list)
    sent_at: list[float] = field(default_factory=list)
    """When each sample went out (monotonic s)."""
    """When each command came (monotonic s) and which (target or velocity)."""
    target_texts: list[str] = field(default_factory=list)
    rom_requests: int = 0
    clients: int = 0
    refused: int = 0
    samples: int = 0
    malformed_sent: int = 0
    out_of_range_sent: int = 0
    bad_commands: int = 0

    def __post_init__(self) -> None:
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(4)
        self.port = self.listener.getsockname()[1]
        self.url = f"tyros://127.0.0.1:{self.port}"
        self._stop = threading.Event()
        self._closed_once = False
        self._velocity = [0.0] * 5
        self._target: list[float] | None = None
        self._lock = threading.Lock()

    def start(self) -> Peer:
        threading.Thread(target=self._accept_loop, daemon=True).start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self.listener.close()

    def _accept_loop(self) -> None:
        busy = threading.Event()
        while not self._stop.is_set():
            try:
                conn, _ = self.listener.accept()
            except OSError:
                return
            if busy.is_set():
                self.refused += 1
                conn.close()
                continue
            busy.set()
            self.clients += 1
            threading.Thread(target=self._serve, args=(conn, busy), daemon=True).start()

    def _serve(self, conn: socket.socket, busy: threading.Event) -> None:
        first = not self._closed_once
        connected = time.monotonic()
        reader = threading.Thread(target=self._read, args=(conn,), daemon=True)
        reader.start()
        next_at = time.monotonic()
        try:
            while not self._stop.is_set():
                close_after = self.faults.close_after_s
                if first and close_after is not None and time.monotonic() - connected > close_after:
                    self._closed_once = True
                    return
                next_at += self.period_s
                time.sleep(max(0.0, next_at - time.monotonic()))
                self._move()
                since = time.monotonic() - connected
                stall = self.faults.stall_at_s
                if first and stall is not None and stall <= since < stall + self.faults.stall_for_s:
                    continue
                self._send_sample(conn)
        except OSError:
            return
        finally:
            conn.close()
            busy.clear()

    def _move(self) -> None:
        with self._lock:
            if self._target is None:
                return
            for i in range(5):
                step = self._velocity[i] * self.period_s
                gap = self._target[i] - self.positions[i]
                self.positions[i] += max(-step, min(step, gap))

    def _send_sample(self, conn: socket.socket) -> None:
        self.samples += 1
        self.sent_at.append(time.monotonic())
        clock = time.strftime("%H:%M:%S")
        with self._lock:
            values = [comma(p) for p in self.positions] + [comma(f, 2) for f in self.force_n]
        line = f"<Amadeo>{clock}\t" + "\t".join(values) + "</Amadeo>\r\n"
        data = line.encode("ascii")
        if self.faults.split_lines:
            cut = len(data) // 2
            conn.sendall(data[:cut])
            time.sleep(0.005)
            conn.sendall(data[cut:])
        else:
            conn.sendall(data)
        n = self.samples
        if self.faults.malformed_every and n % self.faults.malformed_every == 0:
            self.malformed_sent += 1
            conn.sendall(b"<Amadeo>12:00:00\t-0,5\tnot a number</Amadeo>\r\n")
        if self.faults.out_of_range_every and n % self.faults.out_of_range_every == 0:
            self.out_of_range_sent += 1
            bad = "\t".join([comma(-1.5)] * 5 + [comma(0.0, 2)] * 5)
            conn.sendall(f"<Amadeo>12:00:00\t{bad}</Amadeo>\r\n".encode("ascii"))

    def _read(self, conn: socket.socket) -> None:
        buffer = b""
        while True:
            try:
                data = conn.recv(4096)
            except OSError:
                return
            if not data:
                return
            buffer += data
            while True:
                m = COMMAND.search(buffer)
                if m is None:
                    break
                buffer = buffer[m.end() :]
                self._command(m.group(1).decode("ascii").strip(), conn)

    def _command(self, body: str, conn: socket.socket) -> None:
        if body == "<requestROM/>":
            self.rom_requests += 1
            if self.faults.answer_rom:
                values = [comma(x) for x in (*self.extension, *self.flexion)]
                rom = "<AmadeoROM>" + "\t".join(values) + "</AmadeoROM>\r\n"
                conn.sendall(rom.encode("ascii"))
            return
        for pattern, into in ((TARGET, self.targets), (VELOCITY, self.velocities)):
            m = pattern.match(body)
            if m is None:
                continue
            values = [float(v) for v in m.group(1).split("\t")]
            if len(values) != 5:
                self.bad_commands += 1
                return
            into.append(values)
            self.received_at.append((time.monotonic(), "target" if into is self.targets else
                                     "velocity"))  # fmt: skip
            with self._lock:
                if into is self.targets:
                    self.target_texts.append(m.group(1))
                    self._target = values
                else:
                    self._velocity = values
            return
        self.bad_commands += 1
