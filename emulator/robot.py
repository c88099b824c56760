"""The emulated Amadeo: slides, servo, patients and the device's latches, vectorised.

``Emulator`` holds any number of independent devices (sessions) at once, so batch
simulation steps them all with the same few kernel calls. ``emulator.device`` puts one
(``SimulatedDevice``) or many (``BatchSimulator``) behind the engine's Device
interface; ``emulator.server`` behind the UDP protocol.

Timing follows the real link: a COMMAND answering the STATE of period k is applied
from the start of period k+1, so the emulator has one period of latency.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from amadeo_console.core.collector import quiet_collector
from amadeo_console.core.fastnp import count_nonzero as _count
from amadeo_console.core.kernels import PARALLEL_MIN_FINGERS
from amadeo_console.core.protocol import (
    DEFAULT_PERIOD_S,
    N_FINGERS,
    PERIOD_RANGE_S,
    Flag,
    Mode,
    Status,
)
from amadeo_console.emulator import kernels
from amadeo_console.emulator.patient import PatientModel, PatientParams, effort_shape
from amadeo_console.emulator.slide import TRAVEL_MM, SlideIntegrator, SlideParams

# Constants as 0-d arrays: numpy combines them with arrays faster than Python scalars.
_ZERO = np.array(0.0)
_TRAVEL = np.array(TRAVEL_MM)
_IDLE = np.array(int(Mode.IDLE), dtype=np.int64)
_IDLE_MODE = int(Mode.IDLE)
_NONE = np.array(0, dtype=np.int64)
_RESET = np.array(int(Flag.RESET), dtype=np.int64)
_STOP = np.array(int(Flag.STOP), dtype=np.int64)
_FEW_FINGERS = 40

Intention = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
"""Maps per-finger times (s) to the target position (mm) and velocity (mm/s) shown.

One with a true ``elementwise`` attribute (the exercises in ``core.exercise``) maps each
time to its target whatever finger it belongs to: the emulator then evaluates it once
per distinct reaction delay."""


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


CHECKPOINT = (
    "x", "v", "ref", "ref_rate", "motor", "t", "finger_force", "active_force", "resistive_force",
)  # fmt: skip
"""The emulator's attributes one period of physics rebinds (``Emulator.checkpoint``)."""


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
        self._pending: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        """The newest command received (mode, setpoint mm, speed cm/s), applied at the
        next period boundary (``take_command``)."""
        self.safe = np.zeros(self.n_sessions, dtype=bool)
        self.stopped = np.zeros(self.n_sessions, dtype=bool)
        self.commands_applied = np.zeros(self.n_sessions, dtype=np.int64)
        self.applied_seq = np.zeros(self.n_sessions, dtype=np.int64)
        """Per session: seq of the newest command applied (the STATE's ack)."""
        self._pending_seq: np.ndarray | None = None
        self.exercise_t0: float | None = 0.0
        """When the present session's exercise began (the patient follows it from there),
        s; None while the patient waits for it (``hold_exercise``)."""
        self.finger_force = np.zeros(n)
        """Per finger: the finger's force on the slide at the period's end, N."""
        self.active_force = np.zeros(n)
        """Per finger: its active (voluntary) part, N."""
        self.resistive_force = np.zeros(n)
        """Per finger: its resistive part (tone, spasticity), N."""
        self._session_of = np.repeat(np.arange(self.n_sessions), N_FINGERS)
        self._each_finger = np.arange(n)
        # From 40 sessions on the physics shares the slides among threads.
        many = n >= PARALLEL_MIN_FINGERS
        self._integrate = kernels.integrate_batch if many else kernels.integrate
        self._stop_weights = 1 << (3 + np.arange(N_FINGERS))
        self._physics(0)  # what the force sensor measures at the start

    # -- commands -------------------------------------------------------------
    @property
    def command_pending(self) -> bool:
        """Has a command been received that is not applied yet (``apply_pending``)?"""
        return self._pending is not None

    def receive(
        self,
        mode: np.ndarray,
        flags: np.ndarray,
        setpoint_mm: np.ndarray,
        speed_cm_s: np.ndarray,
        seq: np.ndarray | None = None,
    ) -> None:
        """Take the commands answering this period's STATE; applied from the next period.

        STOP and RESET act on the latches at once (a protective stop never waits). A
        newer command received before the period ends replaces a pending one.
        """
        self._pending_seq = None if seq is None else np.asarray(seq, dtype=np.int64)
        flags = np.asarray(flags, dtype=np.int64)
        if _count(flags):
            reset = (flags & _RESET) != _NONE
            self.safe &= ~reset
            self.stopped &= ~reset
            self.stopped |= (flags & _STOP) != _NONE
        self._pending = (
            np.array(mode, dtype=np.int64),
            np.array(setpoint_mm, dtype=float),
            np.array(speed_cm_s, dtype=float),
        )

    def begin_exercise(self, at: float | None = None) -> None:
        """A new session begins: the patient starts the exercise from its beginning, at
        ``at`` (s, default now)."""
        self.exercise_t0 = self.t if at is None else at

    def hold_exercise(self) -> None:
        """Until ``begin_exercise`` the patient holds the exercise's start, as in its first
        reaction delay (a device claimed, its session not begun)."""
        self.exercise_t0 = None

    def trip_watchdog(self, sessions: np.ndarray) -> None:
        """Latch SAFE (the device watchdog: no valid command in time)."""
        self.safe |= sessions

    @property
    def powered(self) -> np.ndarray:
        """Per finger: is the motor driving the slide now?"""
        on = (self.mode != _IDLE) & ~self.safe & ~self.stopped
        return on[self._session_of]

    @property
    def applied_mode(self) -> np.ndarray:
        latched = self.safe | self.stopped
        return np.where(latched, int(Mode.IDLE), self.mode)

    # -- time -----------------------------------------------------------------
    def advance(self) -> None:
        """Integrate one period with the applied command, then apply the pending one."""
        self.integrate()
        self.apply_pending()

    def integrate(self) -> None:
        """One period of physics under the command applied at its start and the latches
        as they are now (a STOP received during the period frees the motors for all of
        it: the UDP server, which integrates each period ahead, integrates it again
        from a ``checkpoint`` when a latch changes)."""
        self._physics(self.slide.substeps)

    def _physics(self, substeps: int) -> None:
        """``substeps`` sub-steps of the physics kernel, then the patient's force in the
        final state (0 sub-steps: only that). Rebinds, never mutates, the state."""
        integ = self.integrator
        pat = self.patient
        powered = self.powered
        n_on = _count(powered)
        flags = pat.kernel_flags
        if n_on:
            flags |= kernels.F_ANY_ON | (kernels.F_ALL_ON if n_on == self.n else 0)
        # The sub-steps' start times and the end, accumulated as the physics does.
        times = [self.t]
        for _ in range(substeps):
            times.append(times[-1] + integ.h)
        x_int, v_int, shape, at = self.intentions(times)
        out = np.empty((kernels.N_OUT, self.n))
        self._integrate(
            self.x,
            self.v,
            self.ref,
            self.ref_rate,
            pat.fatigue,
            pat.slack,
            powered,
            self.setpoint,
            # The applied command holds for the whole period.
            self.speed_mm_s * integ.h,
            x_int,
            v_int,
            shape,
            at,
            np.array(times),
            pat.kernel_params,
            integ.kernel_constants,
            substeps,
            flags,
            out,
        )
        self.x, self.v = out[kernels.O_X], out[kernels.O_V]
        self.ref, self.ref_rate = out[kernels.O_REF], out[kernels.O_REF_RATE]
        self.motor, pat.fatigue = out[kernels.O_MOTOR], out[kernels.O_FATIGUE]
        pat.slack = out[kernels.O_SLACK]
        self.finger_force, self.active_force = out[kernels.O_FINGER], out[kernels.O_ACTIVE]
        self.resistive_force = out[kernels.O_RESIST]
        self.t = times[-1]

    def intentions(
        self, times: list[float]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The patient's intention at each of ``times``, for the physics kernel:
        position, velocity and ``tanh(v / 5 mm/s)`` on a grid (len(times), m), and
        each finger's column of it (n,)."""
        pat = self.patient
        t0 = self.exercise_t0
        # Waiting for the exercise, the patient stays at its time 0.
        since = np.zeros((len(times), 1)) if t0 is None else np.array(times)[:, None] - t0
        if self.n > _FEW_FINGERS and getattr(self.intention, "elementwise", False):
            # The same time gives the same target whatever finger asks (the exercises):
            # evaluated once per distinct reaction delay (for many fingers, it pays).
            return pat.intentions(self.intention, since)
        if getattr(self.intention, "elementwise", False):
            x_int, v_int = self.intention(since - pat.delay)  # all the times in one call
        else:
            x_int = np.empty((len(times), self.n))
            v_int = np.empty((len(times), self.n))
            for row, t in enumerate(since[:, 0]):
                x_int[row], v_int[row] = self.intention(t - pat.delay)
        return x_int, v_int, effort_shape(v_int), self._each_finger

    def apply_pending(self) -> None:
        """At a period boundary: apply the newest command received, and the latches."""
        if self._pending is not None:
            mode, setpoint, speed = np.empty_like(self.mode), np.empty(self.n), np.empty(self.n)
            ref = np.empty(self.n)
            kernels.take_command(
                *self._pending, self.mode, self.x, self.ref, _IDLE_MODE, mode, setpoint, speed, ref
            )
            self.mode, self.setpoint, self.speed_mm_s, self.ref = mode, setpoint, speed, ref
            self.commands_applied += 1
            if self._pending_seq is not None:
                self.applied_seq = self._pending_seq
            self._pending = None

    def checkpoint(self) -> tuple[object, ...]:
        """What ``integrate`` changes (it rebinds, never mutates, these arrays): the
        ``CHECKPOINT`` attributes, then the patient's fatigue and slack."""
        pat = self.patient
        return (*(getattr(self, name) for name in CHECKPOINT), pat.fatigue, pat.slack)

    def restore(self, checkpoint: tuple[object, ...]) -> None:
        """Back to a ``checkpoint`` (to integrate the period again)."""
        *values, self.patient.fatigue, self.patient.slack = checkpoint
        for name, value in zip(CHECKPOINT, values, strict=True):
            setattr(self, name, value)

    # -- measurement ----------------------------------------------------------
    def measured(self) -> tuple[np.ndarray, np.ndarray]:
        """Position (mm) and force (N) as the sensors report them: quantised, noisy."""
        p = self.slide
        out = np.empty((2, self.n))
        kernels.measure(
            self.x,
            self.finger_force,
            self.rng.normal(0.0, p.force_noise_n, self.n),
            p.position_resolution_mm,
            p.force_resolution_n,
            out[0],
            out[1],
        )
        return out[0], out[1]

    def status(self) -> np.ndarray:
        """Status word per session."""
        at_stop = (self.x <= _ZERO) | (self.x >= _TRAVEL)
        if not (_count(at_stop) or _count(self.safe) or _count(self.stopped)):
            return np.zeros(self.n_sessions, dtype=np.int64)
        bits = (at_stop.reshape(self.n_sessions, N_FINGERS) * self._stop_weights).sum(axis=1)
        bits = bits | np.where(self.safe, int(Status.SAFE), 0)
        return bits | np.where(self.stopped, int(Status.STOPPED), 0)

    def truth(self) -> Truth:
        return Truth(
            position_mm=self.x.copy(),
            velocity_mm_s=self.v.copy(),
            motor_force_n=self.motor.copy(),
            finger_force_n=self.finger_force.copy(),
            active_force_n=self.active_force.copy(),
            resistive_force_n=self.resistive_force.copy(),
            strength_cap_n=self.patient.strength_cap.copy(),
        )


def warm_up(emulator: Emulator) -> None:
    """Run two periods of a throwaway copy of ``emulator`` (its patients, exercise and
    period; its own seed), so the compiled physics, exercise and sensor kernels are
    loaded (or, on a machine's first run, compiled) before a real-time device's clock
    starts; then the garbage collector is quieted (``core.collector``). ``emulator``
    itself is not touched."""
    em = Emulator(emulator.patient.params, emulator.intention, seed=0, period_s=emulator.period_s)
    for mode in (Mode.ACTIVE, Mode.IDLE):
        em.receive(np.array([int(mode)]), np.array([0]), em.x + 1.0, np.full(em.n, 5.0))
        em.advance()
        em.measured()
    quiet_collector()  # no full garbage collection between two deadlines
