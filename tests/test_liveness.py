"""Nothing moves without a live operator, and no process outlives its parent: the real
commands in a pty, killed the way crashes, OOM kills and closed laptops kill them."""

from __future__ import annotations

import os
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from amadeo_tui import lifeline
from amadeo_tui.runner import ProcessRunner, SessionRunner
from amadeo_tui.sessions import SessionRequest, build_recorded_session, emulator_for
from core.engine import Session
from core.protocol import Command, Flag, Mode, decode_command
from core.recording import EVENTS, STATE, read_recording
from emulator.server import EmulatorServer
from tests.conftest import ROOT
from tests.terminal import Terminal, alive, descendants, parents

AMADEO = [sys.executable, "-m", "amadeo_tui.cli"]
LEFT_S = 2.0
"""No process may be left this long after its parent died."""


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


@pytest.fixture
def device() -> Iterator[WatchedDevice]:
    d = WatchedDevice()
    yield d
    d.server.stop()


def console(*args: str) -> Terminal:
    return Terminal([*AMADEO, "console", *args], cwd=ROOT, env={"PATH": os.environ["PATH"]})


def start_session(term: Terminal) -> None:
    """Wait for the console to be ready, press s, wait for it to run for 1 s."""
    term.wait_for("ready", 90)
    pressed = time.monotonic()
    term.send("s")
    term.wait_for("running", 30, since=pressed)
    time.sleep(1.0)


def gone_within(pids: list[int], seconds: float) -> list[int]:
    """Those of ``pids`` still alive after waiting up to ``seconds``."""
    end = time.monotonic() + seconds
    while alive(pids) and time.monotonic() < end:
        time.sleep(0.02)
    return alive(pids)


def test_a_killed_console_stops_the_device_and_ends_its_session(
    device: WatchedDevice, tmp_path: Path
) -> None:
    term = console("--device", device.url, "--duration", "60", "--out", str(tmp_path))
    try:
        start_session(term)
        assert any(c.mode == Mode.ACTIVE for c in device.after(time.monotonic() - 0.5))
        tree = descendants(term.pid)
        assert tree  # the session process
        killed = time.monotonic()
        os.kill(term.pid, signal.SIGKILL)
        term.process.wait(timeout=5)
        assert gone_within(tree, LEFT_S) == []
    finally:
        term.close()
    # Watched from the device: IDLE with STOP within 200 ms of the kill, nothing but
    # IDLE from then on.
    stopped = device.first_after(killed, Mode.IDLE)
    assert stopped - killed < 0.200
    later = [c for when, c in device.commands if when >= stopped]
    assert later[0].flags & Flag.STOP and all(c.mode == Mode.IDLE for c in later)
    (path,) = tmp_path.glob("*.mcap")
    rec = read_recording(path)
    assert rec.complete, rec.problem
    messages = [e["message"] for e in rec.messages[EVENTS]]
    assert messages[-2] == "protective_stop: console gone"
    assert messages[-1].startswith("console_lost: the console's process is gone")
    assert len(rec.messages[STATE]) > 50  # the session ran a while before the kill


def test_a_killed_session_process_is_shown_and_its_stop_says_it_was_not_sent(
    tmp_path: Path,
) -> None:
    term = console("--device", "emulator", "--duration", "60", "--out", str(tmp_path))
    try:
        start_session(term)
        tree = descendants(term.pid)
        tree_parents = parents()
        (session,) = [p for p in tree if tree_parents[p] == term.pid]
        assert len(tree) == 2  # the session process and its bundled emulator
        killed = time.monotonic()
        os.kill(session, signal.SIGKILL)
        shown = term.wait_for("SESSION GONE", 5, since=killed)
        assert shown - killed < 0.200
        assert "NO SESSION" in term.text(since=shown)
        assert gone_within(tree, LEFT_S) == []  # the emulator went with its parent
        pressed = time.monotonic()
        term.send(" ")  # the protective stop
        term.wait_for("STOP NOT SENT", 2, since=pressed)
        term.send("q")
        assert term.process.wait(timeout=10) == 1
        assert "error: the session process ended (killed by SIGKILL)" in term.text()
        assert alive([term.pid, *tree]) == []
    finally:
        term.close()


@pytest.mark.parametrize(
    ("command", "ready"),
    [
        (["run", "--device", "emulator", "--duration", "60", "--no-record"], "session"),
        (["console", "--device", "emulator", "--duration", "60", "--no-record"], "ready"),
    ],
    ids=["run", "console"],
)
def test_no_process_outlives_a_killed_command(command: list[str], ready: str) -> None:
    term = Terminal([*AMADEO, *command], cwd=ROOT, env={"PATH": os.environ["PATH"]})
    try:
        term.wait_for(ready, 90)  # run: its progress bar; console: its screen
        end = time.monotonic() + 30
        while len(descendants(term.pid)) < (2 if command[0] == "console" else 1):
            assert time.monotonic() < end, "the command's children did not start"
            time.sleep(0.05)
        tree = descendants(term.pid)
        os.kill(term.pid, signal.SIGKILL)
        term.process.wait(timeout=5)
        assert gone_within(tree, LEFT_S) == []
    finally:
        term.close()


def _wait_for_end(conn: object) -> None:
    try:
        conn.recv()  # type: ignore[attr-defined]
    except EOFError:
        return


def test_a_lifeline_closes_for_real_with_later_children_forked() -> None:
    """The first child sees its pipe close when this side lets go, though a second
    child was forked after it (a fork copies every descriptor)."""
    first, first_end = lifeline.start(_wait_for_end, (), "first")
    second, second_end = lifeline.start(_wait_for_end, (), "second")
    try:
        lifeline.release(first_end)
        first.join(timeout=5)
        assert first.exitcode == 0 and second.is_alive()
    finally:
        lifeline.release(second_end)
        second.join(timeout=5)
        for p in (first, second):
            if p.is_alive():
                p.kill()
    assert second.exitcode == 0


def build(req: SessionRequest, folder: Path) -> Session:
    return build_recorded_session(req, folder)


def test_an_abandoned_session_stops_the_device_and_records_why(tmp_path: Path) -> None:
    session = build(SessionRequest(device="sim", duration_s=30.0, seed=3), tmp_path)
    runner = SessionRunner(session, realtime=True)
    runner.start()
    end = time.monotonic() + 30
    while session.steps_done < 50:
        assert time.monotonic() < end
        time.sleep(0.01)
    runner.abandon("the console's process is gone (test)")
    assert runner.finished
    assert session.steps_done < 30 / session.period_s
    (path,) = tmp_path.glob("*.mcap")
    rec = read_recording(path)
    assert rec.complete
    last = rec.messages["/amadeo/command"][-1]
    assert last["mode"] == Mode.IDLE and last["flags"] & Flag.STOP
    assert rec.messages[EVENTS][-1]["message"] == (
        "console_lost: the console's process is gone (test)"
    )


def build_sim(req: SessionRequest) -> Session:
    return build_recorded_session(req, None)


def test_the_console_s_runner_knows_when_its_session_process_is_gone() -> None:
    runner = ProcessRunner(build_sim, SessionRequest(device="sim", duration_s=30.0), realtime=True)
    try:
        runner.start()
        assert runner.snapshot().state in ("preparing", "ready", "running")
        os.kill(runner._process.pid, signal.SIGKILL)  # the test kills it
        end = time.monotonic() + 2
        while runner.snapshot().state != "gone":
            assert time.monotonic() < end
            time.sleep(0.01)
        snap = runner.snapshot()
        assert snap.link == "gone" and snap.alarms[0].startswith("SESSION GONE")
        assert "killed by SIGKILL" in snap.alarms[0]
        assert runner.protective_stop() is False
        assert runner.snapshot().alarms[0].startswith("STOP NOT SENT")
    finally:
        runner.stop()
    assert runner.gone is not None
