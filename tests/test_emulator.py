"""The emulated Amadeo: slide physics, latches, latency, sensors, determinism."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import pytest

from amadeo_console.core.protocol import Flag, Mode, Status
from amadeo_console.emulator.patient import PatientParams, from_mapping, preset
from amadeo_console.emulator.robot import Emulator
from amadeo_console.emulator.slide import SlideParams


def still(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.full(np.shape(t), 50.0), np.zeros(np.shape(t))


def beyond(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An intention held past the end stop, at 150 mm."""
    return np.full(np.shape(t), 150.0), np.zeros(np.shape(t))


def constant_finger(force: float) -> PatientParams:
    """A finger that wants to be past the end stop (``beyond``), with the strength for
    only ``force`` (N): its push is that cap all along the travel, for 10 N/mm times
    the 50 mm or more it lacks is beyond it (and no spring, tremor or fatigue)."""
    return from_mapping(
        "push",
        {"strength_n": force, "gain_n_per_mm": 10.0, "passive_stiffness_n_per_mm": 0.0},
        preset("flaccid"),
    )


def emulator_with(
    patient: PatientParams,
    x0: float = 50.0,
    seed: int = 1,
    intention: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] = still,
    **slide: float,
) -> Emulator:
    return Emulator(
        [patient], intention, seed=seed, initial_position_mm=x0, slide=SlideParams(**slide)
    )


def idle(em: Emulator, steps: int) -> None:
    for _ in range(steps):
        em.receive(np.array([Mode.IDLE]), np.array([0]), em.x.copy(), np.zeros(5))
        em.advance()


def test_stiction_holds_a_slide_pushed_below_breakaway() -> None:
    em = emulator_with(constant_finger(2.2), intention=beyond)  # below the 2.4 N static friction
    idle(em, 100)
    assert np.allclose(em.x, 50.0)


def test_a_push_above_friction_moves_the_slide_to_the_end_stop() -> None:
    em = emulator_with(constant_finger(3.0), intention=beyond)
    idle(em, 300)
    assert np.allclose(em.x, 100.0)  # hard end stop, not beyond
    assert int(em.status()[0]) >> 3 == 0b11111  # all five end-stop bits


def test_the_force_sensor_measures_the_finger_with_noise_and_quantisation() -> None:
    em = emulator_with(constant_finger(1.0), intention=beyond, force_noise_n=0.03)
    samples = np.array([em.measured()[1] for _ in range(2000)])
    assert abs(samples.mean() - 1.0) < 0.01
    assert 0.02 < samples.std() < 0.04
    assert np.allclose(samples * 100, np.round(samples * 100))  # 0.01 N steps


def test_the_servo_holds_a_setpoint_and_respects_the_velocity_setpoint() -> None:
    em = emulator_with(preset("flaccid"), x0=20.0)
    em.patient.k_passive[:] = 0.0
    em.patient.tremor_amp[:] = 0.0
    speed_cm_s = 2.0  # 20 mm/s
    positions = []
    for _ in range(200):
        em.receive(
            np.array([Mode.PASSIVE]), np.array([0]), np.full(5, 60.0), np.full(5, speed_cm_s)
        )
        em.advance()
        positions.append(em.x.copy())
    v = np.diff(np.array(positions)[:, 2]) / em.period_s
    assert v.max() <= 20.0 * 1.1  # the reference never exceeds it; the slide lags, then catches up
    assert abs(np.median(v[v > 1.0]) - 20.0) < 0.5
    # A position servo without integral action stops inside its friction dead band.
    dead_band = SlideParams().static_friction_n / SlideParams().servo_stiffness_n_per_mm
    assert abs(positions[-1][2] - 60.0) <= dead_band + 0.05


def test_a_command_applies_one_period_later() -> None:
    em = emulator_with(preset("flaccid"), x0=50.0)
    em.receive(np.array([Mode.PASSIVE]), np.array([0]), np.full(5, 60.0), np.full(5, 10.0))
    em.advance()  # the period in which the command arrives: motor still free
    assert np.allclose(em.motor, 0.0)
    em.receive(np.array([Mode.PASSIVE]), np.array([0]), np.full(5, 60.0), np.full(5, 10.0))
    em.advance()
    assert np.all(em.motor > 0.5)


def test_stop_latches_until_reset_and_frees_the_motors() -> None:
    em = emulator_with(preset("flaccid"), x0=50.0)
    em.receive(np.array([Mode.PASSIVE]), np.array([Flag.STOP]), np.full(5, 80.0), np.full(5, 10.0))
    for _ in range(20):
        em.receive(np.array([Mode.PASSIVE]), np.array([0]), np.full(5, 80.0), np.full(5, 10.0))
        em.advance()
    assert int(em.status()[0]) & Status.STOPPED
    assert em.applied_mode[0] == Mode.IDLE
    assert np.allclose(em.motor, 0.0)
    em.receive(np.array([Mode.PASSIVE]), np.array([Flag.RESET]), np.full(5, 80.0), np.full(5, 10.0))
    for _ in range(5):
        em.advance()
    assert not int(em.status()[0]) & Status.STOPPED
    assert np.all(em.motor > 0.5)


def test_same_seed_same_physics_different_seed_different_noise() -> None:
    def run(seed: int) -> np.ndarray:
        em = Emulator([preset("moderate")], still, seed=seed)
        out = []
        for _ in range(50):
            em.advance()
            out.append(em.measured()[1])
        return np.array(out)

    assert np.array_equal(run(4), run(4))
    assert not np.array_equal(run(4), run(5))


@pytest.mark.parametrize("period_ms", [0.5, 51.0])
def test_periods_outside_1_to_50_ms_are_refused(period_ms: float) -> None:
    with pytest.raises(ValueError, match="1-50 ms"):
        Emulator([preset("mild")], still, seed=1, period_s=period_ms / 1000)


def test_a_bundled_emulator_that_cannot_start_says_why(monkeypatch: pytest.MonkeyPatch) -> None:
    """The bundled emulator tells its address before it builds its emulator (the host
    prepares meanwhile); if the build fails, claiming it says why, at once."""
    from amadeo_console.tui import sessions

    def broken(req: object, base: object) -> object:
        raise ValueError("no slide here")

    monkeypatch.setattr(sessions, "emulator_for", broken)  # the forked child has it too
    device = sessions.BundledEmulator(sessions.SessionRequest(device="emulator"), None)
    try:
        start = time.monotonic()
        with pytest.raises(sessions.SetupError, match="could not start: no slide here"):
            device.start()
        assert time.monotonic() - start < 3.0  # not the link's 5 s of silence
    finally:
        device.close()
