"""The emulated Amadeo behind the engine's Device interface: ``SimulatedDevice`` (one
``emulator.robot.Emulator``: in-process, synchronous, faster than real time,
deterministic for a seed) and ``BatchSimulator`` (many, in one set of arrays).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numba
import numpy as np

from amadeo_console.core.controllers import ControllerConfig
from amadeo_console.core.exercise import ContinuousPassiveMotion, GraspRelease
from amadeo_console.core.kernels import PARALLEL_MIN_FINGERS
from amadeo_console.core.protocol import SEQ_MODULUS, Command, Mode, State
from amadeo_console.core.step_record import PeriodBlock
from amadeo_console.emulator.closed_loop import (
    TRACE,
    TRACE_S,
    ClosedLoopTrace,
    run_closed_loop,
    unsupported,
)
from amadeo_console.emulator.patient import PatientParams
from amadeo_console.emulator.robot import Emulator, Truth

if TYPE_CHECKING:
    from amadeo_console.core.engine import Loop


class SimulatedDevice:
    """One emulated Amadeo stepped synchronously: the ``sim`` device URL."""

    def __init__(self, emulator: Emulator, keep_truth: bool = False) -> None:
        """``keep_truth``: keep the emulator's ``Truth`` at each STATE in ``truth`` (the
        emulator itself has moved on by the time the engine hands out the record)."""
        if emulator.n_sessions != 1:
            raise ValueError("SimulatedDevice drives exactly one emulated device")
        self.emulator = emulator
        self.keep_truth = keep_truth
        self.truth: Truth | None = None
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
        if self.keep_truth:
            self.truth = em.truth()
        pos, force = em.measured()
        status = int(em.status()[0])
        return State(
            seq=self._seq,
            ack=int(em.applied_seq[0]),
            device_time_us=round(em.t * 1e6),
            status=status,
            mode=Mode(int(em.applied_mode[0])),
            position=pos,
            force=force,
        )

    def start(self) -> State:
        return self._state()

    def run_closed_loop(
        self,
        loop: Loop,
        n_steps: int,
        last_seq: int,
        progress: Callable[[int], None] | None = None,
        record: Callable[[PeriodBlock], None] | None = None,
    ) -> bool:
        """Start, and run a whole session of ``loop`` in compiled code
        (``emulator.closed_loop``): the STATEs and COMMANDs of ``n_steps`` periods, as
        ``start``, ``send`` and ``receive`` would pass them, the last COMMAND's seq
        ``last_seq``; ``record(block)`` gets them a simulated second at a time, as a
        recording keeps them. False (nothing done) where the closed loop cannot run."""
        em = self.emulator
        if n_steps < 1 or self.keep_truth or unsupported(loop, em) is not None:
            return False  # (the truth is kept STATE by STATE)
        state = self.start()
        first_ack = int(em.applied_seq[0])
        first_command = (last_seq - n_steps + 1) % SEQ_MODULUS

        def block(trace: ClosedLoopTrace) -> None:
            assert record is not None
            k = np.arange(trace.k0, trace.k0 + len(trace.state_time_s))
            command_seq = (first_command + k) % SEQ_MODULUS
            floats = trace.floats
            record(
                PeriodBlock(
                    t=k * em.period_s,
                    device_time_us=np.rint(trace.state_time_s * 1e6).astype(np.int64),
                    seq=state.seq + k,
                    ack=np.where(k == 0, first_ack, (command_seq - 1) % SEQ_MODULUS),
                    status=trace.sessions[:, TRACE_S.status, 0],
                    mode=trace.sessions[:, TRACE_S.mode, 0],
                    position=floats[:, TRACE.position],
                    force=floats[:, TRACE.force],
                    command_seq=command_seq,
                    command_ack=state.seq + k,
                    command_mode=trace.sessions[:, TRACE_S.command_mode, 0],
                    command_flags=trace.sessions[:, TRACE_S.command_flags, 0],
                    position_setpoint=floats[:, TRACE.setpoint],
                    velocity_setpoint=floats[:, TRACE.speed],
                    target_mm=floats[:, TRACE.target],
                    internals=floats[:, len(TRACE) :],
                    aan_case=trace.case.astype(np.int64),
                )
            )

        run_closed_loop(
            loop,
            em,
            n_steps,
            state.position,
            state.force,
            progress=progress,
            on_block=None if record is None else block,
        )
        self._seq += n_steps
        em.applied_seq[0] = last_seq
        return True

    def send(self, command: Command) -> None:
        em = self.emulator
        em.receive(
            np.array([int(command.mode)]),
            np.array([command.flags]),
            command.position_setpoint,
            command.velocity_setpoint,
            np.array([command.seq]),
        )
        em.advance()

    def receive(self) -> State:
        return self._state()

    def close(self) -> None:
        em = self.emulator
        em.receive(np.array([int(Mode.IDLE)]), np.array([0]), em.x.copy(), np.zeros(em.n))
        em.advance()

    def link_events(self) -> list[tuple[float, str, str]]:
        return []

    def link_stats(self) -> None:
        return None

    def interrupt(self) -> None:
        """Nothing to do: ``receive`` never waits."""

    def link_glance(self) -> None:
        return None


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

    def run_closed_loop(
        self, loop: Loop, n_steps: int, progress: Callable[[int], None] | None = None
    ) -> bool:
        """Start, and run ``n_steps`` periods of ``loop`` in compiled code
        (``emulator.closed_loop``), from 40 sessions on shared among numba's threads.
        False (nothing done) where the closed loop cannot run."""
        em = self.emulator
        if n_steps < 1 or unsupported(loop, em) is not None:
            return False
        position, force = self.start()
        threads = numba.get_num_threads() if em.n >= PARALLEL_MIN_FINGERS else 1
        run_closed_loop(loop, em, n_steps, position, force, threads=threads, progress=progress)
        return True


def intention_for(config: ControllerConfig) -> GraspRelease | ContinuousPassiveMotion:
    """What the emulated patient sees: the exercise of the session's mode."""
    if config.mode == Mode.PASSIVE:
        return ContinuousPassiveMotion(config.exercise)
    return GraspRelease(config.exercise)


def build_batch(
    patients: list[PatientParams], config: ControllerConfig, seed: int, period_s: float = 0.010
) -> BatchSimulator:
    """A batch of ``patients`` for ``config``'s sessions (``amadeo batch``, the
    Gymnasium environment), seeded, at the exercise's start."""
    emulator = Emulator(
        patients,
        intention_for(config),
        seed=seed,
        period_s=period_s,
        initial_position_mm=config.exercise.rom_min_mm,
    )
    return BatchSimulator(emulator)


__all__ = [
    "BatchSimulator",
    "Emulator",
    "SimulatedDevice",
    "Truth",
    "build_batch",
    "intention_for",
]
