"""Compiled kernels of the per-period hot path (numba, compiled once and cached).

On five fingers a numpy call costs its dispatch (about a microsecond here), not its
arithmetic, and one RLNN period takes well over a hundred of them; over a batch of
hundreds of fingers the temporaries numpy makes dominate instead. A kernel does a
finger's whole update in one pass over its weights, in one call.

Each kernel loops over fingers (and, inside, over hidden units and inputs) in plain
IEEE arithmetic: no fast-math, so the results do not depend on the machine's vector
width or on how many fingers are in the batch (a finger's numbers are the same alone
or among a hundred sessions).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Indices into the RLNN kernel's constants (``rlnn_constants``).
K_ONE_MINUS_G = 0
K_G = 1
K_LAM_C = 2
K_LAM_A = 3
K_DISCOUNT = 4
K_CRITIC_GAIN = 5
K_RESUME = 6
K_PRESET = 7
K_ALPHA = 8
K_ONE_MINUS_ALPHA = 9
K_LR_MIN = 10
K_LR_MAX = 11
K_HALF = 12
N_CONSTANTS = 13

# Flags of the RLNN kernel.
F_LEARNING = 1
F_ADAPTIVE = 2
F_CRITIC_TURN = 4
F_ACTOR_TURN = 8

# Rows of the RLNN kernel's output block.
OUT_U, OUT_J, OUT_DELTA, OUT_MISS, OUT_CRITIC_ERROR, OUT_ERROR, OUT_LR = range(7)
N_OUT = 7

_MAX_FLOAT = np.finfo(np.float64).max


@njit(cache=True)
def rlnn_step(
    wa: np.ndarray,
    wc: np.ndarray,
    ta: np.ndarray,
    tc: np.ndarray,
    ga: np.ndarray,
    gc_prev: np.ndarray,
    gc_now: np.ndarray,
    xb: np.ndarray,
    outcome: np.ndarray,
    u_prev: np.ndarray,
    j_prev: np.ndarray,
    have_prev: np.ndarray,
    error: np.ndarray,
    converged: np.ndarray,
    learning_rate: np.ndarray,
    k: np.ndarray,
    flags: int,
    out: np.ndarray,
    converged_out: np.ndarray,
) -> None:
    """One RLNN period for every finger (the formulas of ``core.rlnn``'s docstring).

    Per finger ``n``: the actor's forward pass on ``xb[n]`` (inputs and the bias 1)
    and its gradient (into ``ga``), the critic's on the inputs and ``u`` (its
    gradient into ``gc_now``), the TD errors against last period's ``u_prev`` and
    ``j_prev``, the running error, the learning rate, the stopping criterion, then
    the critic's update along its trace (with last period's gradient ``gc_prev``),
    the actor's, and the actor's trace.

    Packed buffers (``wa``, ``ta``, ``ga``: (n, h * (i + 1) + h + 1); ``wc``, ``tc``,
    ``gc_*``: (n, h * (i + 2) + h + 1)) hold layer 1 row by row, then layer 2 with its
    bias last. Writes ``out`` (``N_OUT`` rows: u, J, delta, miss, critic error,
    running error, learning rate in use) and ``converged_out``; updates the weights,
    traces and gradients in place.
    """
    n, cols_a = xb.shape
    n_in = cols_a - 1
    cols_c = n_in + 2
    h_units = (wa.shape[1] - 1) // (cols_a + 1)
    base_a = h_units * cols_a
    base_c = h_units * cols_c
    learning = (flags & F_LEARNING) != 0
    adaptive = (flags & F_ADAPTIVE) != 0
    critic_turn = (flags & F_CRITIC_TURN) != 0
    actor_turn = (flags & F_ACTOR_TURN) != 0
    g_hidden = np.empty(h_units)
    dq = np.empty(h_units)
    cb = np.empty(cols_c)
    for f in range(n):
        # Actor: u = sigma(sum_h wa2_h g_h + bias), g_h = sigma(sum_i wa1_hi x_i).
        s = 0.0
        for h in range(h_units):
            q = 0.0
            row = h * cols_a
            for i in range(cols_a):
                q += wa[f, row + i] * xb[f, i]
            g = math.tanh(q * 0.5)
            g_hidden[h] = g
            s += wa[f, base_a + h] * g
        s += wa[f, base_a + h_units]
        u = math.tanh(s * 0.5)
        du = (1.0 - u * u) * 0.5
        for h in range(h_units):
            g = g_hidden[h]
            ga[f, base_a + h] = du * g
            dq[h] = du * wa[f, base_a + h] * 0.5 * (1.0 - g * g)
        ga[f, base_a + h_units] = du
        for h in range(h_units):
            row = h * cols_a
            for i in range(cols_a):
                ga[f, row + i] = dq[h] * xb[f, i]
        # Critic: J = sum_h wc2_h p_h + bias on (inputs, u, 1).
        for i in range(n_in):
            cb[i] = xb[f, i]
        cb[n_in] = u
        cb[n_in + 1] = 1.0
        j = 0.0
        dj_du = 0.0
        for h in range(h_units):
            q = 0.0
            row = h * cols_c
            for i in range(cols_c):
                q += wc[f, row + i] * cb[i]
            p = math.tanh(q * 0.5)
            gc_now[f, base_c + h] = p
            j += wc[f, base_c + h] * p
            dp = wc[f, base_c + h] * 0.5 * (1.0 - p * p)
            for i in range(cols_c):
                gc_now[f, row + i] = dp * cb[i]
            dj_du += dp * wc[f, row + n_in]
        gc_now[f, base_c + h_units] = 1.0
        j += wc[f, base_c + h_units]
        # TD errors against last period's estimate and cost-to-go.
        prev = have_prev[f]
        if prev:
            delta = k[K_ONE_MINUS_G] * outcome[f] + k[K_G] * u - u_prev[f]
            miss = outcome[f] - u_prev[f]
        else:
            delta = 0.0
            miss = 0.0
        cost = miss * miss
        e = error[f]
        if prev:
            if math.isnan(e):
                e = cost
            e = k[K_ONE_MINUS_ALPHA] * e + k[K_ALPHA] * cost
        e_used = e
        if math.isnan(e_used):
            e_used = 1.0
        elif math.isinf(e_used):
            e_used = _MAX_FLOAT if e_used > 0 else -_MAX_FLOAT
        rate = learning_rate[f]
        if adaptive:
            frac = e_used / (e_used + k[K_HALF])
            rate = k[K_LR_MIN] + (k[K_LR_MAX] - k[K_LR_MIN]) * frac
        # Stopping criterion, with hysteresis: learning resumes only above the resume level.
        conv = e_used <= k[K_RESUME] if converged[f] else e_used < k[K_PRESET]
        lr = rate if (learning and prev and not conv) else 0.0
        critic_error = (j_prev[f] - cost - k[K_DISCOUNT] * j) if prev else 0.0
        # Critic along its trace of last period's gradient.
        if critic_turn:
            k_critic = lr * critic_error
            for c in range(wc.shape[1]):
                t = tc[f, c] * k[K_LAM_C] + gc_prev[f, c]
                tc[f, c] = t
                wc[f, c] -= k_critic * t
        # Actor: TD(lambda) on its prediction, minus the ADHDP critic term.
        if actor_turn:
            k_actor = lr * delta
            adhdp = lr * k[K_CRITIC_GAIN] * j * dj_du
            for c in range(wa.shape[1]):
                wa[f, c] += k_actor * ta[f, c] - adhdp * ga[f, c]
        for c in range(wa.shape[1]):
            ta[f, c] = ta[f, c] * k[K_LAM_A] + ga[f, c]
        out[OUT_U, f] = u
        out[OUT_J, f] = j
        out[OUT_DELTA, f] = delta
        out[OUT_MISS, f] = miss
        out[OUT_CRITIC_ERROR, f] = critic_error
        out[OUT_ERROR, f] = e
        out[OUT_LR, f] = rate
        converged_out[f] = conv


# Safety stage: its constants, and the counts it returns.
S_MAX_FORCE = 0
S_STIFFNESS = 1
S_YIELD = 2
S_MAX_STEP = 3
S_POSITION_MIN = 4
S_POSITION_MAX = 5
S_MAX_VELOCITY = 6
N_SAFETY_CONSTANTS = 7
C_NAN_HOLDS, C_FORCE_CLAMPS, C_YIELDS, C_SLEW_LIMITS, C_RANGE_CLAMPS, C_STOPPED = range(6)
N_SAFETY_COUNTS = 6


@njit(cache=True, inline="always")
def _max(a: float, b: float) -> float:
    """np.maximum(a, b) on non-NaN values (b when they are equal: 0.0 and -0.0 too)."""
    return a if a > b else b


@njit(cache=True, inline="always")
def _min(a: float, b: float) -> float:
    """np.minimum(a, b) on non-NaN values (b when they are equal)."""
    return a if a < b else b


@njit(cache=True, inline="always")
def _clip(a: float, lo: float, hi: float) -> float:
    """np.clip on non-NaN values: np.minimum(np.maximum(a, lo), hi)."""
    return _min(_max(a, lo), hi)


@njit(cache=True, inline="always")
def _sign(a: float) -> float:
    """np.sign on non-NaN values (0.0 for both zeros)."""
    if a > 0.0:
        return 1.0
    if a < 0.0:
        return -1.0
    return 0.0


@njit(cache=True)
def safety_apply(
    mode: np.ndarray,
    setpoint_mm: np.ndarray,
    speed_cm_s: np.ndarray,
    position_mm: np.ndarray,
    force_n: np.ndarray,
    idle: np.ndarray,
    stop_latched: np.ndarray,
    last_position: np.ndarray,
    last_offset: np.ndarray,
    k: np.ndarray,
    fingers: int,
    mode_idle: int,
    mode_active: int,
    flag_stop: int,
    mode_out: np.ndarray,
    flags_out: np.ndarray,
    setpoint_out: np.ndarray,
    speed_out: np.ndarray,
    counts: np.ndarray,
) -> None:
    """The safety stage (``core.safety``'s docstring gives the order), per finger.

    ``idle`` (per session): sessions commanded IDLE (stopped or on hold);
    ``stop_latched`` (per session): those with the protective stop (STOP flag).
    Updates ``last_position`` and ``last_offset`` in place, writes the ``*_out``
    arrays and adds what it changed to ``counts``.
    """
    limit = k[S_MAX_FORCE] / k[S_STIFFNESS]
    give = k[S_YIELD] / k[S_STIFFNESS]
    max_step = k[S_MAX_STEP]
    p_min = k[S_POSITION_MIN]
    p_max = k[S_POSITION_MAX]
    for s in range(mode.shape[0]):
        m = mode_idle if idle[s] else mode[s]
        mode_out[s] = min(max(m, mode_idle), mode_active)  # integers
        flags_out[s] = flag_stop if stop_latched[s] else 0
        if stop_latched[s]:
            counts[C_STOPPED] += 1
    for f in range(setpoint_mm.shape[0]):
        s = f // fingers
        pos = position_mm[f]
        pos_ok = math.isfinite(pos)
        if pos_ok:
            last_position[f] = pos
        anchor = last_position[f] if math.isfinite(last_position[f]) else 50.0
        bad = not (
            pos_ok
            and math.isfinite(setpoint_mm[f])
            and math.isfinite(speed_cm_s[f])
            and math.isfinite(force_n[f])
        )
        if bad:
            counts[C_NAN_HOLDS] += 1
            offset = 0.0
            speed = 0.0
        else:
            offset = setpoint_mm[f] - anchor
            speed = speed_cm_s[f]
        # Force limit on the commanded force.
        clamped = _clip(offset, -limit, limit)
        if clamped != offset:
            counts[C_FORCE_CLAMPS] += 1
        offset = clamped
        # Yield to a finger already pushing beyond the limit.
        force = force_n[f] if math.isfinite(force_n[f]) else 0.0
        if force > k[S_MAX_FORCE]:
            offset = _max(offset, give)
            counts[C_YIELDS] += 1
        elif force < -k[S_MAX_FORCE]:
            offset = _min(offset, -give)
            counts[C_YIELDS] += 1
        # Slew limit on the commanded force.
        slewed = _clip(offset, last_offset[f] - max_step, last_offset[f] + max_step)
        if slewed != offset:
            counts[C_SLEW_LIMITS] += 1
        offset = slewed
        # Range.
        target = anchor + offset
        ranged = _clip(target, p_min, p_max)
        speed_r = _clip(speed, 0.0, k[S_MAX_VELOCITY])
        if ranged != target or speed_r != speed:
            counts[C_RANGE_CLAMPS] += 1
        # Protective stop, and hold.
        if idle[s]:
            ranged = _clip(anchor, p_min, p_max)
            speed_r = 0.0
        setpoint_out[f] = ranged
        speed_out[f] = speed_r
        last_offset[f] = 0.0 if mode_out[s] == mode_idle else ranged - anchor
