"""A control period's command, compiled whole: every path's (real time, batches, the
closed loop).

``command_period`` is what ``core.engine.Loop.command`` does in a period, in one pass
of compiled code over every finger of every session: the exercise's target, the
controller (``core.kernels``' ``controller_inputs_finger``, ``rlnn_finger``,
``controller_output_finger``), the RLNN's and the PID's new state, the NaN guard
(friction compensation, the last good weights), the safety stage
(``core.kernels.safety_apply``, always last before the device) and the PID's
anti-windup (``core.kernels.controller_commanded``). ``Controller.command`` calls it
for a session or a batch (``command_period_batch`` shares the fingers among threads);
``emulator.closed_loop`` calls it in its loop of periods; ``RLNN.step`` runs the same
RLNN functions alone (``rlnn_period``). The state it reads and writes in place is the
controller's state block (``ST_*`` rows: ``Controller``, ``PID`` and ``RLNN`` keep
their per-finger vectors there) and the RLNN's boolean one (``SB_*``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import prange

from core import blocks, layout, protocol
from core import exercise as ex_module
from core import kernels as ck
from core.blocks import (
    RLNN_I,
    RT_SAFE_SP,
    RT_SAFE_SPEED,
    SB,
    ST,
    ST_RLNN,
)
from core.exercise import cpm_at, grasp_at
from core.kernels import kernel, recompile_when_changed, serial_and_batch
from core.protocol import N_FINGERS, Flag, Mode

_IDLE, _ACTIVE, _STOP = int(Mode.IDLE), int(Mode.ACTIVE), int(Flag.STOP)
_BOTH_TURNS = ck.F_ACTOR_TURN | ck.F_CRITIC_TURN | ck.F_NEXT_CRITIC_TURN


@kernel()
def finger_finite(f, wa, wc, u, j):
    """Are finger ``f``'s weights, ``u`` and ``J`` all finite?"""
    if not (math.isfinite(u[f]) and math.isfinite(j[f])):
        return False
    for c in range(wa.shape[1]):
        if not math.isfinite(wa[f, c]):
            return False
    for c in range(wc.shape[1]):  # noqa: SIM110 (numba: no generators)
        if not math.isfinite(wc[f, c]):
            return False
    return True


@kernel()
def finite_fingers(wa, wc, u, j, out):
    """``finger_finite`` for every finger, into ``out``."""
    for f in range(out.shape[0]):
        out[f] = finger_finite(f, wa, wc, u, j)


@kernel()
def copy_row(src, dst, f):
    """``dst[f] = src[f]`` (element by element: no temporary array)."""
    for c in range(src.shape[1]):
        dst[f, c] = src[f, c]


@kernel()
def turn_flags(steps, ri):
    """The RLNN kernel's flags for the period after ``steps`` periods: which network
    learns in turn (both every period when the turn length ``ri[RLNN_I.turn]`` is 0), and
    whether the critic learns next period (for its trace, kept one period ahead)."""
    turn = ri[RLNN_I.turn]
    flags = ri[RLNN_I.flags]
    if turn == 0:
        return flags | _BOTH_TURNS
    flags |= ck.F_CRITIC_TURN if (steps // turn) % 2 == 1 else ck.F_ACTOR_TURN
    if ((steps + 1) // turn) % 2 == 1:
        flags |= ck.F_NEXT_CRITIC_TURN
    return flags


@kernel(inline="always")
def rlnn_commit(steps, rl_out, conv_out, rl_rows, have_prev, converged, ri, wa, wc, gwa, gwc):
    """The RLNN's period, taken (``rl_out``, ``conv_out``: the kernel's outputs; ``steps``:
    the periods before it): its outputs become its state (``rl_rows``: ``ST.u`` on, the
    learning rate only with the self-adaptive rate), and every ``ri[RLNN_I.snapshot]``
    periods each finger whose weights, ``u`` and ``J`` are finite keeps its weights as
    the good ones."""
    n = have_prev.shape[0]
    kept = len(blocks.RLNN_OUT) if ri[RLNN_I.adaptive] else blocks.RLNN_OUT.learning_rate
    for f in range(n):
        for r in range(kept):
            rl_rows[r, f] = rl_out[r, f]
        converged[f] = conv_out[f]
        have_prev[f] = True
    if (steps + 1) % ri[RLNN_I.snapshot] == 0:
        u, j = rl_rows[blocks.RLNN_OUT.u], rl_rows[blocks.RLNN_OUT.j]
        for f in range(n):
            if finger_finite(f, wa, wc, u, j):
                copy_row(wa, gwa, f)
                copy_row(wc, gwc, f)


@kernel(inline="always")
def rlnn_restore_finger(f, wa, wc, ta, tc, gwa, gwc, have_prev, u, j):
    """Finger ``f`` back to its last good weights, its traces cleared, no previous
    period to learn from, ``u`` and ``J`` zero."""
    copy_row(gwa, wa, f)
    copy_row(gwc, wc, f)
    for c in range(ta.shape[1]):
        ta[f, c] = 0.0
    for c in range(tc.shape[1]):
        tc[f, c] = 0.0
    have_prev[f] = False
    u[f] = 0.0
    j[f] = 0.0


@kernel()
def rlnn_restore(mask, wa, wc, ta, tc, gwa, gwc, have_prev, u, j):
    """``rlnn_restore_finger`` for each finger in ``mask``."""
    for f in range(mask.shape[0]):
        if mask[f]:
            rlnn_restore_finger(f, wa, wc, ta, tc, gwa, gwc, have_prev, u, j)


def _rlnn_period(steps, xb, outcome, rl_rows, sb, wa, wc, ta, tc, gwa, gwc, rk, ri, scratch, out,
                 conv_out):  # fmt: skip
    """One period of the RLNN alone (``RLNN.step``): the kernel on the inputs ``xb``
    and the ``outcome`` for every finger (``core.kernels``' ``_rlnn_finger``), then
    ``rlnn_commit``. ``out`` (``len(blocks.RLNN_OUT)`` rows) and ``conv_out`` are work space."""
    n = xb.shape[0]
    flags = turn_flags(steps, ri)
    have_prev, converged = sb[SB.have_prev], sb[SB.converged]
    u, j = rl_rows[blocks.RLNN_OUT.u], rl_rows[blocks.RLNN_OUT.j]
    error, lr = rl_rows[blocks.RLNN_OUT.error], rl_rows[blocks.RLNN_OUT.learning_rate]
    for f in prange(n):
        ck.rlnn_finger(
            f, wa, wc, ta, tc, u, j, have_prev, error, converged, lr, rk, xb, outcome, flags,
            out, conv_out, scratch,
        )  # fmt: skip
    rlnn_commit(steps, out, conv_out, rl_rows, have_prev, converged, ri, wa, wc, gwa, gwc)


rlnn_period, rlnn_period_batch = serial_and_batch(_rlnn_period)


@kernel()
def keep_state(st, inputs, out):
    """A period's results become the controller's and its PID's state: the
    measurement used (also the last good one), the velocity, the command's offset and
    the PID's; this period's position is ``position_now``."""
    for f in range(st.shape[1]):
        x, force, v = (
            inputs[blocks.INPUT.x, f],
            inputs[blocks.INPUT.force, f],
            inputs[blocks.INPUT.v, f],
        )
        st[ST.last_good_position, f] = st[ST.prev_position, f] = st[ST.position_now, f] = x
        st[ST.last_good_force, f] = st[ST.prev_force, f] = force
        st[ST.velocity, f] = st[ST.prev_velocity, f] = v
        st[ST.last_offset, f] = out[blocks.CTRL_OUT.last_offset, f]
        st[ST.pid_offset, f] = out[blocks.CTRL_OUT.offset, f]
        st[ST.pid_integral, f] = out[blocks.CTRL_OUT.integral, f]
        st[ST.pid_derivative, f] = out[blocks.CTRL_OUT.derivative, f]
        st[ST.pid_prev_measured, f] = out[blocks.CTRL_OUT.prev_measured, f]
        st[ST.pid_rate, f] = out[blocks.CTRL_OUT.rate, f]


@kernel()
def nan_guard(rlnn, held, meas_x, meas_f, block, st, sb, c, wa, wc, ta, tc, gwa, gwc, bad):
    """The NaN guard: a finger whose setpoint or assistance is not finite (or, ``held``,
    whose measurement was not; with the ``rlnn``, whose weights, ``u`` or ``J`` are
    not) drops to friction compensation toward its target (the servo's offset for
    the friction force, full speed), its PID reset and its RLNN back to its last good
    weights (``rlnn_restore_finger``); the period's block says so. ``bad`` marks
    them; returns how many."""
    inputs = block[blocks.B_INPUTS : blocks.B_INPUTS + len(blocks.INPUT)]
    v_ref = block[blocks.B_V_REF]
    out = block[blocks.B_OUT : blocks.B_OUT + len(blocks.CTRL_OUT)]
    setpoint, speed = out[blocks.CTRL_OUT.setpoint], out[blocks.CTRL_OUT.speed]
    u, j = st[ST.u], st[ST.j]
    n_bad = 0
    for f in range(meas_x.shape[0]):
        ok = math.isfinite(setpoint[f]) and math.isfinite(out[blocks.CTRL_OUT.desired, f])
        if held:
            ok = ok and math.isfinite(meas_x[f]) and math.isfinite(meas_f[f])
        if rlnn:
            ok = ok and finger_finite(f, wa, wc, u, j)
        bad[f] = not ok
        n_bad += 0 if ok else 1
    if n_bad == 0:
        return 0
    for f in range(meas_x.shape[0]):
        if not bad[f]:
            continue
        xf = inputs[blocks.INPUT.x, f]
        direction = ck.motion_direction(
            v_ref[f], inputs[blocks.INPUT.error, f], c[blocks.CTRL_K.motion_threshold]
        )
        friction = c[blocks.CTRL_K.friction] * direction
        out[blocks.CTRL_OUT.desired, f] = friction
        setpoint[f] = xf + friction / c[blocks.CTRL_K.servo_stiffness]
        speed[f] = c[blocks.CTRL_K.max_speed]
        st[ST.pid_integral, f] = st[ST.pid_derivative, f] = 0.0
        st[ST.pid_offset, f] = st[ST.pid_rate, f] = 0.0
        st[ST.pid_prev_measured, f] = np.nan
        out[blocks.CTRL_OUT.offset, f] = 0.0  # the period's PID output, as reset
        if rlnn:
            rlnn_restore_finger(f, wa, wc, ta, tc, gwa, gwc, sb[SB.have_prev], u, j)
            block[blocks.B_RLNN + blocks.RLNN_OUT.j, f] = 0.0  # the period's J, as restored
        st[ST.last_offset, f] = setpoint[f] - xf
    return n_bad


def _command_period(
    t_lead, steps, meas_x, meas_f, force_target, block, case, modes_out, passive,
    any_passive, ctrl_mode, idle, stop, st, sb, ex, c, ctrl_flags, conv_out, bad, wa,
    wc, ta, tc, good_wa, good_wc, xb, scratch, rk, ri, s_last_pos, s_last_offset, sk,
    counts,
):  # fmt: skip
    """One period's command from the measurement (``meas_x``, ``meas_f``), for every
    finger of every session: what ``core.engine.Loop.command`` does.

    In order: the exercise's target at the controller's aim ``t_lead`` (its time plus
    its lead; with ``CF_TARGETS_GIVEN`` the caller wrote the targets into ``block``);
    per finger the measurement, velocity and inputs, the RLNN's period (``steps``
    periods before it), the assistance (or ``force_target`` with ``CF_FORCE_TARGET``),
    the PID and the setpoint (``core.kernels``' ``*_finger`` functions); the RLNN's
    and the PID's new state; the NaN guard (a finger with a non-finite measurement,
    setpoint, assistance or weight drops to friction compensation, its PID reset and
    its weights restored; ``bad`` marks it); the safety stage (``safety_apply``,
    always last before the device) and the PID's anti-windup.

    Writes ``block`` (``N_RT_ROWS`` rows: ``core.kernels.B_*``, then the safe setpoint
    and speed), ``case`` and ``modes_out`` (the safe mode and flags per session);
    updates the state blocks ``st`` (``ST_*``) and ``sb`` (``SB_*``), the weights and
    the safety stage's state in place; ``conv_out`` is work space. ``_batch`` shares
    the fingers among threads. Returns how many fingers the NaN guard dropped."""
    n = meas_x.shape[0]
    rlnn = (ctrl_flags & ck.CF_RLNN) != 0
    good_x, good_f = st[ST.last_good_position], st[ST.last_good_force]
    prev_x, vel, prev_f = st[ST.prev_position], st[ST.velocity], st[ST.prev_force]
    prev_v, last_offset, pos_now = st[ST.prev_velocity], st[ST.last_offset], st[ST.position_now]
    pid_i, pid_d, pid_prev = st[ST.pid_integral], st[ST.pid_derivative], st[ST.pid_prev_measured]
    pid_off = st[ST.pid_offset]
    rl_rows = st[ST_RLNN:]
    u, j, error, lr = st[ST.u], st[ST.j], st[ST.error], st[ST.learning_rate]
    have_prev, converged = sb[SB.have_prev], sb[SB.converged]
    inputs = block[blocks.B_INPUTS : blocks.B_INPUTS + len(blocks.INPUT)]
    x_ref, v_ref = block[blocks.B_X_REF], block[blocks.B_V_REF]
    out = block[blocks.B_OUT : blocks.B_OUT + len(blocks.CTRL_OUT)]
    rl_out = block[blocks.B_RLNN : blocks.B_RLNN + len(blocks.RLNN_OUT)]
    outcome = inputs[blocks.INPUT.outcome]
    sens = st[ST.sensitivity]
    online = rl_out[blocks.RLNN_OUT.error] if rlnn else error
    given = (ctrl_flags & ck.CF_TARGETS_GIVEN) != 0
    # The exercise at the controller's aim.
    xa, va, xp, vp = 0.0, 0.0, 0.0, 0.0
    if not given:
        xa, va = grasp_at(t_lead, ex[0], ex[1], ex[2], ex[3])
        xp, vp = xa, va
        if any_passive:
            xp, vp = cpm_at(t_lead, ex[4], ex[5], ex[6], ex[7])
    rl_flags = turn_flags(steps, ri)
    held = 0
    bad_out = 0
    nonfinite = 0
    for f in prange(n):
        if given:
            pass  # the caller wrote them
        elif passive[f]:
            x_ref[f] = xp
            v_ref[f] = vp
        else:
            x_ref[f] = xa
            v_ref[f] = va
        held += ck.controller_inputs_finger(
            f, meas_x, meas_f, good_x, good_f, prev_x, vel, prev_f, x_ref, v_ref, last_offset, c,
            ctrl_flags, inputs, xb,
        )  # fmt: skip
        if rlnn:
            nonfinite += ck.rlnn_finger(
                f, wa, wc, ta, tc, u, j, have_prev, error, converged, lr, rk, xb, outcome,
                rl_flags, rl_out, conv_out, scratch,
            )  # fmt: skip
        bad_out += ck.controller_output_finger(
            f, inputs, prev_v, x_ref, v_ref, sens, passive, rl_out[blocks.RLNN_OUT.u], online, rk,
            force_target, pid_i, pid_d, pid_prev, pid_off, c, ctrl_flags, out, case,
        )  # fmt: skip
    if rlnn:
        rlnn_commit(steps, rl_out, conv_out, rl_rows, have_prev, converged, ri, wa, wc,
                    good_wa, good_wc)  # fmt: skip
    keep_state(st, inputs, out)
    n_bad = 0
    if held or bad_out or nonfinite:
        n_bad = nan_guard(
            rlnn, held != 0, meas_x, meas_f, block, st, sb, c, wa, wc, ta, tc, good_wa, good_wc,
            bad,
        )  # fmt: skip
    setpoint, speed = out[blocks.CTRL_OUT.setpoint], out[blocks.CTRL_OUT.speed]
    safe_sp, safe_speed = block[RT_SAFE_SP], block[RT_SAFE_SPEED]
    ck.safety_apply(
        ctrl_mode, setpoint, speed, meas_x, meas_f, idle, stop, s_last_pos, s_last_offset,
        sk, N_FINGERS, _IDLE, _ACTIVE, _STOP, modes_out[0], modes_out[1], safe_sp,
        safe_speed, counts,
    )  # fmt: skip
    ck.controller_commanded(
        safe_sp,
        pos_now,
        vel,
        pid_off,
        pid_i,
        c[blocks.CTRL_K.lead_s],
        last_offset,
        pid_off,
        pid_i,
    )
    return n_bad


command_period, command_period_batch = serial_and_batch(_command_period)


# What its kernels compile in or freeze (the layouts, the protocol's modes and flags).
recompile_when_changed(
    globals(), ck.__file__, ex_module.__file__, blocks.__file__, layout.__file__, protocol.__file__
)
