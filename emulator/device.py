"""The emulated Amadeo: slides, servo, patients and the device's latches, vectorised.

``Emulator`` holds any number of independent devices (sessions) at once, so batch
simulation steps them all with the same few numpy operations. ``SimulatedDevice``
wraps one of them behind the engine's Device interface (in-process, synchronous,
faster than real time, deterministic for a seed).

Timing follows the real link: a COMMAND answering the STATE of period k is applied
from the start of period k+1, so the emulator has one period of latency.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from core.protocol import (
    DEFAULT_PERIOD_S,
    N_FINGERS,
    PERIOD_RANGE_S,
    Command,
    Flag,
    Mode,
    State,
    Status,
)
from emulator.patient import PatientModel, PatientParams
from emulator.slide import TRAVEL_MM, SlideIntegrator, SlideParams, servo_reference

Intention = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
"""Maps per-finger times (s) to the target position (mm) and velocity (mm/s) shown."""


@dataclass(frozen=True)
class Truth:
    """What the emulator knows and a real device would not tell: for tests and metrics."""

    position_mm: np.ndarray
    velocity_mm_s: np.ndarray
    motor_force_n: np.ndarray
    finger_force_n: np.ndarray
    active_force_n: np.ndarray
    resistive_force_n: np.ndarray
    strength_cap_n: np.ndarray


class Emulator:
    """``n_sessions`` emulated devices; per-finger arrays are flat, session-major."""

    def __init__(
        self,
        patients: list[PatientParams],
        intention: Intention,
        *,
        seed: int,
        period_s: float = DEFAULT_PERIOD_S,
        slide: SlideParams | None = None,
        initial_position_mm: float | np.ndarray = 10.0,
    ) -> None:
        if not PERIOD_RANGE_S[0] <= period_s <= PERIOD_RANGE_S[1]:
            raise ValueError(f"period must be 1-50 ms, got {period_s * 1e3:g} ms")
        self.slide = slide or SlideParams()
        self.period_s = period_s
        self.integrator = SlideIntegrator(self.slide, period_s / self.slide.substeps)
        self.n_sessions = len(patients)
        n = self.n_sessions * N_FINGERS
        self.n = n
        self.rng = np.random.default_rng(seed)
        self.patient = PatientModel(patients, self.rng)
        self.intention = intention
        self.t = 0.0
        self.x = np.broadcast_to(np.asarray(initial_position_mm, float), (n,)).copy()
        self.v = np.zeros(n)
        self.ref = self.x.copy()
        self.ref_rate = np.zeros(n)
        self.motor = np.zeros(n)
        # Applied and pending command, per session / per finger.
        self.mode = np.zeros(self.n_sessions, dtype=np.int64)
        self.setpoint = self.x.copy()
        self.speed_mm_s = np.zeros(n)
        self._pending: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        self.safe = np.zeros(self.n_sessions, dtype=bool)
        self.stopped = np.zeros(self.n_sessions, dtype=bool)
        self.commands_applied = np.zeros(self.n_sessions, dtype=np.int64)
        self._finger = np.zeros(n)
        self._active = np.zeros(n)
        self._resist = np.zeros(n)
        self._measure_finger()

    # -- commands -------------------------------------------------------------
    def receive(
        self, mode: np.ndarray, flags: np.ndarray, setpoint_mm: np.ndarray, speed_cm_s: np.ndarray
    ) -> None:
        """Take the commands answering this period's STATE; applied from the next period.

        STOP and RESET act on the latches at once (a protective stop never waits).
        """
        flags = np.asarray(flags, dtype=np.int64)
        reset = (flags & Flag.RESET) != 0
        self.safe &= ~reset
        self.stopped &= ~reset
        self.stopped |= (flags & Flag.STOP) != 0
        self._pending = (
            np.asarray(mode, dtype=np.int64).copy(),
            np.asarray(setpoint_mm, dtype=float).copy(),
            np.asarray(speed_cm_s, dtype=float) * 10.0,
            flags,
        )

    def trip_watchdog(self, sessions: np.ndarray) -> None:
        """Latch SAFE (the device watchdog: no valid command in time)."""
        self.safe |= sessions

    @property
    def powered(self) -> np.ndarray:
        """Per finger: is the motor driving the slide now?"""
        on = (self.mode != Mode.IDLE) & ~self.safe & ~self.stopped
        return np.repeat(on, N_FINGERS)

    @property
    def applied_mode(self) -> np.ndarray:
        latched = self.safe | self.stopped
        return np.where(latched, int(Mode.IDLE), self.mode)

    # -- time -----------------------------------------------------------------
    def advance(self) -> None:
        """Integrate one period with the applied command, then apply the pending one."""
        p = self.slide
        integ = self.integrator
        h = integ.h
        powered = self.powered
        pat = self.patient
        motor_sum = np.zeros(self.n)
        for _ in range(p.substeps):
            if powered.any():
                ref, ref_rate = servo_reference(self.ref, self.setpoint, self.speed_mm_s, h)
                self.ref = np.where(powered, ref, self.x)
                self.ref_rate = ref_rate * powered
            else:
                self.ref, self.ref_rate = self.x, np.zeros(self.n)
            x_int, v_int = self.intention(self.t - pat.delay)
            finger, active, _ = pat.force(self.t, self.x, self.v, x_int, v_int)
            x_new, v_new, motor = integ.step(
                self.x, self.v, self.ref, self.ref_rate, powered, finger
            )
            pat.tire(active, v_new, h)
            self.x, self.v = x_new, v_new
            motor_sum += motor
            self.t += h
        self.motor = motor_sum / p.substeps
        if self._pending is not None:
            mode, setpoint, speed, _ = self._pending
            newly_on = (mode != Mode.IDLE) & (self.mode == Mode.IDLE)
            restart = np.repeat(newly_on, N_FINGERS)
            self.ref = np.where(restart, self.x, self.ref)
            self.mode, self.setpoint, self.speed_mm_s = mode, setpoint, speed
            self.commands_applied += 1
            self._pending = None
        self._measure_finger()

    def _measure_finger(self) -> None:
        pat = self.patient
        x_int, v_int = self.intention(self.t - pat.delay)
        self._finger, self._active, self._resist = pat.force(self.t, self.x, self.v, x_int, v_int)

    # -- measurement ----------------------------------------------------------
    def measured(self) -> tuple[np.ndarray, np.ndarray]:
        """Position (mm) and force (N) as the sensors report them: quantised, noisy."""
        p = self.slide
        pos = np.round(self.x / p.position_resolution_mm) * p.position_resolution_mm
        noisy = self._finger + self.rng.normal(0.0, p.force_noise_n, self.n)
        force = np.round(noisy / p.force_resolution_n) * p.force_resolution_n
        return pos, np.clip(force, -40.0, 40.0)

    def status(self) -> np.ndarray:
        """Status word per session."""
        at_stop = (self.x <= 0.0) | (self.x >= TRAVEL_MM)
        weights = 1 << (3 + np.arange(N_FINGERS))
        bits = (at_stop.reshape(self.n_sessions, N_FINGERS) * weights).sum(axis=1)
        bits = bits | np.where(self.safe, int(Status.SAFE), 0)
        return bits | np.where(self.stopped, int(Status.STOPPED), 0)

    def truth(self) -> Truth:
        return Truth(
            position_mm=self.x.copy(),
            velocity_mm_s=self.v.copy(),
            motor_force_n=self.motor.copy(),
            finger_force_n=self._finger.copy(),
            active_force_n=self._active.copy(),
            resistive_force_n=self._resist.copy(),
            strength_cap_n=self.patient.strength_cap.copy(),
        )


class SimulatedDevice:
    """One emulated Amadeo stepped synchronously: the ``sim`` device URL."""

    def __init__(self, emulator: Emulator) -> None:
        if emulator.n_sessions != 1:
            raise ValueError("SimulatedDevice drives exactly one emulated device")
        self.emulator = emulator
        self._seq = 0

    @property
    def period_s(self) -> float:
        return self.emulator.period_s

    @property
    def url(self) -> str:
        return "sim"

    def _state(self) -> State:
        self._seq += 1
        em = self.emulator
        pos, force = em.measured()
        status = int(em.status()[0])
        return State(
            seq=self._seq,
            ack=int(em.commands_applied[0]),
            device_time_us=round(em.t * 1e6),
            status=status,
            mode=Mode(int(em.applied_mode[0])),
            position=pos,
            force=force,
        )

    def start(self) -> State:
        return self._state()

    def exchange(self, command: Command) -> State:
        em = self.emulator
        em.receive(
            np.array([int(command.mode)]),
            np.array([command.flags]),
            command.position_setpoint,
            command.velocity_setpoint,
        )
        em.advance()
        return self._state()

    def close(self) -> None:
        em = self.emulator
        em.receive(np.array([int(Mode.IDLE)]), np.array([0]), em.x.copy(), np.zeros(em.n))
        em.advance()


class BatchSimulator:
    """Many emulated Amadeos stepped together: the engine's batch device."""

    def __init__(self, emulator: Emulator) -> None:
        self.emulator = emulator

    @property
    def period_s(self) -> float:
        return self.emulator.period_s

    @property
    def n_sessions(self) -> int:
        return self.emulator.n_sessions

    def start(self) -> tuple[np.ndarray, np.ndarray]:
        return self.emulator.measured()

    def exchange(
        self, mode: np.ndarray, flags: np.ndarray, setpoint_mm: np.ndarray, speed_cm_s: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        em = self.emulator
        em.receive(mode, flags, setpoint_mm, speed_cm_s)
        em.advance()
        return em.measured()


__all__ = ["BatchSimulator", "Emulator", "SimulatedDevice", "Truth"]
