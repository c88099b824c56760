"""A control period's command, compiled whole: the real-time loop's and the closed loop's.

``command_period`` is what ``core.engine.Loop.command`` does in a period, in one pass
of compiled code: the exercise's target, the controller's step
(``core.kernels.controller_step``), the RLNN's and the PID's new state, the NaN guard
(friction compensation, the last good weights), the safety stage
(``core.kernels.safety_apply``, always last before the device) and the PID's
anti-windup (``core.kernels.controller_commanded``). ``realtime_command`` runs it for
a real-time session (``Loop.command``); ``emulator.closed_loop`` runs it in its loop
of periods. The state it reads and writes in place is the controller's state block
(``ST_*`` rows: ``Controller``, ``PID`` and ``RLNN`` keep their per-finger vectors
there) and the RLNN's boolean one (``SB_*``).

``Controller.step`` (a batch, a force target, an exercise of another kind) runs the
same kernels one by one with the NaN guard in numpy; ``tests/test_command_kernels``
checks the two paths against each other bit for bit, NaN recoveries included.
"""

from __future__ import annotations

import math

import numpy as np

from core import exercise as ex_module
from core import kernels as ck
from core.exercise import cpm_at, grasp_at
from core.kernels import _sign, kernel, recompile_when_changed
from core.protocol import N_FINGERS, Flag, Mode

# Rows of the controller's state block: the Controller's, its PID's (``ST_PID`` on,
# ``PID.FIELDS``' order) and its RLNN's (``ST_RLNN`` on, in ``core.kernels.OUT_*``'s
# order).
(
    ST_LGP,
    ST_LGF,
    ST_PREV_X,
    ST_VEL,
    ST_PREV_F,
    ST_PREV_V,
    ST_LAST_OFFSET,
    ST_POS_NOW,
    ST_SENS,
    ST_PID_I,
    ST_PID_D,
    ST_PID_PREV,
    ST_PID_OFFSET,
    ST_PID_RATE,
    ST_U,
    ST_J,
    ST_DELTA,
    ST_MISS,
    ST_CRITIC_ERROR,
    ST_ERROR,
    ST_LR,
) = range(21)
N_STATE = 21
ST_PID, N_PID = ST_PID_I, 5
ST_RLNN = ST_U
_RLNN_ROWS = (ST_U, ST_J, ST_DELTA, ST_MISS, ST_CRITIC_ERROR, ST_ERROR, ST_LR)
_OUT_ROWS = (ck.OUT_U, ck.OUT_J, ck.OUT_DELTA, ck.OUT_MISS, ck.OUT_CRITIC_ERROR, ck.OUT_ERROR)
assert tuple(range(ST_RLNN, N_STATE)) == _RLNN_ROWS
assert tuple(range(ck.N_OUT)) == (*_OUT_ROWS, ck.OUT_LR)
# Rows of the RLNN's boolean state block.
SB_HAVE_PREV, SB_CONVERGED = range(2)
N_BOOL_STATE = 2
# The period's float settings (``pf``).
P_LEAD, P_K_SERVO, P_FRICTION, P_MOTION_THRESHOLD, P_MAX_SPEED = range(5)
N_PERIOD_FLOATS = 5
# The RLNN's integer settings (``ri``): its kernel flags, the turn length (0: both
# networks learn every period), the snapshot interval, self-adaptive learning rate?
RI_FLAGS, RI_TURN, RI_SNAPSHOT, RI_ADAPTIVE = range(4)
N_RLNN_INTS = 4
# The exercises' constants (``ex``): ``GraspRelease``'s, then
# ``ContinuousPassiveMotion``'s (their ``_constants``).
N_EX = 8
# ``realtime_command``'s block: ``controller_step``'s, then the safe command.
RT_SAFE_SP = ck.N_STEP_ROWS
RT_SAFE_SPEED = RT_SAFE_SP + 1
N_RT_ROWS = RT_SAFE_SPEED + 1

_IDLE, _ACTIVE, _STOP = int(Mode.IDLE), int(Mode.ACTIVE), int(Flag.STOP)
_BOTH_TURNS = ck.F_ACTOR_TURN | ck.F_CRITIC_TURN | ck.F_NEXT_CRITIC_TURN


@kernel(inline="always")
def finger_finite(f, wa, wc, u, j):
    """``RLNN.finite_fingers`` for finger ``f``."""
    if not (math.isfinite(u[f]) and math.isfinite(j[f])):
        return False
    for c in range(wa.shape[1]):
        if not math.isfinite(wa[f, c]):
            return False
    for c in range(wc.shape[1]):  # noqa: SIM110 (numba: no generators)
        if not math.isfinite(wc[f, c]):
            return False
    return True


@kernel(inline="always")
def copy_row(src, dst, f):
    """``dst[f] = src[f]`` (element by element: no temporary array)."""
    for c in range(src.shape[1]):
        dst[f, c] = src[f, c]


@kernel()
def command_period(
    t_lead, steps, meas_x, meas_f, st, have_prev, converged, passive, any_passive, ex, c,
    ctrl_flags, rk, ri, pf, block, case, conv_out, bad, wa, wc, ta, tc, good_wa, good_wc,
    xb, scratch, ctrl_mode, idle, stop, s_last_pos, s_last_offset, sk, mode_out,
    flags_out, safe_sp, safe_speed, counts,
):  # fmt: skip
    """One period's command from the measurement (``meas_x``, ``meas_f``) at the
    controller's aim ``t_lead`` (its time plus its lead), the RLNN having run ``steps``
    periods: ``Controller.step`` (the exercise ``ex``; ``block``, ``case`` as
    ``controller_step`` writes them), the NaN guard, the safety stage (``mode_out``,
    ``flags_out``, ``safe_sp``, ``safe_speed``, ``counts``) and the PID's anti-windup.
    Updates the state blocks, the weights and the safety stage's state in place;
    ``conv_out`` and ``bad`` are work space. Returns how many fingers the NaN guard
    dropped to friction compensation (``bad`` marks them)."""
    n = meas_x.shape[0]
    rlnn = (ctrl_flags & ck.CF_RLNN) != 0
    lgp, lgf, prev_x, vel = st[ST_LGP], st[ST_LGF], st[ST_PREV_X], st[ST_VEL]
    prev_f, prev_v, last_offset, pos_now = (
        st[ST_PREV_F], st[ST_PREV_V], st[ST_LAST_OFFSET], st[ST_POS_NOW],
    )  # fmt: skip
    pid_i, pid_d, pid_prev, pid_off, pid_rate = (
        st[ST_PID_I], st[ST_PID_D], st[ST_PID_PREV], st[ST_PID_OFFSET], st[ST_PID_RATE],
    )  # fmt: skip
    u, j, error, lr = st[ST_U], st[ST_J], st[ST_ERROR], st[ST_LR]
    inputs = block[ck.B_INPUTS : ck.B_INPUTS + ck.N_INPUT_ROWS]
    x_ref, v_ref = block[ck.B_X_REF], block[ck.B_V_REF]
    out = block[ck.B_OUT : ck.B_OUT + ck.N_CONTROLLER_OUT]
    rl_out = block[ck.B_RLNN : ck.B_RLNN + ck.N_OUT]
    none = block[0, :0]
    # The exercise at the controller's aim.
    xa_l, va_l = grasp_at(t_lead, ex[0], ex[1], ex[2], ex[3])
    xp_l, vp_l = xa_l, va_l
    if any_passive:
        xp_l, vp_l = cpm_at(t_lead, ex[4], ex[5], ex[6], ex[7])
    # RLNN.kernel_flags.
    turn = ri[RI_TURN]
    rl_flags = ri[RI_FLAGS]
    if turn == 0:
        rl_flags |= _BOTH_TURNS
    else:
        rl_flags |= ck.F_CRITIC_TURN if (steps // turn) % 2 == 1 else ck.F_ACTOR_TURN
        if ((steps + 1) // turn) % 2 == 1:
            rl_flags |= ck.F_NEXT_CRITIC_TURN
    held, bad_out, finite = ck.controller_step(
        meas_x, meas_f, lgp, lgf, prev_x, vel, prev_f, prev_v, last_offset, xa_l, va_l,
        xp_l, vp_l, st[ST_SENS], passive, none, pid_i, pid_d, pid_prev, pid_off, c,
        ctrl_flags, block, case, wa, wc, ta, tc, u, j, have_prev, error, converged, lr,
        rk, xb, rl_flags, conv_out, scratch,
    )  # fmt: skip
    if rlnn:  # RLNN.commit
        for f in range(n):
            u[f] = rl_out[ck.OUT_U, f]
            j[f] = rl_out[ck.OUT_J, f]
            st[ST_DELTA, f] = rl_out[ck.OUT_DELTA, f]
            st[ST_MISS, f] = rl_out[ck.OUT_MISS, f]
            st[ST_CRITIC_ERROR, f] = rl_out[ck.OUT_CRITIC_ERROR, f]
            error[f] = rl_out[ck.OUT_ERROR, f]
            converged[f] = conv_out[f]
            if ri[RI_ADAPTIVE]:
                lr[f] = rl_out[ck.OUT_LR, f]
            have_prev[f] = True
        if (steps + 1) % ri[RI_SNAPSHOT] == 0:
            for f in range(n):
                if finger_finite(f, wa, wc, u, j):
                    copy_row(wa, good_wa, f)
                    copy_row(wc, good_wc, f)
    for f in range(n):  # the controller's and the PID's new state
        lgp[f] = prev_x[f] = inputs[ck.I_X, f]
        lgf[f] = prev_f[f] = inputs[ck.I_F, f]
        vel[f] = prev_v[f] = inputs[ck.I_V, f]
        last_offset[f] = out[ck.CO_LAST_OFFSET, f]
        pid_off[f] = out[ck.CO_OFFSET, f]
        pid_i[f] = out[ck.CO_INTEGRAL, f]
        pid_d[f] = out[ck.CO_DERIVATIVE, f]
        pid_prev[f] = out[ck.CO_PREV_MEASURED, f]
        pid_rate[f] = out[ck.CO_RATE, f]
    setpoint, speed = out[ck.CO_SETPOINT], out[ck.CO_SPEED]
    n_bad = 0
    if held or bad_out or not finite:  # the NaN guard (Controller.step_result)
        for f in range(n):
            ok = math.isfinite(setpoint[f]) and math.isfinite(out[ck.CO_DESIRED, f])
            if held:
                ok = ok and math.isfinite(meas_x[f]) and math.isfinite(meas_f[f])
            if rlnn:
                ok = ok and finger_finite(f, wa, wc, u, j)
            bad[f] = not ok
            n_bad += 0 if ok else 1
        if n_bad:
            for f in range(n):
                xf = inputs[ck.I_X, f]
                if bad[f]:
                    if abs(v_ref[f]) > pf[P_MOTION_THRESHOLD]:
                        direction = _sign(v_ref[f])
                    else:
                        direction = _sign(x_ref[f] - xf)
                    friction = pf[P_FRICTION] * direction
                    out[ck.CO_DESIRED, f] = friction
                    setpoint[f] = xf + friction / pf[P_K_SERVO]
                    speed[f] = pf[P_MAX_SPEED]
                    pid_i[f] = pid_d[f] = pid_off[f] = pid_rate[f] = 0.0
                    pid_prev[f] = np.nan
                    out[ck.CO_OFFSET, f] = 0.0  # the period's PID output, as reset
                    if rlnn:  # RLNN.restore
                        copy_row(good_wa, wa, f)
                        copy_row(good_wc, wc, f)
                        ta[f, :] = 0.0
                        tc[f, :] = 0.0
                        have_prev[f] = False
                        u[f] = j[f] = 0.0
                        rl_out[ck.OUT_J, f] = 0.0  # the period's J, as restored
                last_offset[f] = setpoint[f] - xf
    for f in range(n):
        pos_now[f] = inputs[ck.I_X, f]
    ck.safety_apply(
        ctrl_mode, setpoint, speed, meas_x, meas_f, idle, stop, s_last_pos, s_last_offset,
        sk, N_FINGERS, _IDLE, _ACTIVE, _STOP, mode_out, flags_out, safe_sp, safe_speed, counts,
    )  # fmt: skip
    ck.controller_commanded(
        safe_sp, pos_now, vel, pid_off, pid_i, pf[P_LEAD], last_offset, pid_off, pid_i
    )
    return n_bad


@kernel()
def realtime_command(
    t_lead, steps, position, force, block, case, modes_out, passive, any_passive,
    ctrl_mode, idle, stop, st, sb, ex, c, ctrl_flags, pf, conv_out, bad, wa, wc, ta, tc,
    good_wa, good_wc, xb, scratch, rk, ri, s_last_pos, s_last_offset, sk, counts,
):  # fmt: skip
    """``command_period`` for a real-time session (``core.engine.Loop.command``):
    ``block`` (``N_RT_ROWS`` rows: ``controller_step``'s, then the safe setpoint and
    speed) and ``modes_out`` (the safe mode and flags per session) are new each
    period, the rest as ``command_period`` takes it."""
    return command_period(
        t_lead, steps, position, force, st, sb[SB_HAVE_PREV], sb[SB_CONVERGED], passive,
        any_passive, ex, c, ctrl_flags, rk, ri, pf, block, case, conv_out, bad, wa, wc, ta,
        tc, good_wa, good_wc, xb, scratch, ctrl_mode, idle, stop, s_last_pos,
        s_last_offset, sk, modes_out[0], modes_out[1], block[RT_SAFE_SP],
        block[RT_SAFE_SPEED], counts,
    )  # fmt: skip


recompile_when_changed(globals(), ck.__file__, ex_module.__file__)  # what it compiles in
