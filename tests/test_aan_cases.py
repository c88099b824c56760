"""The four assist-as-needed cases (``core.aan``), each driven by the situation it
names: a finger keeping up, a finger that gives no force, a finger moving under its
own force but lagging, a blocked slide the finger pushes against."""

from __future__ import annotations

import numpy as np
import pytest

from amadeo_console.core.aan import AANCase
from amadeo_console.core.controllers import Controller, ControllerConfig, ControllerKind
from amadeo_console.core.exercise import GraspRelease
from amadeo_console.core.protocol import N_FINGERS
from amadeo_console.core.safety import SafetyStage

PERIOD_S = 0.010
QUARTER = 1.25  # s: a quarter of the 5 s cycle, the target moving toward grasp at 50 mm/s


def drive(lag_mm: float, force_n: float, moving: bool) -> tuple[np.ndarray, np.ndarray]:
    """A pid controller for 40 periods up to the quarter cycle: each finger ``lag_mm``
    behind the target (following it, or held where it was 40 periods before the
    end), pushing with ``force_n`` toward grasp. Returns the last period's AAN case
    and desired assistance per finger."""
    cfg = ControllerConfig(kind=ControllerKind.PID)
    ctrl = Controller(cfg, 1, PERIOD_S, np.random.default_rng(0))
    stage = SafetyStage(cfg.safety, 1, PERIOD_S)
    target = GraspRelease(cfg.exercise)
    times = QUARTER - PERIOD_S * np.arange(40)[::-1]
    aim = times + ctrl.lead_s
    start = float(target(aim[:1])[0][0]) - lag_mm
    internals = None
    for t, a in zip(times, aim, strict=True):
        x = float(target(np.array([a]))[0][0]) - lag_mm if moving else start
        position = np.full(N_FINGERS, x)
        force = np.full(N_FINGERS, force_n)
        _, internals = ctrl.command(float(t), position, force, stage)
    assert internals is not None
    return internals.aan_case, internals.desired_assist_n


def test_a_finger_that_keeps_up_gets_nothing() -> None:
    case, desired = drive(lag_mm=0.0, force_n=1.0, moving=True)
    assert np.all(case == AANCase.ADEQUATE)
    assert np.all(desired == 0.0)


def test_a_finger_without_force_gets_friction_and_the_tracking_term() -> None:
    case, desired = drive(lag_mm=12.0, force_n=0.0, moving=True)
    assert np.all(case == AANCase.FRICTION)
    # At least the friction it cannot overcome, pushed toward the target.
    assert np.all(desired > ControllerConfig().aan.friction_compensation_n)


@pytest.mark.parametrize("force_n", [1.0, 3.0])
def test_a_moving_finger_that_lags_gets_its_deficit(force_n: float) -> None:
    """Help only with the deficit: each newton the patient gives is one less the robot
    gives (measured: 11.25 N without force, 10.25 N with 1 N, 8.25 N with 3 N)."""
    case, desired = drive(lag_mm=12.0, force_n=force_n, moving=True)
    _, without_force = drive(lag_mm=12.0, force_n=0.0, moving=True)
    assert np.all(case == AANCase.TRACK)
    assert desired == pytest.approx(without_force - force_n, abs=1e-9)


def test_a_blocked_slide_pushed_against_gets_the_missing_force() -> None:
    """Force but no motion: the missing force, more than for a finger moving with the
    same lag (the tracking damping of the target's speed), less the patient's."""
    case, desired = drive(lag_mm=12.0, force_n=1.0, moving=False)
    no_push_case, no_push = drive(lag_mm=12.0, force_n=0.0, moving=False)
    _, moving_help = drive(lag_mm=12.0, force_n=1.0, moving=True)
    assert np.all(case == AANCase.SUPPLY) and np.all(no_push_case == AANCase.FRICTION)
    assert desired == pytest.approx(no_push - 1.0, abs=1e-9)
    assert np.all(desired > moving_help)
