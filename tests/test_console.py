"""The session console: snapshots of its screens (frozen data, seeded), pilot tests
that its keys reach the engine and the device, and a run inside tmux (a pty, as over
SSH)."""

from __future__ import annotations

import asyncio
import html
import re
import shutil
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from textual.widgets import Input, Static

from amadeo_console.core.engine import SafePolicy, Session
from amadeo_console.core.protocol import Mode
from amadeo_console.core.recording import PERIODIC, read_recording
from amadeo_console.tui.console import ConsoleApp
from amadeo_console.tui.runner import SESSION_GONE, SESSION_SILENT, STOP_NOT_SENT, SessionRunner
from amadeo_console.tui.sessions import SessionRequest, build_session
from amadeo_console.tui.settings import SettingsScreen
from amadeo_console.tui.snapshot import Snapshot
from tests.conftest import ROOT
from tests.test_contrast import contrast


def frozen_snapshot(**changes: object) -> tuple[SessionRunner, Snapshot]:
    """A seeded 5 s sim session, run headless; its last view with the wall-clock
    figures fixed (so the screen is the same on every machine, every time)."""
    session, _ = build_session(SessionRequest(device="sim", duration_s=5.0, seed=1))
    runner = SessionRunner(session)
    runner.start()
    runner.wait(timeout=60)
    assert runner.finished and session.steps_done == 500
    snap = replace(runner.snapshot(), **{"loop_hz": 100.0, "state": "running", **changes})
    idle, _ = build_session(SessionRequest(device="sim", duration_s=5.0, seed=1))
    return SessionRunner(idle), snap


def app_for(ascii_only: bool = False, **changes: object) -> ConsoleApp:
    runner, snap = frozen_snapshot(**changes)
    return ConsoleApp(runner, frozen=snap, ascii_only=ascii_only)


ALARM_STATES: dict[str, dict[str, object]] = {
    "link lost": {
        "link": "lost",
        "alarms": ("LINK LOST: no STATE from the device",),
        "device": "udp://10.0.0.2:47200",
    },
    "safe": {
        "link": "SAFE",
        "alarms": ("DEVICE SAFE: its watchdog latched (press r to reset)",),
        "device": "udp://10.0.0.2:47200",
    },
    "tyros safe": {
        "link": "SAFE",
        "alarms": ("DEVICE SAFE: the tyroS link was lost (press r to reset)",),
        "device": "tyros://192.168.1.20:61585",
        "loop_hz": 20.0,
    },
    "stopped": {"link": "STOPPED", "alarms": ("PROTECTIVE STOP (press r to reset)",)},
    "session gone": {
        "state": "gone",
        "link": "gone",
        "loop_hz": 0.0,
        "alarms": (
            STOP_NOT_SENT,
            SESSION_GONE.format(why="the session process ended (killed by SIGKILL)"),
        ),
    },
    "session not answering": {
        "link": "silent",
        "loop_hz": 0.0,
        "alarms": (SESSION_SILENT.format(seconds=0.8),),
    },
    "recording failed": {
        "alarms": ("RECORDING FAILED: recording to sessions/x.mcap failed: No space left",),
        "recording": "sessions/x.mcap",
    },
}
"""Every alarm the console can show, as the snapshot a frozen console draws of it."""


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
        assert snap_compare(app_for(**ALARM_STATES["link lost"]))

    def test_stopped(self, snap_compare) -> None:  # type: ignore[no-untyped-def]
        assert snap_compare(app_for(**ALARM_STATES["stopped"]))

    def test_device_safe(self, snap_compare) -> None:  # type: ignore[no-untyped-def]
        assert snap_compare(app_for(**ALARM_STATES["safe"]))

    def test_tyros_safe(self, snap_compare) -> None:  # type: ignore[no-untyped-def]
        assert snap_compare(app_for(**ALARM_STATES["tyros safe"]))

    def test_session_gone(self, snap_compare) -> None:  # type: ignore[no-untyped-def]
        assert snap_compare(app_for(**ALARM_STATES["session gone"]))

    def test_recording_failed(self, snap_compare) -> None:  # type: ignore[no-untyped-def]
        assert snap_compare(app_for(**ALARM_STATES["recording failed"]))

    def test_session_not_answering(self, snap_compare) -> None:  # type: ignore[no-untyped-def]
        assert snap_compare(app_for(**ALARM_STATES["session not answering"]))

    def test_ascii_80x24(self, snap_compare) -> None:  # type: ignore[no-untyped-def]
        # --ascii: nothing beyond ASCII on the screen, borders included.
        app = app_for(ascii_only=True)
        assert snap_compare(app, terminal_size=(80, 24))

    def test_monochrome(self, snap_compare, monkeypatch) -> None:  # type: ignore[no-untyped-def]
        monkeypatch.setenv("NO_COLOR", "1")
        assert snap_compare(app_for(**ALARM_STATES["stopped"]))

    def test_help_screen(self, snap_compare) -> None:  # type: ignore[no-untyped-def]
        assert snap_compare(app_for(), press=["question_mark"])

    def test_settings_screen(self, snap_compare) -> None:  # type: ignore[no-untyped-def]
        assert snap_compare(app_for(rebuildable=True), press=["c"])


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


def rebuildable(patient: str = "moderate") -> tuple[ConsoleApp, SessionRunner]:
    """A live console whose session can be built again before start (as the real one)."""
    req = SessionRequest(device="sim", patient=patient, duration_s=30.0, seed=2)

    def build(r: SessionRequest) -> Session:
        return build_session(r)[0]

    runner = SessionRunner(build(req), realtime=True, build=build, request=req)
    return ConsoleApp(runner), runner


def test_the_patient_and_the_rlnn_are_chosen_before_start() -> None:
    asyncio.run(_the_patient_and_the_rlnn_are_chosen_before_start())


async def _the_patient_and_the_rlnn_are_chosen_before_start() -> None:
    app, runner = rebuildable()
    first = runner.session
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("tab", "left", "left")  # the index knob: 98 %, kept across
        await pilot.press("c")
        assert isinstance(app.screen, SettingsScreen)
        await pilot.press("ctrl+u", *"mild", "tab", "ctrl+u", *"12", "enter")
        assert not isinstance(app.screen, SettingsScreen)
        s = runner.session
        assert s is not first and s.info.patient == "mild"
        assert s.controller.rlnn is not None and s.controller.rlnn.wa1.shape[1] == 12
        await pilot.press("s")
        assert await until(lambda: s.steps_done > 10)
        assert s.controller.sensitivity[1] == pytest.approx(0.98)
        await pilot.press("q")


def test_a_bad_setting_is_one_line_on_the_screen_and_changes_nothing() -> None:
    asyncio.run(_a_bad_setting_is_one_line_on_the_screen_and_changes_nothing())


async def _a_bad_setting_is_one_line_on_the_screen_and_changes_nothing() -> None:
    app, runner = rebuildable()
    first = runner.session
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("c", "ctrl+u", *"nobody", "enter")
        error = str(app.screen.query_one("#settings-error", Static).render())
        assert "unknown patient 'nobody'" in error and "\n" not in error
        await pilot.press("ctrl+u", *"mild", "tab", "tab", "ctrl+u", *"-1", "enter")
        error = str(app.screen.query_one("#settings-error", Static).render())
        assert "learning_rate must be in (0, 1]" in error
        app.screen.query_one("#rate", Input).value = "0.05"
        app.screen.query_one("#preset", Input).value = "inf"  # float() takes it; we do not
        await pilot.press("enter")
        error = str(app.screen.query_one("#settings-error", Static).render())
        assert "preset_error must be in (0, 1)" in error
        await pilot.press("escape")
        assert runner.session is first and first.info.patient == "moderate"


async def settings_while_running(app: ConsoleApp, runner: SessionRunner, pilot) -> Session:  # type: ignore[no-untyped-def]
    """Start the session, let it run 10 periods, open the settings screen."""
    await pilot.press("s")
    s = runner.session
    assert await until(lambda: s.steps_done > 10)
    await pilot.press("c")
    assert isinstance(app.screen, SettingsScreen)
    return s


def test_learning_settings_change_while_running_and_are_recorded() -> None:
    asyncio.run(_learning_settings_change_while_running_and_are_recorded())


async def _learning_settings_change_while_running_and_are_recorded() -> None:
    app, runner = rebuildable()
    async with app.run_test(size=(80, 24)) as pilot:
        s = await settings_while_running(app, runner, pilot)
        assert app.screen.query_one("#patient", Input).disabled  # fixed once running
        assert app.screen.query_one("#hidden", Input).disabled
        app.screen.query_one("#rate-max", Input).value = "0.2"  # (typing is slow here)
        await pilot.press("tab", "tab", "tab", "tab", "enter")  # to the rate mode: switch
        await pilot.press("shift+tab", "enter")  # apply from the preset-error field
        rl = s.controller.rlnn
        assert rl is not None
        assert await until(lambda: rl.cfg.adaptive_learning_rate)
        assert rl.cfg.learning_rate_max == 0.2 and s.config.rlnn == rl.cfg
        assert await until(lambda: any(e[1] == "learning" for e in s.events))
        event = next(e for e in s.events if e[1] == "learning")
        assert event[2] == "self-adaptive 0.005-0.2, preset 5e-05"
        assert runner.session is s


def test_ctrl_c_quits_and_ends_the_session() -> None:
    asyncio.run(_ctrl_c_quits_and_ends_the_session())


async def _ctrl_c_quits_and_ends_the_session() -> None:
    app, runner = live()
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("s")
        assert await until(lambda: runner.session.steps_done > 5)
        assert app.return_code is None
        await pilot.press("ctrl+c")
        assert app.return_code == 0  # the app is exiting (not a "press q" notice)
    assert runner.finished  # unmounting stopped the session


@pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux")
def test_the_console_runs_in_tmux_and_quits_with_a_complete_recording(tmp_path: Path) -> None:
    name = f"amadeo-test-{time.monotonic_ns()}"
    amadeo = Path(ROOT / ".venv/bin/amadeo")
    command = (
        f"{amadeo if amadeo.exists() else 'amadeo'} console --device emulator --duration 60 "
        f"--out {tmp_path} --log-file {tmp_path / 'console.log'}"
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
        # The patient is chosen before start: the session process builds it again.
        keys = [["c"], ["C-u"], ["-l", "mild"], ["Enter"]]
        for key in keys:
            subprocess.run(["tmux", "send-keys", "-t", name, *key], check=True)
            time.sleep(0.3)
        deadline = time.monotonic() + 20
        while not screen().startswith("mild") and time.monotonic() < deadline:
            time.sleep(0.2)
        assert screen().startswith("mild"), screen()
        subprocess.run(["tmux", "send-keys", "-t", name, "s"], check=True)
        time.sleep(2.0)
        first = screen()
        time.sleep(1.5)
        second = screen()
        bars = [ln for ln in second.splitlines() if re.search(r" mm │", ln)]
        assert len(bars) == 5, second  # a position bar a finger, drawn with UTF-8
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
    (path,) = tmp_path.glob("*.mcap")  # the first patient's (empty) file is gone
    assert path.name.endswith("_mild.mcap")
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


@pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux")
def test_a_dropped_terminal_sighup_ends_the_session_cleanly(tmp_path: Path) -> None:
    """Killing the tmux session hangs up the console's terminal (SIGHUP), as a dropped
    SSH connection does: the recording is finished, no process is left behind, and the
    log (``--log-file``) holds the session's start and end."""
    name = f"amadeo-hup-{time.monotonic_ns()}"
    amadeo = Path(ROOT / ".venv/bin/amadeo")
    command = (
        f"{amadeo if amadeo.exists() else 'amadeo'} console --device emulator --duration 60 "
        f"--out {tmp_path} --log-file {tmp_path / 'console.log'}"
    )
    env = {"TERM": "xterm-256color", "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    subprocess.run(
        ["tmux", "new-session", "-d", "-s", name, "-x", "80", "-y", "24", command],
        check=True,
        cwd=ROOT,
        env=env,
    )
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            pane = subprocess.run(
                ["tmux", "capture-pane", "-p", "-t", name], capture_output=True, text=True
            ).stdout
            if "link" in pane:
                break
            time.sleep(0.2)
        subprocess.run(["tmux", "send-keys", "-t", name, "s"], check=True)
        time.sleep(2.0)
    finally:
        subprocess.run(["tmux", "kill-session", "-t", name], capture_output=True)

    def left_behind() -> list[str]:
        ps = subprocess.run(["ps", "-eww", "-o", "args"], capture_output=True, text=True).stdout
        return [line for line in ps.splitlines() if str(tmp_path) in line]

    deadline = time.monotonic() + 20
    while left_behind() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert left_behind() == []
    (path,) = tmp_path.glob("*.mcap")
    rec = read_recording(path)
    assert rec.complete, rec.problem  # finished: footer and index written
    counts = {t: len(rec.messages[t]) for t in PERIODIC}
    assert len(set(counts.values())) == 1 and counts[PERIODIC[0]] > 100
    lines = (tmp_path / "console.log").read_text().splitlines()
    assert " INFO console: emulator, moderate, rlnn, 60 s, patient id unassigned" in lines[0]
    assert " INFO console: ended after " in lines[-1]


def test_the_learning_panel_before_any_online_error() -> None:
    asyncio.run(_the_learning_panel_before_any_online_error())


async def _the_learning_panel_before_any_online_error() -> None:
    app = app_for(online_error=np.full(5, np.nan))
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        text = str(app.query_one("#learning", Static).render())
        assert "manual 0.05, preset 5e-05" in text and "10 hidden units" in text
        assert "online error -" in text


def test_the_stop_key_works_on_the_settings_screen() -> None:
    asyncio.run(_the_stop_key_works_on_the_settings_screen())


async def _the_stop_key_works_on_the_settings_screen() -> None:
    app, runner = rebuildable()
    async with app.run_test(size=(80, 24)) as pilot:
        s = await settings_while_running(app, runner, pilot)
        field = app.screen.focused
        assert isinstance(field, Input)  # a text field has the focus, and yet:
        before = field.value
        await pilot.press("space")
        assert s.safety.stop_latched.all()
        assert await until(lambda: any(e[1] == "device_stopped" for e in s.events))
        assert field.value == before  # the space went to the stop, not into the field


def screen_lines(svg: str) -> dict[int, list[tuple[str, str, str]]]:
    """Per line of a console screenshot (Rich's SVG): (text, colour, background) of
    each run of text, the colours as the picture draws them."""
    fills = dict(re.findall(r"\.([\w-]+) \{ fill: (#[0-9a-f]{6})", svg))
    backgrounds: dict[int, list[tuple[float, float, str]]] = {}
    height = float(re.search(r'clipPath id="[\w-]+line-1">\s*<rect[^>]* y="([\d.]+)"', svg)[1])
    top = float(re.search(r'clipPath id="[\w-]+line-0">\s*<rect[^>]* y="([\d.]+)"', svg)[1])
    step = height - top
    for fill, x, y, width in re.findall(
        r'<rect fill="(#[0-9a-f]{6})" x="([\d.]+)" y="([\d.]+)" width="([\d.]+)" height', svg
    ):
        line = round((float(y) - top) / step)
        backgrounds.setdefault(line, []).append((float(x), float(x) + float(width), fill))
    lines: dict[int, list[tuple[str, str, str]]] = {}
    for cls, x, text, line in (
        (m[0], float(m[1]), m[3], int(m[2]))
        for m in re.findall(
            r'<text class="([\w-]+)" x="([\d.]+)" y="[\d.]+" textLength="[\d.]+" '
            r'clip-path="url\(#[\w-]+line-(\d+)\)">([^<]*)</text>',
            svg,
        )
    ):
        text = html.unescape(text).replace("\xa0", " ")
        under = [fill for x0, x1, fill in backgrounds.get(line, []) if x0 <= x + 1 < x1]
        if text.strip() and under:
            lines.setdefault(line, []).append((text, fills[cls], under[0]))
    return lines


@pytest.mark.parametrize("state", list(ALARM_STATES))
def test_every_alarm_is_readable(state: str) -> None:
    """The alarm line, and the status bar's device state, at WCAG AA contrast (4.5:1)
    in the colours the screenshot draws."""
    asyncio.run(_every_alarm_is_readable(state))


async def _every_alarm_is_readable(state: str) -> None:
    app = app_for(**ALARM_STATES[state])
    async with app.run_test(size=(100, 30)) as pilot:
        await pilot.pause()
        svg = app.export_screenshot()
    lines = screen_lines(svg)
    alarm = lines[1]  # the second line: under the session line
    assert "ALARM:" in alarm[0][0]
    labels = ("link", "NO SESSION", "SESSION SILENT")
    status = [run for run in lines[27] if run[0].strip().startswith(labels)]
    assert status, lines[27]
    for text, colour, background in alarm + status:
        assert contrast(colour, background) >= 4.5, (text, colour, background)


def test_ascii_draws_nothing_beyond_ascii() -> None:
    asyncio.run(_ascii_draws_nothing_beyond_ascii())


async def _ascii_draws_nothing_beyond_ascii() -> None:
    for keys in ((), ("question_mark",), ("c",)):  # the panel, the help, the settings
        app = app_for(ascii_only=True, rebuildable=True, **ALARM_STATES["stopped"])
        async with app.run_test(size=(80, 24)) as pilot:
            await pilot.pause()
            for key in keys:
                await pilot.press(key)
                await pilot.pause()
            svg = app.export_screenshot()
        check_ascii(svg, {(): "thumb", ("question_mark",): "Keys", ("c",): "settings"}[keys])


def check_ascii(svg: str, expect: str) -> None:
    texts = [
        html.unescape(t)
        for t in re.findall(r'<text class="terminal-[\w-]*r\d+"[^>]*>([^<]*)<', svg)
    ]
    drawn = "".join(texts).replace("\xa0", " ")
    assert expect in drawn
    assert drawn.isascii(), sorted({c for c in drawn if not c.isascii()})


def test_w_steps_the_graph_window_and_its_axis_says_so() -> None:
    asyncio.run(_w_steps_the_graph_window_and_its_axis_says_so())


async def _w_steps_the_graph_window_and_its_axis_says_so() -> None:
    app = app_for()
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        seen = []
        for _ in range(4):
            graph = app.query_one("#graph", Static)
            seen.append((graph.border_title, str(graph.render()).splitlines()[-2].strip()))
            await pilot.press("w")
            await pilot.pause()
    assert [title for title, _ in seen] == [
        "middle · last 10 s", "middle · last 5 s", "middle · last 2 s", "middle · last 10 s"
    ]  # fmt: skip
    assert seen[1][1].startswith("└-5 s") and seen[1][1].endswith("now")


def test_clicking_the_mode_switch_switches_the_mode() -> None:
    asyncio.run(_clicking_the_mode_switch_switches_the_mode())


async def _clicking_the_mode_switch_switches_the_mode() -> None:
    app, runner = live()
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("s")
        assert await until(lambda: runner.snapshot().device_mode == Mode.ACTIVE)
        await pilot.click("#mode")
        assert await until(lambda: runner.snapshot().device_mode == Mode.PASSIVE)
        await pilot.press("q")
