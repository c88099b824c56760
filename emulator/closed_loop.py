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

What cannot change during a run is what makes it possible: no link, no knob or mode
change, no latch (protective stop, SAFE, hold). A recorder gets the periods it keeps
from a trace the loop writes (``on_block``). The engine uses it for a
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
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numba import prange

from core import blocks, convergence, layout, protocol
from core import command_kernels as cmd
from core import exercise as ex_module
from core import kernels as ck
from core.convergence import watch_convergence
from core.exercise import ContinuousPassiveMotion, GraspRelease, cpm_at, grasp_at
from core.kernels import kernel, recompile_when_changed, serial_and_batch
from core.layout import names, rows
from core.protocol import N_FINGERS, Mode
from core.recording import second_of
from emulator import kernels as ek

if TYPE_CHECKING:
    from core.engine import Loop
    from emulator.robot import Emulator

GROUP_SESSIONS = 8
"""Sessions in one group at most: 40 fingers of RLNN state (about 6 kB each: weights,
traces, good weights, work space) stay within a core's level-2 cache for a block."""

OWNED_ROWS = (
    ("safety", "safety_", ("last_position", "last_offset")),
    ("metrics", "", ("sq_error", "assist_abs", "robot_work", "patient_work", "peak_force")),
    ("convergence", "", ("below_since", "first")),
    ("emulator", "", ("x", "v", "ref", "ref_rate", "motor")),
    ("patient", "", ("fatigue",)),
    ("emulator", "", ("finger_force", "active_force", "resistive_force")),
    ("emulator", "", ("setpoint", "speed_mm_s")),
)
"""The per-finger state the closed loop takes from the loop's and the emulator's objects
and hands back: (owner, prefix of its rows, its attributes)."""
FS = rows(
    "ClosedLoopState",
    "meas_x",
    "meas_f",
    *names(blocks.ST),
    *(prefix + name for _, prefix, attrs in OWNED_ROWS for name in attrs),
)
"""Rows of the per-finger state block (float64): the measurement, the controller's
state block (``core.command_kernels.ST``, from ``FS_CTRL`` on), then ``OWNED_ROWS``."""
FS_CTRL = FS.last_good_position
FB = rows("ClosedLoopFlags", *names(blocks.SB), "passive")
"""Rows of the boolean block: the RLNN's boolean state block, then the PASSIVE mask."""
KF = rows(
    "ClosedLoopFloats",
    "period", "preset", "hold_s", "h", "position_resolution", "force_resolution", "metrics_dt",
)  # fmt: skip
"""Float settings (``kf``): the loop's and the emulator's."""
KI = rows(
    "ClosedLoopInts",
    *names(blocks.RLNN_I),
    "k0", "periods", "substeps", "ctrl_flags", "rl_steps", "patient_flags", "rlnn", "trace",
)  # fmt: skip
"""Integer settings (``ki``): the RLNN's (from the controller's ``network_args``), then
the block's first period and length, the physics' sub-steps, the controller's and the
patients' flags, the RLNN's periods so far, whether there is one, and whether the
periods are traced (``ClosedLoopTrace``)."""
TRACE = rows("TracedFloats", "position", "force", "setpoint", "speed", "target")
"""The first rows of a traced period's floats: the STATE's measurement, the safe
command, the exercise target at ``t``; the recorded internals follow."""
TRACE_S = rows("TracedSessions", "mode", "status", "command_mode", "command_flags")
"""A traced period's rows per session: the STATE's mode and status, the COMMAND's."""
# Rows of the float work space (``wf``): the period's block
# (``core.command_kernels.command_period``'s), the target, the servo's reach per
# sub-step, then the physics' outputs (``emulator.kernels`` ``O_*``).
W_TARGET = blocks.N_RT_ROWS
W_REACH = W_TARGET + 1
W_EO = W_TARGET + 2
N_WORK = W_EO + ek.N_OUT
WB = rows("ClosedLoopWork", "converged", "bad", "powered")
"""Rows of the boolean work space (``wb``)."""

_IDLE = int(Mode.IDLE)


@kernel()
def _chunk(
    fs, fb, ctrl_mode, em_mode, wa, wc, ta, tc, good_wa, good_wc, xb, scratch, p, at,
    x_int, v_int, shape, times, noise, events, counts, c, rk, sk, slk, ex, kf, ki, wf, wb,
    case, ws, no_session, trace_f, trace_case, trace_s, traced_rows,
):  # fmt: skip
    """The periods of one group of whole sessions (every array holds their fingers;
    ``wf``, ``wb``, ``case``, ``ws`` and ``no_session`` are work space). With
    ``ki[KI.trace]`` each period's STATE, COMMAND and internals go into ``trace_f``
    (``TRACE`` rows, then the block's ``traced_rows``), ``trace_case`` and ``trace_s``
    (``TRACE_S`` rows, per session)."""
    n = fs.shape[1]
    rlnn = ki[KI.rlnn] != 0
    traced = ki[KI.trace] != 0
    substeps = ki[KI.substeps]
    period = kf[KF.period]
    lead = c[blocks.CTRL_K.lead_s]
    # Rows as arrays.
    meas_x, meas_f, vel = fs[FS.meas_x], fs[FS.meas_f], fs[FS.velocity]
    error = fs[FS.error]
    sb, passive = fb[: len(blocks.SB)], fb[FB.passive]
    s_last_pos, s_last_offset = fs[FS.safety_last_position], fs[FS.safety_last_offset]
    below, first = fs[FS.below_since], fs[FS.first]
    x, v, ref, ref_rate = fs[FS.x], fs[FS.v], fs[FS.ref], fs[FS.ref_rate]
    fatigue, finger = fs[FS.fatigue], fs[FS.finger_force]
    em_setpoint, em_speed = fs[FS.setpoint], fs[FS.speed_mm_s]
    # The period's work space.
    block = wf[: blocks.N_RT_ROWS]
    out = block[blocks.B_OUT : blocks.B_OUT + len(blocks.CTRL_OUT)]
    target = wf[W_TARGET]
    safe_sp, safe_speed = block[blocks.RT_SAFE_SP], block[blocks.RT_SAFE_SPEED]
    reach = wf[W_REACH]
    eo = wf[W_EO : W_EO + ek.N_OUT]
    conv_out, bad, powered = wb[WB.converged], wb[WB.bad], wb[WB.powered]
    mode_out = ws[0]
    no_target = kf[:0]
    any_passive = False
    for f in range(n):
        any_passive = any_passive or passive[f]
    for i in range(ki[KI.periods]):
        t = (ki[KI.k0] + i) * period
        # The exercise at t (the measures'; the controller aims at t + lead).
        xa, _ = grasp_at(t, ex[0], ex[1], ex[2], ex[3])
        xp = xa
        if any_passive:
            xp, _ = cpm_at(t, ex[4], ex[5], ex[6], ex[7])
        for f in range(n):
            target[f] = xp if passive[f] else xa
        if traced:  # the STATE of this period
            for s in range(em_mode.shape[0]):
                status = 0
                for f in range(s * N_FINGERS, (s + 1) * N_FINGERS):
                    if x[f] <= 0.0 or x[f] >= slk[ek.S_TRAVEL]:
                        status |= 1 << (3 + f - s * N_FINGERS)
                trace_s[i, TRACE_S.status, s] = status
                trace_s[i, TRACE_S.mode, s] = em_mode[s]
            for f in range(n):
                trace_f[i, TRACE.position, f] = meas_x[f]
                trace_f[i, TRACE.force, f] = meas_f[f]
        n_bad = cmd.command_period(
            t + lead, ki[KI.rl_steps] + i, meas_x, meas_f, no_target, block, case, ws,
            passive, any_passive, ctrl_mode, no_session, no_session,
            fs[FS_CTRL : FS_CTRL + len(blocks.ST)], sb, ex, c, ki[KI.ctrl_flags], conv_out,
            bad, wa, wc, ta, tc, good_wa, good_wc, xb, scratch, rk, ki, s_last_pos,
            s_last_offset, sk, counts,
        )  # fmt: skip
        if n_bad:
            for f in range(n):
                if bad[f]:
                    events[i, f] = 1
        if traced:  # the COMMAND and the internals
            for s in range(em_mode.shape[0]):
                trace_s[i, TRACE_S.command_mode, s] = ws[0, s]
                trace_s[i, TRACE_S.command_flags, s] = ws[1, s]
            for f in range(n):
                trace_f[i, TRACE.setpoint, f] = safe_sp[f]
                trace_f[i, TRACE.speed, f] = safe_speed[f]
                trace_f[i, TRACE.target, f] = target[f]
                trace_case[i, f] = case[f]
                for r in range(traced_rows.shape[0]):
                    trace_f[i, len(TRACE) + r, f] = block[traced_rows[r], f]
        # Loop.account: the measures.
        ck.metrics_update(
            meas_x, target, vel, meas_f, out[blocks.CTRL_OUT.robot_now], kf[KF.metrics_dt],
            fs[FS.sq_error], fs[FS.assist_abs], fs[FS.robot_work], fs[FS.patient_work],
            fs[FS.peak_force],
        )  # fmt: skip
        if rlnn:
            watch_convergence(t, error, kf[KF.preset], kf[KF.hold_s], below, first)
        # The device: a period of physics under the command applied at its start.
        n_on = 0
        for f in range(n):
            powered[f] = em_mode[f // N_FINGERS] != _IDLE
            n_on += 1 if powered[f] else 0
            reach[f] = em_speed[f] * kf[KF.h]
        flags = ki[KI.patient_flags]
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
            fs[FS.motor, f] = eo[ek.O_MOTOR, f]
            fatigue[f] = eo[ek.O_FATIGUE, f]
            finger[f] = eo[ek.O_FINGER, f]
            fs[FS.active_force, f] = eo[ek.O_ACTIVE, f]
            fs[FS.resistive_force, f] = eo[ek.O_RESIST, f]
        # The command answering this period's STATE, applied at its end.
        ek.take_command(
            mode_out, safe_sp, safe_speed, em_mode, x, ref, _IDLE, em_mode, em_setpoint,
            em_speed, ref,
        )  # fmt: skip
        # The next STATE's measurement.
        ek.measure(
            x, finger, noise[i], kf[KF.position_resolution], kf[KF.force_resolution], meas_x, meas_f
        )


def _closed_loop(
    bounds, fs, fb, ctrl_mode, em_mode, wa, wc, ta, tc, good_wa, good_wc, xb, scratch, p,
    at, x_int, v_int, shape, times, noise, events, counts, c, rk, sk, slk, ex, kf, ki, wf,
    wb, case, ws, no_session, trace_f, trace_case, trace_s, traced_rows,
):  # fmt: skip
    """``ki[KI.periods]`` periods of every session; ``bounds`` (groups + 1,) divides
    the sessions into groups run apart (on threads, in the ``_batch`` variant)."""
    rlnn = ki[KI.rlnn] != 0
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
            trace_f[:, :, f0:f1], trace_case[:, f0:f1], trace_s[:, :, s0:s1], traced_rows,
        )  # fmt: skip


closed_loop, closed_loop_batch = serial_and_batch(_closed_loop)


def _owners(loop: Loop, em: Emulator) -> dict[str, object]:
    """The objects ``OWNED_ROWS`` names."""
    return {
        "safety": loop.safety,
        "metrics": loop.metrics,
        "convergence": loop.convergence,
        "emulator": em,
        "patient": em.patient,
    }


def _take(loop: Loop, em: Emulator, fs: np.ndarray) -> None:
    """The objects' per-finger state into the state block ``fs``."""
    fs[FS_CTRL : FS_CTRL + len(blocks.ST)] = loop.controller.state_block
    owners = _owners(loop, em)
    for owner, prefix, attrs in OWNED_ROWS:
        for name in attrs:
            fs[getattr(FS, prefix + name)] = getattr(owners[owner], name)


def _give_back(loop: Loop, em: Emulator, fs: np.ndarray) -> None:
    """The state block ``fs`` back into the objects: the controller's rows into its
    state block, the others as new arrays (as a period makes them)."""
    loop.controller.state_block[...] = fs[FS_CTRL : FS_CTRL + len(blocks.ST)]
    owners = _owners(loop, em)
    for owner, prefix, attrs in OWNED_ROWS:
        for name in attrs:
            setattr(owners[owner], name, fs[getattr(FS, prefix + name)].copy())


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
    on_block: Callable[[ClosedLoopTrace], None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Run periods ``k0`` to ``k0 + n_steps - 1`` of ``loop`` against ``em`` from the
    measurement (``position``, ``force``), as ``Loop.period`` and the emulator's
    ``receive``, ``advance`` and ``measured`` would one by one (``unsupported`` says
    when it cannot). ``threads``: how many threads share the sessions (in groups of
    at most ``GROUP_SESSIONS``, each run through a whole block of periods while its
    state stays in the CPU's cache). ``progress(periods done)`` is called after each block of
    periods (a simulated second); ``on_block(trace)`` too, with the block's periods
    (``ClosedLoopTrace``: what a recording keeps of them). Returns the last
    measurement."""
    why = unsupported(loop, em)
    if why is not None:
        raise ValueError(f"the closed loop cannot run: {why}")
    ctrl, rl, safety = loop.controller, loop.controller.rlnn, loop.safety
    n, ns = ctrl.n, ctrl.n_sessions
    fs = np.zeros((len(FS), n))
    _take(loop, em, fs)
    fs[FS.meas_x], fs[FS.meas_f] = position, force
    fb = np.zeros((len(FB), n), dtype=bool)
    fb[FB.passive] = ctrl.passive_fingers()
    if rl is not None:
        fb[FB.have_prev], fb[FB.converged] = rl.have_prev, rl.converged
    *nets, rk, ri = ctrl.network_args()  # wa, ..., scratch; the RLNN's constants, ints
    ctrl_mode = ctrl.mode.copy()
    em_mode = em.mode.copy()
    ex = ctrl.exercise_constants()
    slide, integ = em.slide, em.integrator
    kf = np.zeros(len(KF))
    kf[KF.period] = ctrl.period_s
    kf[KF.preset] = rl.cfg.preset_error if rl is not None else 0.0
    kf[KF.hold_s] = loop.convergence.hold_s
    kf[KF.h] = integ.h
    kf[KF.position_resolution] = slide.position_resolution_mm
    kf[KF.force_resolution] = slide.force_resolution_n
    kf[KF.metrics_dt] = loop.metrics.period_s
    ki = np.zeros(len(KI), dtype=np.int64)
    ki[: len(blocks.RLNN_I)] = ri
    ki[KI.substeps] = slide.substeps
    ki[KI.ctrl_flags] = ctrl.kernel_flags
    ki[KI.patient_flags] = em.patient.kernel_flags
    ki[KI.rlnn] = rl is not None
    ki[KI.trace] = on_block is not None
    traced = [i for key in TRACED_KEYS for i in blocks.INTERNALS if i.recorded == key]
    traced_rows = np.array([i.row for i in traced], dtype=np.int64)
    learning = np.array([r for r, i in enumerate(traced) if i.learning], dtype=np.int64)
    threads = max(1, threads)
    groups = min(ns, -(-ns // GROUP_SESSIONS))
    groups = min(ns, -(-groups // threads) * threads)  # the threads share them evenly
    bounds = np.linspace(0, ns, groups + 1).round().astype(np.int64)
    run = closed_loop_batch if threads > 1 else closed_loop
    counts = np.zeros((groups, len(blocks.SAFETY_COUNT)), dtype=np.int64)
    work = (
        np.zeros((N_WORK, n)),
        np.zeros((len(WB), n), dtype=bool),
        np.zeros(n, dtype=np.int8),
        np.zeros((2, ns), dtype=np.int64),
        np.zeros(ns, dtype=bool),  # no session is held or stopped
    )
    substeps, h = slide.substeps, integ.h
    done = 0
    try:
        while done < n_steps:
            k = _block_length(k0 + done, k0 + n_steps, ctrl.period_s)
            ki[KI.k0] = k0 + done
            ki[KI.periods] = k
            ki[KI.rl_steps] = rl.steps if rl is not None else 0
            # The times of the block's sub-steps, accumulated as the emulator does.
            times = [em.t]
            for _ in range(k * substeps):
                times.append(times[-1] + h)
            x_int, v_int, shape, at = em.intentions(times)
            noise = em.rng.normal(0.0, slide.force_noise_n, (k, n))
            events = np.zeros((k, n), dtype=np.uint8)
            kt = k if on_block is not None else 0
            trace = (
                np.zeros((kt, len(TRACE) + len(traced_rows), n)),
                np.zeros((kt, n), dtype=np.int8),
                np.zeros((kt, len(TRACE_S), ns), dtype=np.int64),
                traced_rows,
            )
            run(
                bounds, fs, fb, ctrl_mode, em_mode, *nets, em.patient.kernel_params,
                np.ascontiguousarray(at, dtype=np.int64), x_int, v_int, shape, np.array(times),
                noise, events, counts, ctrl.constants, rk, safety.constants, integ.kernel_constants,
                ex, kf, ki, *work, *trace,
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
            if on_block is not None:
                if rl is None:  # the RLNN's internals of a controller without one
                    trace[0][:, len(TRACE) + learning] = 0.0
                on_block(ClosedLoopTrace(k0 + done, np.array(times[::substeps][:k]), *trace[:3]))
            done += k
            if progress is not None:
                progress(done)
    finally:
        # Hand the state back, also after an exception between blocks (the blocks run
        # so far are then all the objects have seen): the controller's, PID's, RLNN's
        # and safety stage's rows are copied into their state blocks, the others are
        # new arrays, as a period makes them.
        _hand_back(loop, em, fs, fb, em_mode, counts)
    return fs[FS.meas_x].copy(), fs[FS.meas_f].copy()


def _block_length(first: int, end: int, period_s: float) -> int:
    """How many periods from ``first`` (before ``end``) a block runs: those of the same
    whole second of session time (``core.recording.second_of``), so a recording's
    blocks, and the events queued before each, fall in the chunk of their second."""
    second = second_of(first * period_s)
    # A period or two before the second's end (never past it), then step to it.
    last = max(first + 1, int((second + 1) / period_s) - 2)
    while last < end and second_of(last * period_s) == second:
        last += 1
    return min(last, end) - first


TRACED_KEYS = tuple(i.recorded for i in blocks.INTERNALS if i.recorded is not None)
"""The recorded internals a trace holds, in ``core.blocks.INTERNALS``' order."""


@dataclass(frozen=True)
class ClosedLoopTrace:
    """A block of traced periods (``run_closed_loop``'s ``on_block``): the first
    period's number, per period the emulator's time at its STATE, and the kernel's
    ``trace_f`` (``TRACE`` rows, then the ``TRACED_KEYS`` internals), ``trace_case``
    and ``trace_s`` (``TRACE_S`` rows)."""

    k0: int
    state_time_s: np.ndarray
    floats: np.ndarray
    case: np.ndarray
    sessions: np.ndarray


def _hand_back(
    loop: Loop,
    em: Emulator,
    fs: np.ndarray,
    fb: np.ndarray,
    em_mode: np.ndarray,
    counts: np.ndarray,
) -> None:
    """``run_closed_loop``'s state blocks back into the objects."""
    rl, safety = loop.controller.rlnn, loop.safety
    _give_back(loop, em, fs)
    em.mode = em_mode
    safety.add_counts(counts.sum(axis=0))
    if rl is not None:
        rl.have_prev, rl.converged = fb[FB.have_prev].copy(), fb[FB.converged].copy()


recompile_when_changed(
    globals(),
    ck.__file__,
    cmd.__file__,
    ek.__file__,
    ex_module.__file__,
    convergence.__file__,
    blocks.__file__,
    layout.__file__,
    protocol.__file__,
)  # the kernels it compiles in
