"""Nothing moves without a live operator, and no process outlives its parent: the real
commands in a pty, killed the way crashes, OOM kills and closed laptops kill them."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from amadeo_tui import lifeline
from amadeo_tui.runner import ProcessRunner, SessionRunner
from amadeo_tui.sessions import SessionRequest, build_recorded_session
from core.engine import Session
from core.protocol import Flag, Mode
from core.recording import EVENTS, STATE, read_recording
from tests.kills import WatchedDevice, kill_the_command, kill_the_console, kill_the_session

LEFT_S = 2.0
"""No process may be left this long after its parent died."""


@pytest.fixture
def device() -> Iterator[WatchedDevice]:
    d = WatchedDevice()
    yield d
    d.stop()


def test_a_killed_console_stops_the_device_and_ends_its_session(
    device: WatchedDevice, tmp_path: Path
) -> None:
    seen = kill_the_console(device, tmp_path)
    assert seen.left_s is not None and seen.left_s < LEFT_S
    # Watched from the device: IDLE with STOP within 200 ms of the kill, nothing but
    # IDLE from then on.
    assert seen.stop_s < 0.200
    assert seen.commands_after[0].flags & Flag.STOP
    assert all(c.mode == Mode.IDLE for c in seen.commands_after)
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
    seen = kill_the_session(tmp_path)
    assert seen.shown_s < 0.200
    assert "NO SESSION" in seen.screen
    assert seen.emulator_left_s is not None and seen.emulator_left_s < LEFT_S
    assert seen.stop_note
    assert seen.exit_code == 1
    assert "error: the session process ended (killed by SIGKILL)" in seen.screen
    assert seen.left == []


@pytest.mark.parametrize(
    ("command", "ready"),
    [
        (["run", "--device", "emulator", "--duration", "60", "--no-record"], "session"),
        (["console", "--device", "emulator", "--duration", "60", "--no-record"], "ready"),
    ],
    ids=["run", "console"],
)
def test_no_process_outlives_a_killed_command(command: list[str], ready: str) -> None:
    left = kill_the_command(command, ready)  # run: its progress bar; console: its screen
    assert left is not None and left < LEFT_S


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
