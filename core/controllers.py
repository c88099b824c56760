"""The three controllers, vectorised over fingers and sessions.

* ``rlnn``: assist-as-needed with the RLNN predicting each finger's force, over the
  PID force loop (the paper's system);
* ``pid``: the same assist-as-needed logic and PID force loop on the last measured
  force, without the RLNN (the paper's comparison);
* ``constant``: position control along the exercise with a constant assistive force
  intensity (the Amadeo standard protocol the paper improves on).

All three turn a desired robot force into position and velocity setpoints the same
way: the setpoint leads the finger's predicted position by an offset that the
admittance PID integrates from the error between the desired and the estimated robot
force (the device's servo turns the offset into force). PASSIVE mode is the CPM
profile under position control. What leaves here is a proposal: ``core.safety``
makes it a command.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import NamedTuple

import numpy as np

from core import kernels
from core.aan import AANConfig, motion_direction
from core.exercise import ContinuousPassiveMotion, ExerciseConfig, GraspRelease
from core.fastnp import count_nonzero as _count
from core.pid import PID, PIDConfig
from core.protocol import N_FINGERS, VELOCITY_MAX_CM_S, Mode
from core.rlnn import N_INPUTS, RLNN, RLNNConfig
from core.safety import SafetyConfig

_PASSIVE = np.array(int(Mode.PASSIVE), dtype=np.int64)
# The kernel's row numbers, as module globals (faster to read than kernels.*).
_I_X, _I_F, _I_V = kernels.I_X, kernels.I_F, kernels.I_V
assert kernels.B_INPUTS == 0  # the inputs' rows are the block's first
_B_X_REF, _B_V_REF = kernels.B_X_REF, kernels.B_V_REF
_B_OUT, _B_RLNN = kernels.B_OUT, kernels.B_RLNN
# The outputs' rows in the controller step's block.
(
    _DESIRED,
    _ROBOT_NOW,
    _ESTIMATE,
    _SETPOINT,
    _SPEED,
    _LAST_OFFSET,
    _OFFSET,
    _INTEGRAL,
    _DERIVATIVE,
    _PREV_MEASURED,
    _RATE,
) = (
    _B_OUT + row
    for row in (
        kernels.CO_DESIRED,
        kernels.CO_ROBOT_NOW,
        kernels.CO_ESTIMATE,
        kernels.CO_SETPOINT,
        kernels.CO_SPEED,
        kernels.CO_LAST_OFFSET,
        kernels.CO_OFFSET,
        kernels.CO_INTEGRAL,
        kernels.CO_DERIVATIVE,
        kernels.CO_PREV_MEASURED,
        kernels.CO_RATE,
    )
)
_F64 = np.dtype(np.float64)
_NO_TARGET = (0.0, 0.0)  # an exercise no finger follows now
_NO_TARGETS = _NO_TARGET * 2


class ControllerKind(StrEnum):
    RLNN = "rlnn"
    PID = "pid"
    CONSTANT = "constant"


@dataclass(frozen=True)
class ControllerConfig:
    kind: ControllerKind = ControllerKind.RLNN
    mode: Mode = Mode.ACTIVE
    sensitivity: tuple[float, ...] = (1.0,) * N_FINGERS
    """Per finger, 0-1: how much of the needed assistance is given."""
    exercise: ExerciseConfig = field(default_factory=ExerciseConfig)
    pid: PIDConfig = field(default_factory=PIDConfig)
    rlnn: RLNNConfig = field(default_factory=RLNNConfig)
    aan: AANConfig = field(default_factory=AANConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    constant_assist_n: float = 3.0
    """The standard protocol's constant assistive force intensity, N."""
    constant_stiffness_n_per_mm: float = 1.0
    """Position-control stiffness of the standard protocol, N/mm."""
    velocity_filter: float = 0.5
    lead_periods: float = 1.5
    """How far ahead (in periods) setpoints aim: the command's latency."""
    governor_n: float = 2.25
    """rlnn: how far the force handed to the PID may lead the anticipated force, N.
    While the governor limits the lead the PID's integral does not grow (conditional
    integration: no windup to carry the force past the target)."""
    hold_band_n: float = 0.25
    """rlnn: a slide at rest whose measured force is within this of the desired force
    stays at rest (the PID holds its offset and clears its integral), N. Against the
    slides' stiction (2.4 N static, 2.0 N kinetic) a resting slide only moves in
    stick-slip jumps, about 2 (2.4 - 2.0) k_f / (k_f + k_s) = 0.4 N on the isometric
    2 N/mm finger plus what the servo adds during the slip (~0.5 N): a correction
    smaller than half a jump cannot be made, only hunted for. 0: off."""
    hold_velocity_mm_s: float = 1.0
    """rlnn: below this speed a slide counts as at rest for ``hold_band_n``, mm/s."""
    slide_mass_kg: float = 0.25
    """Moving mass of a slide (the device's data), for the robot-force estimate, kg."""
    friction_velocity_mm_s: float = 3.0
    """Velocity scale of the smooth friction model in the robot-force estimate, mm/s."""

    def __post_init__(self) -> None:
        if len(self.sensitivity) != N_FINGERS:
            raise ValueError("sensitivity needs five values")
        if any(not 0.0 <= s <= 1.0 for s in self.sensitivity):
            raise ValueError("sensitivity values must be within 0-1 (0-100 %)")
        if self.hold_band_n < 0 or self.hold_velocity_mm_s < 0:
            raise ValueError("hold_band_n and hold_velocity_mm_s must be >= 0")
        if not 0.0 <= self.constant_assist_n <= self.safety.max_force_n:
            raise ValueError("constant_assist_n must be within 0 and the safety force limit")


class Proposal(NamedTuple):
    """What a controller asks for this period, before the safety stage (immutable: a
    named tuple, which builds faster than a frozen dataclass on the hot path)."""

    mode: np.ndarray  # (sessions,)
    setpoint_mm: np.ndarray  # (n,)
    speed_cm_s: np.ndarray  # (n,)


class Period(NamedTuple):
    """What ``Controller.step_result`` needs of its period's ``step_args``."""

    t: float
    position: np.ndarray
    force: np.ndarray
    block: np.ndarray
    case: np.ndarray
    converged: np.ndarray
    mode: np.ndarray
    """The sessions' modes the period ran with (read-only)."""


class Internals(NamedTuple):
    """Per finger controller internals of one period (all shape (n,); immutable)."""

    target_mm: np.ndarray
    target_velocity_mm_s: np.ndarray
    velocity_mm_s: np.ndarray
    desired_assist_n: np.ndarray
    robot_force_n: np.ndarray
    aan_case: np.ndarray
    pid_output_mm: np.ndarray
    rlnn_force_n: np.ndarray
    critic_j: np.ndarray
    td_error: np.ndarray
    learning_rate: np.ndarray
    online_error: np.ndarray
    nan_recovered: np.ndarray


def _filled(n: int, value: float) -> np.ndarray:
    """np.full(n, value), faster."""
    out = np.empty(n)
    out.fill(value)
    return out


def _at_one(exercise: object, t: float) -> tuple[float, float]:
    """An elementwise exercise's target at one time: (x, v)."""
    at = getattr(exercise, "at", None)
    if at is not None:
        return at(t)  # type: ignore[no-any-return]
    x, v = exercise(np.array([t]))  # type: ignore[operator]
    return float(x[0]), float(v[0])


class Controller:
    """One controller for ``n_sessions`` sessions of five fingers.

    The per-period work is one call of the compiled ``core.kernels.controller_step``
    over all ``n`` fingers (threaded from ``PARALLEL_MIN_FINGERS`` on); the NaN guard's
    rare path is numpy. Every array it hands out is new each period, or read-only (a
    proposal's modes, a period's all-False ``nan_recovered``).
    """

    def __init__(
        self,
        cfg: ControllerConfig,
        n_sessions: int,
        period_s: float,
        rng: np.random.Generator,
    ) -> None:
        self.cfg = cfg
        self.n_sessions = n_sessions
        self.n = n = n_sessions * N_FINGERS
        self.period_s = period_s
        self.active_exercise = GraspRelease(cfg.exercise)
        self.passive_exercise = ContinuousPassiveMotion(cfg.exercise)
        self._set_modes(np.full(n_sessions, int(cfg.mode), dtype=np.int64))
        self.sensitivity = np.tile(np.asarray(cfg.sensitivity, dtype=float), n_sessions)
        self.pid = PID(cfg.pid, n, period_s)
        self.rlnn = RLNN(cfg.rlnn, n, period_s, rng) if cfg.kind == ControllerKind.RLNN else None
        self.k_servo = cfg.safety.servo_stiffness_n_per_mm
        self.velocity = np.zeros(n)
        self.prev_velocity = np.zeros(n)
        self.prev_position = np.full(n, np.nan)
        self.prev_force = np.zeros(n)
        self.last_good_position = np.full(n, 50.0)
        self.last_good_force = np.zeros(n)
        self.last_offset = np.zeros(n)
        self.position_now = np.full(n, 50.0)
        self.events: list[tuple[float, int, str]] = []
        self.lead_s = cfg.lead_periods * period_s
        # Per finger: its session.
        self._session_of = np.repeat(np.arange(n_sessions), N_FINGERS)
        if self.rlnn is not None:
            assert self.rlnn.input_buffer.shape[1] == N_INPUTS
        self._derive()

    def _derive(self) -> None:
        """The settings' constants (computed once: the settings do not change after
        construction): the kernel's, and the slide model's as 0-d arrays for
        ``robot_force_estimate`` (numpy combines those with arrays faster than floats)."""
        cfg = self.cfg
        self._k_mass = np.array(cfg.slide_mass_kg * 1e-3)
        self._k_friction = np.array(cfg.aan.friction_compensation_n)
        self._k_damping = np.array(cfg.aan.slide_damping_n_s_per_mm)
        self._k_inv_fv = np.array(1.0 / cfg.friction_velocity_mm_s)
        self._hold_on = cfg.hold_band_n > 0 and cfg.hold_velocity_mm_s > 0
        self._unit_stiffness = cfg.constant_stiffness_n_per_mm == 1.0  # x * 1.0 is x
        self._cpm_speed = min(VELOCITY_MAX_CM_S, (1.5 * cfg.exercise.cpm_speed_mm_s + 5.0) / 10.0)
        self._k = self._kernel_constants()
        aan = cfg.aan
        self._flags = (
            (kernels.CF_RLNN if self.rlnn is not None else 0)
            | (kernels.CF_RESIDUAL if cfg.rlnn.residual else 0)
            | (kernels.CF_CONSTANT if cfg.kind == ControllerKind.CONSTANT else 0)
            | (kernels.CF_HOLD if self._hold_on else 0)
            | (kernels.CF_UNIT_STIFFNESS if aan.tracking_stiffness_n_per_mm == 1.0 else 0)
            | (kernels.CF_UNIT_RAMP if aan.ramp_mm == 1.0 else 0)
            | (kernels.CF_UNIT_CONSTANT_STIFFNESS if self._unit_stiffness else 0)
        )
        # For the kernel's arguments that do not apply: empty arrays of the right types.
        self._none = np.zeros(0)
        self._no_rlnn = (
            *(np.zeros((0, 0)) for _ in range(4)),
            *(np.zeros(0) for _ in range(2)),
            np.zeros(0, dtype=bool),
            np.zeros(0),
            np.zeros(0, dtype=bool),
            np.zeros(0),
            np.zeros(kernels.N_CONSTANTS),
        )
        self._no_rlnn_out = (np.zeros(0, dtype=bool), np.zeros((0, 0)))
        self._xb = self.rlnn._xb if self.rlnn is not None else np.zeros((0, N_INPUTS + 1))
        batch = self.n >= kernels.PARALLEL_MIN_FINGERS  # threads share the fingers
        self._step_kernel = kernels.controller_step_batch if batch else kernels.controller_step
        self.serial = not batch
        """Is the step the calling thread's alone (``core.kernels.command_step`` can
        follow it with the safety stage in the same call)?"""
        self._no_passive = np.zeros(self.n, dtype=bool)
        self._none_bad = np.zeros(self.n, dtype=bool)
        self._none_bad.flags.writeable = False
        self._all_passive = np.ones(self.n, dtype=bool)

    def _kernel_constants(self) -> np.ndarray:
        """The settings' numbers for ``core.kernels.controller_*`` (``C_*``)."""
        cfg, pid = self.cfg, self.pid
        aan = cfg.aan
        k = np.zeros(kernels.N_CONTROLLER_CONSTANTS)
        k[kernels.C_FILTER] = cfg.velocity_filter
        k[kernels.C_ONE_MINUS_FILTER] = 1.0 - cfg.velocity_filter
        k[kernels.C_DT] = self.period_s
        k[kernels.C_INV_DT] = 1.0 / self.period_s
        k[kernels.C_LEAD_S] = self.lead_s
        k[kernels.C_MASS] = cfg.slide_mass_kg * 1e-3
        k[kernels.C_FRICTION] = aan.friction_compensation_n
        k[kernels.C_SLIDE_DAMPING] = aan.slide_damping_n_s_per_mm
        k[kernels.C_INV_FRICTION_VELOCITY] = 1.0 / cfg.friction_velocity_mm_s
        k[kernels.C_GOVERNOR] = cfg.governor_n
        k[kernels.C_HOLD_BAND] = cfg.hold_band_n
        k[kernels.C_HOLD_VELOCITY] = cfg.hold_velocity_mm_s
        k[kernels.C_MAX_FORCE] = cfg.safety.max_force_n
        k[kernels.C_CONSTANT_ASSIST] = cfg.constant_assist_n
        k[kernels.C_CONSTANT_STIFFNESS] = cfg.constant_stiffness_n_per_mm
        k[kernels.C_CPM_SPEED] = self._cpm_speed
        k[kernels.C_MAX_SPEED] = VELOCITY_MAX_CM_S
        k[kernels.C_SCALE] = cfg.rlnn.force_scale_n
        k[kernels.C_INV_INPUT_FORCE] = 1.0 / cfg.rlnn.input_force_n
        k[kernels.C_TUNNEL] = aan.tunnel_mm
        k[kernels.C_RAMP] = aan.ramp_mm
        k[kernels.C_STIFFNESS] = aan.tracking_stiffness_n_per_mm
        k[kernels.C_TRACKING_DAMPING] = aan.tracking_damping_n_s_per_mm
        k[kernels.C_FORCE_THRESHOLD] = aan.force_threshold_n
        k[kernels.C_MOTION_THRESHOLD] = aan.motion_threshold_mm_s
        k[kernels.C_KP] = pid.kp
        k[kernels.C_KI] = pid.ki
        k[kernels.C_KD] = pid.kd
        k[kernels.C_PID_FILTER] = pid.cfg.derivative_filter
        k[kernels.C_PID_ONE_MINUS_FILTER] = 1.0 - pid.cfg.derivative_filter
        k[kernels.C_PID_LIMIT] = pid.cfg.output_limit_mm
        k[kernels.C_PID_INTEGRAL_LIMIT] = pid.cfg.integral_limit_mm
        return k

    def _passive_fingers(self, count: int, mask: np.ndarray | None) -> np.ndarray:
        """Per finger: is its session PASSIVE (from ``_passive``'s answer)?"""
        if count == 0:
            return self._no_passive
        return self._all_passive if mask is None else mask

    # -- knobs ------------------------------------------------------------------
    def set_sensitivity(self, finger: int, value: float, session: int = 0) -> None:
        if not 0.0 <= value <= 1.0:
            raise ValueError("sensitivity must be within 0-1")
        self.sensitivity[session * N_FINGERS + finger] = value

    def set_mode(self, mode: Mode, session: int | None = None) -> None:
        modes = self.mode.copy()
        if session is None:
            modes[:] = int(mode)
        else:
            modes[session] = int(mode)
        self._set_modes(modes)

    def _set_modes(self, modes: np.ndarray) -> None:
        """``mode`` (read-only: a new array at each change, which the proposals carry)
        and what a period needs of it, published together in one assignment, so a
        period reads a mode and its PASSIVE mask that belong together."""
        modes.flags.writeable = False
        passive = modes == _PASSIVE
        count = _count(passive)
        mask = None if count in (0, self.n_sessions) else passive[self._session_of]
        self._modes = (modes, count, mask)

    @property
    def mode(self) -> np.ndarray:
        """Per session (read-only; ``set_mode`` changes it)."""
        return self._modes[0]

    def _passive(self) -> tuple[int, np.ndarray | None]:
        """How many sessions are PASSIVE, and (only if some but not all) the finger mask."""
        _, count, mask = self._modes
        return count, mask

    @property
    def active_exercise(self) -> object:
        """What ACTIVE sessions are asked to do (``GraspRelease`` unless replaced)."""
        return self._active_exercise

    @active_exercise.setter
    def active_exercise(self, exercise: object) -> None:
        self._active_exercise = exercise
        self._elementwise = self._both_elementwise()

    @property
    def passive_exercise(self) -> object:
        """What PASSIVE sessions are moved through (``ContinuousPassiveMotion``)."""
        return self._passive_exercise

    @passive_exercise.setter
    def passive_exercise(self, exercise: object) -> None:
        self._passive_exercise = exercise
        self._elementwise = self._both_elementwise()

    def _both_elementwise(self) -> bool:
        """Do both exercises map each time to the same target for every finger (then a
        period evaluates each once, not finger by finger)?"""
        active = getattr(self, "_active_exercise", None)
        passive = getattr(self, "_passive_exercise", None)
        return bool(
            getattr(active, "elementwise", False) and getattr(passive, "elementwise", False)
        )

    def _at(self, t: float, active: bool, passive: bool) -> tuple[float, ...]:
        """The active and the passive exercise's target at ``t`` (the same for every
        finger), ``(x, v, x, v)``; zeros for one no session follows now."""
        xa, va = _at_one(self.active_exercise, t) if active else _NO_TARGET
        xp, vp = _at_one(self.passive_exercise, t) if passive else _NO_TARGET
        return xa, va, xp, vp

    def reference(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The exercise target at time t for every finger (per its session's mode)."""
        count, mask = self._passive()
        if not self._elementwise:
            # An exercise of another kind: evaluated finger by finger, as it asks.
            xa, va = self.active_exercise(np.full(self.n, t))  # type: ignore[operator]
            xp, vp = self.passive_exercise(np.full(self.n, t))  # type: ignore[operator]
            passive = np.repeat(self.mode == Mode.PASSIVE, N_FINGERS)
            return np.where(passive, xp, xa), np.where(passive, vp, va)
        n = self.n
        xa, va, xp, vp = self._at(t, count < self.n_sessions, count > 0)
        if count == 0:
            return _filled(n, xa), _filled(n, va)
        if mask is None:
            return _filled(n, xp), _filled(n, vp)
        return np.where(mask, xp, xa), np.where(mask, vp, va)

    def robot_force_estimate(
        self, velocity: np.ndarray, acceleration: np.ndarray, force: np.ndarray
    ) -> np.ndarray:
        """The robot's force on the slide from the slide model and the measured force.

        The slide needs inertia, friction and damping to move; what the finger does not
        give, the robot does: ``F_robot = m a + F_c tanh(v / v_s) + b v - F_finger``.
        """
        return self._slide_force(velocity, acceleration) - force

    def _slide_force(self, velocity: np.ndarray, acceleration: np.ndarray) -> np.ndarray:
        """``m a + F_c tanh(v / v_s) + b v``: the force the slide needs to move."""
        smooth = np.tanh(velocity * self._k_inv_fv)
        return self._k_mass * acceleration + self._k_friction * smooth + self._k_damping * velocity

    def commanded(self, setpoint_mm: np.ndarray) -> None:
        """What the safety stage let through: the PID follows it (anti-windup) and the
        RLNN sees the command it was under."""
        n = self.n
        pid = self.pid
        out = np.empty((3, n))
        kernels.controller_commanded(
            np.asarray(setpoint_mm, dtype=float),
            self.position_now,
            self.velocity,
            pid.offset,
            pid.integral,
            self.lead_s,
            out[0],
            out[1],
            out[2],
        )
        self.commanded_result(out)

    def commanded_result(self, out: np.ndarray) -> None:
        """Take ``core.kernels.controller_commanded``'s block (3, n): the last offset, the
        PID's offset and its integral."""
        self.last_offset, self.pid.offset, self.pid.integral = out

    # -- one period -------------------------------------------------------------
    def step(
        self,
        t: float,
        position: np.ndarray,
        force: np.ndarray,
        force_target: np.ndarray | None = None,
    ) -> tuple[Proposal, Internals]:
        """One period. ``force_target`` (N, per finger) replaces the AAN: the loop then
        regulates the force each finger receives from its slide (``-force``), as in
        the force-control experiments (step response, training)."""
        args, period = self.step_args(t, position, force, force_target)
        return self.step_result(period, *self._step_kernel(*args))

    def step_args(
        self,
        t: float,
        position: np.ndarray,
        force: np.ndarray,
        force_target: np.ndarray | None = None,
    ) -> tuple[tuple[object, ...], Period]:
        """``step``'s first half: the arguments of ``core.kernels.controller_step`` (the
        engine may hand them to ``core.kernels.command_step``), and what
        ``step_result`` needs of this period."""
        n = self.n
        if type(position) is not np.ndarray or position.dtype is not _F64:
            position = np.asarray(position, dtype=float)
        if type(force) is not np.ndarray or force.dtype is not _F64:
            force = np.asarray(force, dtype=float)
        if position.shape != (n,) or force.shape != (n,):
            raise ValueError(f"the controller needs {n} positions and forces")
        modes, count, mask = self._modes  # one reading
        block = np.empty((kernels.N_STEP_ROWS, n))
        flags = self._flags
        targets = _NO_TARGETS
        if not self._elementwise:
            block[_B_X_REF], block[_B_V_REF] = self.reference(t + self.lead_s)
            flags |= kernels.CF_TARGETS_GIVEN
        else:
            targets = self._at(t + self.lead_s, count < self.n_sessions, count > 0)
        rl = self.rlnn
        if force_target is not None:
            force_target = np.asarray(force_target, dtype=float)
            if force_target.shape != (n,):
                raise ValueError(f"the controller needs {n} force targets")
            flags |= kernels.CF_FORCE_TARGET
        pid = self.pid
        case = np.empty(n, dtype=np.int8)
        if rl is not None:
            rl_state, rl_flags = rl.kernel_state(), rl.kernel_flags()
            converged = np.empty(n, dtype=bool)
            scratch = rl.scratch
        else:
            rl_state, rl_flags = self._no_rlnn, 0
            converged, scratch = self._no_rlnn_out
        args = (
            position,
            force,
            self.last_good_position,
            self.last_good_force,
            self.prev_position,
            self.velocity,
            self.prev_force,
            self.prev_velocity,
            self.last_offset,
            *targets,
            self.sensitivity,
            self._passive_fingers(count, mask),
            self._none if force_target is None else force_target,
            pid.integral,
            pid.derivative,
            pid.prev_measured,
            pid.offset,
            self._k,
            flags,
            block,
            case,
            *rl_state,
            self._xb,
            rl_flags,
            converged,
            scratch,
        )
        return args, Period(t, position, force, block, case, converged, modes)

    def step_result(
        self, period: Period, held: int, bad_out: int, finite: bool
    ) -> tuple[Proposal, Internals]:
        """``step``'s second half, from what the kernel returned: the new state, the NaN
        guard, the proposal and the internals."""
        t, position, force, block, case, converged, modes = period
        cfg, n, rl, pid = self.cfg, self.n, self.rlnn, self.pid
        x_ref, v_ref = block[_B_X_REF], block[_B_V_REF]
        if rl is not None:
            rl.commit(block[_B_RLNN:], converged, finite)
        x, f, v = block[_I_X], block[_I_F], block[_I_V]  # the inputs' rows come first
        self.last_good_position = self.prev_position = x
        self.last_good_force = self.prev_force = f
        self.velocity = self.prev_velocity = v
        desired, robot_now = block[_DESIRED], block[_ROBOT_NOW]
        estimate, setpoint, speed = block[_ESTIMATE], block[_SETPOINT], block[_SPEED]
        self.last_offset = block[_LAST_OFFSET]
        pid.offset = offset = block[_OFFSET]
        pid.integral, pid.derivative = block[_INTEGRAL], block[_DERIVATIVE]
        pid.prev_measured, pid.rate = block[_PREV_MEASURED], block[_RATE]
        if rl is not None:
            extra = (estimate, rl.j, rl.td_error, rl.learning_rate, rl.error)
        else:
            zeros = np.zeros(n)
            extra = (f, zeros, zeros, zeros, zeros)
        finite_in = None if not held else np.isfinite(position) & np.isfinite(force)

        # NaN guard: drop the finger to friction compensation, restore its weights.
        if finite_in is None and not bad_out and finite:
            bad = self._none_bad  # read-only: the same (all False) array each period
        else:
            ok = np.isfinite(setpoint) & np.isfinite(desired)
            bad = ~(ok if finite_in is None else finite_in & ok)
            if rl is not None:
                bad |= ~rl.finite_fingers()
            if bad.any():
                direction = motion_direction(x, x_ref, v_ref, cfg.aan)
                friction = cfg.aan.friction_compensation_n * direction
                desired = np.where(bad, friction, desired)
                setpoint = np.where(bad, x + friction / self.k_servo, setpoint)
                speed = np.where(bad, VELOCITY_MAX_CM_S, speed)
                self.pid.reset(bad)
                if rl is not None:
                    rl.restore(bad)
                for i in np.flatnonzero(bad):
                    self.events.append((t, int(i), "nan_recovery"))
                self.last_offset = setpoint - x
        self.position_now = x
        # (Positional: the fields in Internals' order, quicker than keywords.)
        internals = Internals(x_ref, v_ref, v, desired, robot_now, case, offset, *extra, bad)
        return Proposal(modes, setpoint, speed), internals
