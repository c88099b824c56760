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

import contextlib
import hashlib
import math
import os
import types
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

# Threads waiting for work in a batch yield their CPU instead of spinning: on a busy
# machine (two cores, another process running) spinning threads made a batch 40x
# slower. Set before numba starts its threads (an explicit setting is kept).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numba  # noqa: E402
import numpy as np  # noqa: E402
from numba import njit  # noqa: E402

from amadeo_console.core.blocks import (  # noqa: E402
    B_INPUTS,
    B_OUT,
    B_RLNN,
    B_V_REF,
    B_X_REF,
    CTRL_K,
    CTRL_OUT,
    INPUT,
    NET,
    RLNN_K,
    RLNN_OUT,
    SAFETY_COUNT,
    SAFETY_K,
    SAFETY_ST,
    SB,
    SESSION,
    ST,
    ST_EMKEN_FORCE,
    ST_WOLBRECHT,
    WOLBRECHT_BASES,
)
from amadeo_console.core.protocol import N_FINGERS, Flag, Mode  # noqa: E402

_MODE_IDLE, _MODE_ACTIVE, _FLAG_STOP = int(Mode.IDLE), int(Mode.ACTIVE), int(Flag.STOP)

PARALLEL_MIN_FINGERS = 200
"""From this many fingers (40 sessions) on, callers use the ``*_batch`` kernels, which
share the fingers among the CPU's threads (numba's prange): the batch case. Below it
they use the plain ones, on the calling thread alone, as the real-time loop needs."""


def kernel(**options: Any) -> Callable[[Callable[..., Any]], Any]:
    """numba's ``njit`` as every kernel here uses it: numpy's error model, and compiled
    code cached next to the sources (or in numba's user-wide cache). Where no cache
    location can be written (a read-only install without a writable home), the kernel
    still works: it compiles on each start instead of failing the import.

    A kernel never makes an array (its callers hand it every array it writes), so it
    is compiled without numba's reference counting (``_nrt=False``), except the
    threaded ``parallel=True`` ones: every array handed to an inlined helper cost an
    atomic increment and decrement per finger, which made the serial controller step
    of 500 fingers (the closed loop's, a batch's group after group) 3.4x slower for the
    PID (258 against 68 µs, measured). numba's cache does not look at these options:
    after changing them, delete the ``*.nbi``/``*.nbc`` files in ``__pycache__``."""
    options.setdefault("_nrt", bool(options.get("parallel", False)))

    def wrap(fn: Callable[..., Any]) -> Any:
        try:
            return njit(cache=True, error_model="numpy", **options)(fn)
        except RuntimeError:  # "cannot cache function ...: no locator available"
            return njit(cache=False, error_model="numpy", **options)(fn)

    return wrap


def recompile_when_changed(namespace: dict[str, Any], *sources: str) -> None:
    """numba tells a stale cached kernel by its own source file only, but a kernel
    compiles in the kernels it calls from other modules: after a change to those (a
    safety fix in ``safety_apply``, say) it would go on running their old code. Called
    at the end of such a module (``namespace``: its globals) with the files it builds
    on: when they, or the module itself, differ from what its kernels were cached
    with (a digest of their sources, kept beside the cache), the module's cache is
    flushed and its kernels compile afresh on their first call."""
    mine = [
        d
        for d in namespace.values()
        if isinstance(d, numba.core.registry.CPUDispatcher)
        and d.py_func.__module__ == namespace["__name__"]
        and isinstance(d._cache, numba.core.caching.FunctionCache)  # noqa: SLF001
    ]
    if not mine:
        return  # no cache (kernel's fallback): always compiled afresh
    digest = hashlib.sha256(numba.__version__.encode())
    for path in (namespace["__file__"], *sources):
        digest.update(Path(path).read_bytes())
    stamp = Path(mine[0]._cache.cache_path) / (namespace["__name__"] + ".sources")  # noqa: SLF001
    with contextlib.suppress(OSError):
        if stamp.read_text() == digest.hexdigest():
            return
    for d in mine:
        d._cache.flush()  # noqa: SLF001
    with contextlib.suppress(OSError):
        stamp.write_text(digest.hexdigest())


def serial_and_batch(fn: Callable[..., Any]) -> tuple[Any, Any]:
    """Two compiled kernels from one function whose finger loop is a ``prange``: the
    plain one (``prange`` is ``range``: the calling thread alone) and the batch one
    (``parallel=True``: the fingers shared among threads). Each compiles on its first
    call, so a single session never pays for the batch variant. The batch variant is a
    copy of ``fn`` under its own name, so numba caches the two apart."""
    twin = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__ + "_batch")
    twin.__qualname__ = fn.__qualname__ + "_batch"
    twin.__doc__ = fn.__doc__
    return kernel()(fn), kernel(parallel=True)(twin)


@contextlib.contextmanager
def threads(count: int | None) -> Iterator[int]:
    """Let the kernels use ``count`` threads for a batch (None: every CPU numba may
    use, ``numba.config.NUMBA_NUM_THREADS``) while the block runs; yields the count."""
    most = numba.config.NUMBA_NUM_THREADS
    wanted = most if count is None else max(1, min(count, most))
    previous = numba.get_num_threads()
    numba.set_num_threads(wanted)
    try:
        yield wanted
    finally:
        numba.set_num_threads(previous)


# Flags of the RLNN kernel.
F_LEARNING = 1
F_ADAPTIVE = 2
F_CRITIC_TURN = 4
F_ACTOR_TURN = 8
F_NEXT_CRITIC_TURN = 16
F_REINFORCED = 32
"""The ``assist`` role: the critic learns the cost-to-go of the period's
``reinforcement``, not of the actor's squared miss, and the actor's output layer
fades (``RLNN_K.output_keep``)."""

_MAX_FLOAT = np.finfo(np.float64).max


@kernel()
def _sigmoid(q: float) -> float:
    """The bipolar sigmoid ``(1 - e^-q) / (1 + e^-q)`` (the paper's eq. 15, equal to
    ``tanh(q / 2)``), evaluated on ``|q|`` so ``e^-|q|`` never overflows."""
    e = math.exp(-abs(q))
    t = (1.0 - e) / (1.0 + e)
    return t if q >= 0.0 else -t


def rlnn_scratch_width(hidden_units: int, inputs: int) -> int:
    """Columns of ``rlnn_finger``'s scratch: per finger, the actor's gradient, its hidden
    layer, dq, the critic's input and the critic's gradient."""
    cols_a, cols_c = inputs + 1, inputs + 2
    actor = hidden_units * cols_a + hidden_units + 1
    critic = hidden_units * cols_c + hidden_units + 1
    return actor + 2 * hidden_units + cols_c + critic


@kernel(inline="always")
def rlnn_finger(f, actor, critic, state, flags_block, k, xb, outcome, reinforcement, flags,
                out, converged_out, scratch):  # fmt: skip
    """One RLNN period for finger ``f`` (the formulas of ``core.rlnn``'s docstring).

    The actor's forward pass on ``xb[f]`` (inputs and the bias 1) and its gradient,
    the critic's on the inputs and ``u`` and its gradient, the TD errors against last
    period's ``u_prev`` and ``j_prev``, the running error, the learning rate, the
    stopping criterion, then the critic's update along its trace, the actor's, and
    the traces.

    The critic's trace ``tc`` is kept one period ahead: it already holds last
    period's gradient (``lambda * gamma * trace + grad J(t-1)``, added at the end of
    last period when this one is a critic turn), so no gradient is stored between
    periods.

    ``actor`` and ``critic`` are the networks' blocks (per finger ``NET``: weights,
    traces, good weights); each finger's parameters (actor: h * (i + 1) + h + 1; critic:
    h * (i + 2) + h + 1) hold layer 1 row by row, then layer 2 with its bias last.
    ``state`` holds last period's outputs (``RLNN_OUT`` rows), ``flags_block`` the
    RLNN's boolean state (``SB`` rows). Writes column ``f`` of ``out`` (``RLNN_OUT``
    rows: u, J, delta, miss, critic error, running error, learning rate in use) and
    ``converged_out``; updates the finger's weights and traces in place. The critic's
    cost is the actor's squared miss, or with ``F_REINFORCED`` (the ``assist`` role)
    ``reinforcement[f]``, and the actor's output layer then fades by ``output_keep``
    each period it learns.
    ``scratch``
    (n, ``rlnn_scratch_width``) is work space, a row per finger. Returns 1 if a
    weight, ``u`` or ``J`` is not finite (or the weights' sum overflows), else 0."""
    wa, ta = actor[f, NET.weights], actor[f, NET.traces]
    wc, tc = critic[f, NET.weights], critic[f, NET.traces]
    u_prev, j_prev = state[RLNN_OUT.u], state[RLNN_OUT.j]
    error, learning_rate = state[RLNN_OUT.error], state[RLNN_OUT.learning_rate]
    have_prev, converged = flags_block[SB.have_prev], flags_block[SB.converged]
    cols_a = xb.shape[1]
    n_in = cols_a - 1
    cols_c = n_in + 2
    h_units = (wa.shape[0] - 1) // (cols_a + 1)
    base_a = h_units * cols_a
    base_c = h_units * cols_c
    o_hidden = wa.shape[0]
    o_dq = o_hidden + h_units
    o_cb = o_dq + h_units
    o_gc = o_cb + cols_c  # the critic's gradient of this period
    learning = (flags & F_LEARNING) != 0
    adaptive = (flags & F_ADAPTIVE) != 0
    critic_turn = (flags & F_CRITIC_TURN) != 0
    actor_turn = (flags & F_ACTOR_TURN) != 0
    next_critic_turn = (flags & F_NEXT_CRITIC_TURN) != 0
    # Actor: u = sigma(sum_h wa2_h g_h + bias), g_h = sigma(sum_i wa1_hi x_i).
    s = 0.0
    for h in range(h_units):
        q = 0.0
        row = h * cols_a
        for i in range(cols_a):
            q += wa[row + i] * xb[f, i]
        g = _sigmoid(q)
        scratch[f, o_hidden + h] = g
        s += wa[base_a + h] * g
    s += wa[base_a + h_units]
    u = _sigmoid(s)
    du = (1.0 - u * u) * 0.5
    for h in range(h_units):
        g = scratch[f, o_hidden + h]
        scratch[f, base_a + h] = du * g
        scratch[f, o_dq + h] = du * wa[base_a + h] * 0.5 * (1.0 - g * g)
    scratch[f, base_a + h_units] = du
    for h in range(h_units):
        row = h * cols_a
        for i in range(cols_a):
            scratch[f, row + i] = scratch[f, o_dq + h] * xb[f, i]
    # Critic: J = sum_h wc2_h p_h + bias on (inputs, u, 1).
    for i in range(n_in):
        scratch[f, o_cb + i] = xb[f, i]
    scratch[f, o_cb + n_in] = u
    scratch[f, o_cb + n_in + 1] = 1.0
    j = 0.0
    dj_du = 0.0
    for h in range(h_units):
        q = 0.0
        row = h * cols_c
        for i in range(cols_c):
            q += wc[row + i] * scratch[f, o_cb + i]
        p = _sigmoid(q)
        scratch[f, o_gc + base_c + h] = p
        j += wc[base_c + h] * p
        dp = wc[base_c + h] * 0.5 * (1.0 - p * p)
        for i in range(cols_c):
            scratch[f, o_gc + row + i] = dp * scratch[f, o_cb + i]
        dj_du += dp * wc[row + n_in]
    scratch[f, o_gc + base_c + h_units] = 1.0
    j += wc[base_c + h_units]
    # TD errors against last period's estimate and cost-to-go.
    prev = have_prev[f]
    if prev:
        delta = k[RLNN_K.one_minus_g] * outcome[f] + k[RLNN_K.g] * u - u_prev[f]
        miss = outcome[f] - u_prev[f]
    else:
        delta = 0.0
        miss = 0.0
    cost = miss * miss
    e = error[f]
    if prev:
        if math.isnan(e):
            e = cost
        e = k[RLNN_K.one_minus_alpha] * e + k[RLNN_K.alpha] * cost
    e_used = e
    if math.isnan(e_used):
        e_used = 1.0
    elif math.isinf(e_used):
        e_used = _MAX_FLOAT if e_used > 0 else -_MAX_FLOAT
    rate = learning_rate[f]
    if adaptive:
        frac = e_used / (e_used + k[RLNN_K.half])
        rate = k[RLNN_K.rate_min] + (k[RLNN_K.rate_max] - k[RLNN_K.rate_min]) * frac
    # Stopping criterion, with hysteresis: learning resumes only above the resume level.
    conv = e_used <= k[RLNN_K.resume] if converged[f] else e_used < k[RLNN_K.preset]
    lr = rate if (learning and prev and not conv) else 0.0
    u_cost = reinforcement[f] if flags & F_REINFORCED else cost
    critic_error = (j_prev[f] - u_cost - k[RLNN_K.discount] * j) if prev else 0.0
    # Critic along its trace of last period's gradient. ``total`` sums the weights
    # (a finiteness check on the way).
    total = u + j
    if critic_turn:
        k_critic = lr * critic_error
        for c in range(wc.shape[0]):
            w = wc[c] - k_critic * tc[c]
            wc[c] = w
            total += w
    else:
        for c in range(wc.shape[0]):
            total += wc[c]
    if next_critic_turn:
        for c in range(wc.shape[0]):
            tc[c] = tc[c] * k[RLNN_K.lambda_critic] + scratch[f, o_gc + c]
    # Actor: TD(lambda) on its prediction, minus the ADHDP critic term.
    if actor_turn:
        k_actor = lr * delta
        adhdp = lr * k[RLNN_K.critic_gain] * j * dj_du
        for c in range(wa.shape[0]):
            w = wa[c] + (k_actor * ta[c] - adhdp * scratch[f, c])
            wa[c] = w
            total += w
        if flags & F_REINFORCED and learning and prev:
            # The force-reducing term: the output layer fades where nothing renews it.
            for c in range(base_a, wa.shape[0]):
                total -= wa[c]
                wa[c] *= k[RLNN_K.output_keep]
                total += wa[c]
    else:
        for c in range(wa.shape[0]):
            total += wa[c]
    for c in range(wa.shape[0]):
        ta[c] = ta[c] * k[RLNN_K.lambda_actor] + scratch[f, c]
    out[RLNN_OUT.u, f] = u
    out[RLNN_OUT.j, f] = j
    out[RLNN_OUT.td_error, f] = delta
    out[RLNN_OUT.miss, f] = miss
    out[RLNN_OUT.critic_error, f] = critic_error
    out[RLNN_OUT.error, f] = e
    out[RLNN_OUT.learning_rate, f] = rate
    converged_out[f] = conv
    return 0 if math.isfinite(total) else 1


@kernel()
def maximum(a: float, b: float) -> float:
    """np.maximum(a, b), bit for bit: NaN if either is, b when they are equal (0.0
    and -0.0 too)."""
    if a > b or a != a:
        return a
    return b


@kernel()
def minimum(a: float, b: float) -> float:
    """np.minimum(a, b), bit for bit: NaN if either is, b when they are equal."""
    if a < b or a != a:
        return a
    return b


@kernel()
def clip(a: float, lo: float, hi: float) -> float:
    """np.clip(a, lo, hi) as np.minimum(np.maximum(a, lo), hi)."""
    return minimum(maximum(a, lo), hi)


@kernel()
def sign(a: float) -> float:
    """np.sign: 0.0 for both zeros, NaN for NaN."""
    if a > 0.0:
        return 1.0
    if a < 0.0:
        return -1.0
    if a == 0.0:
        return 0.0
    return a  # NaN


@kernel()
def safety_apply(
    sessions: np.ndarray,
    setpoint_mm: np.ndarray,
    speed_cm_s: np.ndarray,
    position_mm: np.ndarray,
    force_n: np.ndarray,
    state: np.ndarray,
    k: np.ndarray,
    counts: np.ndarray,
    setpoint_out: np.ndarray,
    speed_out: np.ndarray,
) -> None:
    """The safety stage (``core.safety``'s docstring gives the order): the sessions'
    safe modes and flags (``safe_modes``), then every finger's safe command
    (``safe_finger``). ``sessions`` is a ``SESSION`` block, ``state`` the stage's
    ``SAFETY_ST`` block (updated in place); writes the ``*_out`` arrays and adds what
    it changed to ``counts``."""
    safe_modes(sessions, counts)
    for f in range(setpoint_mm.shape[0]):
        s = f // N_FINGERS
        setpoint_out[f], speed_out[f] = safe_finger(
            f, sessions[SESSION.idle, s] != 0, sessions[SESSION.safe_mode, s] == _MODE_IDLE,
            setpoint_mm[f], speed_cm_s[f], position_mm[f], force_n[f], state, k, counts,
        )  # fmt: skip


@kernel(inline="always")
def safe_modes(sessions: np.ndarray, counts: np.ndarray) -> None:
    """Per session: IDLE where commanded so, else its mode within IDLE … ACTIVE; the
    STOP flag where the protective stop holds (counted)."""
    for s in range(sessions.shape[1]):
        m = _MODE_IDLE if sessions[SESSION.idle, s] else sessions[SESSION.mode, s]
        sessions[SESSION.safe_mode, s] = min(max(m, _MODE_IDLE), _MODE_ACTIVE)  # integers
        stopped = sessions[SESSION.stop, s] != 0
        sessions[SESSION.safe_flags, s] = _FLAG_STOP if stopped else 0
        if stopped:
            counts[SAFETY_COUNT.stopped] += 1


@kernel(inline="always")
def safe_finger(f, idle, safe_idle, setpoint, speed, position, force, state, k, counts):
    """Finger ``f``'s safe command (setpoint mm, speed cm/s): a non-finite input holds
    it, then the force limit, the yield to a finger pushing beyond it, the slew limit,
    the range; ``idle`` holds it where it is. Updates its ``state`` (``SAFETY_ST``)."""
    stiffness = k[SAFETY_K.stiffness]
    limit = k[SAFETY_K.max_offset]
    give = k[SAFETY_K.yield_force] / stiffness
    max_step = k[SAFETY_K.max_step]
    p_min, p_max = k[SAFETY_K.position_min], k[SAFETY_K.position_max]
    last_position, last_offset = state[SAFETY_ST.last_position], state[SAFETY_ST.last_offset]
    pos_ok = math.isfinite(position)
    if pos_ok:
        last_position[f] = position
    anchor = last_position[f] if math.isfinite(last_position[f]) else 50.0
    if pos_ok and math.isfinite(setpoint) and math.isfinite(speed) and math.isfinite(force):
        offset = setpoint - anchor
    else:
        counts[SAFETY_COUNT.nan_holds] += 1
        offset = 0.0
        speed = 0.0
    # Force limit on the commanded force.
    clamped = clip(offset, -limit, limit)
    if clamped != offset:
        counts[SAFETY_COUNT.force_clamps] += 1
    offset = clamped
    # Yield to a finger already pushing beyond the limit.
    force = force if math.isfinite(force) else 0.0
    if force > k[SAFETY_K.max_force]:
        offset = maximum(offset, give)
        counts[SAFETY_COUNT.yields] += 1
    elif force < -k[SAFETY_K.max_force]:
        offset = minimum(offset, -give)
        counts[SAFETY_COUNT.yields] += 1
    # Slew limit on the commanded force.
    slewed = clip(offset, last_offset[f] - max_step, last_offset[f] + max_step)
    if slewed != offset:
        counts[SAFETY_COUNT.slew_limits] += 1
    offset = slewed
    # Range.
    target = anchor + offset
    ranged = clip(target, p_min, p_max)
    speed_r = clip(speed, 0.0, k[SAFETY_K.max_velocity])
    if ranged != target or speed_r != speed:
        counts[SAFETY_COUNT.range_clamps] += 1
    # Protective stop, and hold.
    if idle:
        ranged = clip(anchor, p_min, p_max)
        speed_r = 0.0
    last_offset[f] = 0.0 if safe_idle else ranged - anchor
    return ranged, speed_r


# The controller's flags.
CF_RLNN = 1
CF_RESIDUAL = 2
CF_FORCE_TARGET = 4
CF_CONSTANT = 8
CF_HOLD = 16
CF_UNIT_STIFFNESS = 32
CF_UNIT_RAMP = 64
CF_UNIT_CONSTANT_STIFFNESS = 128
CF_TARGETS_GIVEN = 256
CF_GOVERNOR = 512
CF_PERSISTENCE = 1024
CF_EMKEN = 2048
CF_ASSIST = 4096
"""The RLNN's ``assist`` role: its output is a learned assistive force, not an estimate."""
CF_WOLBRECHT = 16384
"""The ``wolbrecht`` controller: the AAN's force plus a learned model of the need."""
CF_BINARY = 8192
"""The ``assist`` role's reinforcement is the paper's binary one (failure: 1), not the
continuous cost."""
CF_ACTION_FORCE = 32768
"""A policy's action is the robot force each finger needs, N (times its sensitivity):
it replaces the assistance; the robot-force estimate, the PID force loop, the setpoint
and the safety stage follow as for ``pid``."""
CF_ACTION_OFFSET = 65536
"""A policy's action is each finger's setpoint offset ahead of its predicted position,
mm: it replaces the PID's output; the safety stage follows."""

# AAN cases (core.aan.AANCase).
_TRACK, _SUPPLY, _FRICTION_CASE, _ADEQUATE = 0, 1, 2, 3


@kernel(inline="always")
def finger_measurement(f, position, force, st, c):
    """Finger ``f``'s measurement as a period takes it, from the controller's state
    block ``st`` (``ST`` rows), without changing it: the position and force (the last
    finite ones where a value is not finite) and the filtered velocity. Returns
    (x, force, v, 1 if the measurement was not finite else 0)."""
    held = 0
    x = position[f]
    force_f = force[f]
    if not (math.isfinite(x) and math.isfinite(force_f)):
        x = st[ST.last_good_position, f]
        force_f = st[ST.last_good_force, f]
        held = 1
    prev = st[ST.prev_position, f]
    if math.isnan(prev):  # before the first period
        prev = x
    v_filtered = c[CTRL_K.filter] * st[ST.velocity, f]
    v = v_filtered + c[CTRL_K.one_minus_filter] * (x - prev) / c[CTRL_K.dt]
    return x, force_f, v, held


@kernel(inline="always")
def controller_inputs_finger(f, position, force, st, block, c, flags, xb):
    """The first part of a controller period for finger ``f``: the measurement (the last
    finite one where a value is not finite), the filtered velocity, the tracking
    error, the force change and (with the RLNN) its inputs into ``xb`` and the outcome
    it learns from (in the ``assist`` role also the reinforcement: the outcome is last
    period's force plus what the AAN added to it, the reinforcement its cost), from the
    controller's state block ``st`` (``ST`` rows) and the targets in the period's
    ``block``. Writes the block's ``INPUT`` rows. Returns 1 if its measurement is not
    finite, else 0."""
    out = block[B_INPUTS : B_INPUTS + len(INPUT)]
    x_ref, v_ref = block[B_X_REF], block[B_V_REF]
    rlnn = (flags & CF_RLNN) != 0
    residual = (flags & CF_RESIDUAL) != 0
    x, force_f, v, held = finger_measurement(f, position, force, st, c)
    error = x_ref[f] - x
    df = force_f - st[ST.prev_force, f]
    out[INPUT.x, f] = x
    out[INPUT.force, f] = force_f
    out[INPUT.v, f] = v
    out[INPUT.error, f] = error
    out[INPUT.df, f] = df
    if rlnn and flags & CF_ASSIST:
        assist_inputs(f, x, v, force_f, error, df, x_ref[f], v_ref[f], xb, c)
        needed = st[ST.assist_force, f] + st[ST.assist_teacher, f]
        out[INPUT.outcome, f] = needed / c[CTRL_K.scale]
        out[INPUT.reinforcement, f] = assist_cost(
            error, st[ST.assist_force, f], (flags & CF_BINARY) != 0, c
        )
    elif rlnn:
        xb[f, 0] = (x - 50.0) / 50.0
        xb[f, 1] = v / 100.0
        xb[f, 2] = force_f * c[CTRL_K.inv_input_force]
        xb[f, 3] = df * 2.0
        xb[f, 4] = error / 20.0
        xb[f, 5] = v_ref[f] / 100.0
        xb[f, 6] = st[ST.last_offset, f] / 5.0
        out[INPUT.outcome, f] = (df if residual else force_f) / c[CTRL_K.scale]
    return held


@kernel(inline="always")
def assist_inputs(f, x, v, force, error, df, x_ref, v_ref, xb, c):
    """The ``assist`` role's actor inputs for finger ``f`` into ``xb``: where the exercise
    is (the target's position and velocity: its phase), then the finger's position,
    velocity, force, tracking error and force change, each scaled to about -1..1."""
    xb[f, 0] = (x_ref - 50.0) / 50.0
    xb[f, 1] = v_ref / 100.0
    xb[f, 2] = (x - 50.0) / 50.0
    xb[f, 3] = v / 100.0
    xb[f, 4] = force * c[CTRL_K.inv_input_force]
    xb[f, 5] = error / 20.0
    xb[f, 6] = df * 2.0


@kernel()
def assist_cost(error, assist, binary, c):
    """The ``assist`` role's reinforcement, as a cost: the paper's binary signal (1: a
    failure, the finger outside the tunnel around its target; 0: a success), or the
    continuous one: the squared lag beyond the tunnel (/ 20 mm) plus ``assist_cost``
    times the squared learned force (/ the force scale)."""
    lag = maximum(0.0, abs(error) - c[CTRL_K.tunnel])
    if binary:
        return 1.0 if lag > 0.0 else 0.0
    a = assist / c[CTRL_K.scale]
    return (lag / 20.0) ** 2 + c[CTRL_K.assist_cost] * a * a


@kernel()
def motion_direction(v_ref, error, threshold):
    """+1 toward grasp, -1 toward extension: the target's direction while it moves
    faster than ``threshold``, else toward the target (``error``: target - position)."""
    return sign(v_ref) if abs(v_ref) > threshold else sign(error)


@kernel()
def trusted_estimate(force, u, online_error, residual, rlnn_k, scale):
    """The patient's force as the controller takes it: the RLNN's estimate (``u`` times
    the force scale; with ``residual``, added to the measured force), trusted from 1
    at the preset error down to 0 at the distrust level, the measured force for the
    rest. Returns (trust, estimate, patient force)."""
    e = online_error
    if math.isnan(e):
        e = math.inf
    elif math.isinf(e):
        e = _MAX_FLOAT if e > 0 else -_MAX_FLOAT
    trust = minimum(1.0, maximum(0.0, (rlnn_k[RLNN_K.distrust] - e) / rlnn_k[RLNN_K.trust_span]))
    estimate = force + scale * u if residual else scale * u
    return trust, estimate, trust * estimate + (1.0 - trust) * force


@kernel()
def constant_direction(v_ref, error, direction, c):
    """The standard protocol's direction: ``motion_direction``'s ``direction`` while the
    target moves faster than the motion threshold; while it rests, toward it, fading
    linearly to 0 within ``constant_fade`` mm of it (with 0: ``direction``, the
    error's sign)."""
    fade = c[CTRL_K.constant_fade]
    if fade <= 0.0 or abs(v_ref) > c[CTRL_K.motion_threshold]:
        return direction
    return minimum(1.0, maximum(-1.0, error / fade))


@kernel()
def constant_assistance(error, v, v_ref, direction, c, flags):
    """The standard protocol's robot force: a constant intensity along the motion
    (``constant_direction`` of ``motion_direction``'s ``direction``) plus position
    control, a spring on the error and a damper on the velocity error, within the
    force limit."""
    spring = error if flags & CF_UNIT_CONSTANT_STIFFNESS else c[CTRL_K.constant_stiffness] * error
    damper = c[CTRL_K.constant_damping] * (v_ref - v)
    along = c[CTRL_K.constant_assist] * constant_direction(v_ref, error, direction, c)
    return force_limited(along + spring + damper, c)


@kernel()
def force_limited(force, c):
    """``force`` within the force limit, N."""
    return clip(force, -c[CTRL_K.max_force], c[CTRL_K.max_force])


@kernel()
def tracking_spring(lag, c, flags):
    """The AAN's spring on a lag beyond the tunnel (mm): its stiffness times it, N."""
    return lag if flags & CF_UNIT_STIFFNESS else c[CTRL_K.stiffness] * lag


@kernel()
def slide_force(v, prev_v, c):
    """The force the slide needs to move (its model: ``m a + F_c tanh(v / v_s) + b v``):
    what the finger does not give, the robot does."""
    acceleration = (v - prev_v) * c[CTRL_K.inv_dt]
    smooth = math.tanh(v * c[CTRL_K.inv_friction_velocity])
    return c[CTRL_K.mass] * acceleration + c[CTRL_K.friction] * smooth + c[CTRL_K.slide_damping] * v


@kernel()
def governed(desired, robot_est, governor):
    """The governor: the force handed to the PID leads the anticipated one by at most
    ``governor`` N. Returns (the PID's reference, whether it limits: the integral then
    waits)."""
    lead = minimum(governor, maximum(-governor, desired - robot_est))
    return robot_est + lead, abs(lead) >= governor


@kernel()
def at_rest_on_target(desired, measured, v, c):
    """The hold rule: a slide at rest whose measured force is within the hold band of
    the desired one stays at rest."""
    return abs(desired - measured) < c[CTRL_K.hold_band] and abs(v) < c[CTRL_K.hold_velocity]


@kernel()
def pid_update(error, measured, prev_measured, derivative, offset, integral, freeze, hold, c):
    """The admittance PID's period (``core.pid``): the derivative on the filtered
    measurement, the integral clamped and held while the output pushes into its limit
    (or ``freeze``), the output's rate and the new offset within its limit; ``hold``
    keeps the offset and clears the integral. Returns (offset, integral, derivative,
    rate)."""
    prev = measured if math.isnan(prev_measured) else prev_measured
    d = c[CTRL_K.pid_filter] * derivative + c[CTRL_K.pid_one_minus_filter] * (prev - measured)
    limit = c[CTRL_K.pid_limit]
    ilimit = c[CTRL_K.pid_integral_limit]
    grown = minimum(maximum(integral + c[CTRL_K.ki] * error, -ilimit), ilimit)
    into_clamp = abs(offset) >= limit and error * offset > 0
    new_integral = integral if (into_clamp or freeze) else grown
    rate = c[CTRL_K.kp] * error + new_integral + c[CTRL_K.kd] * d
    if hold:
        new_integral = 0.0
        rate = 0.0
    return minimum(maximum(offset + rate, -limit), limit), new_integral, d, rate


@kernel(inline="always")
def emken_assistance(f, phase_bin, learn_bin, error, st, c):
    """The ``emken`` controller's learned force (Emken, Bobrow, Reinkensmeyer 2007),
    added to the AAN's: at a phase of the exercise it is what it was there one
    repetition ago, forgotten by ``f`` and corrected by ``g`` times the tracking error
    found there, ``u_{i+1}(phase) = f u_i(phase) + g e_i(phase + lag)``. A bin's force
    is updated when the errors leave it, with their mean. Returns the force of this
    period's ``phase_bin`` (N, within the force limit); this period's error counts
    toward ``learn_bin``, the bin ``emken_lag`` s before (``exercise_phase_bin``).
    Updates finger ``f``'s rows of ``st``."""
    last = st[ST.emken_bin, f]
    if last != learn_bin:
        if st[ST.emken_count, f] > 0.0:
            row = ST_EMKEN_FORCE + int(last)
            mean_error = st[ST.emken_error_sum, f] / st[ST.emken_count, f]
            learned = c[CTRL_K.emken_forgetting] * st[row, f] + c[CTRL_K.emken_gain] * mean_error
            st[row, f] = force_limited(learned, c)
        st[ST.emken_bin, f] = learn_bin
        st[ST.emken_error_sum, f] = 0.0
        st[ST.emken_count, f] = 0.0
    st[ST.emken_error_sum, f] += error
    st[ST.emken_count, f] += 1.0
    return st[ST_EMKEN_FORCE + phase_bin, f]


@kernel(inline="always")
def wolbrecht_assistance(f, x, error, v, v_ref, direction, st, c):
    """The ``wolbrecht`` controller's learned force (Wolbrecht, Chan, Reinkensmeyer,
    Bobrow 2008), added to the AAN's: a model of the patient's need, ``F = sum_i
    phi_i(x) a_i`` over Gaussian radial basis functions of the position (one set of
    weights per direction of motion), adapted along the sliding error ``s = (v_ref -
    v) + lambda e`` with the force-reducing term that decays every weight, so the
    force fades where the errors are small: ``a_i += dt (Gamma phi_i s - a_i / tau)``
    (``wolbrecht_keep`` is ``1 - dt / tau``, ``wolbrecht_gain`` ``Gamma dt``; the other
    direction's weights only decay). Returns this period's force (with the weights
    before this period's update; N, within the force limit); updates finger ``f``'s
    weights in ``st``."""
    s = (v_ref - v) + c[CTRL_K.wolbrecht_lambda] * error
    first = ST_WOLBRECHT if direction > 0.0 else ST_WOLBRECHT + WOLBRECHT_BASES
    other = ST_WOLBRECHT + WOLBRECHT_BASES if direction > 0.0 else ST_WOLBRECHT
    spacing = 100.0 / WOLBRECHT_BASES
    keep = c[CTRL_K.wolbrecht_keep]
    force = 0.0
    for i in range(WOLBRECHT_BASES):
        z = (x - (i + 0.5) * spacing) / c[CTRL_K.wolbrecht_width]
        phi = math.exp(-0.5 * z * z)
        row = first + i
        force += phi * st[row, f]
        st[row, f] = keep * st[row, f] + c[CTRL_K.wolbrecht_gain] * phi * s
        st[other + i, f] = keep * st[other + i, f]
    return force_limited(force, c)


@kernel(inline="always")
def controller_output_finger(
    f, block, st, passive, learns, rlnn_k, force_target, c, flags, case_out, phase_bin, learn_bin
):
    """The rest of a controller period after the RLNN for finger ``f``: the patient's force
    (the RLNN's estimate, trusted by its online error; the measured force without the
    RLNN, with ``CF_PERSISTENCE`` or in the ``assist`` role), the AAN assistance (in
    the ``assist`` role with the network's learned force; plus, for ``emken``, its
    learned force at the exercise's ``phase_bin``, for ``wolbrecht`` its model's; or
    the standard protocol's, a force target, or a policy's action: ``CF_ACTION_*``),
    the robot-force estimate, the governor (``CF_GOVERNOR``) and the hold rule
    (``CF_HOLD``), which any controller may use, the PID force loop (or a policy's
    offset), the setpoint and speed, PASSIVE's position control
    (``passive``: is the finger's session PASSIVE?). ``emken``'s and ``wolbrecht``'s
    forces are given and learned only in a period that ``learns`` (ACTIVE, the session
    not held); so is the ``assist`` network's correction kept.
    Reads the period's ``block`` (its inputs, targets and RLNN outputs) and the
    controller's state block ``st`` (``ST`` rows).

    Writes the block's ``CTRL_OUT`` rows (the PID's new state among them), ``case_out``
    and the learning controllers' rows of ``st``. Returns 1 if its setpoint or
    assistance is not finite, else 0.
    """
    inputs = block[B_INPUTS : B_INPUTS + len(INPUT)]
    x_ref, v_ref = block[B_X_REF], block[B_V_REF]
    out = block[B_OUT : B_OUT + len(CTRL_OUT)]
    rlnn = (flags & CF_RLNN) != 0
    targeted = (flags & CF_FORCE_TARGET) != 0
    x = inputs[INPUT.x, f]
    force = inputs[INPUT.force, f]
    v = inputs[INPUT.v, f]
    error = inputs[INPUT.error, f]
    vr = v_ref[f]
    # The patient's force: the RLNN's estimate as far as its online error allows.
    assist = rlnn and (flags & CF_ASSIST) != 0
    trust, estimate, patient = 0.0, force, force
    if rlnn and not (flags & CF_PERSISTENCE or assist):
        u, online_error = block[B_RLNN + RLNN_OUT.u, f], block[B_RLNN + RLNN_OUT.error, f]
        trust, estimate, patient = trusted_estimate(
            force, u, online_error, (flags & CF_RESIDUAL) != 0, rlnn_k, c[CTRL_K.scale]
        )
    # The robot force the finger needs.
    offset_given = (flags & CF_ACTION_OFFSET) != 0
    given = 0.0
    if offset_given:  # the knob scales it, within the PID's output limit
        given = st[ST.sensitivity, f] * force_target[f]
        limit = c[CTRL_K.pid_limit]
        if math.isfinite(given):  # NaN and infinities stay, for the NaN guard
            given = min(max(given, -limit), limit)
    if targeted:
        desired = force_target[f]
        case = _SUPPLY
    elif flags & CF_ACTION_FORCE:
        desired = st[ST.sensitivity, f] * force_target[f]
        case = _SUPPLY
    elif offset_given:
        desired = given * c[CTRL_K.servo_stiffness]  # what it asks of the servo
        case = _SUPPLY
    else:
        direction = motion_direction(vr, error, c[CTRL_K.motion_threshold])
        if flags & CF_CONSTANT:
            desired = constant_assistance(error, v, vr, direction, c, flags)
            case = _TRACK
        else:
            sensitivity = st[ST.sensitivity, f]
            if assist:
                u = block[B_RLNN + RLNN_OUT.u, f]
                desired, case = learned_assistance(
                    f, u, error, v, vr, direction, patient, sensitivity, learns, st, c, flags
                )
            else:
                desired, case = aan_force(error, v, vr, direction, patient, sensitivity, c, flags)
            if flags & CF_EMKEN and learns:
                desired += sensitivity * emken_assistance(f, phase_bin, learn_bin, error, st, c)
            if flags & CF_WOLBRECHT and learns:
                desired += sensitivity * wolbrecht_assistance(f, x, error, v, vr, direction, st, c)
    # The robot force now, and as the patient's estimated force leaves it.
    slide = slide_force(v, st[ST.prev_velocity, f], c)
    robot_now = slide - force
    robot_est = -patient if targeted else slide - patient
    reference = desired
    hold = False
    freeze = False
    if flags & CF_GOVERNOR:
        reference, freeze = governed(desired, robot_est, c[CTRL_K.governor])
    if flags & CF_HOLD:
        measured = -force if targeted else robot_now
        hold = at_rest_on_target(desired, measured, v, c)
    if offset_given:
        new_offset, new_integral, derivative, rate = given, 0.0, 0.0, 0.0
    else:
        new_offset, new_integral, derivative, rate = pid_update(
            reference - robot_est, robot_est, st[ST.pid_prev_measured, f],
            st[ST.pid_derivative, f], st[ST.pid_offset, f], st[ST.pid_integral, f], freeze,
            hold, c,
        )  # fmt: skip
    setpoint = x + v * c[CTRL_K.lead_s] + new_offset
    speed = c[CTRL_K.max_speed]
    # PASSIVE: position control along the CPM profile.
    if passive:
        setpoint = x_ref[f]
        speed = c[CTRL_K.cpm_speed]
        desired = 0.0
    bad = 0 if (math.isfinite(setpoint) and math.isfinite(desired)) else 1
    out[CTRL_OUT.desired, f] = desired
    out[CTRL_OUT.robot_now, f] = robot_now
    out[CTRL_OUT.estimate, f] = estimate
    out[CTRL_OUT.setpoint, f] = setpoint
    out[CTRL_OUT.speed, f] = speed
    out[CTRL_OUT.last_offset, f] = setpoint - x
    out[CTRL_OUT.offset, f] = new_offset
    out[CTRL_OUT.integral, f] = new_integral
    out[CTRL_OUT.derivative, f] = derivative
    out[CTRL_OUT.prev_measured, f] = robot_est
    out[CTRL_OUT.rate, f] = rate
    case_out[f] = case
    return bad


@kernel(inline="always")
def learned_assistance(f, u, error, v, v_ref, direction, patient, sensitivity, learns, st,
                       c, flags):  # fmt: skip
    """The ``assist`` role's assistance: the network's learned force (``u`` times the
    force scale, only along the motion: it assists, never resists) plus the AAN's
    (``aan_force``) on top, both times the sensitivity. Keeps the learned force and
    the AAN's correction of it (``teacher``: the AAN's force, less a spring on the lead
    beyond the tunnel where the finger is pushed ahead of its target) in ``st``:
    the next period's outcome is what the network should have given. A period that
    does not ``learn`` (PASSIVE, or the session held) keeps no correction. Returns
    (assistance, AAN case)."""
    learned = maximum(0.0, c[CTRL_K.scale] * u * direction) * direction
    aan, case = aan_force(error, v, v_ref, direction, patient, 1.0, c, flags)
    lead = maximum(0.0, -error * direction - c[CTRL_K.tunnel])
    st[ST.assist_force, f] = learned
    st[ST.assist_teacher, f] = aan - tracking_spring(lead, c, flags) * direction if learns else 0.0
    return sensitivity * (aan + learned), case


@kernel(inline="always")
def aan_force(error, v, v_ref, direction, patient, sensitivity, c, flags):
    """``core.aan.assist_from_error`` for one finger: (assistance, AAN case)."""
    abs_error = abs(error)
    tunnel = c[CTRL_K.tunnel]
    lag = sign(error) * maximum(0.0, abs_error - tunnel)  # dead band
    spring = tracking_spring(lag, c, flags)
    need = c[CTRL_K.friction] * direction + c[CTRL_K.slide_damping] * v_ref + spring
    if abs_error <= tunnel:
        need += 0.0  # no damping term (kept: it turns -0.0 into 0.0)
    else:
        need += c[CTRL_K.tracking_damping] * (v_ref - v)
    deficit = (need - patient) * direction
    # Inside the tunnel the patient is keeping up: no help. Help ramps in at its edge.
    edge = error * direction - tunnel
    if not flags & CF_UNIT_RAMP:
        edge = edge / c[CTRL_K.ramp]
    gate = minimum(1.0, maximum(0.0, edge + 1.0))
    help_ = maximum(0.0, deficit) * gate * direction * sensitivity
    # ADEQUATE > FRICTION > SUPPLY > TRACK in precedence and in value.
    if deficit <= 0.0 or gate <= 0.0:
        case = _ADEQUATE
    elif patient * direction < c[CTRL_K.force_threshold]:
        case = _FRICTION_CASE
    elif abs(v) > c[CTRL_K.motion_threshold]:
        case = _TRACK
    else:
        case = _SUPPLY
    return help_, case


CUT_TOLERANCE_MM = 1e-9
"""How much the safety stage must shorten the PID's offset to count as a cut, mm."""


@kernel()
def controller_commanded(setpoint_mm: np.ndarray, st: np.ndarray, lead_s: float) -> None:
    """The anti-windup: the PID follows the offset the safety stage let
    through where it cut it (``core.pid.PID.limit``); the RLNN's last offset. Updates
    the controller's state block ``st`` (``ST`` rows) in place."""
    for f in range(setpoint_mm.shape[0]):
        offset = setpoint_mm[f] - st[ST.position_now, f]
        commanded = offset - st[ST.velocity, f] * lead_s
        pid = st[ST.pid_offset, f]
        integral = st[ST.pid_integral, f]
        # A cut, not rounding: a setpoint passed unchanged differs from the PID's
        # offset only by rounding, and must not count as one (it would clear the
        # integral at random).
        if abs(commanded) < abs(pid) - CUT_TOLERANCE_MM:
            pid = commanded
            if integral * pid > 0:
                integral = 0.0
        st[ST.last_offset, f] = offset
        st[ST.pid_offset, f] = pid
        st[ST.pid_integral, f] = integral


@kernel()
def _nan_to_num(a: float) -> float:
    """np.nan_to_num: NaN 0, infinities the largest finite values."""
    if math.isnan(a):
        return 0.0
    if math.isinf(a):
        return _MAX_FLOAT if a > 0 else -_MAX_FLOAT
    return a


@kernel()
def metrics_update(
    position: np.ndarray,
    target: np.ndarray,
    velocity: np.ndarray,
    force: np.ndarray,
    robot_force: np.ndarray,
    dt: float,
    sq_error: np.ndarray,
    assist_abs: np.ndarray,
    robot_work: np.ndarray,
    patient_work: np.ndarray,
    peak_force: np.ndarray,
) -> None:
    """One period of ``core.metrics.Metrics`` (non-finite values count as
    ``np.nan_to_num`` makes them), accumulated in place."""
    for f in range(position.shape[0]):
        error = _nan_to_num(position[f] - target[f])
        robot = _nan_to_num(robot_force[f])
        robot_power = _nan_to_num(robot_force[f] * velocity[f])
        patient_power = _nan_to_num(force[f] * velocity[f])
        sq_error[f] += error * error
        assist_abs[f] += abs(robot)
        # N * mm/s * s = mJ
        robot_work[f] += maximum(0.0, robot_power) * dt * 1e-3
        patient_work[f] += maximum(0.0, patient_power) * dt * 1e-3
        peak_force[f] = maximum(peak_force[f], abs(_nan_to_num(force[f])))


# The layouts the kernels here read are frozen into their compiled code.
recompile_when_changed(
    globals(),
    *(str(Path(__file__).with_name(f)) for f in ("blocks.py", "layout.py", "protocol.py")),
)
