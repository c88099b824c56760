"""Nothing moves without a live operator, and no process outlives its parent: the real
commands in a pty, killed the way crashes, OOM kills and closed laptops kill them."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from amadeo_console.core.engine import SafePolicy, Session
from amadeo_console.core.protocol import Flag, Mode
from amadeo_console.core.recording import EVENTS, STATE, read_recording
from amadeo_console.tui import lifeline
from amadeo_console.tui.runner import (
    CONSOLE_SILENT_S,
    SESSION_SILENT_S,
    ProcessRunner,
    SessionRunner,
)
from amadeo_console.tui.sessions import SessionRequest, build_recorded_session
from tests.kills import WatchedDevice, kill_the_command, kill_the_console, kill_the_session

LEFT_S = 1.0
"""No process may be left this long after its parent died, s (issue 13: 1 s)."""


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
    assert messages[-3] == "protective_stop: console gone"
    assert messages[-2].startswith("console_lost: the console's process is gone")
    assert messages[-1].startswith("link_stats: ")  # what the link counted, last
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


POLICY = ["--controller", "python:amadeo_console.core.policy:pid_assistance"]


@pytest.mark.parametrize(
    ("command", "ready", "children"),
    [
        (["run", "--device", "emulator", "--duration", "60", "--no-record"], "session", 1),
        (["console", "--device", "emulator", "--duration", "60", "--no-record"], "ready", 2),
        # The emulator and the policy's process; and under a console, its session too.
        (["run", "--device", "emulator", *POLICY, "--duration", "60", "--no-record"], "session", 2),
        (
            ["console", "--device", "emulator", *POLICY, "--duration", "60", "--no-record"],
            "ready",
            3,
        ),
    ],  # fmt: skip
    ids=["run", "console", "run-policy", "console-policy"],
)
def test_no_process_outlives_a_killed_command(
    command: list[str], ready: str, children: int
) -> None:
    # run: its progress bar; console: its screen
    left = kill_the_command(command, ready, children)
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


def until(predicate: Callable[[], bool], seconds: float) -> bool:
    end = time.monotonic() + seconds
    while not predicate():
        if time.monotonic() > end:
            return False
        time.sleep(0.01)
    return True


def test_a_reset_that_lands_inside_the_abandon_cannot_clear_its_stop(tmp_path: Path) -> None:
    """The operator's r, applied on the control thread just as the console dies: the
    abandoned session still ends on a command that carries STOP."""
    session = build(SessionRequest(device="sim", duration_s=30.0, seed=3), tmp_path)
    runner = SessionRunner(session, realtime=True)
    real_stop = session.protective_stop
    raced: list[str] = []

    def stop_then_reset(why: str = "operator") -> None:
        real_stop(why)
        if not raced:  # once: the queued reset, landing between its check and the stop
            raced.append(why)
            session.reset()

    runner.start()
    assert until(lambda: session.steps_done > 20, 30)
    session.protective_stop = stop_then_reset  # type: ignore[method-assign]
    runner.abandon("the console's process is gone (test)")
    assert runner.finished and raced == ["console gone"]
    rec = read_recording(next(tmp_path.glob("*.mcap")))
    last = rec.messages["/amadeo/command"][-1]
    assert last["mode"] == Mode.IDLE and last["flags"] & Flag.STOP
    assert rec.messages[EVENTS][-1]["message"].startswith("console_lost")


def test_an_abandon_while_the_link_is_down_ends_within_a_second(tmp_path: Path) -> None:
    """The console dies while no STATE comes (the link waits up to 10 s to give up):
    the wait is interrupted, and the recording ends whole with the error events."""
    device = WatchedDevice()
    try:
        session = build(
            SessionRequest(device=device.url, duration_s=30.0, safe_policy=SafePolicy.WAIT),
            tmp_path,
        )
        runner = SessionRunner(session)
        runner.start()
        assert until(lambda: session.steps_done > 50, 30)
    finally:
        device.stop()  # the device falls silent
    assert until(lambda: bool(session.device.lost), 2)  # type: ignore[attr-defined]
    began = time.monotonic()
    runner.abandon("the console's process is gone (test)")
    assert runner.finished and time.monotonic() - began < 1.0
    rec = read_recording(next(tmp_path.glob("*.mcap")))
    assert rec.complete
    messages = [e["message"] for e in rec.messages[EVENTS]]
    assert any(m.startswith("console_lost") for m in messages)
    assert messages[-2].startswith("link_gave_up")
    assert messages[-1].startswith("link_stats: ")


def test_a_silent_console_stops_its_session(tmp_path: Path) -> None:
    """A console that is alive but says nothing (frozen, stopped, hung) is no operator:
    the session latches the protective stop and goes on, stopped, for the operator."""
    runner = ProcessRunner(build_sim, SessionRequest(device="sim", duration_s=30.0), realtime=True)
    try:
        assert until(lambda: runner.snapshot().state == "ready", 60)
        runner.start()
        assert until(lambda: runner.snapshot().state == "running", 10)
        time.sleep(CONSOLE_SILENT_S + 0.5)  # no snapshot: no heartbeat
        snap = runner.snapshot()
        assert any("PROTECTIVE STOP" in a for a in snap.alarms), snap.alarms
        assert any("protective_stop: console silent" in e for e in snap.events)
        assert snap.state == "running"
    finally:
        runner.stop()


def test_a_session_process_that_stops_answering_is_shown() -> None:
    runner = ProcessRunner(build_sim, SessionRequest(device="sim", duration_s=30.0), realtime=True)
    pid = runner._process.pid  # the test freezes it
    try:
        assert until(lambda: runner.snapshot().state == "ready", 60)
        runner.start()
        assert until(lambda: runner.snapshot().state == "running", 10)
        os.kill(pid, signal.SIGSTOP)
        assert until(lambda: runner.snapshot().link == "silent", SESSION_SILENT_S + 1.0)
        assert runner.snapshot().alarms[0].startswith("SESSION NOT ANSWERING")
        os.kill(pid, signal.SIGCONT)
        assert until(lambda: runner.snapshot().link == "ok", 2)
    finally:
        os.kill(pid, signal.SIGCONT)
        runner.stop()
