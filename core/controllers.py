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

import numpy as np

from core.aan import AANCase, AANConfig, assist, motion_direction
from core.exercise import ContinuousPassiveMotion, ExerciseConfig, GraspRelease
from core.pid import PID, PIDConfig
from core.protocol import N_FINGERS, VELOCITY_MAX_CM_S, Mode
from core.rlnn import N_INPUTS, RLNN, RLNNConfig
from core.safety import SafetyConfig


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
    governor_n: float = 2.0
    """rlnn: how far the force handed to the PID may lead the anticipated force, N."""
    slide_mass_kg: float = 0.25
    """Moving mass of a slide (the device's data), for the robot-force estimate, kg."""
    friction_velocity_mm_s: float = 3.0
    """Velocity scale of the smooth friction model in the robot-force estimate, mm/s."""

    def __post_init__(self) -> None:
        if len(self.sensitivity) != N_FINGERS:
            raise ValueError("sensitivity needs five values")
        if any(not 0.0 <= s <= 1.0 for s in self.sensitivity):
            raise ValueError("sensitivity values must be within 0-1 (0-100 %)")
        if not 0.0 <= self.constant_assist_n <= self.safety.max_force_n:
            raise ValueError("constant_assist_n must be within 0 and the safety force limit")


@dataclass(frozen=True)
class Proposal:
    """What a controller asks for this period, before the safety stage."""

    mode: np.ndarray  # (sessions,)
    setpoint_mm: np.ndarray  # (n,)
    speed_cm_s: np.ndarray  # (n,)


@dataclass(frozen=True)
class Internals:
    """Per finger controller internals of one period (all shape (n,))."""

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


class Controller:
    """One controller for ``n_sessions`` sessions of five fingers."""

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
        self.mode = np.full(n_sessions, int(cfg.mode), dtype=np.int64)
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

    # -- knobs ------------------------------------------------------------------
    def set_sensitivity(self, finger: int, value: float, session: int = 0) -> None:
        if not 0.0 <= value <= 1.0:
            raise ValueError("sensitivity must be within 0-1")
        self.sensitivity[session * N_FINGERS + finger] = value

    def set_mode(self, mode: Mode, session: int | None = None) -> None:
        if session is None:
            self.mode[:] = int(mode)
        else:
            self.mode[session] = int(mode)

    def reference(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The exercise target at time t for every finger (per its session's mode)."""
        xa, va = self.active_exercise(np.full(self.n, t))
        xp, vp = self.passive_exercise(np.full(self.n, t))
        passive = np.repeat(self.mode == Mode.PASSIVE, N_FINGERS)
        return np.where(passive, xp, xa), np.where(passive, vp, va)

    def robot_force_estimate(
        self, velocity: np.ndarray, acceleration: np.ndarray, force: np.ndarray
    ) -> np.ndarray:
        """The robot's force on the slide from the slide model and the measured force.

        The slide needs inertia, friction and damping to move; what the finger does not
        give, the robot does: ``F_robot = m a + F_c tanh(v / v_s) + b v - F_finger``.
        """
        cfg = self.cfg
        aan = cfg.aan
        smooth = np.tanh(velocity * (1.0 / cfg.friction_velocity_mm_s))
        return (
            cfg.slide_mass_kg * 1e-3 * acceleration
            + aan.friction_compensation_n * smooth
            + aan.slide_damping_n_s_per_mm * velocity
            - force
        )

    def commanded(self, setpoint_mm: np.ndarray) -> None:
        """What the safety stage let through: the PID follows it (anti-windup) and the
        RLNN sees the command it was under."""
        self.pid.limit(setpoint_mm - self.position_now - self.velocity * self.lead_s)
        self.last_offset = setpoint_mm - self.position_now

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
        cfg = self.cfg
        dt = self.period_s
        finite_in = np.isfinite(position) & np.isfinite(force)
        x = np.where(finite_in, position, self.last_good_position)
        f = np.where(finite_in, force, self.last_good_force)
        self.last_good_position, self.last_good_force = x, f
        prev = np.where(np.isnan(self.prev_position), x, self.prev_position)
        a = cfg.velocity_filter
        self.velocity = a * self.velocity + (1.0 - a) * (x - prev) / dt
        v = self.velocity
        x_ref, v_ref = self.reference(t + self.lead_s)
        passive = np.repeat(self.mode == Mode.PASSIVE, N_FINGERS)

        # High level: the RLNN's estimate of the finger's next force.
        if self.rlnn is not None:
            scale = cfg.rlnn.force_scale_n
            inputs = np.stack(
                [
                    (x - 50.0) / 50.0,
                    v / 100.0,
                    f * (1.0 / cfg.rlnn.input_force_n),
                    (f - self.prev_force) * 2.0,
                    (x_ref - x) / 20.0,
                    v_ref / 100.0,
                    self.last_offset / 5.0,
                ],
                axis=1,
            )
            assert inputs.shape[1] == N_INPUTS
            rl = self.rlnn
            if rl.cfg.residual:
                u = rl.step(inputs, (f - self.prev_force) / scale)
                estimate = f + scale * u
            else:
                u = rl.step(inputs, f / scale)
                estimate = scale * u
            trust = rl.trust
            patient_est = trust * estimate + (1.0 - trust) * f
            extra = (estimate, rl.j, rl.td_error, rl.learning_rate, rl.error)
        else:
            patient_est = f
            zeros = np.zeros(self.n)
            trust = zeros
            extra = (f, zeros, zeros, zeros, zeros)
        self.prev_position, self.prev_force = x, f

        # AAN: the robot force the finger needs.
        if force_target is not None:
            desired = np.asarray(force_target, dtype=float)
            case = np.full(self.n, AANCase.SUPPLY, dtype=np.int8)
        elif cfg.kind == ControllerKind.CONSTANT:
            direction = motion_direction(x, x_ref, v_ref, cfg.aan)
            desired = cfg.constant_assist_n * direction + cfg.constant_stiffness_n_per_mm * (
                x_ref - x
            )
            desired = np.clip(desired, -cfg.safety.max_force_n, cfg.safety.max_force_n)
            case = np.full(self.n, AANCase.TRACK, dtype=np.int8)
        else:
            desired, case = assist(x, v, x_ref, v_ref, patient_est, self.sensitivity, cfg.aan)

        # Low level: the admittance PID on the robot-force error sets the offset.
        acceleration = (v - self.prev_velocity) * (1.0 / dt)
        self.prev_velocity = v
        robot_now = self.robot_force_estimate(v, acceleration, f)
        if force_target is None:
            robot_est = self.robot_force_estimate(v, acceleration, patient_est)
        else:
            # Force control on the finger: the force it receives from its slide.
            robot_est = -patient_est
        reference = desired
        if self.rlnn is not None:
            # The RLNN regulates the desired force it hands the PID: never more than
            # ``governor_n`` ahead of the force it anticipates (no overshoot, slower).
            lead = np.clip(desired - robot_est, -cfg.governor_n, cfg.governor_n)
            reference = np.where(trust > 0.0, robot_est + lead, desired)
        offset = self.pid.update(reference - robot_est, robot_est)
        setpoint = x + v * self.lead_s + offset
        speed = np.full(self.n, VELOCITY_MAX_CM_S)

        # PASSIVE: position control along the CPM profile.
        cpm_speed = min(VELOCITY_MAX_CM_S, (1.5 * cfg.exercise.cpm_speed_mm_s + 5.0) / 10.0)
        setpoint = np.where(passive, x_ref, setpoint)
        speed = np.where(passive, cpm_speed, speed)
        desired = np.where(passive, 0.0, desired)

        # NaN guard: drop the finger to friction compensation, restore its weights.
        bad = ~(finite_in & np.isfinite(setpoint) & np.isfinite(desired))
        if self.rlnn is not None:
            bad |= ~self.rlnn.finite_fingers()
        if bad.any():
            direction = motion_direction(x, x_ref, v_ref, cfg.aan)
            friction = cfg.aan.friction_compensation_n * direction
            desired = np.where(bad, friction, desired)
            setpoint = np.where(bad, x + friction / self.k_servo, setpoint)
            speed = np.where(bad, VELOCITY_MAX_CM_S, speed)
            self.pid.reset(bad)
            if self.rlnn is not None:
                self.rlnn.restore(bad)
            for i in np.flatnonzero(bad):
                self.events.append((t, int(i), "nan_recovery"))
        self.position_now = x
        self.last_offset = setpoint - x
        proposal = Proposal(self.mode.copy(), setpoint, speed)
        internals = Internals(
            target_mm=x_ref,
            target_velocity_mm_s=v_ref,
            velocity_mm_s=v,
            desired_assist_n=desired,
            robot_force_n=robot_now,
            aan_case=case,
            pid_output_mm=offset,
            rlnn_force_n=extra[0],
            critic_j=extra[1],
            td_error=extra[2],
            learning_rate=extra[3],
            online_error=extra[4],
            nan_recovered=bad,
        )
        return proposal, internals
