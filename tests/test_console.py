"""The session console: snapshots of its screens (frozen data, seeded), pilot tests
that its keys reach the engine and the device, and a run inside tmux (a pty, as over
SSH)."""

from __future__ import annotations

import asyncio
import shutil
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from amadeo_tui.console import ConsoleApp
from amadeo_tui.runner import SessionRunner, Snapshot
from amadeo_tui.sessions import SessionRequest, build_session
from core.engine import SafePolicy
from core.protocol import Mode
from core.recording import PERIODIC, read_recording
from tests.conftest import ROOT


def frozen_snapshot(**changes: object) -> tuple[SessionRunner, Snapshot]:
    """A seeded 5 s sim session, run headless; its last view with the wall-clock
    figures fixed (so the screen is the same on every machine, every time)."""
    session, _ = build_session(SessionRequest(device="sim", duration_s=5.0, seed=1))
    runner = SessionRunner(session)
    runner.start()
    runner.wait(timeout=60)
    assert runner.finished and session.steps_done == 500
    snap = replace(runner.snapshot(), loop_hz=100.0, state="running", **changes)
    idle, _ = build_session(SessionRequest(device="sim", duration_s=5.0, seed=1))
    return SessionRunner(idle), snap


def app_for(**changes: object) -> ConsoleApp:
    runner, snap = frozen_snapshot(**changes)
    return ConsoleApp(runner, frozen=snap)


class TestScreens:
    def test_main_screen_80x24(self, snap_compare) -> None:  # type: ignore[no-untyped-def]
        assert snap_compare(app_for(), terminal_size=(80, 24))

    def test_main_screen_120x40(self, snap_compare) -> None:  # type: ignore[no-untyped-def]
        assert snap_compare(app_for(), terminal_size=(120, 40))

    def test_a_knob_changed(self, snap_compare) -> None:  # type: ignore[no-untyped-def]
        assert snap_compare(app_for(), press=["tab", "tab", "shift+left", "left"])

    def test_passive_mode(self, snap_compare) -> None:  # type: ignore[no-untyped-def]
        assert snap_compare(app_for(mode=Mode.PASSIVE, device_mode=Mode.PASSIVE))

    def test_link_lost_alarm(self, snap_compare) -> None:  # type: ignore[no-untyped-def]
        alarm = ("LINK LOST: no STATE from the device",)
        assert snap_compare(app_for(link="lost", alarms=alarm, device="udp://10.0.0.2:47200"))

    def test_stopped(self, snap_compare) -> None:  # type: ignore[no-untyped-def]
        alarm = ("PROTECTIVE STOP (press r to reset)",)
        assert snap_compare(app_for(link="STOPPED", alarms=alarm))

    def test_help_screen(self, snap_compare) -> None:  # type: ignore[no-untyped-def]
        assert snap_compare(app_for(), press=["question_mark"])


def live(patient: str = "moderate") -> tuple[ConsoleApp, SessionRunner]:
    req = SessionRequest(device="sim", patient=patient, duration_s=30.0, seed=2)
    session, emulator = build_session(replace(req, safe_policy=SafePolicy.WAIT))
    runner = SessionRunner(session, realtime=True)
    return ConsoleApp(runner), runner


async def until(predicate, seconds: float = 5.0) -> bool:  # type: ignore[no-untyped-def]
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if predicate():
            return True
        await asyncio.sleep(0.01)
    return bool(predicate())


def test_knob_keys_change_the_sensitivity_in_the_controller() -> None:
    asyncio.run(_knob_keys_change_the_sensitivity_in_the_controller())


async def _knob_keys_change_the_sensitivity_in_the_controller() -> None:
    app, runner = live()
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("s")
        await pilot.press("tab", "shift+left")  # the second knob: index
        ctrl = runner.session.controller
        assert await until(lambda: ctrl.sensitivity[1] == pytest.approx(0.90))
        assert ctrl.sensitivity[0] == 1.0 and ctrl.sensitivity[2] == 1.0
        events = [e for e in runner.session.events if e[1] == "sensitivity"]
        assert events and events[-1][2] == "index 90 %"


def test_the_stop_key_latches_stopped_at_the_device_within_one_period() -> None:
    asyncio.run(_the_stop_key_latches_stopped_at_the_device_within_one_period())


async def _the_stop_key_latches_stopped_at_the_device_within_one_period() -> None:
    app, runner = live()
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("s")
        assert await until(lambda: runner.session.steps_done > 20)
        await pilot.press("space")
        s = runner.session
        assert await until(lambda: any(e[1] == "device_stopped" for e in s.events))
        pressed = next(t for t, k, _ in s.events if k == "protective_stop")
        latched = next(t for t, k, _ in s.events if k == "device_stopped")
        # The STOP goes with the next command; the STATE after it says STOPPED.
        assert latched - pressed <= 2 * s.period_s + 1e-9
        await pilot.press("q")


def test_the_mode_switch_reaches_the_device() -> None:
    asyncio.run(_the_mode_switch_reaches_the_device())


async def _the_mode_switch_reaches_the_device() -> None:
    app, runner = live()
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("s")
        assert await until(lambda: runner.snapshot().device_mode == Mode.ACTIVE)
        await pilot.press("m")
        assert await until(lambda: runner.snapshot().device_mode == Mode.PASSIVE)
        assert runner.session.controller.mode[0] == Mode.PASSIVE


def test_the_live_console_keeps_drawing_under_the_help_screen() -> None:
    asyncio.run(_the_live_console_keeps_drawing_under_the_help_screen())


async def _the_live_console_keeps_drawing_under_the_help_screen() -> None:
    app, runner = live()
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("s", "question_mark")
        assert await until(lambda: runner.session.steps_done > 30)
        assert app._shown is not None and app._shown.t > 0.2
        await pilot.press("space")  # the stop works on the help screen too
        assert await until(lambda: any(e[1] == "device_stopped" for e in runner.session.events))


@pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux")
def test_the_console_runs_in_tmux_and_quits_with_a_complete_recording(tmp_path: Path) -> None:
    name = f"amadeo-test-{time.monotonic_ns()}"
    amadeo = Path(ROOT / ".venv/bin/amadeo")
    command = (
        f"{amadeo if amadeo.exists() else 'amadeo'} console --device emulator --duration 60 "
        f"--out {tmp_path}"
    )
    subprocess.run(
        ["tmux", "new-session", "-d", "-s", name, "-x", "80", "-y", "24", command],
        check=True,
        cwd=ROOT,
        env={"TERM": "xterm-256color", "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)},
    )

    def screen() -> str:
        return subprocess.run(
            ["tmux", "capture-pane", "-p", "-t", name], capture_output=True, text=True
        ).stdout

    try:
        deadline = time.monotonic() + 20
        while "link" not in screen() and time.monotonic() < deadline:
            time.sleep(0.2)
        subprocess.run(["tmux", "send-keys", "-t", name, "s"], check=True)
        time.sleep(2.0)
        first = screen()
        time.sleep(1.5)
        second = screen()
        bars = [ln for ln in second.splitlines() if " pos " in ln]
        assert len(bars) == 5, second
        assert first != second  # the bars and the clock moved
        subprocess.run(["tmux", "send-keys", "-t", name, "q"], check=True)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            alive = subprocess.run(["tmux", "has-session", "-t", name], capture_output=True)
            if alive.returncode != 0:
                break
            time.sleep(0.2)
        else:
            pytest.fail("the console did not quit on q")
    finally:
        subprocess.run(["tmux", "kill-session", "-t", name], capture_output=True)
    (path,) = tmp_path.glob("*.mcap")
    rec = read_recording(path)
    assert rec.complete
    counts = {t: len(rec.messages[t]) for t in PERIODIC}
    assert len(set(counts.values())) == 1 and counts[PERIODIC[0]] > 200
    assert np.isfinite(rec.messages[PERIODIC[0]][-1]["position"]).all()


def test_a_stop_after_a_queued_reset_stays_latched() -> None:
    """r then space before the control thread got to the reset: the stop wins."""
    session, _ = build_session(SessionRequest(device="sim", duration_s=1.0))
    runner = SessionRunner(session)
    runner.reset()
    runner.protective_stop()
    while runner._requests:  # what the control thread does before the next period
        runner._requests.popleft()()
    assert session.safety.stop_latched.all() and not session._reset_next
    runner.reset()  # a reset asked for after the stop does clear it
    while runner._requests:
        runner._requests.popleft()()
    assert not session.safety.stop_latched.any() and session._reset_next
