"""The compiled closed loop (``emulator.closed_loop``) is the engine's loop, bit for bit.

Each test runs the same seeded session (or batch) twice: period by period through the
engine (``Session.steps``; a batch device without ``run_closed_loop``), and in one go
(``Session.run``; ``run_batch`` on the sim device, which runs the closed loop). Every
figure of the summary and every array of state after it must be the same bits.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from amadeo_console.core import kernels
from amadeo_console.core.controllers import Controller, ControllerConfig, ControllerKind
from amadeo_console.core.engine import BatchResult, Loop, Session, SessionInfo, run_batch
from amadeo_console.core.exercise import GraspRelease
from amadeo_console.core.protocol import Mode
from amadeo_console.core.rlnn import RLNNConfig
from amadeo_console.emulator.closed_loop import run_closed_loop
from amadeo_console.emulator.device import BatchSimulator
from amadeo_console.emulator.patient import PRESETS, preset
from amadeo_console.emulator.robot import Emulator
from amadeo_console.tui.sessions import SessionRequest, build_batch, build_session
from tests.conftest import EXAMPLES


class PeriodByPeriod:
    """A batch device that cannot run the loop itself: the engine's own loop runs."""

    def __init__(self, device: BatchSimulator) -> None:
        self.device = device
        self.period_s = device.period_s
        self.n_sessions = device.n_sessions

    def start(self) -> tuple[np.ndarray, np.ndarray]:
        return self.device.start()

    def exchange(self, *command: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.device.exchange(*command)


def state_arrays(loop: Loop, em: Emulator) -> dict[str, object]:
    """Everything a period changes, by name."""
    ctrl, pid, rl, safety, metrics = (
        loop.controller,
        loop.controller.pid,
        loop.controller.rlnn,
        loop.safety,
        loop.metrics,
    )
    state: dict[str, object] = {f"controller.{k}": getattr(ctrl, k) for k in Controller.FIELDS}
    state["controller.learned_state"] = ctrl.learned_state
    state |= {f"pid.{k}": getattr(pid, k) for k in pid.FIELDS}
    state |= {f"safety.{k}": getattr(safety, k) for k in ("last_position", "last_offset")}
    state["safety.counts"] = np.array(list(vars(safety.counts).values()))
    state |= {
        f"metrics.{k}": getattr(metrics, k)
        for k in ("sq_error", "assist_abs", "robot_work", "patient_work", "peak_force")
    }
    state["metrics.steps"] = np.array(metrics.steps)
    state["convergence.first"] = loop.convergence.first
    state["convergence.below_since"] = loop.convergence.below_since
    for k in ("x", "v", "ref", "ref_rate", "motor", "setpoint", "speed_mm_s", "mode", "t"):
        state[f"emulator.{k}"] = np.asarray(getattr(em, k))
    for k in ("finger_force", "active_force", "resistive_force"):
        state[f"emulator.{k}"] = np.asarray(getattr(em, k))
    state["emulator.fatigue"] = em.patient.fatigue
    state["emulator.slack"] = em.patient.slack
    state["emulator.commands_applied"] = em.commands_applied
    state["emulator.rng"] = np.array([str(em.rng.bit_generator.state)])
    state["events"] = np.array([str(ctrl.events)])
    if rl is not None:
        for k in ("u", "j", "td_error", "miss", "critic_error", "error", "learning_rate"):
            state[f"rlnn.{k}"] = getattr(rl, k)
        for k in ("have_prev", "converged", "good_wa", "good_wc"):
            state[f"rlnn.{k}"] = getattr(rl, k)
        for k, w in rl.weights().items():
            state[f"rlnn.{k}"] = w
        for k in ("actor", "critic", "_xb"):  # weights, traces, good ones; the last inputs
            state[f"rlnn.{k}"] = getattr(rl, k)
        state["rlnn.steps"] = np.array(rl.steps)
    return state


def assert_same_state(a: dict[str, object], b: dict[str, object]) -> None:
    assert a.keys() == b.keys()
    for name in a:
        x, y = np.asarray(a[name]), np.asarray(b[name])
        assert x.dtype == y.dtype and x.shape == y.shape, name
        if x.dtype.kind == "f":
            same = np.array_equal(x.view(np.int64), y.view(np.int64))  # bits: -0.0, NaNs
        else:
            same = np.array_equal(x, y)
        assert same, f"{name} differs"


def run_both(req: SessionRequest, tweak=None) -> tuple[Session, Session]:  # type: ignore[no-untyped-def]
    """The session of ``req`` period by period, then in one go (``tweak(session)``
    first, on each)."""
    sessions = []
    for fused in (False, True):
        session, _ = build_session(req)
        if tweak is not None:
            tweak(session)
        if fused:
            session.run()
        else:
            for _ in session.steps():
                pass
        sessions.append(session)
    return sessions[0], sessions[1]


def check(a: Session, b: Session) -> None:
    assert json.dumps(a.summary().to_json()) == json.dumps(b.summary().to_json())
    assert_same_state(
        state_arrays(a.loop, a.device.emulator),  # type: ignore[attr-defined]
        state_arrays(b.loop, b.device.emulator),  # type: ignore[attr-defined]
    )
    assert (a.steps_done, a.periods_elapsed, a.t) == (b.steps_done, b.periods_elapsed, b.t)
    assert a.safety.seq == b.safety.seq
    assert a.device._seq == b.device._seq  # type: ignore[attr-defined]  # noqa: SLF001
    assert np.array_equal(
        a.device.emulator.applied_seq,  # type: ignore[attr-defined]
        b.device.emulator.applied_seq,  # type: ignore[attr-defined]
    )


@pytest.mark.parametrize(
    "req",
    [
        SessionRequest(controller=ControllerKind.RLNN, duration_s=12.0),
        SessionRequest(controller=ControllerKind.PID, patient="spastic", duration_s=6.0),
        SessionRequest(controller=ControllerKind.CONSTANT, patient="severe", duration_s=6.0),
        SessionRequest(controller="emken+shared", patient="moderate", duration_s=12.0),
        SessionRequest(
            controller="wolbrecht", patient=str(EXAMPLES / "slacking.toml"), duration_s=6.0
        ),
        SessionRequest(controller="rlnn+assist", patient="moderate", duration_s=6.0),
        SessionRequest(controller=ControllerKind.RLNN, mode=Mode.PASSIVE, duration_s=6.0),
        SessionRequest(
            controller=ControllerKind.RLNN, patient="healthy", period_s=0.004, duration_s=3.0
        ),
        SessionRequest(
            controller=ControllerKind.RLNN,
            patient="flaccid",
            sensitivity=(1.0, 0.7, 0.4, 0.1, 0.0),
            duration_s=4.0,
            seed=7,
        ),
        SessionRequest(
            controller=ControllerKind.RLNN,
            rlnn=RLNNConfig(adaptive_learning_rate=True, turn_steps=7, hidden_units=4),
            duration_s=4.0,
        ),
        SessionRequest(
            controller=ControllerKind.RLNN,
            rlnn=RLNNConfig(preset_error=0.05, resume_factor=1.5, snapshot_steps=30),
            duration_s=4.0,
        ),
        SessionRequest(controller=ControllerKind.RLNN, duration_s=0.004),  # no period at all
        SessionRequest(controller=ControllerKind.RLNN, duration_s=0.73, period_s=0.020),
    ],
    ids=[
        "rlnn",
        "pid-spastic",
        "constant",
        "emken-shared",
        "wolbrecht-slacking",
        "rlnn-assist",
        "passive",
        "4ms",
        "knobs",
        "adaptive",
        "converging",
        "empty",
        "under-a-block",
    ],
)
def test_a_sim_session_runs_the_same_in_one_go(req: SessionRequest) -> None:
    a, b = run_both(req)
    check(a, b)


@pytest.mark.filterwarnings("ignore:overflow encountered")
def test_loaded_weights_run_the_same_in_one_go(tmp_path: Path) -> None:
    trained, _ = build_session(SessionRequest(duration_s=3.0, seed=5))
    trained.run()
    assert trained.controller.rlnn is not None
    path = tmp_path / "weights.npz"
    trained.controller.rlnn.save(path)
    a, b = run_both(SessionRequest(duration_s=3.0, weights=path))
    check(a, b)


def test_nan_recoveries_are_the_same_in_one_go() -> None:
    """Weights so large that the updates overflow: the NaN guard drops finger 1 to
    friction compensation and restores its weights, again and again. Finger 3's
    weights are finite but their sum is not: the guard looks, and finds nothing bad."""

    def huge(session: Session) -> None:
        rl = session.controller.rlnn
        assert rl is not None
        rl.wc2[1] = 1e200
        rl.wa2[3] = 1e308
        rl.snapshot()

    a, b = run_both(SessionRequest(duration_s=3.0), huge)
    recoveries = [e for e in a.controller.events if e[2] == "nan_recovery"]
    assert len(recoveries) > 10
    assert {finger for _, finger, _ in recoveries} == {1}
    check(a, b)


def test_what_one_go_cannot_run_runs_period_by_period(monkeypatch: pytest.MonkeyPatch) -> None:
    """A pause, a protective stop or another exercise: ``run`` steps period by period
    (the closed loop is never started), with the same result as ``steps``."""
    req = SessionRequest(duration_s=0.5)

    def never(*_: object, **__: object) -> None:
        raise AssertionError("the closed loop ran")

    monkeypatch.setattr("amadeo_console.emulator.device.run_closed_loop", never)

    def paused(session: Session) -> None:
        session.paused = True

    def stopped(session: Session) -> None:
        session.protective_stop()

    def other_exercise(session: Session) -> None:
        class Slower(GraspRelease):
            pass

        session.controller.active_exercise = Slower(session.config.exercise)

    for tweak in (paused, stopped, other_exercise):
        a, b = run_both(req, tweak)
        check(a, b)


def batch_both(
    sessions: int, kind: ControllerKind, duration_s: float, threads: int | None
) -> tuple[BatchResult, BatchResult, BatchSimulator, BatchSimulator]:
    patients = [preset(PRESETS[i % len(PRESETS)]) for i in range(sessions)]
    config = replace(ControllerConfig(kind=kind), sensitivity=(1.0, 0.9, 0.8, 0.5, 0.0))
    plain, fused = build_batch(patients, config, 3), build_batch(patients, config, 3)
    with kernels.threads(threads):
        a = run_batch(PeriodByPeriod(plain), config, duration_s, np.random.default_rng([3, 1]))
        b = run_batch(fused, config, duration_s, np.random.default_rng([3, 1]))
    return a, b, plain, fused


@pytest.mark.parametrize(
    ("sessions", "kind", "threads"),
    [
        (3, ControllerKind.RLNN, None),
        (3, ControllerKind.PID, None),
        (3, ControllerKind.EMKEN, None),
        (48, ControllerKind.RLNN, 1),  # 240 fingers: the batch kernels' path
        (48, ControllerKind.RLNN, None),  # ... and the sessions shared among threads
        (9, ControllerKind.RLNN, None),  # two groups of sessions, 5 and 4
    ],
)
def test_a_batch_runs_the_same_in_one_go(
    sessions: int, kind: ControllerKind, threads: int | None
) -> None:
    a, b, plain, fused = batch_both(sessions, kind, 1.5, threads)
    for i in range(sessions):
        info = SessionInfo(PRESETS[i % len(PRESETS)], 3, kind.value, "sim")
        assert a.summary(i, info) == b.summary(i, info)
    assert_same_state(state_arrays(a.loop, plain.emulator), state_arrays(b.loop, fused.emulator))


def test_a_batch_of_mixed_modes_runs_the_same_in_one_go() -> None:
    """Sessions PASSIVE and ACTIVE side by side (``Controller.set_mode`` per session):
    the period-by-period batch loop (as ``run_batch`` steps it) against the closed loop."""
    patients = [preset(PRESETS[i % len(PRESETS)]) for i in range(12)]
    config = ControllerConfig()
    runs = []
    for fused in (False, True):
        device = build_batch(patients, config, 4)
        loop = Loop(config, len(patients), device.period_s, np.random.default_rng([4, 1]))
        for session in (1, 2, 7):
            loop.controller.set_mode(Mode.PASSIVE, session=session)
        n_steps = 150
        if fused:
            assert device.run_closed_loop(loop, n_steps)
        else:
            position, force = device.start()
            for k in range(n_steps):
                (mode, flags, setpoint, speed), _ = loop.period(k * 0.01, position, force)
                position, force = device.exchange(mode, flags, setpoint, speed)
        runs.append(state_arrays(loop, device.emulator))
    assert_same_state(*runs)


def test_a_batch_reports_progress_per_simulated_second() -> None:
    patients = [preset("mild")] * 2
    seen: list[tuple[int, int]] = []
    config = ControllerConfig()
    run_batch(
        build_batch(patients, config, 1),
        config,
        2.5,
        np.random.default_rng(0),
        lambda done, total: seen.append((done, total)),
    )
    assert seen == [(100, 250), (200, 250), (250, 250)]


def test_the_closed_loop_refuses_a_latched_device() -> None:
    config = ControllerConfig()
    device = build_batch([preset("mild")], config, 1)
    loop = Loop(config, 1, device.period_s, np.random.default_rng(0))
    device.emulator.trip_watchdog(np.array([True]))
    assert not device.run_closed_loop(loop, 10)
    with pytest.raises(ValueError, match="latch"):
        run_closed_loop(loop, device.emulator, 10, np.zeros(5), np.zeros(5))
