"""The real commands killed the way crashes, OOM kills and closed laptops kill them, and
what each side then saw, in time: shared by ``tests/test_liveness.py`` (which asserts)
and ``benchmarks/liveness.py`` (which prints)."""

from __future__ import annotations

import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from amadeo_console.core.protocol import Command, Mode, decode_command
from amadeo_console.emulator.server import EmulatorServer
from amadeo_console.tui.sessions import SessionRequest, emulator_for
from tests.terminal import Terminal, alive, descendants, parents

ROOT = Path(__file__).resolve().parents[1]
AMADEO = [sys.executable, "-m", "amadeo_console.tui.cli"]
WAIT_S = 5.0
"""How long a scenario waits for a process to go before it gives up, s."""


class WatchedDevice:
    """An emulated Amadeo on loopback (in this process) that notes when each valid
    COMMAND arrived, and its mode and flags: the device's side of the story."""

    def __init__(self) -> None:
        self.server = EmulatorServer(emulator_for(SessionRequest()), ("127.0.0.1", 0))
        self.commands: list[tuple[float, Command]] = []
        handle = self.server.handle

        def watched(data: bytes, addr: tuple[str, int], now: float) -> None:
            command = decode_command(data)
            if isinstance(command, Command):
                self.commands.append((time.monotonic(), command))
            handle(data, addr, now)

        self.server.handle = watched  # type: ignore[method-assign]
        self.server.start()

    @property
    def url(self) -> str:
        return f"udp://127.0.0.1:{self.server.address[1]}"

    def after(self, t: float) -> list[Command]:
        return [c for when, c in self.commands if when >= t]

    def first_after(self, t: float, mode: Mode) -> float:
        return next(when for when, c in self.commands if when >= t and c.mode == mode)

    def stop(self) -> None:
        self.server.stop()


def amadeo(*args: str) -> Terminal:
    """``amadeo ARGS`` in a pty."""
    return Terminal([*AMADEO, *args], cwd=ROOT, env={"PATH": os.environ["PATH"]})


def start_session(term: Terminal) -> None:
    """Wait for the console to be ready, press s, wait for it to run for 1 s."""
    term.wait_for("ready", 90)
    pressed = time.monotonic()
    term.send("s")
    term.wait_for("running", 30, since=pressed)
    time.sleep(1.0)


def gone_after(pids: list[int], since: float, seconds: float = WAIT_S) -> float | None:
    """When the last of ``pids`` had gone, s after ``since`` (None: not within
    ``seconds``)."""
    end = since + seconds
    while alive(pids):
        if time.monotonic() > end:
            return None
        time.sleep(0.002)
    return time.monotonic() - since


def kill(pid: int) -> float:
    """SIGKILL ``pid``; when it was sent (monotonic)."""
    killed = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    return killed


@dataclass(frozen=True)
class ConsoleKilled:
    """The console killed during an ACTIVE session on a watched device."""

    stop_s: float
    """From the kill to the device's first IDLE command, s."""
    commands_after: list[Command]
    """Every command the device got from then on."""
    left_s: float | None
    """From the kill to the last of its children gone, s (None: some stayed)."""


def kill_the_console(device: WatchedDevice, out: Path) -> ConsoleKilled:
    term = amadeo("console", "--device", device.url, "--duration", "60", "--out", str(out))
    try:
        start_session(term)
        running = [c for c in device.after(time.monotonic() - 0.5) if c.mode == Mode.ACTIVE]
        assert running, "the device got no ACTIVE command"
        tree = descendants(term.pid)
        assert tree, "no session process"
        killed = kill(term.pid)
        term.process.wait(timeout=5)
        left = gone_after(tree, killed)
    finally:
        term.close()
    stopped = device.first_after(killed, Mode.IDLE)
    later = [c for when, c in device.commands if when >= stopped]
    return ConsoleKilled(stopped - killed, later, left)


@dataclass(frozen=True)
class SessionKilled:
    """The session process killed under a console on the bundled emulator."""

    shown_s: float
    """From the kill to SESSION GONE on the console's screen, s."""
    emulator_left_s: float | None
    """From the kill to the bundled emulator gone, s (None: it stayed)."""
    stop_note: bool
    """After space, the screen said STOP NOT SENT."""
    exit_code: int
    screen: str
    """What the console showed, escape sequences removed."""
    left: list[int]
    """Processes of the console's tree still alive after it quit."""


def kill_the_session(out: Path) -> SessionKilled:
    term = amadeo("console", "--device", "emulator", "--duration", "60", "--out", str(out))
    try:
        start_session(term)
        tree = descendants(term.pid)
        tree_parents = parents()
        (session,) = [p for p in tree if tree_parents[p] == term.pid]
        assert len(tree) == 2, "expected the session process and its emulator"
        killed = kill(session)
        shown = term.wait_for("SESSION GONE", WAIT_S, since=killed)
        left = gone_after(tree, killed)
        pressed = time.monotonic()
        term.send(" ")  # the protective stop
        try:
            term.wait_for("STOP NOT SENT", 2, since=pressed)
            note = True
        except AssertionError:
            note = False
        term.send("q")
        code = term.process.wait(timeout=10)
        return SessionKilled(shown - killed, left, note, code, term.text(), alive([*tree]))
    finally:
        term.close()


def kill_the_command(command: list[str], ready: str, children: int = 0) -> float | None:
    """``amadeo COMMAND`` killed once ``ready`` is on its screen and its ``children``
    (processes under it; 0: a console's session and emulator, or a run's emulator) run:
    s from the kill to the last of them gone (None: some stayed)."""
    term = amadeo(*command)
    try:
        term.wait_for(ready, 90)
        wanted = children or (2 if command[0] == "console" else 1)
        end = time.monotonic() + 30
        while len(descendants(term.pid)) < wanted:
            assert time.monotonic() < end, "the command's children did not start"
            time.sleep(0.05)
        tree = descendants(term.pid)
        killed = kill(term.pid)
        term.process.wait(timeout=5)
        return gone_after(tree, killed)
    finally:
        term.close()
