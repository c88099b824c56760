"""A whole sim session (or batch) in compiled code: the engine's loop and the emulator.

``core.engine`` runs a period as a few kernel calls with Python between them: the
command (``core.command_kernels.command_period``), the measures, then the emulated
device's command handling, physics and sensors. Against the in-process emulator
nothing in between needs Python, so ``run_closed_loop`` runs many periods in one call
of ``closed_loop``, which calls the same functions in the same order
(``command_period``, ``core.kernels.metrics_update``,
``core.convergence.watch_convergence``; ``emulator.kernels.integrate``,
``take_command`` and ``measure``). ``test_closed_loop`` checks every session and
batch against the engine's loop bit for bit, NaN recoveries included.

What cannot change during a run is what makes it possible: no recorder, no link, no
knob or mode change, no latch (protective stop, SAFE, hold). The engine uses it for a
``sim`` session's ``Session.run`` and for ``run_batch``, and falls back to the
period-by-period loop otherwise.

The patient's intention and the sensor noise do not depend on the loop: each block of
periods draws them first, with the emulator's own code and random generator, in the
same order as period by period (``rng.normal(size=(k, n))`` gives the stream that k
draws of n give). Batches share the sessions among threads (whole sessions, for the
whole block: no thread waits on another within a block).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from numba import prange

from core import command_kernels as cmd
from core import convergence
from core import exercise as ex_module
from core import kernels as ck
from core.convergence import watch_convergence
from core.exercise import ContinuousPassiveMotion, GraspRelease, cpm_at, grasp_at
from core.kernels import kernel, recompile_when_changed, serial_and_batch
from core.protocol import N_FINGERS, Mode
from emulator import kernels as ek

if TYPE_CHECKING:
    from core.engine import Loop
    from emulator.robot import Emulator

GROUP_SESSIONS = 8
"""Sessions in one group at most: 40 fingers of RLNN state (about 6 kB each: weights,
traces, good weights, work space) stay within a core's level-2 cache for a block."""

# Rows of the per-finger state block (float64): the measurement, the controller's
# state block (``core.command_kernels.ST_*``, rows R_LGP to R_LR), then the rest.
R_MEAS_X, R_MEAS_F = range(2)
R_CTRL = 2
(
    R_LGP,
    R_LGF,
    R_PREV_X,
    R_VEL,
    R_PREV_F,
    R_PREV_V,
    R_LAST_OFFSET,
    R_POS_NOW,
    R_SENS,
    R_PID_I,
    R_PID_D,
    R_PID_PREV,
    R_PID_OFFSET,
    R_PID_RATE,
    R_U,
    R_J,
    R_DELTA,
    R_MISS,
    R_CRITIC_ERROR,
    R_ERROR,
    R_LR,
) = range(R_CTRL, R_CTRL + cmd.N_STATE)
(
    R_S_LAST_POS,
    R_S_LAST_OFFSET,
    R_SQ,
    R_ASSIST,
    R_ROBOT_W,
    R_PATIENT_W,
    R_PEAK,
    R_BELOW,
    R_FIRST,
    R_X,
    R_V,
    R_REF,
    R_REF_RATE,
    R_MOTOR,
    R_FATIGUE,
    R_FINGER,
    R_ACTIVE,
    R_RESIST,
    R_SETPOINT,
    R_SPEED,
) = range(R_CTRL + cmd.N_STATE, R_CTRL + cmd.N_STATE + 20)
N_ROWS = R_SPEED + 1
assert (R_U - R_CTRL, R_LR - R_CTRL) == (cmd.ST_U, cmd.ST_LR)
# Rows of the boolean block: the RLNN's boolean state block, then the PASSIVE mask.
B_HAVE_PREV, B_CONVERGED, B_PASSIVE = cmd.SB_HAVE_PREV, cmd.SB_CONVERGED, cmd.N_BOOL_STATE
N_BOOL_ROWS = 3

# Float settings (``kf``): the controller's ``period_floats`` first
# (``core.command_kernels.P_*``), then these.
KF_LEAD = cmd.P_LEAD
(
    KF_PERIOD,
    KF_PRESET,
    KF_HOLD_S,
    KF_H,
    KF_POS_RES,
    KF_FORCE_RES,
    KF_METRICS_DT,
) = range(cmd.N_PERIOD_FLOATS, cmd.N_PERIOD_FLOATS + 7)
N_KF = KF_METRICS_DT + 1
# Integer settings (``ki``): the RLNN's (``core.command_kernels.RI_*``, from the
# controller's ``network_args``) first, then these.
(
    KI_K0,
    KI_PERIODS,
    KI_SUBSTEPS,
    KI_CTRL_FLAGS,
    KI_RL_STEPS,
    KI_PATIENT_FLAGS,
    KI_RLNN,
) = range(cmd.N_RLNN_INTS, cmd.N_RLNN_INTS + 7)
N_KI = KI_RLNN + 1
# Rows of the float work space (``wf``): the period's block first
# (``core.command_kernels.command_period``'s), then these.
W_TARGET = cmd.N_RT_ROWS
W_REACH = W_TARGET + 1
W_EO = W_TARGET + 2
N_WORK = W_EO + ek.N_OUT
# Rows of the boolean work space (``wb``).
WB_CONVERGED, WB_BAD, WB_POWERED = range(3)
N_BOOL_WORK = 3

_IDLE = int(Mode.IDLE)


@kernel()
def _chunk(
    fs, fb, ctrl_mode, em_mode, wa, wc, ta, tc, good_wa, good_wc, xb, scratch, p, at,
    x_int, v_int, shape, times, noise, events, counts, c, rk, sk, slk, ex, kf, ki, wf, wb,
    case, ws, no_session,
):  # fmt: skip
    """The periods of one group of whole sessions (every array holds their fingers;
    ``wf``, ``wb``, ``case``, ``ws`` and ``no_session`` are work space)."""
    n = fs.shape[1]
    rlnn = ki[KI_RLNN] != 0
    substeps = ki[KI_SUBSTEPS]
    period = kf[KF_PERIOD]
    lead = kf[KF_LEAD]
    # Rows as arrays.
    meas_x, meas_f, vel = fs[R_MEAS_X], fs[R_MEAS_F], fs[R_VEL]
    error = fs[R_ERROR]
    sb, passive = fb[: cmd.N_BOOL_STATE], fb[B_PASSIVE]
    s_last_pos, s_last_offset = fs[R_S_LAST_POS], fs[R_S_LAST_OFFSET]
    below, first = fs[R_BELOW], fs[R_FIRST]
    x, v, ref, ref_rate = fs[R_X], fs[R_V], fs[R_REF], fs[R_REF_RATE]
    fatigue, finger = fs[R_FATIGUE], fs[R_FINGER]
    em_setpoint, em_speed = fs[R_SETPOINT], fs[R_SPEED]
    # The period's work space.
    block = wf[: cmd.N_RT_ROWS]
    out = block[ck.B_OUT : ck.B_OUT + ck.N_CONTROLLER_OUT]
    target = wf[W_TARGET]
    safe_sp, safe_speed = block[cmd.RT_SAFE_SP], block[cmd.RT_SAFE_SPEED]
    reach = wf[W_REACH]
    eo = wf[W_EO : W_EO + ek.N_OUT]
    conv_out, bad, powered = wb[WB_CONVERGED], wb[WB_BAD], wb[WB_POWERED]
    mode_out = ws[0]
    no_target = kf[:0]
    any_passive = False
    for f in range(n):
        any_passive = any_passive or passive[f]
    for i in range(ki[KI_PERIODS]):
        t = (ki[KI_K0] + i) * period
        # The exercise at t (the measures'; the controller aims at t + lead).
        xa, _ = grasp_at(t, ex[0], ex[1], ex[2], ex[3])
        xp = xa
        if any_passive:
            xp, _ = cpm_at(t, ex[4], ex[5], ex[6], ex[7])
        for f in range(n):
            target[f] = xp if passive[f] else xa
        n_bad = cmd.command_period(
            t + lead, ki[KI_RL_STEPS] + i, meas_x, meas_f, no_target, block, case, ws,
            passive, any_passive, ctrl_mode, no_session, no_session,
            fs[R_CTRL : R_CTRL + cmd.N_STATE], sb, ex, c, ki[KI_CTRL_FLAGS], kf, conv_out,
            bad, wa, wc, ta, tc, good_wa, good_wc, xb, scratch, rk, ki, s_last_pos,
            s_last_offset, sk, counts,
        )  # fmt: skip
        if n_bad:
            for f in range(n):
                if bad[f]:
                    events[i, f] = 1
        # Loop.account: the measures.
        ck.metrics_update(
            meas_x, target, vel, meas_f, out[ck.CO_ROBOT_NOW], kf[KF_METRICS_DT],
            fs[R_SQ], fs[R_ASSIST], fs[R_ROBOT_W], fs[R_PATIENT_W], fs[R_PEAK],
        )  # fmt: skip
        if rlnn:
            watch_convergence(t, error, kf[KF_PRESET], kf[KF_HOLD_S], below, first)
        # The device: a period of physics under the command applied at its start.
        n_on = 0
        for f in range(n):
            powered[f] = em_mode[f // N_FINGERS] != _IDLE
            n_on += 1 if powered[f] else 0
            reach[f] = em_speed[f] * kf[KF_H]
        flags = ki[KI_PATIENT_FLAGS]
        if n_on:
            flags |= ek.F_ANY_ON | (ek.F_ALL_ON if n_on == n else 0)
        row = i * substeps
        ek.integrate(
            x, v, ref, ref_rate, fatigue, powered, em_setpoint, reach,
            x_int[row : row + substeps + 1], v_int[row : row + substeps + 1],
            shape[row : row + substeps + 1], at, times[row : row + substeps + 1], p, slk,
            substeps, flags, eo,
        )  # fmt: skip
        for f in range(n):
            x[f] = eo[ek.O_X, f]
            v[f] = eo[ek.O_V, f]
            ref[f] = eo[ek.O_REF, f]
            ref_rate[f] = eo[ek.O_REF_RATE, f]
            fs[R_MOTOR, f] = eo[ek.O_MOTOR, f]
            fatigue[f] = eo[ek.O_FATIGUE, f]
            finger[f] = eo[ek.O_FINGER, f]
            fs[R_ACTIVE, f] = eo[ek.O_ACTIVE, f]
            fs[R_RESIST, f] = eo[ek.O_RESIST, f]
        # The command answering this period's STATE, applied at its end.
        ek.take_command(
            mode_out, safe_sp, safe_speed, em_mode, x, ref, _IDLE, em_mode, em_setpoint,
            em_speed, ref,
        )  # fmt: skip
        # The next STATE's measurement.
        ek.measure(x, finger, noise[i], kf[KF_POS_RES], kf[KF_FORCE_RES], meas_x, meas_f)


def _closed_loop(
    bounds, fs, fb, ctrl_mode, em_mode, wa, wc, ta, tc, good_wa, good_wc, xb, scratch, p,
    at, x_int, v_int, shape, times, noise, events, counts, c, rk, sk, slk, ex, kf, ki, wf,
    wb, case, ws, no_session,
):  # fmt: skip
    """``ki[KI_PERIODS]`` periods of every session; ``bounds`` (groups + 1,) divides
    the sessions into groups run apart (on threads, in the ``_batch`` variant)."""
    rlnn = ki[KI_RLNN] != 0
    for g in prange(bounds.shape[0] - 1):
        s0, s1 = bounds[g], bounds[g + 1]
        f0, f1 = s0 * N_FINGERS, s1 * N_FINGERS
        r0, r1 = (f0, f1) if rlnn else (0, 0)
        _chunk(
            fs[:, f0:f1], fb[:, f0:f1], ctrl_mode[s0:s1], em_mode[s0:s1], wa[r0:r1],
            wc[r0:r1], ta[r0:r1], tc[r0:r1], good_wa[r0:r1], good_wc[r0:r1], xb[r0:r1],
            scratch[r0:r1], p[:, f0:f1], at[f0:f1], x_int, v_int, shape, times,
            noise[:, f0:f1], events[:, f0:f1], counts[g], c, rk, sk, slk, ex, kf, ki,
            wf[:, f0:f1], wb[:, f0:f1], case[f0:f1], ws[:, s0:s1], no_session[s0:s1],
        )  # fmt: skip


closed_loop, closed_loop_batch = serial_and_batch(_closed_loop)


def _fields(loop: Loop, em: Emulator) -> list[tuple[int, object, str]]:
    """The state block's rows: (row, owner, attribute)."""
    ctrl, pid, rl, safety = loop.controller, loop.controller.pid, loop.controller.rlnn, loop.safety
    metrics, watch, pat = loop.metrics, loop.convergence, em.patient
    rows = [
        (R_LGP, ctrl, "last_good_position"),
        (R_LGF, ctrl, "last_good_force"),
        (R_PREV_X, ctrl, "prev_position"),
        (R_VEL, ctrl, "velocity"),
        (R_PREV_F, ctrl, "prev_force"),
        (R_PREV_V, ctrl, "prev_velocity"),
        (R_LAST_OFFSET, ctrl, "last_offset"),
        (R_POS_NOW, ctrl, "position_now"),
        (R_SENS, ctrl, "sensitivity"),
        (R_PID_I, pid, "integral"),
        (R_PID_D, pid, "derivative"),
        (R_PID_PREV, pid, "prev_measured"),
        (R_PID_OFFSET, pid, "offset"),
        (R_PID_RATE, pid, "rate"),
        (R_S_LAST_POS, safety, "last_position"),
        (R_S_LAST_OFFSET, safety, "last_offset"),
        (R_SQ, metrics, "sq_error"),
        (R_ASSIST, metrics, "assist_abs"),
        (R_ROBOT_W, metrics, "robot_work"),
        (R_PATIENT_W, metrics, "patient_work"),
        (R_PEAK, metrics, "peak_force"),
        (R_BELOW, watch, "below_since"),
        (R_FIRST, watch, "first"),
        (R_X, em, "x"),
        (R_V, em, "v"),
        (R_REF, em, "ref"),
        (R_REF_RATE, em, "ref_rate"),
        (R_MOTOR, em, "motor"),
        (R_FATIGUE, pat, "fatigue"),
        (R_FINGER, em, "finger_force"),
        (R_ACTIVE, em, "active_force"),
        (R_RESIST, em, "resistive_force"),
        (R_SETPOINT, em, "setpoint"),
        (R_SPEED, em, "speed_mm_s"),
    ]
    if rl is not None:
        rows += [
            (R_U, rl, "u"),
            (R_J, rl, "j"),
            (R_DELTA, rl, "td_error"),
            (R_MISS, rl, "miss"),
            (R_CRITIC_ERROR, rl, "critic_error"),
            (R_ERROR, rl, "error"),
            (R_LR, rl, "learning_rate"),
        ]
    return rows


def unsupported(loop: Loop, em: Emulator) -> str | None:
    """Why ``run_closed_loop`` cannot run this loop on this emulator now (None: it can)."""
    ctrl = loop.controller
    if type(ctrl.active_exercise) is not GraspRelease:
        return "an active exercise of another kind"
    if type(ctrl.passive_exercise) is not ContinuousPassiveMotion:
        return "a passive exercise of another kind"
    if em.n != ctrl.n:
        return "a loop and an emulator of different sizes"
    if em.command_pending:
        return "a command pending at the device"
    if em.safe.any() or em.stopped.any() or loop.safety.stop_latched.any():
        return "a latch (SAFE, STOPPED or the protective stop)"
    return None


def run_closed_loop(
    loop: Loop,
    em: Emulator,
    n_steps: int,
    position: np.ndarray,
    force: np.ndarray,
    *,
    k0: int = 0,
    threads: int = 1,
    progress: Callable[[int], None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Run periods ``k0`` to ``k0 + n_steps - 1`` of ``loop`` against ``em`` from the
    measurement (``position``, ``force``), as ``Loop.period`` and the emulator's
    ``receive``, ``advance`` and ``measured`` would one by one (``unsupported`` says
    when it cannot). ``threads``: how many threads share the sessions (in groups of
    at most ``GROUP_SESSIONS``, each run through a whole block of periods while its
    state stays in the CPU's cache). ``progress(periods done)`` is called after each block of
    periods (a simulated second). Returns the last measurement."""
    why = unsupported(loop, em)
    if why is not None:
        raise ValueError(f"the closed loop cannot run: {why}")
    ctrl, rl, safety = loop.controller, loop.controller.rlnn, loop.safety
    n, ns = ctrl.n, ctrl.n_sessions
    fields = _fields(loop, em)
    fs = np.zeros((N_ROWS, n))
    for row, owner, name in fields:
        fs[row] = getattr(owner, name)
    fs[R_MEAS_X], fs[R_MEAS_F] = position, force
    fb = np.zeros((N_BOOL_ROWS, n), dtype=bool)
    fb[B_PASSIVE] = ctrl.passive_fingers()
    if rl is not None:
        fb[B_HAVE_PREV], fb[B_CONVERGED] = rl.have_prev, rl.converged
    *nets, rk, ri = ctrl.network_args()  # wa, ..., scratch; the RLNN's constants, ints
    ctrl_mode = ctrl.mode.copy()
    em_mode = em.mode.copy()
    ex = ctrl.exercise_constants()
    slide, integ = em.slide, em.integrator
    kf = np.zeros(N_KF)
    kf[: cmd.N_PERIOD_FLOATS] = ctrl.period_floats
    kf[KF_PERIOD] = ctrl.period_s
    kf[KF_PRESET] = rl.cfg.preset_error if rl is not None else 0.0
    kf[KF_HOLD_S] = loop.convergence.hold_s
    kf[KF_H] = integ.h
    kf[KF_POS_RES] = slide.position_resolution_mm
    kf[KF_FORCE_RES] = slide.force_resolution_n
    kf[KF_METRICS_DT] = loop.metrics.period_s
    ki = np.zeros(N_KI, dtype=np.int64)
    ki[: cmd.N_RLNN_INTS] = ri
    ki[KI_SUBSTEPS] = slide.substeps
    ki[KI_CTRL_FLAGS] = ctrl.kernel_flags
    ki[KI_PATIENT_FLAGS] = em.patient.kernel_flags
    ki[KI_RLNN] = rl is not None
    threads = max(1, threads)
    groups = min(ns, -(-ns // GROUP_SESSIONS))
    groups = min(ns, -(-groups // threads) * threads)  # the threads share them evenly
    bounds = np.linspace(0, ns, groups + 1).round().astype(np.int64)
    run = closed_loop_batch if threads > 1 else closed_loop
    counts = np.zeros((groups, ck.N_SAFETY_COUNTS), dtype=np.int64)
    block = max(1, round(1.0 / ctrl.period_s))
    work = (
        np.zeros((N_WORK, n)),
        np.zeros((N_BOOL_WORK, n), dtype=bool),
        np.zeros(n, dtype=np.int8),
        np.zeros((2, ns), dtype=np.int64),
        np.zeros(ns, dtype=bool),  # no session is held or stopped
    )
    substeps, h = slide.substeps, integ.h
    done = 0
    try:
        while done < n_steps:
            k = min(block, n_steps - done)
            ki[KI_K0] = k0 + done
            ki[KI_PERIODS] = k
            ki[KI_RL_STEPS] = rl.steps if rl is not None else 0
            # The times of the block's sub-steps, accumulated as the emulator does.
            times = [em.t]
            for _ in range(k * substeps):
                times.append(times[-1] + h)
            x_int, v_int, shape, at = em.intentions(times)
            noise = em.rng.normal(0.0, slide.force_noise_n, (k, n))
            events = np.zeros((k, n), dtype=np.uint8)
            run(
                bounds, fs, fb, ctrl_mode, em_mode, *nets, em.patient.kernel_params,
                np.ascontiguousarray(at, dtype=np.int64), x_int, v_int, shape, np.array(times),
                noise, events, counts, ctrl.constants, rk, safety.constants, integ.kernel_constants,
                ex, kf, ki,
                *work,
            )  # fmt: skip
            em.t = times[-1]
            em.commands_applied += k
            if rl is not None:
                rl.steps += k
            loop.metrics.steps += k
            for period, finger in zip(*np.nonzero(events), strict=True):
                ctrl.events.append(
                    ((k0 + done + int(period)) * ctrl.period_s, int(finger), "nan_recovery")
                )
            done += k
            if progress is not None:
                progress(done)
    finally:
        # Hand the state back, also after an exception between blocks (the blocks run
        # so far are then all the objects have seen): the controller's, PID's, RLNN's
        # and safety stage's rows are copied into their state blocks, the others are
        # new arrays, as a period makes them.
        _hand_back(loop, em, fields, fs, fb, em_mode, counts)
    return fs[R_MEAS_X].copy(), fs[R_MEAS_F].copy()


def _hand_back(
    loop: Loop,
    em: Emulator,
    fields: list[tuple[int, object, str]],
    fs: np.ndarray,
    fb: np.ndarray,
    em_mode: np.ndarray,
    counts: np.ndarray,
) -> None:
    """``run_closed_loop``'s state blocks back into the objects."""
    rl, safety = loop.controller.rlnn, loop.safety
    for row, owner, name in fields:
        setattr(owner, name, fs[row].copy())
    em.mode = em_mode
    safety.add_counts(counts.sum(axis=0))
    if rl is not None:
        rl.have_prev, rl.converged = fb[B_HAVE_PREV].copy(), fb[B_CONVERGED].copy()


recompile_when_changed(
    globals(), ck.__file__, cmd.__file__, ek.__file__, ex_module.__file__, convergence.__file__
)  # the kernels it compiles in
