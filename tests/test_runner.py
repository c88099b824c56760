"""The console's session runners: the history ring the session process sends in pieces,
and the session process itself."""

from __future__ import annotations

import pickle
import time
from dataclasses import fields, replace

import numpy as np
import pytest

from amadeo_console.core.engine import Session, Summary
from amadeo_console.core.protocol import N_FINGERS
from amadeo_console.tui.runner import History, ProcessRunner, SessionRunner, pack, unpack
from amadeo_console.tui.sessions import SessionRequest, build_session
from amadeo_console.tui.snapshot import HISTORY_ROWS, Snapshot


def push_rows(history: History, start: int, count: int) -> None:
    for k in range(start, start + count):
        five = np.full(N_FINGERS, float(k))
        history.push(k * 0.01, five, five + 0.1, five + 0.2, five + 0.3, five + 0.4)


def test_the_history_sent_in_pieces_is_the_session_s_history() -> None:
    rng = np.random.default_rng(7)
    source, mirror = History(700), History(700)
    sent = 0
    for _ in range(60):
        push_rows(source, source.written, int(rng.integers(0, 90)))
        sent, rows = source.since(sent)
        mirror.extend(sent, rows)
        theirs, ours = source.fields(), mirror.fields()
        assert theirs.keys() == ours.keys()
        for key in theirs:
            np.testing.assert_array_equal(theirs[key], ours[key])
    assert source.written > 2 * len(source.ring)  # the ring wrapped, more than once
    assert len(mirror.fields()["history_t"]) <= HISTORY_ROWS
    # The session built again (a new patient): its history starts afresh, and so does
    # the mirror's.
    source.clear()
    push_rows(source, 0, 5)
    sent, rows = source.since(0)
    mirror.extend(sent, rows)
    np.testing.assert_array_equal(mirror.fields()["history_t"], np.arange(5) * 0.01)
    np.testing.assert_array_equal(mirror.fields()["history_error"][:, 0], np.arange(5) + 0.4)


def test_the_thinned_history_keeps_the_newest_row_and_its_order() -> None:
    history = History(1000)
    push_rows(history, 0, 2500)
    t = history.fields()["history_t"]
    assert len(t) <= HISTORY_ROWS and t[-1] == 2499 * 0.01
    assert np.all(np.diff(t) > 0) and t[0] >= 1500 * 0.01


def build(req: SessionRequest) -> Session:
    return build_session(req)[0]


def run_to_its_end(runner: ProcessRunner) -> None:
    """Wait for the session process to be ready, start it, wait for its end."""
    deadline = time.monotonic() + 60
    while runner.snapshot().state == "preparing" and time.monotonic() < deadline:
        time.sleep(0.05)
    assert runner.snapshot().state == "ready"
    runner.start()
    deadline = time.monotonic() + 20
    while not runner.finished and time.monotonic() < deadline:
        time.sleep(0.05)
    assert runner.finished


def test_the_session_process_sends_frames_with_their_history() -> None:
    req = SessionRequest(device="sim", patient="mild", duration_s=2.0, seed=4)
    runner = ProcessRunner(build, req, realtime=True)
    try:
        # The first frame comes before the kernels are loaded (a few tens of ms when they
        # are cached), then it is ready.
        first = runner.snapshot()
        assert first.state in ("preparing", "ready") and len(first.history_t) == 0
        run_to_its_end(runner)
        snap = runner.snapshot()
        assert runner.finished and snap.t == 1.99
        assert snap.history_t[-1] == snap.t and np.all(np.diff(snap.history_t) > 0)
        np.testing.assert_array_equal(snap.history_position[-1], snap.position)
    finally:
        runner.stop()
    assert isinstance(runner.summary, Summary) and runner.summary.steps == 200


def test_a_snapshot_crosses_the_pipe_unchanged() -> None:
    session = build(SessionRequest(device="sim", patient="mild", duration_s=0.5, seed=4))
    runner = SessionRunner(session)
    runner.start()
    runner.wait(timeout=30)
    for snap in (runner.snapshot(), runner.snapshot(history=False)):
        back = unpack(pickle.loads(pickle.dumps(pack(snap))))
        for f in fields(Snapshot):
            ours, theirs = getattr(back, f.name), getattr(snap, f.name)
            if isinstance(theirs, np.ndarray):
                assert ours.shape == theirs.shape and ours.dtype == theirs.dtype, f.name
                np.testing.assert_array_equal(ours, theirs)
            else:
                assert ours == theirs and type(ours) is type(theirs), f.name


def test_a_refused_learning_change_is_shown_and_the_session_goes_on() -> None:
    session = build(SessionRequest(device="sim", patient="mild", duration_s=1.0, seed=4))
    runner = SessionRunner(session)
    runner.start()
    runner.wait(timeout=30)
    rl = session.controller.rlnn
    assert rl is not None
    with pytest.raises(ValueError, match="only the learning rate"):
        runner.configure("mild", replace(rl.cfg, discount=0.5))  # not a live setting
    with pytest.raises(ValueError, match="before start"):
        runner.configure("mild", replace(rl.cfg, hidden_units=12))
    # A request that fails on the control thread ends nothing: it is shown.
    runner._apply(lambda: session.set_sensitivity(7, 0.5))
    assert runner.error is None and runner.refused is not None
    assert any(a.startswith("REQUEST REFUSED") for a in runner.snapshot().alarms)
    runner.refused = (runner.refused[0] - 11.0, runner.refused[1])  # 11 s later: gone
    assert not any(a.startswith("REQUEST REFUSED") for a in runner.snapshot().alarms)


def test_a_rebuild_before_start_keeps_a_latched_stop() -> None:
    req = SessionRequest(device="sim", patient="mild", duration_s=1.0, seed=4)
    runner = SessionRunner(build(req), build=build, request=req)
    runner.protective_stop()
    assert runner.session.controller.rlnn is not None
    runner.configure("moderate", runner.session.controller.rlnn.cfg)
    assert runner.session.info.patient == "moderate"
    assert runner.session.safety.stop_latched.all()  # latched until the operator's reset
    assert any("PROTECTIVE STOP" in a for a in runner.snapshot().alarms)
    with pytest.raises(ValueError, match="unknown patient"):
        runner.configure("nobody", runner.session.controller.rlnn.cfg)
    assert runner.session.info.patient == "moderate" and runner.session.safety.stop_latched.all()


def test_a_runner_preparing_its_kernels_says_so_until_it_is_ready() -> None:
    runner = SessionRunner(build(SessionRequest(device="sim", duration_s=1.0)))
    runner.preparing = True
    assert runner.snapshot().state == "preparing"
    runner.preparing = False
    assert runner.snapshot().state == "ready"
    runner.start()
    runner.preparing = True  # only a session not yet started is preparing
    assert runner.snapshot().state in ("running", "finished")
    runner.wait(timeout=30)
