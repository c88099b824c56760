"""``amadeo replay``: a recording played back in the console, read-only (play/pause,
seek, speed), with a frozen clock and a seeded recording."""

from __future__ import annotations

import asyncio
import hashlib
from pathlib import Path

import numpy as np
import pytest

from amadeo_console.core.protocol import Mode
from amadeo_console.core.recording import Recorder, read_recording
from amadeo_console.tui.console import Knob
from amadeo_console.tui.replay import ReplayApp, ReplayRunner
from amadeo_console.tui.sessions import SessionRequest, build_session, session_metadata


def record(path: Path) -> Path:
    """A seeded 6 s sim session: the index knob to 60 % at 2 s, a protective stop at
    4.5 s."""
    req = SessionRequest(device="sim", patient="mild", duration_s=6.0, seed=3)
    session, _ = build_session(req)
    session.recorder = Recorder(path, session_metadata(req, session, "P-0001", 0.0))
    for k, _ in enumerate(session.steps()):
        if k == 200:
            session.set_sensitivity(1, 0.6)
        if k == 450:
            session.protective_stop()
    return path


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record(tmp_path_factory.mktemp("replay") / "replay.mcap")


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_the_replay_screen(snap_compare, recording: Path) -> None:  # type: ignore[no-untyped-def]
    runner = ReplayRunner(read_recording(recording), clock=Clock())
    assert snap_compare(ReplayApp(runner), press=["right", "2"], terminal_size=(80, 24))


def test_play_pause_seek_and_speed_follow_the_recording(recording: Path) -> None:
    asyncio.run(_play_pause_seek_and_speed(recording))


async def _play_pause_seek_and_speed(recording: Path) -> None:
    before = hashlib.sha256(recording.read_bytes()).hexdigest()
    clock = Clock()
    runner = ReplayRunner(read_recording(recording), clock=clock)
    app = ReplayApp(runner)
    async with app.run_test(size=(80, 24)) as pilot:
        assert runner.snapshot().t == 0.0 and not runner.playing
        await pilot.press("p")
        clock.now += 1.0
        assert runner.cursor == pytest.approx(1.0)
        await pilot.press("plus")  # x2
        clock.now += 1.0
        assert runner.cursor == pytest.approx(3.0) and runner.speed == 2.0
        await pilot.press("space")  # pause: in a replay there is nothing else to stop
        clock.now += 5.0
        assert runner.cursor == pytest.approx(3.0) and not runner.playing
        snap = runner.snapshot()
        assert snap.sensitivity[1] == pytest.approx(0.6)  # the knob as it was recorded
        assert app.query_one("#knob-1", Knob).value == 60
        assert not app.query_one("#knob-1", Knob).focusable  # read-only
        await pilot.press("right")  # 3 + 5 s is past the end (5.99 s): the end
        assert runner.cursor == pytest.approx(5.99)
        await pilot.press("left")
        assert runner.cursor == pytest.approx(0.99)
        await pilot.press("home", "minus", "minus", "minus")
        assert runner.cursor == 0.0 and runner.speed == 0.25
        await pilot.press("end")
        snap = runner.snapshot()
        assert snap.link == "STOPPED" and snap.t == pytest.approx(5.99)
        await pilot.press("s", "m", "r", "c", "q")
    assert hashlib.sha256(recording.read_bytes()).hexdigest() == before


def test_the_replayed_values_are_the_recorded_ones(recording: Path) -> None:
    rec = read_recording(recording)
    runner = ReplayRunner(rec, clock=Clock())
    runner.seek(2.505)
    snap = runner.snapshot()
    k = 250  # t = 2.50 s: the newest period at the cursor
    state = rec.messages["/amadeo/state"][k]
    assert snap.position.tolist() == state["position"] and snap.force.tolist() == state["force"]
    assert snap.mode == Mode(state["mode"])
    assert len(snap.history_t) > 0 and snap.history_t[-1] == pytest.approx(2.5)
    assert snap.history_t[0] >= 0.0 and np.all(np.diff(snap.history_t) > 0)
    runner.seek(4.6)
    assert any("protective_stop" in a for a in runner.snapshot().alarms)
    runner.seek(1.0)
    assert runner.snapshot().alarms == ()


def test_a_replay_drives_nothing(recording: Path) -> None:
    """The requests of a live console change nothing of a replay; settings are refused."""
    rec = read_recording(recording)
    runner = ReplayRunner(rec, clock=Clock())
    runner.seek(2.505)
    before = runner.snapshot()
    runner.start()
    runner.set_mode(Mode.PASSIVE)
    runner.set_paused(True)
    runner.set_sensitivity(1, 0.1)
    runner.protective_stop()
    runner.reset()
    after = runner.snapshot()
    assert not runner.playing and after.t == before.t and after.mode == before.mode
    assert after.sensitivity == before.sensitivity and after.alarms == before.alarms
    with pytest.raises(ValueError, match="recorded settings"):
        runner.configure("healthy", before.rlnn)


def test_a_recording_without_a_whole_period_cannot_be_replayed(tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    recorder = Recorder(path, {"patient": "mild"})
    recorder.start()
    recorder.close()
    with pytest.raises(ValueError, match="no whole period to replay"):
        ReplayRunner(read_recording(path))
