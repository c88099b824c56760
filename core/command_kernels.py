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

from amadeo_console.core import blocks, layout, protocol
from amadeo_console.core import exercise as ex_module
from amadeo_console.core import kernels as ck
from amadeo_console.core.blocks import (
    B_INPUTS,
    B_OUT,
    B_RLNN,
    B_V_REF,
    B_X_REF,
    CTRL_K,
    CTRL_OUT,
    EMKEN_BINS,
    FINGER,
    INPUT,
    N_LEARNED,
    NET,
    RLNN_I,
    RLNN_OUT,
    RT_SAFE_SP,
    RT_SAFE_SPEED,
    SB,
    SESSION,
    ST,
    ST_LEARNED,
    ST_RLNN,
)
from amadeo_console.core.exercise import cpm_at, grasp_at
from amadeo_console.core.kernels import kernel, recompile_when_changed, serial_and_batch
from amadeo_console.core.protocol import N_FINGERS, Mode

_PASSIVE = int(Mode.PASSIVE)
_BOTH_TURNS = ck.F_ACTOR_TURN | ck.F_CRITIC_TURN | ck.F_NEXT_CRITIC_TURN


@kernel()
def finger_finite(f, actor, critic, rl_state):
    """Are finger ``f``'s weights, ``u`` and ``J`` (``rl_state``'s ``RLNN_OUT`` rows)
    all finite?"""
    if not (math.isfinite(rl_state[RLNN_OUT.u, f]) and math.isfinite(rl_state[RLNN_OUT.j, f])):
        return False
    for c in range(actor.shape[2]):
        if not math.isfinite(actor[f, NET.weights, c]):
            return False
    for c in range(critic.shape[2]):  # noqa: SIM110 (numba: no generators)
        if not math.isfinite(critic[f, NET.weights, c]):
            return False
    return True


@kernel()
def finite_fingers(actor, critic, rl_state, out):
    """``finger_finite`` for every finger, into ``out``."""
    for f in range(out.shape[0]):
        out[f] = finger_finite(f, actor, critic, rl_state)


@kernel()
def copy_layer(net, f, src, dst):
    """Finger ``f``'s layer ``dst`` of a network block becomes its layer ``src`` (element
    by element: no temporary array)."""
    for c in range(net.shape[2]):
        net[f, dst, c] = net[f, src, c]


@kernel()
def turn_flags(steps, rlnn_i):
    """The RLNN kernel's flags for the period after ``steps`` periods: which network
    learns in turn (both every period when the turn length ``rlnn_i[RLNN_I.turn]`` is 0), and
    whether the critic learns next period (for its trace, kept one period ahead)."""
    turn = rlnn_i[RLNN_I.turn]
    flags = rlnn_i[RLNN_I.flags]
    if turn == 0:
        return flags | _BOTH_TURNS
    flags |= ck.F_CRITIC_TURN if (steps // turn) % 2 == 1 else ck.F_ACTOR_TURN
    if ((steps + 1) // turn) % 2 == 1:
        flags |= ck.F_NEXT_CRITIC_TURN
    return flags


@kernel(inline="always")
def rlnn_commit(steps, rl_out, converged_now, rl_state, sb, rlnn_i, actor, critic):
    """The RLNN's period, taken (``rl_out``, ``converged_now``: the kernel's outputs;
    ``steps``: the periods before it): its outputs become its state (``rl_state``,
    ``RLNN_OUT`` rows: ``u`` on, the learning rate only with the self-adaptive rate;
    ``sb``: ``SB`` rows), and every ``rlnn_i[RLNN_I.snapshot]`` periods each finger whose
    weights, ``u`` and ``J`` are finite keeps its weights as the good ones."""
    have_prev, converged = sb[SB.have_prev], sb[SB.converged]
    n = have_prev.shape[0]
    kept = len(RLNN_OUT) if rlnn_i[RLNN_I.adaptive] else RLNN_OUT.learning_rate
    for f in range(n):
        for r in range(kept):
            rl_state[r, f] = rl_out[r, f]
        converged[f] = converged_now[f]
        have_prev[f] = True
    if (steps + 1) % rlnn_i[RLNN_I.snapshot] == 0:
        for f in range(n):
            if finger_finite(f, actor, critic, rl_state):
                copy_layer(actor, f, NET.weights, NET.good)
                copy_layer(critic, f, NET.weights, NET.good)


@kernel(inline="always")
def rlnn_restore_finger(f, actor, critic, sb, rl_state):
    """Finger ``f`` back to its last good weights, its traces cleared, no previous
    period to learn from, ``u`` and ``J`` zero."""
    for net in (actor, critic):
        copy_layer(net, f, NET.good, NET.weights)
        for c in range(net.shape[2]):
            net[f, NET.traces, c] = 0.0
    sb[SB.have_prev, f] = False
    rl_state[RLNN_OUT.u, f] = 0.0
    rl_state[RLNN_OUT.j, f] = 0.0


@kernel()
def rlnn_restore(mask, actor, critic, sb, rl_state):
    """``rlnn_restore_finger`` for each finger in ``mask``."""
    for f in range(mask.shape[0]):
        if mask[f]:
            rlnn_restore_finger(f, actor, critic, sb, rl_state)


def _rlnn_period(steps, xb, outcome, reinforcement, rl_state, sb, actor, critic, rlnn_k,
                 rlnn_i, scratch, out, converged_now):  # fmt: skip
    """One period of the RLNN alone (``RLNN.step``): the kernel on the inputs ``xb``,
    the ``outcome`` and ``reinforcement`` for every finger (``core.kernels.rlnn_finger``), then
    ``rlnn_commit``. ``out`` (``RLNN_OUT`` rows) and ``converged_now`` are work space."""
    flags = turn_flags(steps, rlnn_i)
    for f in prange(xb.shape[0]):
        ck.rlnn_finger(
            f, actor, critic, rl_state, sb, rlnn_k, xb, outcome, reinforcement, flags, out,
            converged_now, scratch,
        )  # fmt: skip
    rlnn_commit(steps, out, converged_now, rl_state, sb, rlnn_i, actor, critic)


rlnn_period, rlnn_period_batch = serial_and_batch(_rlnn_period)


@kernel()
def keep_state(st, block):
    """A period's results (its ``block``) become the controller's and its PID's state
    (``st``): the measurement used (also the last good one), the velocity, the
    command's offset and the PID's; this period's position is ``position_now``."""
    inputs = block[B_INPUTS : B_INPUTS + len(INPUT)]
    out = block[B_OUT : B_OUT + len(CTRL_OUT)]
    for f in range(st.shape[1]):
        x, force, v = inputs[INPUT.x, f], inputs[INPUT.force, f], inputs[INPUT.v, f]
        st[ST.last_good_position, f] = st[ST.prev_position, f] = st[ST.position_now, f] = x
        st[ST.last_good_force, f] = st[ST.prev_force, f] = force
        st[ST.velocity, f] = st[ST.prev_velocity, f] = v
        st[ST.last_offset, f] = out[CTRL_OUT.last_offset, f]
        st[ST.pid_offset, f] = out[CTRL_OUT.offset, f]
        st[ST.pid_integral, f] = out[CTRL_OUT.integral, f]
        st[ST.pid_derivative, f] = out[CTRL_OUT.derivative, f]
        st[ST.pid_prev_measured, f] = out[CTRL_OUT.prev_measured, f]
        st[ST.pid_rate, f] = out[CTRL_OUT.rate, f]


@kernel(inline="always")
def finger_ok(f, rlnn, held, meas_x, meas_f, out, st, actor, critic):
    """Is finger ``f``'s period sound: a finite setpoint and assistance (``held``: and
    measurement; with the ``rlnn``: and weights, ``u`` and ``J``)?"""
    ok = math.isfinite(out[CTRL_OUT.setpoint, f]) and math.isfinite(out[CTRL_OUT.desired, f])
    if held:
        ok = ok and math.isfinite(meas_x[f]) and math.isfinite(meas_f[f])
    if rlnn:
        ok = ok and finger_finite(f, actor, critic, st[ST_RLNN:])
    return ok


@kernel(inline="always")
def drop_to_friction(f, block, st, c):
    """Finger ``f``'s command becomes friction compensation toward its target (the
    servo's offset for the friction force, full speed), its PID reset, any of its
    learned forces that is not finite back to zero, and a velocity filter that
    overflowed restarted."""
    inputs = block[B_INPUTS : B_INPUTS + len(INPUT)]
    out = block[B_OUT : B_OUT + len(CTRL_OUT)]
    xf = inputs[INPUT.x, f]
    direction = ck.motion_direction(
        block[B_V_REF, f], inputs[INPUT.error, f], c[CTRL_K.motion_threshold]
    )
    friction = c[CTRL_K.friction] * direction
    out[CTRL_OUT.desired, f] = friction
    out[CTRL_OUT.setpoint, f] = xf + friction / c[CTRL_K.servo_stiffness]
    out[CTRL_OUT.speed, f] = c[CTRL_K.max_speed]
    st[ST.pid_integral, f] = st[ST.pid_derivative, f] = 0.0
    st[ST.pid_offset, f] = st[ST.pid_rate, f] = 0.0
    st[ST.pid_prev_measured, f] = np.nan
    out[CTRL_OUT.offset, f] = 0.0  # the period's PID output, as reset
    st[ST.last_offset, f] = out[CTRL_OUT.setpoint, f] - xf
    for row in range(ST_LEARNED, ST_LEARNED + N_LEARNED):
        if not math.isfinite(st[row, f]):
            st[row, f] = 0.0  # a learned force gone non-finite starts again
    if not (math.isfinite(st[ST.velocity, f]) and math.isfinite(st[ST.prev_velocity, f])):
        # An absurd position (finite, but far beyond the travel) overflowed the velocity
        # filter: it starts again from the next measurement, as in the first period.
        st[ST.velocity, f] = st[ST.prev_velocity, f] = 0.0
        st[ST.prev_position, f] = np.nan


@kernel()
def nan_guard(rlnn, held, meas_x, meas_f, block, st, fb, c, actor, critic):
    """The NaN guard: a finger whose setpoint or assistance is not finite (or, ``held``,
    whose measurement was not; with the ``rlnn``, whose weights, ``u`` or ``J`` are
    not) drops to friction compensation (``drop_to_friction``) and its RLNN back to
    its last good weights (``rlnn_restore_finger``); the period's block says so. The
    ``FINGER.bad`` row of ``fb`` marks them; returns how many."""
    out = block[B_OUT : B_OUT + len(CTRL_OUT)]
    bad = fb[FINGER.bad]
    n_bad = 0
    for f in range(meas_x.shape[0]):
        ok = finger_ok(f, rlnn, held, meas_x, meas_f, out, st, actor, critic)
        bad[f] = not ok
        n_bad += 0 if ok else 1
    if n_bad == 0:
        return 0
    for f in range(meas_x.shape[0]):
        if not bad[f]:
            continue
        drop_to_friction(f, block, st, c)
        if rlnn:
            rlnn_restore_finger(f, actor, critic, fb, st[ST_RLNN:])
            block[B_RLNN + RLNN_OUT.j, f] = 0.0  # the period's J, as restored
    return n_bad


@kernel(inline="always")
def exercise_targets(t, sessions, exercise_k, x_out, v_out):
    """Each finger's target and its velocity at ``t`` into ``x_out`` and ``v_out``: the
    active exercise's (``grasp_at``), or the passive one's (``cpm_at``) for a PASSIVE
    session (``sessions``: a ``SESSION`` block)."""
    xa, va = grasp_at(t, exercise_k[0], exercise_k[1], exercise_k[2], exercise_k[3])
    xp, vp = xa, va
    modes = sessions[SESSION.mode]
    for s in range(modes.shape[0]):
        if modes[s] == _PASSIVE:
            xp, vp = cpm_at(t, exercise_k[4], exercise_k[5], exercise_k[6], exercise_k[7])
            break
    for f in range(x_out.shape[0]):
        passive = modes[f // N_FINGERS] == _PASSIVE
        x_out[f] = xp if passive else xa
        v_out[f] = vp if passive else va


@kernel()
def aan_assistance(obs, c, flags, out):
    """The assist-as-needed force of ``pid`` for each finger of a policy's observation
    (``observe_fingers``'s rows) into ``out``, before its sensitivity: the AAN of
    ``controller_output_finger`` on the measured force, so that a policy answering
    it runs a ``pid`` session."""
    for f in range(obs.shape[0]):
        x, v, force, x_ref, v_ref = obs[f, 0], obs[f, 1], obs[f, 2], obs[f, 3], obs[f, 4]
        error = x_ref - x
        direction = ck.motion_direction(v_ref, error, c[CTRL_K.motion_threshold])
        out[f], _ = ck.aan_force(error, v, v_ref, direction, force, 1.0, c, flags)


@kernel()
def exercise_phase(t, omega):
    """Where in the grasp/release cycle (angular frequency ``omega``) ``t`` is, 0-1 (the
    cycle starts at ``t = 0``; 0 before)."""
    cycles = omega * (t if t > 0.0 else 0.0) / (2.0 * math.pi)
    return cycles - math.floor(cycles)


@kernel()
def exercise_phase_bin(t, omega):
    """Which of ``EMKEN_BINS`` equal parts of the grasp/release cycle (angular
    frequency ``omega``) ``t`` falls in (``exercise_phase``)."""
    return min(int(exercise_phase(t, omega) * EMKEN_BINS), EMKEN_BINS - 1)


@kernel()
def observe_fingers(position, force, st, c, x_ref, v_ref, phase, out):
    """A policy's observation of a period (``core.policy.OBSERVATION``), per finger into
    the rows of ``out``: the position, velocity and force as the period's controller
    takes them (``finger_measurement``; nothing of ``st`` changes), the target and
    its velocity at the controller's aim (``x_ref``, ``v_ref``), and ``phase``."""
    for f in range(position.shape[0]):
        x, force_f, v, _ = ck.finger_measurement(f, position, force, st, c)
        out[f, 0] = x
        out[f, 1] = v
        out[f, 2] = force_f
        out[f, 3] = x_ref[f]
        out[f, 4] = v_ref[f]
        out[f, 5] = phase


def _command_period(
    t_lead, steps, meas_x, meas_f, force_target, block, case, sessions, st, fb, exercise_k, c,
    ctrl_flags, actor, critic, xb, scratch, rlnn_k, rlnn_i, safety_state, safety_k, counts,
):  # fmt: skip
    """One period's command from the measurement (``meas_x``, ``meas_f``), for every
    finger of every session: what ``core.engine.Loop.command`` does.

    In order: the exercise's target at the controller's aim ``t_lead`` (its time plus
    its lead; with ``CF_TARGETS_GIVEN`` the caller wrote the targets into ``block``);
    per finger the measurement, velocity and inputs, the RLNN's period (``steps``
    periods before it), the assistance (or ``force_target`` with ``CF_FORCE_TARGET``),
    the PID and the setpoint (``core.kernels``' ``*_finger`` functions); the RLNN's
    and the PID's new state; the NaN guard; the safety stage (``safety_apply``, always
    last before the device) and the PID's anti-windup.

    The blocks: ``block`` (``N_RT_ROWS`` rows: ``core.blocks.B_*``, then the safe
    setpoint and speed) and ``case`` are written; ``sessions`` (``SESSION``) gives the
    modes and gets the safe ones; the controller's state blocks ``st`` (``ST``) and
    ``fb`` (``FINGER``), the networks' (``actor``, ``critic``: ``NET``) and the safety
    stage's (``safety_state``: ``SAFETY_ST``; ``counts``) are updated in place.
    Settings: the exercises' ``exercise_k``, the controller's ``c`` and ``ctrl_flags``, the
    RLNN's ``rlnn_k`` and ``rlnn_i``, the safety stage's ``safety_k``; ``xb`` and ``scratch`` are
    the RLNN's work space. ``_batch`` shares the fingers among threads. Returns how
    many fingers the NaN guard dropped."""
    n = meas_x.shape[0]
    rlnn = (ctrl_flags & ck.CF_RLNN) != 0
    rl_state = st[ST_RLNN:]
    rl_out = block[B_RLNN : B_RLNN + len(RLNN_OUT)]
    outcome = block[B_INPUTS + INPUT.outcome]
    reinforcement = block[B_INPUTS + INPUT.reinforcement]
    modes = sessions[SESSION.mode]
    converged_now = fb[FINGER.converged_now]
    if (ctrl_flags & ck.CF_TARGETS_GIVEN) == 0:
        exercise_targets(t_lead, sessions, exercise_k, block[B_X_REF], block[B_V_REF])
    rl_flags = turn_flags(steps, rlnn_i)
    assist = (ctrl_flags & ck.CF_ASSIST) != 0
    emken = (ctrl_flags & ck.CF_EMKEN) != 0
    phase_bin = exercise_phase_bin(t_lead, exercise_k[3]) if emken else 0
    learn_bin = exercise_phase_bin(t_lead - c[CTRL_K.emken_lag], exercise_k[3]) if emken else 0
    held = 0
    bad_out = 0
    nonfinite = 0
    for f in prange(n):
        held += ck.controller_inputs_finger(f, meas_x, meas_f, st, block, c, ctrl_flags, xb)
        session = f // N_FINGERS
        passive = modes[session] == _PASSIVE
        learns = not passive and sessions[SESSION.idle, session] == 0
        if rlnn:
            if assist and not learns:
                fb[FINGER.have_prev, f] = False  # a held period teaches it nothing
            nonfinite += ck.rlnn_finger(
                f, actor, critic, rl_state, fb, rlnn_k, xb, outcome, reinforcement, rl_flags,
                rl_out, converged_now, scratch,
            )  # fmt: skip
        bad_out += ck.controller_output_finger(
            f, block, st, passive, learns, rlnn_k, force_target, c, ctrl_flags, case, phase_bin,
            learn_bin,
        )  # fmt: skip
    if rlnn:
        rlnn_commit(steps, rl_out, converged_now, rl_state, fb, rlnn_i, actor, critic)
    keep_state(st, block)
    n_bad = 0
    if held or bad_out or nonfinite:
        n_bad = nan_guard(rlnn, held != 0, meas_x, meas_f, block, st, fb, c, actor, critic)
    out = block[B_OUT : B_OUT + len(CTRL_OUT)]
    safe_sp, safe_speed = block[RT_SAFE_SP], block[RT_SAFE_SPEED]
    ck.safety_apply(
        sessions, out[CTRL_OUT.setpoint], out[CTRL_OUT.speed], meas_x, meas_f, safety_state,
        safety_k, counts, safe_sp, safe_speed,
    )  # fmt: skip
    ck.controller_commanded(safe_sp, st, c[CTRL_K.lead_s])
    return n_bad


command_period, command_period_batch = serial_and_batch(_command_period)


# What its kernels compile in or freeze (the layouts, the protocol's modes and flags).
recompile_when_changed(
    globals(), ck.__file__, ex_module.__file__, blocks.__file__, layout.__file__, protocol.__file__
)
