"""The safety stage: every command within limits, whatever the patient, knobs or NaNs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from amadeo_console.core.controllers import ControllerConfig, ControllerKind
from amadeo_console.core.engine import Loop
from amadeo_console.core.exercise import GraspRelease
from amadeo_console.core.protocol import Command, Flag, Mode
from amadeo_console.core.safety import SafetyConfig, SafetyStage
from amadeo_console.emulator.patient import PatientParams
from amadeo_console.emulator.robot import Emulator

SAFETY = SafetyConfig()
K = SAFETY.servo_stiffness_n_per_mm


def five(lo: float, hi: float) -> st.SearchStrategy[tuple[float, ...]]:
    return st.tuples(*[st.floats(lo, hi, allow_nan=False)] * 5)


@st.composite
def patients(draw: st.DrawFn) -> PatientParams:
    lo = draw(five(0.0, 50.0))
    span = draw(five(10.0, 50.0))
    return PatientParams(
        name="random",
        strength_n=draw(five(0.0, 15.0)),
        effort_n=draw(five(0.0, 3.0)),
        gain_n_per_mm=draw(five(0.0, 1.5)),
        damping_n_s_per_mm=draw(five(0.0, 0.03)),
        reaction_delay_s=draw(five(0.0, 0.3)),
        active_rom_min_mm=lo,
        active_rom_max_mm=tuple(min(100.0, a + b) for a, b in zip(lo, span, strict=True)),
        passive_stiffness_n_per_mm=draw(five(0.0, 0.08)),
        rest_position_mm=draw(five(20.0, 80.0)),
        spasticity_n_s_per_mm=draw(five(0.0, 0.05)),
        spastic_threshold_mm_s=draw(five(0.0, 20.0)),
        tremor_amplitude_n=draw(five(0.0, 0.5)),
        tremor_frequency_hz=draw(five(3.0, 10.0)),
        fatigue_per_j=draw(five(0.0, 1.0)),
        recovery_s=draw(five(10.0, 600.0)),
        initial_fatigue=draw(five(0.0, 0.9)),
        slacking_per_n=draw(five(0.0, 1.0)),
        slacking_s=draw(five(0.1, 60.0)),
    )


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")  # injected NaN/inf
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    patient=patients(),
    sensitivity=five(0.0, 1.0),
    mode=st.sampled_from([Mode.ACTIVE, Mode.PASSIVE]),
    kind=st.sampled_from(list(ControllerKind)),
    nan_step=st.integers(0, 299),
    nan_finger=st.integers(0, 4),
    nan_where=st.sampled_from(["position", "force", "weights", "none"]),
    seed=st.integers(0, 2**16),
)
def test_no_command_leaves_the_limits(
    patient: PatientParams,
    sensitivity: tuple[float, ...],
    mode: Mode,
    kind: ControllerKind,
    nan_step: int,
    nan_finger: int,
    nan_where: str,
    seed: int,
) -> None:
    cfg = ControllerConfig(kind=kind, mode=mode, sensitivity=sensitivity)
    em = Emulator([patient], GraspRelease(cfg.exercise), seed=seed)
    loop = Loop(cfg, 1, em.period_s, np.random.default_rng(seed))
    peak_force = 0.0
    for k in range(300):
        position, force = em.measured()
        if k == nan_step and nan_where in ("position", "force"):
            (position if nan_where == "position" else force)[nan_finger] = np.nan
        if k == nan_step and nan_where == "weights" and loop.controller.rlnn is not None:
            loop.controller.rlnn.wa2[nan_finger, 0] = np.inf
        (m, flags, setpoint, speed), internals = loop.period(k * em.period_s, position, force)
        assert np.all(np.isfinite(setpoint)) and np.all(np.isfinite(speed))
        assert np.all((setpoint >= 0.0) & (setpoint <= 100.0))
        assert np.all((speed >= 0.0) & (speed <= 10.0))
        assert np.all((m >= Mode.IDLE) & (m <= Mode.ACTIVE))
        known = np.isfinite(position)
        commanded = np.abs(setpoint[known] - position[known]) * K
        assert np.all(commanded <= SAFETY.max_force_n + 1e-9)
        em.receive(m, flags, setpoint, speed)
        em.advance()
        peak_force = max(peak_force, float(np.abs(em.truth().finger_force_n).max()))
        if k == nan_step and nan_where != "none" and (nan_where != "weights" or kind == "rlnn"):
            assert internals.nan_recovered[nan_finger]
    assert peak_force <= SAFETY.max_force_n + 2.0
    if nan_where != "none" and (nan_where != "weights" or kind == ControllerKind.RLNN):
        events = [e for e in loop.controller.events if e[2] == "nan_recovery"]
        assert events and events[0][1] == nan_finger
    if loop.controller.rlnn is not None:
        assert loop.controller.rlnn.all_finite()


def test_nan_weights_are_replaced_by_the_last_good_ones() -> None:
    cfg = ControllerConfig()
    loop = Loop(cfg, 1, 0.01, np.random.default_rng(1))
    x, f = np.full(5, 30.0), np.zeros(5)
    for k in range(150):
        loop.period(k * 0.01, x, f)
    good = loop.controller.rlnn.good_weights()["wa1"]
    loop.controller.rlnn.wa1[2, 0, 0] = np.nan
    _, internals = loop.period(1.5, x, f)
    assert internals.nan_recovered.tolist() == [False, False, True, False, False]
    assert np.array_equal(loop.controller.rlnn.wa1[2], good[2])
    assert np.isfinite(internals.desired_assist_n).all()


def test_protective_stop_latches_until_an_explicit_reset() -> None:
    stage = SafetyStage(SAFETY, 1, 0.01)
    x = np.full(5, 40.0)
    stage.protective_stop()
    for _ in range(3):
        mode, flags, sp, sv = stage.apply(
            np.array([Mode.ACTIVE]), x + 3, np.full(5, 10.0), x, np.zeros(5)
        )
        assert mode[0] == Mode.IDLE and flags[0] == Flag.STOP
        assert np.array_equal(sp, x) and np.all(sv == 0)
    stage.reset()
    mode, flags, _, _ = stage.apply(
        np.array([Mode.ACTIVE]), x + 3, np.full(5, 10.0), x, np.zeros(5)
    )
    assert mode[0] == Mode.ACTIVE and flags[0] == 0


def test_a_finger_pushing_beyond_the_limit_is_yielded_to() -> None:
    stage = SafetyStage(SAFETY, 1, 0.01)
    x = np.full(5, 40.0)
    force = np.array([25.0, -25.0, 0.0, 0.0, 0.0])
    _, _, sp, _ = stage.apply(np.array([Mode.ACTIVE]), x - 5, np.full(5, 10.0), x, force)
    assert sp[0] > x[0]  # toward grasp, with the finger
    assert sp[1] < x[1]


@pytest.mark.parametrize(
    "bad",
    [
        {"position_setpoint": np.full(5, 101.0)},
        {"velocity_setpoint": np.full(5, -1.0)},
        {"velocity_setpoint": np.full(5, 10.5)},
        {"position_setpoint": np.array([1, 2, np.nan, 4, 5.0])},
        {"flags": 4},
    ],
)
def test_a_command_outside_the_protocol_cannot_be_built(bad: dict[str, object]) -> None:
    fields = {
        "seq": 1,
        "ack": 0,
        "mode": Mode.ACTIVE,
        "flags": 0,
        "position_setpoint": np.full(5, 50.0),
        "velocity_setpoint": np.full(5, 5.0),
    }
    fields.update(bad)
    with pytest.raises(ValueError):
        Command(**fields)  # type: ignore[arg-type]


@pytest.mark.parametrize("short", ["mode", "setpoint", "speed", "position", "force", "hold"])
def test_a_short_input_is_refused_not_read_past(short: str) -> None:
    # The kernel reads as many values as there are fingers: a short array must not be
    # completed from whatever memory follows it.
    stage = SafetyStage(SafetyConfig(), 2, 0.01)
    args = {
        "mode": np.array([2, 2]),
        "setpoint": np.full(10, 30.0),
        "speed": np.full(10, 5.0),
        "position": np.full(10, 29.0),
        "force": np.zeros(10),
        "hold": np.zeros(2, dtype=bool),
    }
    args[short] = args[short][:-1]
    with pytest.raises(ValueError, match="the safety stage needs"):
        stage.apply(
            args["mode"],
            args["setpoint"],
            args["speed"],
            args["position"],
            args["force"],
            args["hold"],
        )


@pytest.mark.parametrize("spec", ["rlnn", "pid", "wolbrecht", "rlnn+assist"])
@pytest.mark.parametrize("absurd", [1e308, -1e308, 1e200])
def test_an_absurd_finite_position_costs_one_recovery(spec: str, absurd: float) -> None:
    """One reading far beyond the travel (finite, so not held as a NaN is) may overflow
    the velocity filter: the NaN guard then drops that finger to friction for that one
    period and the filter restarts (before, it stayed NaN: a recovery every period for
    the rest of the session). Every command stays within the travel."""
    from amadeo_console.core.controllers import Controller
    from amadeo_console.core.variants import Variant

    cfg = Variant.parse(spec).apply(ControllerConfig())
    ctrl = Controller(cfg, 1, 0.01, np.random.default_rng(0))
    stage = SafetyStage(cfg.safety, 1, 0.01)
    recovered = 0
    for k in range(300):
        position = np.full(5, 40.0)
        if k == 50:
            position[2] = absurd
        (_, _, setpoint, _), internals = ctrl.command(k * 0.01, position, np.zeros(5), stage)
        recovered += int(internals.nan_recovered.sum())
        assert np.all((setpoint >= 0.0) & (setpoint <= 100.0)), k
    assert recovered <= 1
    assert np.isfinite(ctrl.velocity).all()
