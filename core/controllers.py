"""The controllers, vectorised over fingers and sessions.

* ``rlnn``: assist-as-needed with the RLNN predicting each finger's force, over the
  PID force loop (the paper's system); with ``RLNNConfig.role`` ``assist`` the RLNN
  learns an assistive force along the exercise instead, which the AAN adds to;
* ``pid``: the same assist-as-needed logic and PID force loop on the last measured
  force, without the RLNN (the paper's comparison);
* ``constant``: position control along the exercise (a spring and a damper) with a
  constant assistive force intensity along the motion, fading toward a resting
  target (the Amadeo standard protocol the paper improves on);
* ``wolbrecht``: ``pid``'s assistance plus a model of the patient's need over the
  position (Gaussian radial basis functions, a set per direction of motion), adapted
  along the sliding error with a force-reducing term (Wolbrecht et al. 2008):
  ``a_i += dt (Gamma phi_i(x) s - a_i / tau)``, ``s = de/dt + lambda e``;
* ``emken``: ``pid``'s assistance plus a force learned from repetition to repetition
  with forgetting (Emken, Bobrow, Reinkensmeyer 2007): at each phase of the exercise
  it is last repetition's there, times ``emken_forgetting``, plus
  ``emken_gain_n_per_mm`` times the tracking error found ``emken_lag_periods`` after it.

All turn a desired robot force into position and velocity setpoints the same
way: the setpoint leads the finger's predicted position by an offset that the
admittance PID integrates from the error between the desired and the estimated robot
force (the device's servo turns the offset into force). PASSIVE mode is the CPM
profile under position control. What leaves here is a proposal: ``core.safety``
makes it a command.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from amadeo_console.core import blocks, kernels
from amadeo_console.core import command_kernels as cmd
from amadeo_console.core.aan import AANConfig
from amadeo_console.core.blocks import B_INPUTS, B_OUT, B_V_REF, B_X_REF, CTRL_OUT, INPUT, INTERNALS
from amadeo_console.core.choices import Action, Estimate
from amadeo_console.core.exercise import ContinuousPassiveMotion, ExerciseConfig, GraspRelease
from amadeo_console.core.fastnp import count_nonzero as _count
from amadeo_console.core.pid import PID, PID_ROWS, PIDConfig
from amadeo_console.core.protocol import N_FINGERS, VELOCITY_MAX_CM_S, Mode
from amadeo_console.core.rlnn import (
    N_INPUTS,
    RLNN,
    Reinforcement,
    RLNNConfig,
    Role,
    kept_per_period,
)
from amadeo_console.core.safety import SafetyConfig, SafetyStage
from amadeo_console.core.state_rows import row

_PASSIVE = np.array(int(Mode.PASSIVE), dtype=np.int64)
# The rows of a period's block the controller reads itself.
_B_X_REF, _B_V_REF = B_X_REF, B_V_REF
_ESTIMATE = B_OUT + CTRL_OUT.estimate
_I_F = B_INPUTS + INPUT.force
_F64 = np.dtype(np.float64)
_NO_TARGET = (0.0, 0.0)  # an exercise no finger follows now


class ControllerKind(StrEnum):
    RLNN = "rlnn"
    PID = "pid"
    CONSTANT = "constant"
    EMKEN = "emken"
    WOLBRECHT = "wolbrecht"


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
    constant_damping_n_s_per_mm: float = 0.1
    """Position-control damping of the standard protocol, N per mm/s of the velocity
    error. Without it the spring swings the finger about the target at 50 ms (1061
    force clamps a minute, moderate patient, mean of 10 seeds); 0.1 holds it there
    (0.08: 0.6 a minute) and is about the most 10 ms takes (0.12: 13.3 a minute; 0.1:
    0.3). ``benchmarks/slow_period_ablation.py`` measures each."""
    constant_fade_mm: float = 3.0
    """While the target rests, the standard protocol's constant force points toward it
    and fades linearly to 0 within this distance of it (0: a step at the target, which
    chatters about a resting target: 79 force clamps a minute at 10 ms on the exercise
    a ``tyros://`` session runs, whose target rests longer; 0.3 with it)."""
    emken_forgetting: float = 0.9
    """emken: the forgetting factor f of ``u_{i+1} = f u_i + g e_i`` (< 1: assistance
    the patient does not need fades, repetition by repetition)."""
    emken_gain_n_per_mm: float = 0.1
    """emken: the error gain g, N of robot force per mm of tracking error, per
    repetition (0.3 and 0.5 made the error grow from repetition to repetition on
    ``examples/patients/end_range_weak.toml``; 0.1 made it shrink)."""
    emken_lag_periods: int = 4
    """emken: a phase's force learns from the errors measured this many periods after
    it (iterative learning's lead: the command acts over the next period and the
    position answers through the slide's mass). 0, the same period, is Emken's
    ``e_i(phase)``: at 50 ms the learned force then grows, repetition by repetition,
    into a swing against the force limit (312 clamps a minute); 3 still lets 2.1 a
    minute through, 4 and 6 none, and at 10 ms 0 to 6 track within 0.02 mm
    (``benchmarks/slow_period_ablation.py``, moderate, 10 seeds)."""
    wolbrecht_gain: float = 0.01
    """wolbrecht: the adaptation gain Gamma, N of weight per second per mm/s of sliding
    error and unit basis function."""
    wolbrecht_decay_s: float = 10.0
    """wolbrecht: the force-reducing term's time constant tau, s: every weight decays
    with it, so where the errors are small the model's force fades in about this time.
    A direction's weights decay also while the finger moves the other way: tau spans
    more than a repetition (4 s)."""
    wolbrecht_lambda_per_s: float = 10.0
    """wolbrecht: the sliding error's weight of the position error, ``s = de/dt + lambda
    e``, 1/s."""
    wolbrecht_width_mm: float = 10.0
    """wolbrecht: the standard deviation of each Gaussian basis function, mm (their
    centres are 10 mm apart)."""
    velocity_filter: float = 0.5
    lead_periods: float = 1.5
    """How far ahead (in periods) setpoints aim: the command's latency."""
    max_lead_s: float = 0.015
    """...but never more than this, s (the lead at 10 ms). The velocity lead feeds the
    finger's motion into the setpoint: at 50 ms a 75 ms lead made every controller
    oscillate against the force limit, 15 ms does not (``docs/results.md``)."""
    governor: bool | None = None
    """Use the governor (``governor_n``)? None: for rlnn only (``uses_governor``). Any
    controller may: a comparison then credits the RLNN with what the network does."""
    hold: bool | None = None
    """Use the hold rule (``hold_band_n``)? None: for rlnn only (``uses_hold``)."""
    estimate: Estimate = Estimate.NETWORK
    """rlnn: the patient's force the AAN works from: the network's estimate, trusted
    by its online error, or ``persistence`` (the last measured force, as ``pid``; the
    network still learns, unused: an ablation)."""
    governor_n: float = 2.25
    """How far the force handed to the PID may lead the anticipated force, N.
    While the governor limits the lead the PID's integral does not grow (conditional
    integration: no windup to carry the force past the target)."""
    hold_band_n: float = 0.25
    """A slide at rest whose measured force is within this of the desired force
    stays at rest (the PID holds its offset and clears its integral), N. Against the
    slides' stiction (2.4 N static, 2.0 N kinetic) a resting slide only moves in
    stick-slip jumps, about 2 (2.4 - 2.0) k_f / (k_f + k_s) = 0.4 N on the isometric
    2 N/mm finger plus what the servo adds during the slip (~0.5 N): a correction
    smaller than half a jump cannot be made, only hunted for. 0: off."""
    hold_velocity_mm_s: float = 1.0
    """Below this speed a slide counts as at rest for ``hold_band_n``, mm/s."""
    action: Action | None = None
    """A policy's action replaces the assistance (``Action.FORCE``) or the PID's output
    (``Action.OFFSET``): ``command`` then takes it each period (``core.policy``). Only
    over ``pid``'s force loop. None: the controller's own."""
    slide_mass_kg: float = 0.25
    """Moving mass of a slide (the device's data), for the robot-force estimate, kg."""
    friction_velocity_mm_s: float = 3.0
    """Velocity scale of the smooth friction model in the robot-force estimate, mm/s."""

    def __post_init__(self) -> None:
        if len(self.sensitivity) != N_FINGERS:
            raise ValueError("sensitivity needs five values")
        if any(not 0.0 <= s <= 1.0 for s in self.sensitivity):
            raise ValueError("sensitivity values must be within 0-1 (0-100 %)")
        if self.action is not None and self.kind != ControllerKind.PID:
            raise ValueError("a policy's action runs over the pid controller only")
        if self.hold_band_n < 0 or self.hold_velocity_mm_s < 0:
            raise ValueError("hold_band_n and hold_velocity_mm_s must be >= 0")
        if not 0.0 <= self.constant_assist_n <= self.safety.max_force_n:
            raise ValueError("constant_assist_n must be within 0 and the safety force limit")
        if not self.governor_n > 0:
            raise ValueError("governor_n must be > 0")
        if not (self.lead_periods >= 0 and self.max_lead_s >= 0):
            raise ValueError("lead_periods and max_lead_s must be >= 0")
        if not (0.0 <= self.emken_forgetting < 1.0 and self.emken_gain_n_per_mm >= 0.0):
            raise ValueError("need 0 <= emken_forgetting < 1 and emken_gain_n_per_mm >= 0")
        if not (self.constant_damping_n_s_per_mm >= 0 and self.constant_fade_mm >= 0):
            raise ValueError("constant_damping_n_s_per_mm and constant_fade_mm must be >= 0")
        if not (isinstance(self.emken_lag_periods, int) and self.emken_lag_periods >= 0):
            raise ValueError("emken_lag_periods must be a whole number >= 0")
        if not (
            self.wolbrecht_gain >= 0
            and self.wolbrecht_decay_s > 0
            and self.wolbrecht_lambda_per_s >= 0
            and self.wolbrecht_width_mm > 0
        ):
            raise ValueError(
                "need wolbrecht_gain >= 0, wolbrecht_lambda_per_s >= 0, wolbrecht_decay_s > 0 "
                "and wolbrecht_width_mm > 0"
            )

    @property
    def uses_governor(self) -> bool:
        """Is the governor on (``governor``, or by default for rlnn)?"""
        return self.kind == ControllerKind.RLNN if self.governor is None else self.governor

    @property
    def uses_hold(self) -> bool:
        """Is the hold rule on (``hold``, or by default for rlnn; never with a zero band
        or speed)?"""
        on = self.kind == ControllerKind.RLNN if self.hold is None else self.hold
        return on and self.hold_band_n > 0 and self.hold_velocity_mm_s > 0


class _BlockRow:
    """An ``Internals`` field: a row of the period's block."""

    def __init__(self, index: int, doc: str) -> None:
        self.index = index
        self.__doc__ = doc

    def __get__(self, obj: Internals | None, owner: type | None = None) -> Any:
        if obj is None:
            return self  # the field itself, read on the class
        return obj._block[self.index]  # noqa: SLF001


class _LearningRow(_BlockRow):
    """An ``Internals`` field of the RLNN's: zeros for a controller without one."""

    def __get__(self, obj: Internals | None, owner: type | None = None) -> Any:
        if obj is None:
            return self
        zeros = obj._zeros  # noqa: SLF001
        return obj._block[self.index] if zeros is None else zeros  # noqa: SLF001


class Internals:
    """Per finger controller internals of one period (all shape (n,)): rows of the
    period's block, new each period (or, for a controller without the RLNN, its
    learning fields, a shared read-only array of zeros). Nothing writes them once the
    period is over."""

    __slots__ = ("_block", "aan_case", "nan_recovered", "_zeros")
    FIELDS = (*(i.name for i in INTERNALS), "aan_case", "nan_recovered")

    def __init__(
        self,
        block: np.ndarray,
        aan_case: np.ndarray,
        nan_recovered: np.ndarray,
        zeros: np.ndarray | None,
    ) -> None:
        self._block = block
        self.aan_case = aan_case
        self.nan_recovered = nan_recovered
        self._zeros = zeros

    @property
    def rlnn_force_n(self) -> np.ndarray:
        """The RLNN's force estimate, N (without the RLNN: the measured force)."""
        return self._block[_ESTIMATE if self._zeros is None else _I_F]


for _internal in INTERNALS:  # each row of core.blocks.INTERNALS, by its name
    if _internal.name != "rlnn_force_n":
        _kind = _LearningRow if _internal.learning else _BlockRow
        setattr(Internals, _internal.name, _kind(_internal.row, _internal.doc))


def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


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

    A period (``command``) is one call of the compiled
    ``core.command_kernels.command_period``, the safety stage included, for one
    session or a batch (whose fingers numba's threads share from
    ``PARALLEL_MIN_FINGERS`` on). Every array a period hands out (its command and its
    internals) is new each period, or read-only (the modes, an all-False
    ``nan_recovered``). The per-finger state is the rows of the state block
    (``core.state_rows``: live views, updated in place), which the PID's and the RLNN's
    share.
    """

    FIELDS = blocks.CONTROLLER_STATE
    """The controller's own per-finger state (its PID's and RLNN's: their ``FIELDS``)."""
    last_good_position = row(
        blocks.ST.last_good_position, "Per finger: the last finite position, mm."
    )
    last_good_force = row(blocks.ST.last_good_force, "Per finger: the last finite force, N.")
    prev_position = row(
        blocks.ST.prev_position, "Per finger: last period's position, mm (NaN: none)."
    )
    velocity = row(blocks.ST.velocity, "Per finger: the filtered velocity, mm/s.")
    prev_force = row(blocks.ST.prev_force, "Per finger: last period's force, N.")
    prev_velocity = row(blocks.ST.prev_velocity, "Per finger: last period's velocity, mm/s.")
    last_offset = row(blocks.ST.last_offset, "Per finger: the last command's offset, mm.")
    position_now = row(blocks.ST.position_now, "Per finger: this period's position, mm.")
    sensitivity = row(blocks.ST.sensitivity, "Per finger, 0-1: how much of the need is given.")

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
        self._rows = np.zeros((len(blocks.ST), n))
        """The state block (``core.blocks.ST``): the controller's vectors,
        its PID's and its RLNN's, which a real-time period updates in place."""
        self._bool_rows = np.zeros((len(blocks.FINGER), n), dtype=bool)
        """The boolean block (``core.blocks.FINGER``): its RLNN's state rows, then a
        period's work rows."""
        self.sensitivity = np.tile(np.asarray(cfg.sensitivity, dtype=float), n_sessions)
        self.pid = PID(
            cfg.pid,
            n,
            period_s,
            self._rows[blocks.ST_PID : blocks.ST_PID + len(PID_ROWS)],
            cfg.safety.servo_stiffness_n_per_mm,
        )
        self.rlnn = (
            RLNN(cfg.rlnn, n, period_s, rng, *self._rlnn_rows())
            if cfg.kind == ControllerKind.RLNN
            else None
        )
        self.k_servo = cfg.safety.servo_stiffness_n_per_mm
        self.prev_position = np.nan
        self.last_good_position = 50.0
        self.position_now = 50.0
        self.events: list[tuple[float, int, str]] = []
        self.lead_s = min(cfg.lead_periods * period_s, cfg.max_lead_s)
        # Per finger: its session.
        self._session_of = np.repeat(np.arange(n_sessions), N_FINGERS)
        if self.rlnn is not None:
            assert self.rlnn.input_buffer.shape[1] == N_INPUTS
        self._derive()

    def _derive(self) -> None:
        """The settings' constants (computed once: the settings do not change after
        construction)."""
        cfg = self.cfg
        self._unit_stiffness = cfg.constant_stiffness_n_per_mm == 1.0  # x * 1.0 is x
        self._cpm_speed = min(VELOCITY_MAX_CM_S, (1.5 * cfg.exercise.cpm_speed_mm_s + 5.0) / 10.0)
        self._k = self._kernel_constants()
        aan = cfg.aan
        self._flags = (
            (kernels.CF_RLNN if self.rlnn is not None else 0)
            | (kernels.CF_RESIDUAL if cfg.rlnn.residual else 0)
            | (kernels.CF_CONSTANT if cfg.kind == ControllerKind.CONSTANT else 0)
            | (kernels.CF_EMKEN if cfg.kind == ControllerKind.EMKEN else 0)
            | (kernels.CF_WOLBRECHT if cfg.kind == ControllerKind.WOLBRECHT else 0)
            | (kernels.CF_HOLD if cfg.uses_hold else 0)
            | (kernels.CF_GOVERNOR if cfg.uses_governor else 0)
            | (kernels.CF_PERSISTENCE if cfg.estimate == Estimate.PERSISTENCE else 0)
            | (kernels.CF_ASSIST if cfg.rlnn.role == Role.ASSIST else 0)
            | (kernels.CF_BINARY if cfg.rlnn.reinforcement == Reinforcement.BINARY else 0)
            | (kernels.CF_UNIT_STIFFNESS if aan.tracking_stiffness_n_per_mm == 1.0 else 0)
            | (kernels.CF_UNIT_RAMP if aan.ramp_mm == 1.0 else 0)
            | (kernels.CF_UNIT_CONSTANT_STIFFNESS if self._unit_stiffness else 0)
            | (kernels.CF_ACTION_FORCE if cfg.action == Action.FORCE else 0)
            | (kernels.CF_ACTION_OFFSET if cfg.action == Action.OFFSET else 0)
        )
        self._none = np.zeros(0)  # no force target
        self._no_action = _read_only(np.zeros(self.n))
        self._xb = self.rlnn._xb if self.rlnn is not None else np.zeros((0, N_INPUTS + 1))
        batch = self.n >= kernels.PARALLEL_MIN_FINGERS  # threads share the fingers
        self._command_kernel = cmd.command_period_batch if batch else cmd.command_period
        self._none_bad = np.zeros(self.n, dtype=bool)
        self._none_bad.flags.writeable = False
        self._no_learning = None if self.rlnn is not None else _read_only(np.zeros(self.n))
        if self.rlnn is None:
            ri = np.zeros(len(blocks.RLNN_I), dtype=np.int64)
            ri[blocks.RLNN_I.snapshot] = 1
            no_net = np.zeros((0, len(blocks.NET), 0))
            no_k = np.zeros(len(blocks.RLNN_K))
            self._no_rlnn_fixed = (no_net, no_net, self._xb, np.zeros((0, 0)), no_k, ri)

    def __setstate__(self, state: dict[str, object]) -> None:
        """A copy (``copy.deepcopy``, pickle) copies every array apart: the PID and the
        RLNN get their rows of this controller's state block back."""
        self.__dict__.update(state)
        self.pid._rows = self._rows[blocks.ST_PID : blocks.ST_PID + len(PID_ROWS)]  # noqa: SLF001
        if self.rlnn is not None:
            self.rlnn.share_rows(*self._rlnn_rows())

    def _rlnn_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """The RLNN's rows of the state blocks: its floats and its booleans."""
        return self._rows[blocks.ST_RLNN :], self._bool_rows[: len(blocks.SB)]

    def _kernel_constants(self) -> np.ndarray:
        """The settings' numbers for ``core.kernels.controller_*`` (``C_*``)."""
        cfg, pid = self.cfg, self.pid
        aan = cfg.aan
        k = np.zeros(len(blocks.CTRL_K))
        k[blocks.CTRL_K.filter] = cfg.velocity_filter
        k[blocks.CTRL_K.one_minus_filter] = 1.0 - cfg.velocity_filter
        k[blocks.CTRL_K.dt] = self.period_s
        k[blocks.CTRL_K.inv_dt] = 1.0 / self.period_s
        k[blocks.CTRL_K.lead_s] = self.lead_s
        k[blocks.CTRL_K.mass] = cfg.slide_mass_kg * 1e-3
        k[blocks.CTRL_K.friction] = aan.friction_compensation_n
        k[blocks.CTRL_K.slide_damping] = aan.slide_damping_n_s_per_mm
        k[blocks.CTRL_K.inv_friction_velocity] = 1.0 / cfg.friction_velocity_mm_s
        k[blocks.CTRL_K.governor] = cfg.governor_n
        k[blocks.CTRL_K.hold_band] = cfg.hold_band_n
        k[blocks.CTRL_K.hold_velocity] = cfg.hold_velocity_mm_s
        k[blocks.CTRL_K.max_force] = cfg.safety.max_force_n
        k[blocks.CTRL_K.constant_assist] = cfg.constant_assist_n
        k[blocks.CTRL_K.constant_stiffness] = cfg.constant_stiffness_n_per_mm
        k[blocks.CTRL_K.constant_damping] = cfg.constant_damping_n_s_per_mm
        k[blocks.CTRL_K.constant_fade] = cfg.constant_fade_mm
        k[blocks.CTRL_K.cpm_speed] = self._cpm_speed
        k[blocks.CTRL_K.max_speed] = VELOCITY_MAX_CM_S
        k[blocks.CTRL_K.scale] = cfg.rlnn.force_scale_n
        k[blocks.CTRL_K.inv_input_force] = 1.0 / cfg.rlnn.input_force_n
        k[blocks.CTRL_K.tunnel] = aan.tunnel_mm
        k[blocks.CTRL_K.ramp] = aan.ramp_mm
        k[blocks.CTRL_K.stiffness] = aan.tracking_stiffness_n_per_mm
        k[blocks.CTRL_K.tracking_damping] = aan.tracking_damping_n_s_per_mm
        k[blocks.CTRL_K.force_threshold] = aan.force_threshold_n
        k[blocks.CTRL_K.motion_threshold] = aan.motion_threshold_mm_s
        k[blocks.CTRL_K.kp] = pid.kp
        k[blocks.CTRL_K.ki] = pid.ki
        k[blocks.CTRL_K.kd] = pid.kd
        k[blocks.CTRL_K.pid_filter] = pid.cfg.derivative_filter
        k[blocks.CTRL_K.pid_one_minus_filter] = 1.0 - pid.cfg.derivative_filter
        k[blocks.CTRL_K.pid_limit] = pid.cfg.output_limit_mm
        k[blocks.CTRL_K.pid_integral_limit] = pid.cfg.integral_limit_mm
        k[blocks.CTRL_K.servo_stiffness] = self.k_servo
        k[blocks.CTRL_K.emken_forgetting] = cfg.emken_forgetting
        k[blocks.CTRL_K.emken_gain] = cfg.emken_gain_n_per_mm
        k[blocks.CTRL_K.emken_lag] = cfg.emken_lag_periods * self.period_s
        k[blocks.CTRL_K.assist_cost] = cfg.rlnn.assist_cost
        k[blocks.CTRL_K.wolbrecht_gain] = cfg.wolbrecht_gain * self.period_s
        k[blocks.CTRL_K.wolbrecht_keep] = kept_per_period(self.period_s, cfg.wolbrecht_decay_s)
        k[blocks.CTRL_K.wolbrecht_lambda] = cfg.wolbrecht_lambda_per_s
        k[blocks.CTRL_K.wolbrecht_width] = cfg.wolbrecht_width_mm
        return k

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
        self._exercises_changed()

    @property
    def passive_exercise(self) -> object:
        """What PASSIVE sessions are moved through (``ContinuousPassiveMotion``)."""
        return self._passive_exercise

    @passive_exercise.setter
    def passive_exercise(self, exercise: object) -> None:
        self._passive_exercise = exercise
        self._exercises_changed()

    def _exercises_changed(self) -> None:
        """What a period needs of the exercises: do both map each time to the same
        target for every finger (then ``reference`` evaluates each once, not finger by
        finger), and are they the standard ones, whose targets the compiled period
        computes itself (``exercise_constants``)?"""
        active = getattr(self, "_active_exercise", None)
        passive = getattr(self, "_passive_exercise", None)
        self._elementwise = bool(
            getattr(active, "elementwise", False) and getattr(passive, "elementwise", False)
        )
        self._standard = type(active) is GraspRelease and type(passive) is ContinuousPassiveMotion
        self._ex = self.exercise_constants()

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

    def _measurement(self, position: object, force: object) -> tuple[np.ndarray, np.ndarray]:
        """The period's measurement as float arrays of ``n`` (as they are, if they are)."""
        if type(position) is not np.ndarray or position.dtype is not _F64:
            position = np.asarray(position, dtype=float)
        if type(force) is not np.ndarray or force.dtype is not _F64:
            force = np.asarray(force, dtype=float)
        if position.shape != (self.n,) or force.shape != (self.n,):
            raise ValueError(f"the controller needs {self.n} positions and forces")
        return position, force

    # -- one period -------------------------------------------------------------
    def observe(self, t: float, position: np.ndarray, force: np.ndarray) -> np.ndarray:
        """What a policy sees of the period at ``t`` before its command
        (``core.policy.OBSERVATION``), per finger, (n, 6): the measurement and the
        filtered velocity as ``command`` will take them, and the exercise's target,
        its velocity and phase at the controller's aim (``t`` plus its lead). Changes
        nothing."""
        position, force = self._measurement(position, force)
        aim = t + self.lead_s
        x_ref, v_ref = self.reference(aim)
        phase = cmd.exercise_phase(aim, self._ex[3]) if self._standard else 0.0
        out = np.empty((self.n, 6))
        cmd.observe_fingers(position, force, self._rows, self._k, x_ref, v_ref, phase, out)
        return out

    @property
    def state_block(self) -> np.ndarray:
        """The per-finger state, live (``core.command_kernels.ST``'s rows: the
        controller's, its PID's and its RLNN's vectors); assigning into it changes the
        state."""
        return self._rows

    def exercise_constants(self) -> np.ndarray:
        """The standard exercises' constants, ``core.command_kernels``' ``ex``
        (zeros for an exercise of another kind: the caller then gives the targets)."""
        if not self._standard:
            return np.zeros(blocks.N_EX)
        ex = np.array(self.active_exercise.constants + self.passive_exercise.constants)  # type: ignore[attr-defined]
        assert ex.shape == (blocks.N_EX,)
        return ex

    def network_args(self) -> tuple[object, ...]:
        """``core.command_kernels``' arguments of the networks, ``actor`` to ``ri``
        (empty ones, snapshot interval 1, without the RLNN)."""
        return self._no_rlnn_fixed if self.rlnn is None else self.rlnn.kernel_fixed

    @property
    def learned_state(self) -> np.ndarray:
        """The learning controllers' rows of the state block, live: ``emken``'s
        (``core.blocks.EMKEN_STATE``: the last phase bin, its error sum and count, then
        the learned force per bin), the RLNN ``assist`` role's (``ASSIST_STATE``) and
        ``wolbrecht``'s weights (``WOLBRECHT_STATE``), (rows, n)."""
        return self._rows[blocks.ST_LEARNED : blocks.ST_LEARNED + blocks.N_LEARNED]

    @property
    def flags_block(self) -> np.ndarray:
        """The boolean state block, live (``core.blocks.FINGER``'s rows: its RLNN's
        ``have_prev`` and ``converged``, then a period's work rows)."""
        return self._bool_rows

    @property
    def kernel_flags(self) -> int:
        """The controller's flags for ``core.command_kernels.command_period``
        (``core.kernels.CF_*``) with the standard exercises and no force target."""
        return self._flags

    @property
    def constants(self) -> np.ndarray:
        """The controller's constants for ``command_period`` (``core.kernels.C_*``)."""
        return self._k

    def command(
        self,
        t: float,
        position: np.ndarray,
        force: np.ndarray,
        safety: SafetyStage,
        hold: np.ndarray | None = None,
        force_target: np.ndarray | None = None,
        action: np.ndarray | None = None,
    ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], Internals]:
        """One period's command, ``safety`` last: one call of the compiled
        ``core.command_kernels.command_period`` (its ``_batch`` variant, on numba's
        threads, from ``PARALLEL_MIN_FINGERS`` fingers on). ``hold``: sessions whose
        device cannot take assistance now (IDLE commands). ``force_target`` (N, per
        finger) replaces the AAN: the loop then regulates the force each finger
        receives from its slide (``-force``), as in the force-control experiments (step
        response, training). ``action`` (per finger; ``ControllerConfig.action`` says
        what it is) is a policy's: required with an action, refused without (None:
        zeros, for a period the session holds anyway). Returns the safe command (mode,
        flags, setpoint, speed) and the internals."""
        n = self.n
        position, force = self._measurement(position, force)
        sessions = safety.sessions(self._modes[0], hold)
        block = np.empty((blocks.N_RT_ROWS, n))
        case = np.empty(n, dtype=np.int8)
        flags = self._flags
        if not self._standard:
            if self.cfg.kind == ControllerKind.EMKEN:
                raise ValueError("emken learns along the grasp/release exercise's phase only")
            # An exercise of another kind: evaluated here, as it asks.
            block[_B_X_REF], block[_B_V_REF] = self.reference(t + self.lead_s)
            flags |= kernels.CF_TARGETS_GIVEN
        target = self._none
        if force_target is not None:
            target = np.asarray(force_target, dtype=float)
            if target.shape != (n,):
                raise ValueError(f"the controller needs {n} force targets")
            flags |= kernels.CF_FORCE_TARGET
        if self.cfg.action is not None:
            if force_target is not None:
                raise ValueError("a force target and a policy's action exclude each other")
            target = self._no_action if action is None else np.asarray(action, dtype=float)
            if target.shape != (n,):
                raise ValueError(f"the policy's action needs {n} values")
        elif action is not None:
            raise ValueError("an action needs a controller with ControllerConfig.action")
        rl = self.rlnn
        steps = 0 if rl is None else rl.steps
        n_bad = self._command_kernel(
            t + self.lead_s,
            steps,
            position,
            force,
            target,
            block,
            case,
            sessions,
            self._rows,
            self._bool_rows,
            self._ex,
            self._k,
            flags,
            *self.network_args(),
            *safety.kernel_fixed,
        )
        bad = self._none_bad
        if rl is not None:
            rl.counted(steps + 1)
        if n_bad:
            bad = self._bool_rows[blocks.FINGER.bad].copy()
            for i in np.flatnonzero(bad):
                self.events.append((t, int(i), "nan_recovery"))
        safe = (
            sessions[blocks.SESSION.safe_mode],
            sessions[blocks.SESSION.safe_flags],
            block[blocks.RT_SAFE_SP],
            block[blocks.RT_SAFE_SPEED],
        )
        return safe, Internals(block, case, bad, self._no_learning)
