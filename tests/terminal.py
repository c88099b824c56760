"""A real command in a pseudo-terminal, as a user's terminal (or SSH) runs it: keys in,
the screen's text out (escape sequences stripped), every byte stamped with the time it
came; and the process tree under it, read from /proc."""

from __future__ import annotations

import contextlib
import fcntl
import os
import pty
import re
import signal
import struct
import subprocess
import termios
import threading
import time
from pathlib import Path

ESCAPES = re.compile(rb"\x1b(\[[0-?]*[ -/]*[@-~]|\][^\x07\x1b]*(\x07|\x1b\\)|[()][A-Z0-9]|[=>78M])")


class Terminal:
    """``argv`` in a pty of ``columns`` x ``rows``; read with ``text``/``wait_for``."""

    def __init__(
        self,
        argv: list[str],
        *,
        cwd: Path,
        env: dict[str, str] | None = None,
        columns: int = 100,
        rows: int = 30,
    ) -> None:
        master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, columns, 0, 0))
        environment = {"TERM": "xterm-256color", "COLUMNS": str(columns), "LINES": str(rows)}
        environment.update(env or {})
        self.process = subprocess.Popen(
            argv,
            cwd=cwd,
            env=environment,
            stdin=slave,
            stdout=slave,
            stderr=slave,
            start_new_session=True,  # its own session: the pty is its controlling terminal
        )
        os.close(slave)
        self.master = master
        self.chunks: list[tuple[float, bytes]] = []
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    @property
    def pid(self) -> int:
        return self.process.pid

    def _read(self) -> None:
        while True:
            try:
                data = os.read(self.master, 65536)
            except OSError:
                return  # the other side closed
            if not data:
                return
            with self._lock:
                self.chunks.append((time.monotonic(), data))

    def text(self, since: float = 0.0) -> str:
        """What came since ``since`` (monotonic), escape sequences removed."""
        with self._lock:
            raw = b"".join(data for t, data in self.chunks if t >= since)
        return ESCAPES.sub(b"", raw).decode("utf-8", "replace")

    def first_time(self, needle: str, since: float = 0.0) -> float | None:
        """When ``needle`` first appeared in what came after ``since`` (monotonic)."""
        with self._lock:
            chunks = [(t, data) for t, data in self.chunks if t >= since]
        seen = b""
        for t, data in chunks:
            seen += data
            if needle in ESCAPES.sub(b"", seen).decode("utf-8", "replace"):
                return t
        return None

    def wait_for(self, needle: str, timeout: float, since: float = 0.0) -> float:
        """When ``needle`` appeared (waiting up to ``timeout`` s); AssertionError if not."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            when = self.first_time(needle, since)
            if when is not None:
                return when
            time.sleep(0.02)
        raise AssertionError(f"{needle!r} not seen in {timeout} s; screen:\n{self.text()[-3000:]}")

    def send(self, keys: str) -> None:
        os.write(self.master, keys.encode())

    def close(self) -> None:
        """Kill whatever is left of the command's process group, and close the pty."""
        for pid in [self.pid, *descendants(self.pid)]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=5)
        with contextlib.suppress(OSError):
            os.close(self.master)


def parents() -> dict[int, int]:
    """Every process's parent, from /proc."""
    out: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        # pid (comm) state ppid ...: comm may hold spaces and parentheses.
        fields = stat[stat.rfind(")") + 2 :].split()
        if fields[0] != "Z":  # a zombie has ended; only its parent has not reaped it
            out[int(entry.name)] = int(fields[1])
    return out


def descendants(pid: int) -> list[int]:
    """The living processes under ``pid`` (children, theirs, ...)."""
    tree = parents()
    found: list[int] = []
    frontier = [pid]
    while frontier:
        parent = frontier.pop()
        kids = [p for p, pp in tree.items() if pp == parent]
        found += kids
        frontier += kids
    return found


def alive(pids: list[int]) -> list[int]:
    """Those of ``pids`` still running (zombies count as ended)."""
    tree = parents()
    return [p for p in pids if p in tree]
