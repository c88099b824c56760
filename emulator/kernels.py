"""Compiled kernel of the emulator's physics: one period of slides and patients.

The formulas are those of ``slide.py``'s and ``patient.py``'s docstrings, finger by
finger; ``tests/test_kernels.py`` holds them in numpy (``RefEmulator``), and the kernel
gives its results bit for bit. What
needs the exercise (the patient's intention) or a transcendental function of time (the
tremor) is computed by the caller for every sub-step at once and passed in.
"""

from __future__ import annotations

import math

import numpy as np
from numba import prange

from amadeo_console.core import kernels as ck
from amadeo_console.core.kernels import (
    kernel,
    maximum,
    minimum,
    recompile_when_changed,
    serial_and_batch,
    sign,
)

# Rows of the patient parameter block (``PatientModel.kernel_params``).
P_STRENGTH = 0
P_EFFORT = 1
P_GAIN = 2
P_DAMPING = 3
P_ROM_LO = 4
P_ROM_HI = 5
P_PASSIVE = 6
P_REST = 7
P_SPASTICITY = 8
P_SPASTIC_THRESHOLD = 9
P_FATIGUE_RATE = 10
P_RECOVERY = 11
P_TREMOR_AMPLITUDE = 12
P_TREMOR_PHASE = 13
P_TREMOR_OMEGA = 14
P_SLACK_RATE = 15
P_SLACK_TIME = 16
N_PATIENT_PARAMS = 17
FATIGUE_MAX = 0.95
"""Fatigue never exceeds this: a finger keeps 5 % of its strength, however tired."""
SLACK_MAX = 0.9
"""Slacking never exceeds this: a patient keeps 10 % of their voluntary force."""

# The slide constants (``slide_constants``).
S_H = 0
S_INV_H = 1
S_M_H = 2
S_STIFFNESS = 3
S_DAMPING = 4
S_GAIN_ON = 5
S_DENOM_FREE = 6
S_DENOM_ON = 7
S_COULOMB_ON = 8
S_FMAX = 9
S_STICK = 10
S_COULOMB = 11
S_STATIC = 12
S_TRAVEL = 13
S_INV_FADE = 14
N_SLIDE_CONSTANTS = 15

# Flags.
F_SPASTIC = 1
F_TREMOR = 2
F_FATIGUE = 4
F_ANY_ON = 8
F_ALL_ON = 16
F_SLACK = 32

# Rows of the output block.
O_X, O_V, O_REF, O_REF_RATE, O_MOTOR, O_FATIGUE, O_FINGER, O_ACTIVE, O_RESIST, O_SLACK = range(10)
N_OUT = 10


@kernel(inline="always")
def _patient(f, x, v, x_int, v_int, shape, t, fatigue, slack, p, inv_fade, flags):
    """The patient model of ``patient.py`` for finger ``f`` at time ``t``: (total,
    active, resist)."""
    cap = p[P_STRENGTH, f] * (1.0 - fatigue)
    drive = p[P_EFFORT, f] * shape + p[P_GAIN, f] * (x_int - x)
    voluntary = drive + p[P_DAMPING, f] * (v_int - v)
    if flags & F_SLACK:
        voluntary *= 1.0 - slack
    active = minimum(maximum(voluntary, -cap), cap)
    beyond = maximum(p[P_ROM_LO, f] - x, x - p[P_ROM_HI, f])
    if beyond > 0.0:
        active *= maximum(0.0, 1.0 - beyond * inv_fade)
    resist = -p[P_PASSIVE, f] * (x - p[P_REST, f])
    if flags & F_SPASTIC:
        resist -= p[P_SPASTICITY, f] * maximum(0.0, -v - p[P_SPASTIC_THRESHOLD, f])
    total = active + resist
    if flags & F_TREMOR:
        total += p[P_TREMOR_AMPLITUDE, f] * math.sin(
            p[P_TREMOR_OMEGA, f] * t + p[P_TREMOR_PHASE, f]
        )
    return total, active, resist


def _integrate(
    x0: np.ndarray,
    v0: np.ndarray,
    ref0: np.ndarray,
    ref_rate0: np.ndarray,
    fatigue0: np.ndarray,
    slack0: np.ndarray,
    powered: np.ndarray,
    setpoint: np.ndarray,
    reach: np.ndarray,
    x_int: np.ndarray,
    v_int: np.ndarray,
    shape: np.ndarray,
    at: np.ndarray,
    times: np.ndarray,
    p: np.ndarray,
    k: np.ndarray,
    substeps: int,
    flags: int,
    out: np.ndarray,
) -> None:
    """One period of ``substeps`` sub-steps for every slide, then the patient's force
    in the final state (what the force sensor measures).

    ``x_int``, ``v_int`` and ``shape`` (``tanh(v_int / 5)``) are (substeps + 1, m):
    the patient's intention at each of ``times`` (the sub-steps' starts and the end),
    finger ``f`` reading column ``at[f]``. The inputs are not changed; ``out``
    (``N_OUT`` rows) receives the new state, the mean motor force and the patient's
    forces.
    """
    n = x0.shape[0]
    for f in prange(n):
        _integrate_finger(
            f,
            x0,
            v0,
            ref0,
            ref_rate0,
            fatigue0,
            slack0,
            powered,
            setpoint,
            reach,
            x_int,
            v_int,
            shape,
            at,
            times,
            p,
            k,
            substeps,
            flags,
            out,
        )


integrate, integrate_batch = serial_and_batch(_integrate)


@kernel(inline="always")
def _integrate_finger(
    f,
    x0,
    v0,
    ref0,
    ref_rate0,
    fatigue0,
    slack0,
    powered,
    setpoint,
    reach,
    x_int,
    v_int,
    shape,
    at,
    times,
    p,
    k,
    substeps,
    flags,
    out,
):
    """``integrate`` for slide ``f``."""
    h = k[S_H]
    any_on = (flags & F_ANY_ON) != 0
    all_on = (flags & F_ALL_ON) != 0
    x = x0[f]
    v = v0[f]
    r = ref0[f]
    r_rate = ref_rate0[f]
    fat = fatigue0[f]
    slack = slack0[f]
    on = powered[f]
    col = at[f]
    motor_sum = 0.0
    for s in range(substeps):
        # The servo reference (servo_step), or the slide itself when unpowered.
        if any_on:
            step = minimum(maximum(setpoint[f] - r, -reach[f]), reach[f])
            new_rate = step * k[S_INV_H]
            if on:
                r = r + step
                r_rate = new_rate
            else:
                r = x
                r_rate = new_rate * 0.0
        else:
            r = x
            r_rate = 0.0
        force, active, _ = _patient(
            f,
            x,
            v,
            x_int[s, col],
            v_int[s, col],
            shape[s, col],
            times[s],
            fat,
            slack,
            p,
            k[S_INV_FADE],
            flags,
        )
        # The slide (slide.py): backward Euler on the servo and the guide's damping.
        servo = k[S_STIFFNESS] * (r - x) + k[S_DAMPING] * r_rate
        momentum = k[S_M_H] * v + force
        if all_on:
            drive = servo
            gain = k[S_GAIN_ON]
            denom = k[S_DENOM_ON]
        else:
            w = 1.0 if on else 0.0
            drive = w * servo
            gain = w * k[S_GAIN_ON]
            denom = k[S_DENOM_FREE] + gain
        motor_est = drive - gain * ((momentum + drive) / denom)
        slide_on = all_on
        if abs(motor_est) > k[S_FMAX]:
            applied = sign(motor_est) * k[S_FMAX]
            gain = 0.0
            denom = k[S_DENOM_FREE] + gain
            slide_on = False
        else:
            applied = drive
        v_nofric = (momentum + applied) / denom
        at_rest = abs(v) < k[S_STICK]
        net = applied + force
        direction = sign(net if at_rest else v)
        friction = k[S_COULOMB_ON] if slide_on else k[S_COULOMB] / denom
        v_new = v_nofric - direction * friction
        hold = v_new * v_nofric <= 0.0
        if at_rest and abs(net) <= k[S_STATIC]:
            hold = True
        if hold:
            v_new = 0.0
        x_new = x + h * v_new
        if x_new < 0.0:
            x_new = 0.0
            if v_new < 0:
                v_new = 0.0
        elif x_new > k[S_TRAVEL]:
            x_new = k[S_TRAVEL]
            if v_new > 0:
                v_new = 0.0
        motor_sum += applied - gain * v_new
        # PatientModel.tire, with the force at the sub-step's start.
        if flags & F_FATIGUE:
            power_w = maximum(0.0, active * v_new) * 1e-3
            rate = p[P_FATIGUE_RATE, f] * power_w - fat / p[P_RECOVERY, f]
            fat = minimum(maximum(fat + h * rate, 0.0), FATIGUE_MAX)
        # Slacking: the voluntary force follows the robot's help along the intention.
        if flags & F_SLACK:
            help_n = maximum(0.0, (applied - gain * v_new) * sign(v_int[s, col]))
            rate = (p[P_SLACK_RATE, f] * help_n - slack) / p[P_SLACK_TIME, f]
            slack = minimum(maximum(slack + h * rate, 0.0), SLACK_MAX)
        x = x_new
        v = v_new
    force, active, resist = _patient(
        f,
        x,
        v,
        x_int[substeps, col],
        v_int[substeps, col],
        shape[substeps, col],
        times[substeps],
        fat,
        slack,
        p,
        k[S_INV_FADE],
        flags,
    )
    out[O_X, f] = x
    out[O_V, f] = v
    out[O_REF, f] = r
    out[O_REF_RATE, f] = r_rate
    out[O_MOTOR, f] = motor_sum / substeps if substeps else 0.0
    out[O_FATIGUE, f] = fat
    out[O_SLACK, f] = slack
    out[O_FINGER, f] = force
    out[O_ACTIVE, f] = active
    out[O_RESIST, f] = resist


@kernel()
def take_command(
    new_mode: np.ndarray,
    new_setpoint: np.ndarray,
    new_speed_cm_s: np.ndarray,
    mode: np.ndarray,
    x: np.ndarray,
    ref: np.ndarray,
    idle: int,
    mode_out: np.ndarray,
    setpoint_out: np.ndarray,
    speed_out: np.ndarray,
    ref_out: np.ndarray,
) -> None:
    """A command applied at a period boundary: its mode per session, its setpoint and
    speed per finger (cm/s in, the slide's mm/s out). A session powered on from IDLE
    starts its servo's reference at the slide's position ``x``. The outputs may be the
    inputs (each element is read before it is written)."""
    fingers = x.shape[0] // mode.shape[0]
    for s in range(mode.shape[0]):
        newly_on = new_mode[s] != idle and mode[s] == idle
        for f in range(s * fingers, (s + 1) * fingers):
            ref_out[f] = x[f] if newly_on else ref[f]
            setpoint_out[f] = new_setpoint[f]
            speed_out[f] = new_speed_cm_s[f] * 10.0
        mode_out[s] = new_mode[s]


@kernel()
def measure(
    x: np.ndarray,
    finger: np.ndarray,
    noise: np.ndarray,
    position_resolution: float,
    force_resolution: float,
    position_out: np.ndarray,
    force_out: np.ndarray,
) -> None:
    """The sensors: position quantised, force plus ``noise`` quantised and limited to
    +-40 N (``Emulator.measured``)."""
    for f in range(x.shape[0]):
        position_out[f] = np.rint(x[f] / position_resolution) * position_resolution
        force = np.rint((finger[f] + noise[f]) / force_resolution) * force_resolution
        force_out[f] = minimum(40.0, maximum(-40.0, force))


recompile_when_changed(globals(), ck.__file__)  # the kernels it compiles in
