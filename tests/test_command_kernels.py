"""A real-time period in one kernel call (``Controller.command_now``) is the one-by-one
path (``Controller.step``, ``SafetyStage.apply``, ``Controller.commanded``), bit for bit.

Two loops of the same settings and seed get the same measurements, period by period
(those an emulated patient answers the first loop's commands with, with NaNs and
infinities injected): one through ``Loop.command``'s kernel, one through the kernels
one by one. Every command, every field of the internals, every event and every array
of state must be the same bits, each period.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from core.controllers import Controller, ControllerConfig, ControllerKind, Internals
from core.engine import Loop
from core.exercise import GraspRelease
from core.protocol import Mode
from core.rlnn import RLNN, RLNNConfig
from emulator.device import Emulator
from emulator.patient import preset

PERIOD_S = 0.01


def one_by_one(loop: Loop, t: float, position: np.ndarray, force: np.ndarray, hold: object):
    ctrl, safety = loop.controller, loop.safety
    proposal, internals = ctrl.step(t, position, force)
    safe = safety.apply(
        proposal.mode, proposal.setpoint_mm, proposal.speed_cm_s, position, force, hold
    )
    ctrl.commanded(safe[2])
    return safe, internals


def same(a: object, b: object, what: str) -> None:
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape, what
    if a.dtype.kind == "f":
        assert np.array_equal(a.view(np.uint64), b.view(np.uint64)), what
    else:
        assert np.array_equal(a, b), what


def state(loop: Loop) -> dict[str, object]:
    ctrl, rl, safety = loop.controller, loop.controller.rlnn, loop.safety
    out: dict[str, object] = {f"ctrl.{k}": getattr(ctrl, k) for k in Controller.FIELDS}
    out |= {f"pid.{k}": getattr(ctrl.pid, k) for k in ctrl.pid.FIELDS}
    out |= {f"safety.{k}": getattr(safety, k) for k in ("last_position", "last_offset")}
    out["safety.counts"] = np.array(list(vars(safety.counts).values()))
    out["events"] = np.array([(t, f) for t, f, _ in ctrl.events]).reshape(-1, 2)
    if rl is not None:
        out |= {f"rl.{k}": getattr(rl, k) for k in (*RLNN.FIELDS, *RLNN.BOOL_FIELDS)}
        out |= {f"rl.{k}": getattr(rl, k) for k in ("wa1", "wa2", "wc1", "wc2")}
        out |= {f"rl.{k}": getattr(rl, k) for k in ("trace_a1", "trace_a2", "trace_c1")}
        out |= {f"rl.{k}": getattr(rl, k) for k in ("trace_c2", "good_wa", "good_wc")}
        out["rl.steps"] = np.array(rl.steps)
        out["rl._all_prev"] = np.array(rl._all_prev)  # noqa: SLF001
    return out


Event = Callable[[int, Loop, np.ndarray, np.ndarray], object]


def run_both(
    cfg: ControllerConfig,
    patient: str,
    periods: int,
    event: Event | None = None,
    sessions: int = 1,
) -> tuple[Loop, Loop, int]:
    """Both loops through ``periods``; ``event(k, loop, position, force)`` may change a
    loop (called on both) or the measurement (in place) and return a hold."""
    fast, slow = (Loop(cfg, sessions, PERIOD_S, np.random.default_rng(3)) for _ in range(2))
    patients = [preset(patient)] * sessions
    em = Emulator(patients, GraspRelease(cfg.exercise), seed=4, period_s=PERIOD_S)
    position, force = em.measured()
    recovered = 0
    for k in range(periods):
        t = k * PERIOD_S
        hold = None
        if event is not None:
            for loop in (fast, slow):
                hold = event(k, loop, position, force)
        safe_a, int_a = fast.command(t, position.copy(), force.copy(), hold)
        safe_b, int_b = one_by_one(slow, t, position.copy(), force.copy(), hold)
        at = f"period {k}"
        for name, a, b in zip(("mode", "flags", "setpoint", "speed"), safe_a, safe_b, strict=True):
            same(a, b, f"{at}: command {name}")
        for name in Internals.FIELDS:
            same(getattr(int_a, name), getattr(int_b, name), f"{at}: internals {name}")
        recovered += int(np.count_nonzero(int_a.nan_recovered))
        sa, sb = state(fast), state(slow)
        for name in sa:
            same(sa[name], sb[name], f"{at}: {name}")
        mode, _, setpoint, speed = safe_a
        em.receive(mode, np.zeros(sessions, dtype=np.int64), setpoint, speed)
        em.advance()
        position, force = em.measured()
    return fast, slow, recovered


@pytest.mark.parametrize(
    ("kind", "patient", "rlnn"),
    [
        (ControllerKind.RLNN, "moderate", RLNNConfig()),
        (ControllerKind.PID, "spastic", RLNNConfig()),
        (ControllerKind.CONSTANT, "mild", RLNNConfig()),
        (
            ControllerKind.RLNN,
            "severe",
            RLNNConfig(adaptive_learning_rate=True, turn_steps=7, snapshot_steps=13),
        ),
        (ControllerKind.RLNN, "healthy", RLNNConfig(preset_error=0.05, resume_factor=1.5)),
    ],
    ids=["rlnn", "pid", "constant", "adaptive-turns", "converging"],
)
def test_a_real_time_period_is_the_one_by_one_path(
    kind: ControllerKind, patient: str, rlnn: RLNNConfig
) -> None:
    fast, _, _ = run_both(ControllerConfig(kind=kind, rlnn=rlnn), patient, 400)
    assert fast.controller._realtime  # noqa: SLF001 (the kernel ran, not the fallback)


def test_knobs_modes_holds_and_stops_are_the_same() -> None:
    """Sensitivities, a PASSIVE spell, a hold, a protective stop and its reset."""

    def event(k: int, loop: Loop, position: np.ndarray, force: np.ndarray) -> object:
        ctrl = loop.controller
        if k == 40:
            ctrl.set_sensitivity(2, 0.3)
        if k == 80:
            ctrl.set_mode(Mode.PASSIVE)
        if k == 160:
            ctrl.set_mode(Mode.ACTIVE)
        if k == 200:
            loop.safety.protective_stop()
        if k == 230:
            loop.safety.reset()
        return np.array([True]) if 250 <= k < 270 else None

    fast, _, _ = run_both(ControllerConfig(), "moderate", 320, event)
    counts = fast.safety.counts
    assert counts.stopped_commands == 30


@pytest.mark.filterwarnings("ignore:overflow encountered", "ignore:invalid value")
def test_nan_recoveries_are_the_same() -> None:
    """A NaN position, an infinite force, and weights whose updates overflow: the NaN
    guard acts in the kernel as in numpy."""

    def event(k: int, loop: Loop, position: np.ndarray, force: np.ndarray) -> object:
        if k == 50:
            position[2] = np.nan
        if k == 90:
            force[4] = np.inf
        rl = loop.controller.rlnn
        if k == 130 and rl is not None:
            rl.wc2[1] = 1e200
            rl.wa2[3] = 1e308  # finite weights whose sum is not: nothing is bad
            rl.snapshot()  # good weights that overflow again: recovery after recovery
        return None

    fast, _, recovered = run_both(ControllerConfig(), "mild", 300, event)
    fingers = {f for _, f, _ in fast.controller.events}
    assert fingers == {1, 2, 4}
    assert recovered > 10


def test_an_exercise_of_another_kind_takes_the_one_by_one_path() -> None:
    class Shifted(GraspRelease):
        pass

    loop = Loop(ControllerConfig(), 1, PERIOD_S, np.random.default_rng(0))
    assert loop.controller.command_now(0.0, np.full(5, 20.0), np.zeros(5), loop.safety) is not None
    loop.controller.active_exercise = Shifted(loop.controller.cfg.exercise)
    position = np.full(5, 20.0)
    assert loop.controller.command_now(0.01, position, np.zeros(5), loop.safety) is None
    safe, _ = loop.command(0.01, position, np.zeros(5))  # the one-by-one path
    assert np.isfinite(safe[2]).all()


@pytest.mark.parametrize("kind", [ControllerKind.RLNN, ControllerKind.PID])
def test_a_small_batch_is_the_same_session_by_session(kind: ControllerKind) -> None:
    """Three sessions in one serial kernel call: per-session PASSIVE, hold and stop."""

    def event(k: int, loop: Loop, position: np.ndarray, force: np.ndarray) -> object:
        if k == 30:
            loop.controller.set_mode(Mode.PASSIVE, session=1)
        if k == 60:
            loop.safety.protective_stop(np.array([False, False, True]))
        if k == 90:
            loop.safety.reset()
        if k == 120:
            position[7] = np.nan  # session 1, finger 2
        return np.array([k % 50 < 5, False, False])

    fast, _, _ = run_both(ControllerConfig(kind=kind), "moderate", 200, event, sessions=3)
    assert fast.controller.one_call
    assert {f for _, f, _ in fast.controller.events} == {7}


@pytest.mark.filterwarnings("ignore:invalid value")
def test_settings_changed_during_a_session_are_the_same() -> None:
    """New learning settings, new weights, a snapshot, an exercise of another kind
    and back, a NaN in the very first period."""
    cfg = ControllerConfig()
    weights = RLNN(cfg.rlnn, 5, PERIOD_S, np.random.default_rng(9)).weights()

    class Shifted(GraspRelease):
        pass

    def event(k: int, loop: Loop, position: np.ndarray, force: np.ndarray) -> object:
        ctrl = loop.controller
        rl = ctrl.rlnn
        assert rl is not None
        if k == 0:
            force[0] = np.nan
        if k == 60:
            rl.set_learning(replace(cfg.rlnn, adaptive_learning_rate=True))
        if k == 120:
            rl.set_learning(replace(cfg.rlnn, learning_rate=0.2))
        if k == 150:
            rl.set_weights(weights)
        if k == 180:
            rl.snapshot()
        if k == 200:
            ctrl.active_exercise = Shifted(cfg.exercise)
        if k == 240:
            ctrl.active_exercise = GraspRelease(cfg.exercise)
        return None

    fast, _, _ = run_both(cfg, "mild", 300, event)
    assert fast.controller.one_call
    assert (0.0, 0, "nan_recovery") in fast.controller.events


def test_a_copied_loop_runs_as_the_original() -> None:
    """A copy copies every array apart; its PID, RLNN and safety stage still share the
    state the kernel updates."""
    loop = Loop(ControllerConfig(), 1, PERIOD_S, np.random.default_rng(0))
    em = Emulator([preset("moderate")], GraspRelease(loop.controller.cfg.exercise), seed=1)
    position, force = em.measured()
    loop.command(0.0, position, force)
    twin = copy.deepcopy(loop)
    for k in range(1, 40):
        safe, _ = loop.command(k * PERIOD_S, position, force)
        safe_twin, _ = twin.command(k * PERIOD_S, position, force)
        for a, b in zip(safe, safe_twin, strict=True):
            same(a, b, f"period {k}")
        mode, _, setpoint, speed = safe
        em.receive(mode, np.zeros(1, dtype=np.int64), setpoint, speed)
        em.advance()
        position, force = em.measured()
    for name, value in state(twin).items():
        same(value, state(loop)[name], name)
    ctrl = twin.controller
    assert np.shares_memory(ctrl.pid.integral, ctrl._rows)  # noqa: SLF001
    assert ctrl.rlnn is not None and np.shares_memory(ctrl.rlnn.u, ctrl._rows)  # noqa: SLF001
    assert np.shares_memory(twin.safety.kernel_fixed[0], twin.safety._rows)  # noqa: SLF001
    assert not np.shares_memory(ctrl._rows, loop.controller._rows)  # noqa: SLF001
