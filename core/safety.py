"""The one safety stage every command to the device passes, last.

Per finger, in this order:

1. NaN guard: a non-finite setpoint, speed or measurement holds the finger at its last
   finite position with zero speed (the controller has already dropped it to friction
   compensation and restored its weights; this is the last line).
2. Force limit: the commanded interaction force is the setpoint offset times the
   device's servo stiffness; the offset is clamped so it never asks for more than
   ``max_force_n``. A finger whose measured force already exceeds the limit gets no
   command against it: the slide yields to the finger.
3. Slew limit on the commanded force.
4. Range: position 0-100 mm, velocity 0-10 cm/s.
5. Protective stop: once requested, every command is IDLE with STOP set, until an
   explicit ``reset()``. A session on ``hold`` (its device latched SAFE or STOPPED) gets
   IDLE commands too, without STOP.

The stage counts what it changed so the session summary can report it. The per-finger
work is one call of the compiled ``core.kernels.safety_apply``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from amadeo_console.core import blocks, kernels
from amadeo_console.core.blocks import SESSION
from amadeo_console.core.protocol import (
    N_FINGERS,
    POSITION_MAX_MM,
    POSITION_MIN_MM,
    SEQ_MODULUS,
    VELOCITY_MAX_CM_S,
    Command,
    Flag,
    Mode,
    next_seq,
)
from amadeo_console.core.state_rows import row

_INT, _FLOAT, _BOOL = np.dtype(np.int64), np.dtype(np.float64), np.dtype(bool)


def _vector(a: object, dtype: np.dtype, length: int, what: str) -> np.ndarray:
    """``a`` as a 1-D array of ``dtype`` and ``length`` (as it is, if it is one)."""
    if type(a) is not np.ndarray or a.dtype is not dtype:
        a = np.asarray(a, dtype=dtype)
    if a.shape != (length,):
        raise ValueError(f"the safety stage needs {length} {what}")
    return a


@dataclass(frozen=True)
class SafetyConfig:
    max_force_n: float = 20.0
    """Largest interaction force a command may ask for, N."""
    max_velocity_cm_s: float = VELOCITY_MAX_CM_S
    position_min_mm: float = POSITION_MIN_MM
    position_max_mm: float = POSITION_MAX_MM
    servo_stiffness_n_per_mm: float = 2.0
    """The device servo's documented stiffness: converts setpoint offset to force, N/mm."""
    max_force_slew_n_per_s: float = 1000.0
    yield_force_n: float = 2.0
    """Offset (as force) given in the finger's direction when it exceeds the limit, N."""

    def __post_init__(self) -> None:
        if not 0.0 < self.max_force_n <= 40.0:
            raise ValueError("max_force_n must be in (0, 40] N")
        if not 0.0 < self.max_velocity_cm_s <= VELOCITY_MAX_CM_S:
            raise ValueError("max_velocity_cm_s must be in (0, 10] cm/s")
        if not POSITION_MIN_MM <= self.position_min_mm < self.position_max_mm <= POSITION_MAX_MM:
            raise ValueError("position limits must lie within 0-100 mm")
        if not self.servo_stiffness_n_per_mm > 0:
            raise ValueError("servo_stiffness_n_per_mm must be > 0")

    @property
    def max_offset_mm(self) -> float:
        """The setpoint offset that asks the force limit of the servo: the stage's
        clamp on every command's offset from the measured position, mm."""
        return self.max_force_n / self.servo_stiffness_n_per_mm


@dataclass(frozen=True)
class SafetyCounts:
    nan_holds: int = 0
    force_clamps: int = 0
    yields: int = 0
    slew_limits: int = 0
    range_clamps: int = 0
    stopped_commands: int = 0


class SafetyStage:
    """Vectorised over ``n_sessions`` sessions of five fingers. Its per-finger state is
    two rows of one block (``core.state_rows``: live views, updated in place)."""

    last_position = row(
        blocks.SAFETY_ST.last_position,
        "Per finger: the last finite measured position, mm (NaN: none).",
    )
    last_offset = row(
        blocks.SAFETY_ST.last_offset, "Per finger: the last command's offset from it, mm."
    )

    def __init__(self, cfg: SafetyConfig, n_sessions: int, period_s: float) -> None:
        self.cfg = cfg
        self.n_sessions = n_sessions
        n = n_sessions * N_FINGERS
        self.period_s = period_s
        self._n = n
        self._rows = np.zeros((len(blocks.SAFETY_ST), n))
        self.last_position = np.nan
        self.stop_latched = np.zeros(n_sessions, dtype=bool)
        self._counts = np.zeros(len(blocks.SAFETY_COUNT), dtype=np.int64)
        self._seq = 0
        k = np.zeros(len(blocks.SAFETY_K))
        k[blocks.SAFETY_K.max_force] = cfg.max_force_n
        k[blocks.SAFETY_K.stiffness] = cfg.servo_stiffness_n_per_mm
        k[blocks.SAFETY_K.yield_force] = cfg.yield_force_n
        k[blocks.SAFETY_K.max_step] = (
            cfg.max_force_slew_n_per_s * period_s / cfg.servo_stiffness_n_per_mm
        )
        k[blocks.SAFETY_K.position_min] = cfg.position_min_mm
        k[blocks.SAFETY_K.position_max] = cfg.position_max_mm
        k[blocks.SAFETY_K.max_velocity] = cfg.max_velocity_cm_s
        k[blocks.SAFETY_K.max_offset] = cfg.max_offset_mm
        self._k = k

    @property
    def kernel_fixed(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``core.command_kernels.command_period``'s arguments of the stage: its state
        block (``core.blocks.SAFETY_ST``), constants and counts."""
        return self._rows, self._k, self._counts

    def protective_stop(self, sessions: np.ndarray | None = None) -> None:
        """Latch the protective stop (all sessions by default)."""
        if sessions is None:
            self.stop_latched[:] = True
        else:
            self.stop_latched |= sessions

    def reset(self, sessions: np.ndarray | None = None) -> None:
        """Clear the protective stop: the only way out of it."""
        if sessions is None:
            self.stop_latched[:] = False
        else:
            self.stop_latched &= ~sessions

    def apply(
        self,
        mode: np.ndarray,
        setpoint_mm: np.ndarray,
        speed_cm_s: np.ndarray,
        position_mm: np.ndarray,
        force_n: np.ndarray,
        hold: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Make a proposal safe. Returns (mode, flags, setpoint mm, speed cm/s).

        ``hold`` (per session, optional): sessions that must get IDLE commands now."""
        n = self._n
        sessions = self.sessions(mode, hold)
        # The kernel reads as many values as there are fingers: a short array is refused.
        setpoint_mm = _vector(setpoint_mm, _FLOAT, n, "values per finger input")
        speed_cm_s = _vector(speed_cm_s, _FLOAT, n, "values per finger input")
        position_mm = _vector(position_mm, _FLOAT, n, "values per finger input")
        force_n = _vector(force_n, _FLOAT, n, "values per finger input")
        setpoint = np.empty(n)
        speed = np.empty(n)
        kernels.safety_apply(
            sessions,
            setpoint_mm,
            speed_cm_s,
            position_mm,
            force_n,
            self._rows,
            self._k,
            self._counts,
            setpoint,
            speed,
        )
        return sessions[SESSION.safe_mode], sessions[SESSION.safe_flags], setpoint, speed

    def sessions(self, mode: np.ndarray, hold: np.ndarray | None) -> np.ndarray:
        """A period's per-session block (``core.blocks.SESSION``): the proposal's modes,
        the sessions commanded IDLE (stopped or on hold), those with the protective
        stop (STOP flag); the kernel writes the safe modes and flags into it."""
        ns = self.n_sessions
        block = np.empty((len(SESSION), ns), dtype=np.int64)
        block[SESSION.mode] = _vector(mode, _INT, ns, "session values")
        stop = block[SESSION.stop]
        stop[:] = self.stop_latched  # one reading, whatever another thread does
        if hold is None:
            block[SESSION.idle] = stop
        else:
            block[SESSION.idle] = stop | _vector(hold, _BOOL, ns, "session values")
        return block

    @property
    def constants(self) -> np.ndarray:
        """The stage's constants for ``core.kernels.safety_apply`` (``S_*``)."""
        return self._k

    def add_counts(self, counts: np.ndarray) -> None:
        """Count what a loop run in compiled code changed (``C_*``, as ``safety_apply``
        adds them)."""
        self._counts += counts

    @property
    def counts(self) -> SafetyCounts:
        """What the stage changed so far."""
        c = self._counts
        return SafetyCounts(
            nan_holds=int(c[blocks.SAFETY_COUNT.nan_holds]),
            force_clamps=int(c[blocks.SAFETY_COUNT.force_clamps]),
            yields=int(c[blocks.SAFETY_COUNT.yields]),
            slew_limits=int(c[blocks.SAFETY_COUNT.slew_limits]),
            range_clamps=int(c[blocks.SAFETY_COUNT.range_clamps]),
            stopped_commands=int(c[blocks.SAFETY_COUNT.stopped]),
        )

    @property
    def seq(self) -> int:
        """The seq of the last COMMAND ``command`` made (0: none yet)."""
        return self._seq

    def seq_after(self, count: int) -> int:
        """The seq of the last of ``count`` more COMMANDs ``command`` would make."""
        return (self._seq + count) % SEQ_MODULUS

    def count_commands(self, count: int) -> None:
        """Move the sequence on as ``count`` calls of ``command`` would (for a loop
        that ran them in compiled code)."""
        self._seq = self.seq_after(count)

    def command(
        self,
        ack: int,
        mode: np.ndarray,
        flags: np.ndarray,
        setpoint_mm: np.ndarray,
        speed_cm_s: np.ndarray,
        reset: bool = False,
    ) -> Command:
        """The COMMAND a single session sends, from what ``apply`` let through."""
        if self.n_sessions != 1:
            raise ValueError("command() is for a single session")
        self._seq = next_seq(self._seq)
        return Command(
            seq=self._seq,
            ack=ack,
            mode=Mode(int(mode[0])),
            flags=int(flags[0]) | (int(Flag.RESET) if reset else 0),
            position_setpoint=setpoint_mm,
            velocity_setpoint=speed_cm_s,
        )
