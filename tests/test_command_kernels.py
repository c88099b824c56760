"""A control period (``Controller.command``: one call of
``core.command_kernels.command_period``) gives a session the same bits whatever runs
beside it, and whichever way its targets come.

A session alone and the same session in a batch (three sessions in the serial kernel,
forty in the threaded one) get the same measurements, period by period (those an
emulated patient answers the alone loop's commands with, NaNs and infinities
injected): every command, every field of the internals, every event and every array
of state must be the same bits, each period. An exercise of another kind (its targets
given to the kernel) that computes the standard formula must give the standard bits.
The formulas themselves are checked against numpy references in ``test_kernels``.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from amadeo_console.core.controllers import Controller, ControllerConfig, ControllerKind, Internals
from amadeo_console.core.engine import Loop
from amadeo_console.core.exercise import ContinuousPassiveMotion, GraspRelease
from amadeo_console.core.protocol import N_FINGERS, Mode
from amadeo_console.core.rlnn import RLNN, RLNNConfig
from amadeo_console.emulator.patient import preset
from amadeo_console.emulator.robot import Emulator

PERIOD_S = 0.01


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
    out["ctrl.learned_state"] = ctrl.learned_state.T  # fingers first, as the others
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
    return out


Event = Callable[[int, Loop, np.ndarray, np.ndarray, np.ndarray], object]


def part(value: object, session: int, sessions: int) -> object:
    """Session ``session``'s share of a batch's array (per finger or per session)."""
    a = np.asarray(value)
    if a.ndim == 0:
        return a
    if a.shape[0] == sessions * N_FINGERS:
        return a[session * N_FINGERS : (session + 1) * N_FINGERS]
    if a.shape[0] == sessions:
        return a[session : session + 1]
    return a


def run_alone_and_batched(
    cfg: ControllerConfig,
    patient: str,
    periods: int,
    sessions: int,
    event: Event | None = None,
) -> tuple[list[Loop], Loop, int]:
    """``sessions`` loops alone and one loop of them all through ``periods``, the
    batch's RLNN weights those of the loops alone. ``event(k, loop, position, force,
    who)`` may change a loop (called on the batch and on each loop alone; ``who``: the
    batch's sessions the loop holds, in order) or the measurement (in place: the
    batch's; a loop alone gets a copy of its share) and return a hold (per session
    of the loop)."""
    alone = [Loop(cfg, 1, PERIOD_S, np.random.default_rng(3 + s)) for s in range(sessions)]
    batch = Loop(cfg, sessions, PERIOD_S, np.random.default_rng(0))
    if batch.controller.rlnn is not None:
        weights = [lp.controller.rlnn.weights() for lp in alone]  # type: ignore[union-attr]
        batch.controller.rlnn.set_weights(
            {k: np.concatenate([w[k] for w in weights]) for k in weights[0]}
        )
    em = Emulator([preset(patient)] * sessions, GraspRelease(cfg.exercise), seed=4)
    position, force = em.measured()
    recovered = 0
    for k in range(periods):
        t = k * PERIOD_S
        everyone = np.arange(sessions)
        hold = event(k, batch, position, force, everyone) if event is not None else None
        safe_b, int_b = batch.command(t, position.copy(), force.copy(), hold)
        recovered += int(np.count_nonzero(int_b.nan_recovered))
        state_b = state(batch)
        for s, loop in enumerate(alone):
            own_hold = None
            if event is not None:
                share = part(position, s, sessions), part(force, s, sessions)
                own_hold = event(k, loop, share[0].copy(), share[1].copy(), everyone[s : s + 1])
            safe_a, int_a = loop.command(
                t, part(position, s, sessions).copy(), part(force, s, sessions).copy(), own_hold
            )
            at = f"period {k}, session {s}"
            names = ("mode", "flags", "setpoint", "speed")
            for name, a, b in zip(names, safe_a, safe_b, strict=True):
                same(a, part(b, s, sessions), f"{at}: command {name}")
            for name in Internals.FIELDS:
                same(
                    getattr(int_a, name),
                    part(getattr(int_b, name), s, sessions),
                    f"{at}: internals {name}",
                )
            state_a = state(loop)
            for name, value in state_a.items():
                if name == "events":
                    mine = [(t_, f - s * N_FINGERS) for t_, f, _ in batch.controller.events
                            if f // N_FINGERS == s]  # fmt: skip
                    same(value, np.array(mine).reshape(-1, 2), f"{at}: events")
                elif name != "safety.counts":
                    same(value, part(state_b[name], s, sessions), f"{at}: {name}")
        mode, _, setpoint, speed = safe_b
        em.receive(mode, np.zeros(sessions, dtype=np.int64), setpoint, speed)
        em.advance()
        position, force = em.measured()
    counted = [np.array(list(vars(loop.safety.counts).values())) for loop in alone]
    same(state(batch)["safety.counts"], np.sum(counted, axis=0), "safety counts")
    return alone, batch, recovered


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
        (ControllerKind.RLNN, "severe", RLNNConfig(role="assist", reinforcement="binary")),
        (ControllerKind.WOLBRECHT, "moderate", RLNNConfig()),
    ],
    ids=["rlnn", "pid", "constant", "adaptive-turns", "converging", "assist", "wolbrecht"],
)
def test_a_session_is_the_same_alone_or_in_a_batch(
    kind: ControllerKind, patient: str, rlnn: RLNNConfig
) -> None:
    run_alone_and_batched(ControllerConfig(kind=kind, rlnn=rlnn), patient, 300, 3)


@pytest.mark.filterwarnings("ignore:overflow encountered", "ignore:invalid value")
@pytest.mark.parametrize("kind", [ControllerKind.RLNN, ControllerKind.PID])
def test_the_threaded_batch_is_the_same_session_by_session(kind: ControllerKind) -> None:
    """Forty sessions (200 fingers): the kernel's threaded variant, with a PASSIVE
    session, a protective stop, holds, a NaN and overflowing weights."""

    def event(
        k: int, loop: Loop, position: np.ndarray, force: np.ndarray, who: np.ndarray
    ) -> object:
        ctrl = loop.controller
        for s in np.flatnonzero(who == 7):
            if k == 10:
                ctrl.set_mode(Mode.PASSIVE, session=int(s))
        if k == 20:
            loop.safety.protective_stop(who == 11)
        if k == 30:
            loop.safety.reset()
        if k == 25:
            position[(5 * 23 + 1) % len(position)] = np.nan  # the batch's: session 23
        rl = ctrl.rlnn
        if k == 35 and rl is not None:
            for i in np.flatnonzero(who == 31):
                rl.wc2[i * N_FINGERS + 4] = 1e200
        return np.array([s % 9 == 0 and 40 <= k < 45 for s in who])

    _, batch, recovered = run_alone_and_batched(
        ControllerConfig(kind=kind), "moderate", 60, 40, event
    )
    assert batch.controller.n >= 200
    assert batch.safety.counts.stopped_commands == 10
    assert recovered >= (2 if kind == ControllerKind.RLNN else 1)


def test_knobs_modes_holds_and_stops_are_the_same_in_a_batch() -> None:
    """Per-session sensitivities, a PASSIVE spell, holds, a protective stop and its
    reset, a NaN: each session of the batch as alone."""

    def event(
        k: int, loop: Loop, position: np.ndarray, force: np.ndarray, who: np.ndarray
    ) -> object:
        ctrl, last = loop.controller, who == 2
        for s in np.flatnonzero(last):
            if k == 40:
                ctrl.set_sensitivity(2, 0.3, session=int(s))
            if k == 80:
                ctrl.set_mode(Mode.PASSIVE, session=int(s))
        if k == 160:
            ctrl.set_mode(Mode.ACTIVE)
        if k == 200:
            loop.safety.protective_stop(last)
        if k == 230:
            loop.safety.reset()
        if k == 120:
            position[7 % len(position)] = np.nan  # the batch's: session 1, finger 2
        return np.array([250 <= k < 270 and s != 1 for s in who])

    alone, batch, _ = run_alone_and_batched(ControllerConfig(), "moderate", 320, 3, event)
    assert batch.safety.counts.stopped_commands == 30  # session 2, periods 200-229
    assert {f for _, f, _ in batch.controller.events} == {7}


@pytest.mark.filterwarnings("ignore:overflow encountered", "ignore:invalid value")
def test_nan_recoveries_are_the_same_in_a_batch() -> None:
    """A NaN position, an infinite force, and weights whose updates overflow."""

    def event(
        k: int, loop: Loop, position: np.ndarray, force: np.ndarray, who: np.ndarray
    ) -> object:
        if k == 50:
            position[2] = np.nan  # the batch's: session 0, finger 2
        if k == 90:
            force[-1] = np.inf  # the batch's: session 1, finger 4
        rl = loop.controller.rlnn
        if k == 130 and rl is not None:
            for i, s in enumerate(who):
                if s == 0:
                    rl.wc2[i * N_FINGERS + 1] = 1e200
                    rl.wa2[i * N_FINGERS + 3] = 1e308  # finite, with a sum that is not
            rl.snapshot()  # good weights that overflow again: recovery after recovery
        return None

    _, batch, recovered = run_alone_and_batched(ControllerConfig(), "mild", 300, 2, event)
    fingers = {f for _, f, _ in batch.controller.events}
    assert fingers == {1, 2, 9}
    assert recovered > 10


class Shifted(GraspRelease):
    """The standard grasp/release formula, as an exercise of another kind would give it
    (the controller evaluates it and hands the kernel the targets)."""

    def __call__(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        return super().__call__(t)


class Triangle(ContinuousPassiveMotion):
    """The standard CPM formula, likewise."""


def test_an_exercise_of_another_kind_gives_the_standard_bits() -> None:
    """Targets given to the kernel (``CF_TARGETS_GIVEN``) run the same period."""

    def event(k: int, loop: Loop) -> object:
        if k == 0 and loop is given:
            ctrl = loop.controller
            ctrl.active_exercise = Shifted(ctrl.cfg.exercise)
            ctrl.passive_exercise = Triangle(ctrl.cfg.exercise)
        if k == 60:
            loop.controller.set_mode(Mode.PASSIVE, session=0)
        if k == 150:
            loop.controller.set_mode(Mode.ACTIVE)
        return None

    cfg = ControllerConfig()
    standard = Loop(cfg, 2, PERIOD_S, np.random.default_rng(3))
    given = copy.deepcopy(standard)
    em = Emulator([preset("moderate")] * 2, GraspRelease(cfg.exercise), seed=4)
    position, force = em.measured()
    for k in range(200):
        t = k * PERIOD_S
        for loop in (standard, given):
            event(k, loop)
        safe_a, int_a = standard.command(t, position, force)
        safe_b, int_b = given.command(t, position, force)
        for a, b in zip(safe_a, safe_b, strict=True):
            same(a, b, f"period {k}: command")
        for name in Internals.FIELDS:
            same(getattr(int_a, name), getattr(int_b, name), f"period {k}: {name}")
        mode, _, setpoint, speed = safe_a
        em.receive(mode, np.zeros(2, dtype=np.int64), setpoint, speed)
        em.advance()
        position, force = em.measured()
    sa, sb = state(standard), state(given)
    for name in sa:
        same(sa[name], sb[name], name)


@pytest.mark.filterwarnings("ignore:invalid value")
def test_settings_changed_during_a_session_are_the_same_in_a_batch() -> None:
    """New learning settings, new weights, a snapshot, a NaN in the very first period."""
    cfg = ControllerConfig()
    weights = RLNN(cfg.rlnn, 5, PERIOD_S, np.random.default_rng(9)).weights()

    def event(
        k: int, loop: Loop, position: np.ndarray, force: np.ndarray, who: np.ndarray
    ) -> object:
        rl = loop.controller.rlnn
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
        return None

    _, batch, _ = run_alone_and_batched(cfg, "mild", 240, 2, event)
    assert (0.0, 0, "nan_recovery") in batch.controller.events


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


@pytest.mark.filterwarnings("ignore:overflow encountered", "ignore:invalid value")
def test_the_nan_guard_drops_a_bad_finger_to_friction_and_restores_its_network() -> None:
    """What the NaN guard must do, checked from outside: a finger whose measurement is
    NaN (finger 2) or whose critic overflows (finger 1) gets the friction
    compensation toward its target as its assistance, a reset PID and its last good
    weights with cleared traces; every other finger runs as if nothing happened (the
    same bits as a twin loop without the faults)."""
    cfg = ControllerConfig()
    faulty = Loop(cfg, 1, PERIOD_S, np.random.default_rng(3))
    em = Emulator([preset("moderate")], GraspRelease(cfg.exercise), seed=4)
    position, force = em.measured()
    for k in range(150):
        (mode, _, setpoint, speed), _ = faulty.command(k * PERIOD_S, position, force)
        em.receive(mode, np.zeros(1, dtype=np.int64), setpoint, speed)
        em.advance()
        position, force = em.measured()
    twin = copy.deepcopy(faulty)
    rl = faulty.controller.rlnn
    assert rl is not None
    good = rl.good_weights()
    held_x = faulty.controller.last_good_position[2]
    rl.wc2[1] = 1e200  # J overflows this period
    bad_position = position.copy()
    bad_position[2] = np.nan
    t = 150 * PERIOD_S
    _, inside = faulty.command(t, bad_position, force)
    _, clean = twin.command(t, position, force)

    assert list(np.flatnonzero(inside.nan_recovered)) == [1, 2]
    assert {(e[1], e[2]) for e in faulty.controller.events} == {
        (1, "nan_recovery"),
        (2, "nan_recovery"),
    }
    aan = cfg.aan
    for f, x in ((1, position[1]), (2, held_x)):
        x_ref, v_ref = inside.target_mm[f], inside.target_velocity_mm_s[f]
        moving = abs(v_ref) > aan.motion_threshold_mm_s
        direction = np.sign(v_ref) if moving else np.sign(x_ref - x)
        assert direction != 0
        assert inside.desired_assist_n[f] == aan.friction_compensation_n * direction
        assert inside.critic_j[f] == 0.0
        pid = faulty.controller.pid
        assert pid.integral[f] == pid.derivative[f] == pid.offset[f] == pid.rate[f] == 0.0
        assert np.isnan(pid.prev_measured[f])
        for name, value in rl.weights().items():
            assert np.array_equal(value[f], good[name][f]), name
        for trace in (rl.trace_a1, rl.trace_a2, rl.trace_c1, rl.trace_c2):
            assert not trace[f].any()
        assert not rl.have_prev[f] and rl.u[f] == 0.0 and rl.j[f] == 0.0
    others = [0, 3, 4]
    for name in Internals.FIELDS:
        same(getattr(inside, name)[others], getattr(clean, name)[others], name)
    for name, value in state(faulty).items():
        if name in ("events", "safety.counts", "rl.steps"):
            continue
        same(np.asarray(value)[others], np.asarray(state(twin)[name])[others], name)
