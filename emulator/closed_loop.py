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

from amadeo_console.core import blocks, convergence, layout, protocol
from amadeo_console.core import command_kernels as cmd
from amadeo_console.core import exercise as ex_module
from amadeo_console.core import kernels as ck
from amadeo_console.core.convergence import watch_convergence
from amadeo_console.core.exercise import ContinuousPassiveMotion, GraspRelease
from amadeo_console.core.kernels import kernel, recompile_when_changed, serial_and_batch
from amadeo_console.core.layout import names, rows
from amadeo_console.core.protocol import N_FINGERS, Mode
from amadeo_console.core.recording import second_of
from amadeo_console.emulator import kernels as ek

if TYPE_CHECKING:
    from amadeo_console.core.engine import Loop
    from amadeo_console.emulator.robot import Emulator

GROUP_SESSIONS = 8
"""Sessions in one group at most: 40 fingers of RLNN state (about 6 kB each: weights,
traces, good weights, work space) stay within a core's level-2 cache for a block."""

OWNED_ROWS = (
    ("safety", "safety_", names(blocks.SAFETY_ST)),
    ("metrics", "", ("sq_error", "assist_abs", "robot_work", "patient_work", "peak_force")),
    ("convergence", "", ("below_since", "first")),
    ("emulator", "", ("x", "v", "ref", "ref_rate", "motor")),
    ("patient", "", ("fatigue", "slack")),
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
FS_SAFETY = FS.safety_last_position
FB = rows("ClosedLoopFlags", *names(blocks.FINGER), "powered")
"""Rows of the boolean block: the controller's (``core.blocks.FINGER``), then which
fingers' slides are powered this period."""
CS = rows("ClosedLoopSessions", *names(blocks.SESSION), "device_mode")
"""Rows of the per-session block (int64): a period's (``core.blocks.SESSION``: the
controller's mode, never held or stopped; the safe mode and flags), then the
emulated device's mode."""
KF = rows(
    "ClosedLoopFloats",
    "period", "preset", "hold_s", "h", "position_resolution", "force_resolution", "metrics_dt",
)  # fmt: skip
"""Float settings (``loop_k``): the loop's and the emulator's."""
KI = rows(
    "ClosedLoopInts",
    *names(blocks.RLNN_I),
    "k0", "periods", "substeps", "ctrl_flags", "rl_steps", "patient_flags", "rlnn", "trace",
)  # fmt: skip
"""Integer settings (``loop_i``): the RLNN's (from the controller's ``network_args``), then
the block's first period and length, the physics' sub-steps, the controller's and the
patients' flags, the RLNN's periods so far, whether there is one, and whether the
periods are traced (``ClosedLoopTrace``)."""
TRACE = rows("TracedFloats", "position", "force", "setpoint", "speed", "target")
"""The first rows of a traced period's floats: the STATE's measurement, the safe
command, the exercise target at ``t``; the recorded internals follow."""
TRACE_S = rows("TracedSessions", "mode", "status", "command_mode", "command_flags")
"""A traced period's rows per session: the STATE's mode and status, the COMMAND's."""
# Rows of the float work space (``wf``): the period's block
# (``core.command_kernels.command_period``'s), the target and its velocity, the servo's
# reach per sub-step, then the physics' outputs (``emulator.kernels`` ``O_*``).
W_TARGET = blocks.N_RT_ROWS
W_TARGET_V = W_TARGET + 1
W_REACH = W_TARGET + 2
W_PHYSICS = W_TARGET + 3
N_WORK = W_PHYSICS + ek.N_OUT

_IDLE = int(Mode.IDLE)


@kernel(inline="always")
def trace_state(i, fs, sessions, travel, trace_f, trace_s):
    """Period ``i``'s STATE into the trace: per session the device's mode and status
    (a finger at an end stop), per finger the measurement."""
    x = fs[FS.x]
    for s in range(sessions.shape[1]):
        status = 0
        for f in range(s * N_FINGERS, (s + 1) * N_FINGERS):
            if x[f] <= 0.0 or x[f] >= travel:
                status |= 1 << (3 + f - s * N_FINGERS)
        trace_s[i, TRACE_S.status, s] = status
        trace_s[i, TRACE_S.mode, s] = sessions[CS.device_mode, s]
    for f in range(x.shape[0]):
        trace_f[i, TRACE.position, f] = fs[FS.meas_x, f]
        trace_f[i, TRACE.force, f] = fs[FS.meas_f, f]


@kernel(inline="always")
def trace_command(i, sessions, wf, case, trace_f, trace_case, trace_s, traced_rows):
    """Period ``i``'s COMMAND, target and recorded internals (``traced_rows`` of its
    block) into the trace."""
    for s in range(sessions.shape[1]):
        trace_s[i, TRACE_S.command_mode, s] = sessions[CS.safe_mode, s]
        trace_s[i, TRACE_S.command_flags, s] = sessions[CS.safe_flags, s]
    for f in range(case.shape[0]):
        trace_f[i, TRACE.setpoint, f] = wf[blocks.RT_SAFE_SP, f]
        trace_f[i, TRACE.speed, f] = wf[blocks.RT_SAFE_SPEED, f]
        trace_f[i, TRACE.target, f] = wf[W_TARGET, f]
        trace_case[i, f] = case[f]
        for r in range(traced_rows.shape[0]):
            trace_f[i, len(TRACE) + r, f] = wf[traced_rows[r], f]


@kernel(inline="always")
def measures(t, fs, wf, loop_k, rlnn):
    """``Loop.account``: the period's measures and (with the RLNN) the convergence."""
    robot_now = wf[blocks.B_OUT + blocks.CTRL_OUT.robot_now]
    ck.metrics_update(
        fs[FS.meas_x], wf[W_TARGET], fs[FS.velocity], fs[FS.meas_f], robot_now,
        loop_k[KF.metrics_dt], fs[FS.sq_error], fs[FS.assist_abs], fs[FS.robot_work],
        fs[FS.patient_work], fs[FS.peak_force],
    )  # fmt: skip
    if rlnn:
        watch_convergence(
            t, fs[FS.error], loop_k[KF.preset], loop_k[KF.hold_s], fs[FS.below_since], fs[FS.first]
        )


@kernel(inline="always")
def device_period(row, fs, fb, sessions, wf, p, at, x_int, v_int, shape, times, noise,
                  slide_k, loop_k, loop_i):  # fmt: skip
    """The emulated device's period: its physics under the command applied at its start
    (sub-steps ``row`` on of the intentions), the command answering this period's
    STATE applied at its end, then the next STATE's measurement."""
    n = fs.shape[1]
    substeps = loop_i[KI.substeps]
    powered, reach = fb[FB.powered], wf[W_REACH]
    physics = wf[W_PHYSICS : W_PHYSICS + ek.N_OUT]
    em_mode = sessions[CS.device_mode]
    x, ref = fs[FS.x], fs[FS.ref]
    n_on = 0
    for f in range(n):
        powered[f] = em_mode[f // N_FINGERS] != _IDLE
        n_on += 1 if powered[f] else 0
        reach[f] = fs[FS.speed_mm_s, f] * loop_k[KF.h]
    flags = loop_i[KI.patient_flags]
    if n_on:
        flags |= ek.F_ANY_ON | (ek.F_ALL_ON if n_on == n else 0)
    end = row + substeps + 1
    ek.integrate(
        x, fs[FS.v], ref, fs[FS.ref_rate], fs[FS.fatigue], fs[FS.slack], powered, fs[FS.setpoint],
        reach,
        x_int[row:end], v_int[row:end], shape[row:end], at, times[row:end], p, slide_k, substeps,
        flags, physics,
    )  # fmt: skip
    for r_out, r_state in _PHYSICS_ROWS:
        for f in range(n):
            fs[r_state, f] = physics[r_out, f]
    ek.take_command(
        sessions[CS.safe_mode], wf[blocks.RT_SAFE_SP], wf[blocks.RT_SAFE_SPEED], em_mode, x,
        ref, _IDLE, em_mode, fs[FS.setpoint], fs[FS.speed_mm_s], ref,
    )  # fmt: skip
    ek.measure(
        x, fs[FS.finger_force], noise, loop_k[KF.position_resolution], loop_k[KF.force_resolution],
        fs[FS.meas_x], fs[FS.meas_f],
    )  # fmt: skip


_PHYSICS_ROWS = (
    (ek.O_X, FS.x),
    (ek.O_V, FS.v),
    (ek.O_REF, FS.ref),
    (ek.O_REF_RATE, FS.ref_rate),
    (ek.O_MOTOR, FS.motor),
    (ek.O_FATIGUE, FS.fatigue),
    (ek.O_SLACK, FS.slack),
    (ek.O_FINGER, FS.finger_force),
    (ek.O_ACTIVE, FS.active_force),
    (ek.O_RESIST, FS.resistive_force),
)
"""The physics' outputs (``emulator.kernels`` ``O_*``) and the state rows they become."""


@kernel()
def _chunk(
    fs, fb, sessions, actor, critic, xb, scratch, p, at, x_int, v_int, shape, times, noise,
    events, counts, c, rlnn_k, safety_k, slide_k, exercise_k, loop_k, loop_i, wf, case,
    trace_f, trace_case, trace_s, traced_rows,
):  # fmt: skip
    """The periods of one group of whole sessions (every array holds their fingers;
    ``wf`` and ``case`` are work space): ``closed_loop``'s work. With ``loop_i[KI.trace]``
    each period's STATE, COMMAND and internals go into ``trace_f`` (``TRACE`` rows,
    then the block's ``traced_rows``), ``trace_case`` and ``trace_s`` (``TRACE_S``
    rows, per session)."""
    rlnn = loop_i[KI.rlnn] != 0
    traced = loop_i[KI.trace] != 0
    substeps = loop_i[KI.substeps]
    period = loop_k[KF.period]
    lead = c[blocks.CTRL_K.lead_s]
    st = fs[FS_CTRL : FS_CTRL + len(blocks.ST)]
    safety_state = fs[FS_SAFETY : FS_SAFETY + len(blocks.SAFETY_ST)]
    block = wf[: blocks.N_RT_ROWS]
    bad = fb[FB.bad]
    no_target = loop_k[:0]
    for i in range(loop_i[KI.periods]):
        t = (loop_i[KI.k0] + i) * period
        # The exercise at t (the measures'; the controller aims at t + lead).
        cmd.exercise_targets(t, sessions, exercise_k, wf[W_TARGET], wf[W_TARGET_V])
        if traced:
            trace_state(i, fs, sessions, slide_k[ek.S_TRAVEL], trace_f, trace_s)
        n_bad = cmd.command_period(
            t + lead, loop_i[KI.rl_steps] + i, fs[FS.meas_x], fs[FS.meas_f], no_target, block,
            case, sessions, st, fb, exercise_k, c, loop_i[KI.ctrl_flags], actor, critic, xb,
            scratch, rlnn_k, loop_i, safety_state, safety_k, counts,
        )  # fmt: skip
        if n_bad:
            for f in range(bad.shape[0]):
                if bad[f]:
                    events[i, f] = 1
        if traced:
            trace_command(i, sessions, wf, case, trace_f, trace_case, trace_s, traced_rows)
        measures(t, fs, wf, loop_k, rlnn)
        device_period(
            i * substeps, fs, fb, sessions, wf, p, at, x_int, v_int, shape, times, noise[i],
            slide_k, loop_k, loop_i,
        )  # fmt: skip


def _closed_loop(
    bounds, fs, fb, sessions, actor, critic, xb, scratch, p, at, x_int, v_int, shape, times,
    noise, events, counts, c, rlnn_k, safety_k, slide_k, exercise_k, loop_k, loop_i, wf,
    case, trace_f, trace_case, trace_s, traced_rows,
):  # fmt: skip
    """``loop_i[KI.periods]`` periods of every session; ``bounds`` (groups + 1,) divides
    the sessions into groups run apart (on threads, in the ``_batch`` variant)."""
    rlnn = loop_i[KI.rlnn] != 0
    for g in prange(bounds.shape[0] - 1):
        s0, s1 = bounds[g], bounds[g + 1]
        f0, f1 = s0 * N_FINGERS, s1 * N_FINGERS
        r0, r1 = (f0, f1) if rlnn else (0, 0)
        _chunk(
            fs[:, f0:f1], fb[:, f0:f1], sessions[:, s0:s1], actor[r0:r1],
            critic[r0:r1], xb[r0:r1], scratch[r0:r1], p[:, f0:f1], at[f0:f1], x_int,
            v_int, shape, times, noise[:, f0:f1], events[:, f0:f1], counts[g], c, rlnn_k, safety_k,
            slide_k, exercise_k, loop_k, loop_i, wf[:, f0:f1], case[f0:f1], trace_f[:, :, f0:f1],
            trace_case[:, f0:f1], trace_s[:, :, s0:s1], traced_rows,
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
    if ctrl.cfg.action is not None:
        return "a policy's action (each period from Python)"
    if em.n != ctrl.n:
        return "a loop and an emulator of different sizes"
    if em.command_pending:
        return "a command pending at the device"
    if em.safe.any() or em.stopped.any() or loop.safety.stop_latched.any():
        return "a latch (SAFE, STOPPED or the protective stop)"
    return None


def _settings(loop: Loop, em: Emulator) -> tuple[np.ndarray, np.ndarray]:
    """The closed loop's float and integer settings (``KF``, ``KI``) of the loop and the
    emulator; the RLNN's and the tracing's are the caller's to fill."""
    ctrl, rl = loop.controller, loop.controller.rlnn
    slide = em.slide
    loop_k = np.zeros(len(KF))
    loop_k[KF.period] = ctrl.period_s
    loop_k[KF.preset] = rl.cfg.preset_error if rl is not None else 0.0
    loop_k[KF.hold_s] = loop.convergence.hold_s
    loop_k[KF.h] = em.integrator.h
    loop_k[KF.position_resolution] = slide.position_resolution_mm
    loop_k[KF.force_resolution] = slide.force_resolution_n
    loop_k[KF.metrics_dt] = loop.metrics.period_s
    loop_i = np.zeros(len(KI), dtype=np.int64)
    loop_i[KI.substeps] = slide.substeps
    loop_i[KI.ctrl_flags] = ctrl.kernel_flags
    loop_i[KI.patient_flags] = em.patient.kernel_flags
    loop_i[KI.rlnn] = rl is not None
    return loop_k, loop_i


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
    fb[: len(blocks.FINGER)] = ctrl.flags_block
    sessions = np.zeros((len(CS), ns), dtype=np.int64)  # never held or stopped
    sessions[CS.mode] = ctrl.mode
    sessions[CS.device_mode] = em.mode
    actor, critic, xb, scratch, rlnn_k, rlnn_i = ctrl.network_args()
    exercise_k = ctrl.exercise_constants()
    loop_k, loop_i = _settings(loop, em)
    loop_i[: len(blocks.RLNN_I)] = rlnn_i
    loop_i[KI.trace] = on_block is not None
    traced = [i for key in TRACED_KEYS for i in blocks.INTERNALS if i.recorded == key]
    traced_rows = np.array([i.row for i in traced], dtype=np.int64)
    learning = np.array([r for r, i in enumerate(traced) if i.learning], dtype=np.int64)
    bounds = _group_bounds(ns, max(1, threads))
    run = closed_loop_batch if threads > 1 else closed_loop
    counts = np.zeros((len(bounds) - 1, len(blocks.SAFETY_COUNT)), dtype=np.int64)
    wf, case = np.zeros((N_WORK, n)), np.zeros(n, dtype=np.int8)
    slide, integ = em.slide, em.integrator
    substeps, h = slide.substeps, integ.h
    done = 0
    try:
        while done < n_steps:
            k = _block_length(k0 + done, k0 + n_steps, ctrl.period_s)
            loop_i[KI.k0] = k0 + done
            loop_i[KI.periods] = k
            loop_i[KI.rl_steps] = rl.steps if rl is not None else 0
            times = _substep_times(em.t, k * substeps, h)
            x_int, v_int, shape, at = em.intentions(times)
            noise = em.rng.normal(0.0, slide.force_noise_n, (k, n))
            events = np.zeros((k, n), dtype=np.uint8)
            trace = _new_trace(k if on_block is not None else 0, traced_rows, n, ns)
            run(
                bounds, fs, fb, sessions, actor, critic, xb, scratch, em.patient.kernel_params,
                np.ascontiguousarray(at, dtype=np.int64), x_int, v_int, shape, np.array(times),
                noise, events, counts, ctrl.constants, rlnn_k, safety.constants,
                integ.kernel_constants, exercise_k, loop_k, loop_i, wf, case, *trace,
            )  # fmt: skip
            _count_block(loop, em, k0 + done, k, times[-1], events)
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
        _hand_back(loop, em, fs, fb, sessions[CS.device_mode].copy(), counts)
    return fs[FS.meas_x].copy(), fs[FS.meas_f].copy()


def _new_trace(
    periods: int, traced_rows: np.ndarray, n: int, ns: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A block's trace for ``periods`` periods (0: untraced): ``_chunk``'s ``trace_f``,
    ``trace_case``, ``trace_s`` and ``traced_rows``."""
    return (
        np.zeros((periods, len(TRACE) + len(traced_rows), n)),
        np.zeros((periods, n), dtype=np.int8),
        np.zeros((periods, len(TRACE_S), ns), dtype=np.int64),
        traced_rows,
    )


def _group_bounds(ns: int, threads: int) -> np.ndarray:
    """The first session of each group, then ``ns``: groups of at most
    ``GROUP_SESSIONS`` sessions, as many as the threads share evenly."""
    groups = min(ns, -(-ns // GROUP_SESSIONS))
    groups = min(ns, -(-groups // threads) * threads)
    return np.linspace(0, ns, groups + 1).round().astype(np.int64)


def _substep_times(t0: float, count: int, h: float) -> list[float]:
    """The times of a block's sub-steps from ``t0``, accumulated as the emulator does."""
    times = [t0]
    for _ in range(count):
        times.append(times[-1] + h)
    return times


def _count_block(
    loop: Loop, em: Emulator, first: int, k: int, t_end: float, events: np.ndarray
) -> None:
    """A block of ``k`` periods from period ``first`` ran: the objects' clocks and
    counters move on, and its NaN recoveries become the controller's events."""
    ctrl = loop.controller
    em.t = t_end
    em.commands_applied += k
    if ctrl.rlnn is not None:
        ctrl.rlnn.steps += k
    loop.metrics.steps += k
    for period, finger in zip(*np.nonzero(events), strict=True):
        ctrl.events.append(((first + int(period)) * ctrl.period_s, int(finger), "nan_recovery"))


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
    safety = loop.safety
    _give_back(loop, em, fs)
    em.mode = em_mode
    safety.add_counts(counts.sum(axis=0))
    loop.controller.flags_block[...] = fb[: len(blocks.FINGER)]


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
