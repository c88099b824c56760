"""The layouts of the compiled period's blocks and settings, each declared once by name.

A block is a 2-D array whose rows are per-finger vectors; a settings vector holds a
kernel's constants. Each layout is a named tuple of indices (``core.layout.rows``):
the kernels read ``block[CTRL_OUT.desired, f]``, Python reads the same rows by the
same names, and a layout made of others takes their names. ``INTERNALS`` says which
rows of a period's block a caller sees (``core.controllers.Internals``) and which of
them a recording keeps (``core.recording``'s ``/amadeo/controller``).

This module imports nothing compiled: a reader of recordings loads it without numba.
"""

from __future__ import annotations

from dataclasses import dataclass

from amadeo_console.core.layout import names, rows

RLNN_K = rows(
    "RLNNConstants", "one_minus_g", "g", "lambda_critic", "lambda_actor", "discount",
    "critic_gain", "resume", "preset", "alpha", "one_minus_alpha", "rate_min", "rate_max",
    "half", "distrust", "trust_span", "output_keep",
)  # fmt: skip
"""The RLNN's constants (``RLNN._derive``): 1 - gamma and gamma (the prediction's
discount), the traces' decay (critic: lambda * discount; actor: lambda), the critic's
discount and gain, the resume and preset errors, the running error's weight (and
1 - it), the self-adaptive rate's bounds and half point, the trust's bounds, and (the
``assist`` role) the share of the actor's output layer kept each learning period."""


RLNN_OUT = rows(
    "RLNNOutput", "u", "j", "td_error", "miss", "critic_error", "error", "learning_rate"
)
"""The RLNN's period per finger (``rlnn_finger``): the actor's output, the critic's J,
the TD error, the actor's miss, the critic's error, the running (online) error and
the learning rate in use; also the RLNN's state rows, in this order."""


SAFETY_K = rows(
    "SafetyConstants", "max_force", "stiffness", "yield_force", "max_step", "position_min",
    "position_max", "max_velocity", "max_offset",
)  # fmt: skip
"""The safety stage's constants (``SafetyStage``)."""
SAFETY_COUNT = rows(
    "SafetyCounts", "nan_holds", "force_clamps", "yields", "slew_limits", "range_clamps",
    "stopped",
)  # fmt: skip
"""What the safety stage changed, counted (``safety_apply``)."""
SAFETY_ST = rows("SafetyState", "last_position", "last_offset")
"""Rows of the safety stage's state block: per finger the last finite measured position
(mm, NaN: none) and the last command's offset from it (mm)."""

CTRL_K = rows(
    "ControllerConstants", "filter", "one_minus_filter", "dt", "inv_dt", "lead_s", "mass",
    "friction", "slide_damping", "inv_friction_velocity", "governor", "hold_band",
    "hold_velocity", "max_force", "constant_assist", "constant_stiffness",
    "constant_damping", "constant_fade", "cpm_speed",
    "max_speed", "scale", "inv_input_force", "tunnel", "ramp", "stiffness",
    "tracking_damping", "force_threshold", "motion_threshold", "kp", "ki", "kd",
    "pid_filter", "pid_one_minus_filter", "pid_limit", "pid_integral_limit", "servo_stiffness",
    "emken_forgetting", "emken_gain", "emken_lag", "assist_cost", "wolbrecht_gain",
    "wolbrecht_keep", "wolbrecht_lambda", "wolbrecht_width",
)  # fmt: skip
"""The controller's constants (``Controller._kernel_constants``)."""


INPUT = rows("ControllerInputs", "x", "force", "v", "error", "df", "outcome", "reinforcement")
"""A period's measurement per finger (``controller_inputs_finger``): the position and
force used (the last finite ones where a value is not), the filtered velocity, the
tracking error, the force change, the outcome the RLNN's actor learns to predict and
(for its ``assist`` role) the reinforcement its critic learns the cost-to-go of."""
CTRL_OUT = rows(
    "ControllerOutput", "desired", "robot_now", "estimate", "setpoint", "speed",
    "last_offset", "offset", "integral", "derivative", "prev_measured", "rate",
)  # fmt: skip
"""A period's result per finger (``controller_output_finger``): the desired robot
force, the robot force now, the patient-force estimate, the setpoint and speed, the
command's offset, the PID's new offset, integral, derivative, measurement and rate."""

# Rows of a period's block (``core.command_kernels.command_period``): the inputs, the
# targets, the outputs, the RLNN's.
B_INPUTS = 0
B_X_REF = len(INPUT)
B_V_REF = B_X_REF + 1
B_OUT = B_V_REF + 1
B_RLNN = B_OUT + len(CTRL_OUT)
N_STEP_ROWS = B_RLNN + len(RLNN_OUT)


PID_ROWS = rows("PIDState", "integral", "derivative", "prev_measured", "offset", "rate")
"""Rows of a PID's state block (the controller's state block holds them as ``pid_*``)."""
EMKEN_BINS = 40
"""Phase bins of the ``emken`` controller's learned force, per repetition of the
exercise (0.1 s each at the default 4 s grasp/release cycle)."""
CONTROLLER_STATE = (
    "last_good_position", "last_good_force", "prev_position", "velocity", "prev_force",
    "prev_velocity", "last_offset", "position_now", "sensitivity",
)  # fmt: skip
EMKEN_STATE = (
    "emken_bin", "emken_error_sum", "emken_count",
    *(f"emken_force_{b}" for b in range(EMKEN_BINS)),
)  # fmt: skip
ASSIST_STATE = ("assist_force", "assist_teacher")
WOLBRECHT_BASES = 10
"""Radial basis functions over the slide's 0-100 mm of the ``wolbrecht`` controller's
model of the patient's need, per direction of motion (centres 5, 15, ... 95 mm)."""
WOLBRECHT_STATE = tuple(
    f"wolbrecht_{d}_{i}" for d in ("grasp", "extension") for i in range(WOLBRECHT_BASES)
)
ST = rows(
    "ControllerState",
    *CONTROLLER_STATE,
    *EMKEN_STATE,
    *ASSIST_STATE,
    *WOLBRECHT_STATE,
    *(f"pid_{name}" for name in names(PID_ROWS)),
    *names(RLNN_OUT),
)
"""Rows of the controller's state block: the Controller's, the ``emken`` controller's,
the RLNN ``assist`` role's (last period's learned force and the AAN's correction of it,
N), the ``wolbrecht`` controller's (its basis functions' weights, N), its PID's
(``PID.FIELDS`` with ``pid_``) and its RLNN's (``RLNN_OUT``'s order)."""
ST_PID, ST_RLNN = ST.pid_integral, ST.u
ST_EMKEN_FORCE = ST.emken_force_0
"""The first of the ``emken`` controller's ``EMKEN_BINS`` learned-force rows (N): the
bin's row is ``ST_EMKEN_FORCE + bin``. ``emken_bin`` is the bin of the last period,
``emken_error_sum`` and ``emken_count`` its tracking errors so far (a bin left without
any is not updated)."""
ST_WOLBRECHT = ST.wolbrecht_grasp_0
"""The first of the ``wolbrecht`` controller's weights: ``WOLBRECHT_BASES`` for motion
toward grasp, then as many toward extension (N)."""
ST_LEARNED = ST.emken_bin
N_LEARNED = len(EMKEN_STATE) + len(ASSIST_STATE) + len(WOLBRECHT_STATE)
"""The learning controllers' rows of the state block (``emken``'s, the RLNN ``assist``
role's, ``wolbrecht``'s), ``N_LEARNED`` from ``ST_LEARNED`` on."""
assert ST.wolbrecht_extension_9 == ST_LEARNED + N_LEARNED - 1
SB = rows("RLNNFlags", "have_prev", "converged")
"""Rows of the RLNN's boolean state block."""
FINGER = rows("FingerFlags", *names(SB), "converged_now", "bad")
"""Rows of the controller's boolean block: the RLNN's boolean state block, then a
period's: the RLNN's convergence (work space) and the fingers the NaN guard dropped."""
NET = rows("NetworkBlock", "weights", "traces", "good")
"""Per finger, the layers of a network's block ((n, 3, parameters), each in
``core.rlnn``'s packed layout): its weights, their eligibility traces, the last good
weights."""
SESSION = rows("SessionBlock", "mode", "idle", "stop", "safe_mode", "safe_flags")
"""Rows of a period's per-session block (int64): the controller's mode, commanded IDLE
(stopped or on hold)?, the protective stop (STOP flag)?; the safety stage writes the
safe mode and flags."""
RLNN_I = rows("RLNNInts", "flags", "turn", "snapshot", "adaptive")
"""The RLNN's integer settings (``ri``): its kernel flags, the turn length (0: both
networks learn every period), the snapshot interval, self-adaptive learning rate?"""
# The exercises' constants (``ex``): ``GraspRelease``'s, then
# ``ContinuousPassiveMotion``'s (their ``constants``).
N_EX = 8
# ``command_period``'s block: the controller step's (``B_*``), then the
# safe command.
RT_SAFE_SP = N_STEP_ROWS
RT_SAFE_SPEED = RT_SAFE_SP + 1
N_RT_ROWS = RT_SAFE_SPEED + 1


@dataclass(frozen=True)
class Internal:
    """One per-finger internal of a period, as ``core.controllers.Internals`` hands it
    out: row ``row`` of the period's block."""

    name: str
    row: int
    doc: str
    recorded: str | None = None
    """Its key in a recording's ``/amadeo/controller`` messages (None: not recorded)."""
    learning: bool = False
    """The RLNN's: zeros for a controller without one."""


INTERNALS = (
    Internal("desired_assist_n", B_OUT + CTRL_OUT.desired, "robot force the AAN asks for, N",
             "desired_assist_n"),
    Internal("pid_output_mm", B_OUT + CTRL_OUT.offset,
             "admittance PID output (setpoint offset), mm", "pid_output_mm"),
    Internal("rlnn_force_n", B_OUT + CTRL_OUT.estimate,
             "RLNN estimate of the coming finger force, N (without the RLNN, or in its"
             " assist role: the measured force)", "rlnn_force_n"),
    Internal("critic_j", B_RLNN + RLNN_OUT.j, "critic's cost-to-go estimate J", "critic_j",
             learning=True),
    Internal("td_error", B_RLNN + RLNN_OUT.td_error, "actor's temporal-difference error",
             "td_error", learning=True),
    Internal("learning_rate", B_RLNN + RLNN_OUT.learning_rate, "learning rate in use",
             "learning_rate", learning=True),
    Internal("online_error", B_RLNN + RLNN_OUT.error, "online error (running mean square)",
             "online_error", learning=True),
    Internal("target_mm", B_X_REF,
             "where the controller aims: the target one latency ahead, mm", "aim_mm"),
    Internal("velocity_mm_s", B_INPUTS + INPUT.v, "filtered slide velocity, mm/s",
             "velocity_mm_s"),
    Internal("robot_force_n", B_OUT + CTRL_OUT.robot_now,
             "estimated robot force on the slide, N", "robot_force_n"),
    Internal("target_velocity_mm_s", B_V_REF, "the target's velocity at the aim, mm/s"),
)  # fmt: skip
"""The rows of a period's block a caller sees, by name (besides them ``Internals`` has
``aan_case`` and ``nan_recovered``, arrays of their own). A recording keeps those with
a key, in this order, with ``aan_case`` second (``core.recording.CONTROLLER_FIELDS``)."""
