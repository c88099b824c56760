"""The high-level actor-critic RLNN (ADHDP, Si & Wang 2001), vectorised over fingers.

Each finger has its own pair of one-hidden-layer networks with bipolar-sigmoid units
(the paper's eq. 15, ``(1 - e^-q) / (1 + e^-q)``):

* the **actor** maps the finger's state (including the command it is under) to ``u``
  in (-1, 1): its estimate of the interaction force to come, ``F_hat = force_scale_n *
  u``, learned as the discounted future force ``(1 - g) sum_k g^k F(t+1+k)`` with the
  prediction discount ``g`` (a horizon of a few periods): the force the patient will
  apply, which the AAN logic turns into the assistance needed, and the force the PID
  loop is about to reach, so it can stop pushing before an overshoot;
* the **critic** maps state and action to ``J``, the discounted cost-to-go of the
  actor's squared prediction error in its output units,
  ``U = ((F_next - F_hat) / force_scale_n)^2`` (the preset error is in these units:
  5e-5 is an RMS error of 0.07 N at the default 10 N scale).

That is the ``estimate`` role (``Role.ESTIMATE``). In the ``assist`` role the actor's
``u`` is an assistive force, ``force_scale_n * u`` along the motion, which the AAN adds
its own force to (``core.kernels.learned_assistance``); its inputs say where the
exercise is (``core.kernels.assist_inputs``); its outcome is the force that was
needed, ``(F_learned + F_AAN - spring * lead) / scale`` (what it gave plus what the AAN
added, less a spring on any lead beyond the tunnel); its output layer fades with the
time constant ``assist_decay_s`` while it learns (the force-reducing term); it learns
only in ACTIVE periods of a session not held; and its critic learns the cost-to-go of
the reinforcement (``core.kernels.assist_cost``: the paper's binary failure signal or a
continuous cost).
Its output layer starts at zero: no force before it has learned one.

Learning, every period (eqs. 6, 8-9, 12-13, 17-20):

* actor: TD(lambda) on its prediction, ``delta = (1 - g) F(t+1) / scale + g u(t+1) -
  u(t)``, ``dw = a_a * delta * sum_k lambda^(t-k) grad u_k`` (eq. 6), plus the ADHDP
  term that descends the critic, ``- a_a * beta * J * dJ/du * grad u`` (eqs. 19-20);
* critic: ``e_c = J(t-1) - U(t) - gamma * J(t)``, ``dw = -a_c * e_c * trace`` with a
  TD(lambda) eligibility trace;
* the two networks are tuned in turn: for ``turn_steps`` periods one learns while the
  other's weights are held, then they swap;
* learning rates are manual, or self-adaptive inside [min, max], rising with the
  recent error; learning stops while the recent error (1 s average of ``U``) is below
  the preset error and resumes when it exceeds ``resume_factor`` times the preset.

Every ``snapshot_steps`` periods each finger whose weights, ``u`` and ``J`` are all
finite keeps its weights as good ones; a finger whose networks produce a NaN or
infinity is restored from its last good weights.
"""

from __future__ import annotations

import io
import zipfile
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, replace
from enum import StrEnum
from pathlib import Path
from typing import IO

import numpy as np

from amadeo_console.core import blocks, kernels
from amadeo_console.core import command_kernels as cmd
from amadeo_console.core.layout import names
from amadeo_console.core.state_rows import own_or_given, row

N_INPUTS = 7
"""Actor inputs: position, velocity, force, force change, tracking error, target
velocity, last setpoint offset (each normalised to about -1..1)."""

WEIGHT_FORMAT = 1
WEIGHT_NAMES = ("wa1", "wa2", "wc1", "wc2")
"""The arrays of a weights file (``RLNN.save``), besides ``format`` and ``hidden``."""
WEIGHT_LIMIT = 1e3
"""The largest weight magnitude ``check_weights`` accepts.

Learned weights stay near their initial range (``init_range``, 0.5): after ``amadeo
train`` (285 epochs) and after 60 s to 600 s sessions on every
preset at learning rates 0.05-0.3, the largest was 0.74. A learning rate of 0.5 or more
diverges: the critic's weights reach 1e74 to 1e308 within 600 s (and the NaN guard's
"good" weights are those). 1e3 lies three orders of magnitude above the one and seventy
below the other. A hidden unit of |w| = 1e3 on its inputs of about ±1 is saturated
(``tanh(500)`` is 1.0 in float64): no gradient brings a weight there. And it is far
below what overflows: the critic squares J, so one output weight past about 1e154
overflows within a minute (1e156: 6,857 NaN recoveries in 60 s), while sessions started
from weights of 1e3 ran 30 min without one."""


class WeightsFileError(ValueError):
    """A weights file that cannot be read or does not fit the networks (one line)."""


def weight_shapes(hidden_units: int) -> dict[str, tuple[int, ...]]:
    """Each weight array's shape after its first axis (the fingers)."""
    h, i = hidden_units, N_INPUTS
    return {"wa1": (h, i + 1), "wa2": (h + 1,), "wc1": (h, i + 2), "wc2": (h + 1,)}


def check_weights(
    weights: Mapping[str, object], hidden_units: int, fingers: int | None = None
) -> dict[str, np.ndarray]:
    """The four weight arrays as float64, or a WeightsFileError naming the first that
    is not real floating-point numbers (complex, text, integers, booleans and objects
    are refused, never converted), not of the networks' shape, not finite, or beyond
    ``WEIGHT_LIMIT``. Every array holds the same number of fingers, and (given the
    networks' ``fingers``) a number they can be repeated to."""
    checked: dict[str, np.ndarray] = {}
    counts: set[int] = set()
    for name, tail in weight_shapes(hidden_units).items():
        if name not in weights:
            raise WeightsFileError(f"the weights {name} are missing")
        arr = np.asarray(weights[name])
        if arr.dtype.kind != "f":
            raise WeightsFileError(
                f"{name} holds {arr.dtype} values, not real floating-point numbers"
            )
        if arr.ndim != 1 + len(tail) or arr.shape[1:] != tail or arr.shape[0] < 1:
            want = ", ".join(["fingers", *map(str, tail)])
            raise WeightsFileError(
                f"{name} has shape {arr.shape}, not ({want}) as networks of "
                f"{hidden_units} hidden units need"
            )
        bad = np.count_nonzero(~np.isfinite(arr))
        if bad:
            raise WeightsFileError(f"{name} holds {bad} NaN or infinite values (of {arr.size})")
        arr = arr.astype(float)
        peak = float(np.abs(arr).max())
        if peak > WEIGHT_LIMIT:
            raise WeightsFileError(
                f"{name} holds a weight of magnitude {peak:.6g}, beyond the limit "
                f"{WEIGHT_LIMIT:g} (learned weights stay within about 1): not weights that "
                "learning made"
            )
        counts.add(arr.shape[0])
        checked[name] = arr
    if len(counts) > 1:
        each = ", ".join(f"{k} {v.shape[0]}" for k, v in checked.items())
        raise WeightsFileError(f"the arrays hold different numbers of fingers ({each})")
    (count,) = counts
    if fingers is not None and fingers % count != 0:
        raise WeightsFileError(
            f"weights of {count} fingers do not fit networks of {fingers} fingers"
        )
    return checked


_ZIP_ERRORS = (
    zipfile.BadZipFile,
    zlib.error,
    EOFError,
    ValueError,
    OSError,
    KeyError,
    NotImplementedError,
    RuntimeError,
    MemoryError,
)
"""What numpy and zipfile raise on a damaged .npz: a truncated or corrupt archive or
member (NotImplementedError: a flipped byte that names another compression method or
zip version; found by flipping and cutting 4,000 copies of a trained file;
RuntimeError: a flipped bit that marks a member encrypted; MemoryError: a member whose
header claims an absurd shape)."""


def read_weights(
    source: str | Path | IO[bytes],
    hidden_units: int,
    fingers: int | None = None,
    role: str = "estimate",
) -> dict[str, np.ndarray]:
    """The weights of a file ``RLNN.save`` wrote, whole and checked (``check_weights``)
    for networks of ``hidden_units`` (and ``fingers``) in ``role`` (a file without
    one is of the ``estimate`` role); a one-line WeightsFileError for anything else: no
    file, an empty file, an .npy or a text file, a truncated archive, a member that
    fails its CRC, a missing array, another format, hidden-unit count or role."""
    where = _where(source)
    try:
        raw = Path(source).read_bytes() if isinstance(source, str | Path) else source.read()
    except OSError as exc:
        why = "it is a folder" if isinstance(exc, IsADirectoryError) else exc.strerror or exc
        raise WeightsFileError(f"cannot read weights file {where}: {why}") from None
    try:
        arrays = _npz_arrays(raw)
    except WeightsFileError as exc:
        raise WeightsFileError(f"cannot read weights file {where}: {exc}") from None
    try:
        for key, want in (("format", WEIGHT_FORMAT), ("hidden", hidden_units)):
            value = arrays[key]
            if value.ndim != 0 or value.dtype.kind not in "iu":
                raise WeightsFileError(
                    f"its {key} is not a whole number ({value.dtype}, shape {value.shape})"
                )
            if key == "format" and int(value) != want:
                raise WeightsFileError(f"it is of format {int(value)}; this version reads {want}")
            if key == "hidden" and int(value) != want:
                raise WeightsFileError(
                    f"its networks have {int(value)} hidden units; these have {want}"
                )
        held, want_role = str(arrays.pop("role", Role.ESTIMATE)), str(role)
        if held != want_role:
            raise WeightsFileError(
                f"its networks were trained for the {held!r} role; these are for {want_role!r}"
            )
        return check_weights(arrays, hidden_units, fingers)
    except WeightsFileError as exc:
        raise WeightsFileError(f"weights file {where}: {exc}") from None


def _where(source: str | Path | IO[bytes]) -> str:
    """A weights source, for a message: its path, or where its bytes came from."""
    return str(source) if isinstance(source, str | Path) else "(in memory)"


def _npz_arrays(raw: bytes) -> dict[str, np.ndarray]:
    """``format``, ``hidden`` and the weights of an .npz file's bytes, every member
    checked against its CRC."""
    if not raw:
        raise WeightsFileError("the file is empty")
    if raw.startswith(b"\x93NUMPY"):
        raise WeightsFileError("it is one .npy array, not the .npz file 'amadeo train' writes")
    if not raw.startswith(b"PK\x03\x04"):
        raise WeightsFileError("it is not an .npz file (not a zip archive)")
    try:
        with np.load(io.BytesIO(raw), allow_pickle=False) as data:
            damaged = data.zip.testzip()  # reads every member against its CRC
            names = list(data.files)
            wanted = ("format", "hidden", *WEIGHT_NAMES)
            arrays = {} if damaged else {k: data[k] for k in (*wanted, "role") if k in names}
    except _ZIP_ERRORS as exc:
        if isinstance(exc, ValueError) and "allow_pickle" in str(exc):
            raise WeightsFileError("it holds Python objects, not numbers") from None
        raise WeightsFileError(
            f"it is truncated or corrupt ({type(exc).__name__}: {exc})"
        ) from None
    if damaged is not None:
        raise WeightsFileError(f"it is corrupt: its member {damaged} fails its CRC check")
    missing = [k for k in wanted if k not in arrays]
    if missing:
        raise WeightsFileError(
            f"it lacks the array {missing[0]} (it holds: {', '.join(names) or 'nothing'})"
        )
    return arrays


class Role(StrEnum):
    """What the actor's output ``u`` stands for (``docs/paper.md``)."""

    ESTIMATE = "estimate"
    """The patient's force to come, which the AAN logic works from."""
    ASSIST = "assist"
    """An assistive force, learned along the exercise, which the AAN adds to."""


class Reinforcement(StrEnum):
    """The ``assist`` role's reinforcement signal, the cost its critic learns."""

    BINARY = "binary"
    """The paper's: 1 for a failure (the finger outside the tunnel), 0 for a success."""
    CONTINUOUS = "continuous"
    """The squared lag beyond the tunnel plus ``assist_cost`` times the squared force."""


@dataclass(frozen=True)
class RLNNConfig:
    role: Role = Role.ESTIMATE
    reinforcement: Reinforcement = Reinforcement.CONTINUOUS
    assist_decay_s: float = 30.0
    """``assist``: the time constant in which the actor's output layer fades while it
    learns (the force-reducing term: learned force nothing renews goes), s."""
    assist_cost: float = 0.1
    """``assist``, continuous reinforcement: the weight of the squared learned force."""
    hidden_units: int = 10
    learning_rate: float = 0.05
    adaptive_learning_rate: bool = False
    learning_rate_min: float = 0.005
    learning_rate_max: float = 0.1
    preset_error: float = 5e-5
    """Stopping criterion: normalised mean squared prediction error (1 s average)."""
    resume_factor: float = 4.0
    distrust_factor: float = 20.0
    """Above this many times the preset error the controller ignores the estimate."""
    trace_decay: float = 0.3
    """TD(lambda) trace decay lambda."""
    discount: float = 0.9
    """Discount factor gamma of the critic's cost-to-go."""
    critic_gain: float = 0.1
    """Weight beta of the ADHDP critic term in the actor's update."""
    force_scale_n: float = 10.0
    """The actor's output ``u`` = 1 stands for this force, N; the online error is
    measured in these units too."""
    residual: bool = True
    """Estimate = measured force + force_scale_n * u (the networks learn what changes);
    False: estimate = force_scale_n * u."""
    input_force_n: float = 10.0
    """Force that normalises the measured-force input, N."""
    prediction_discount: float = 0.75
    """Discount ``g`` of the future force the actor estimates (horizon ~1/(1-g) periods)."""
    turn_steps: int = 0
    """0: every period the critic learns with the actor held, then the actor with the
    critic held. N > 0: each network learns for N periods while the other is held."""
    init_range: float = 0.5
    error_window_s: float = 1.0
    snapshot_steps: int = 100
    learning: bool = True

    def __post_init__(self) -> None:
        if not 1 <= self.hidden_units <= 200:
            raise ValueError("hidden_units must be 1-200")
        if not 0.0 < self.learning_rate_min <= self.learning_rate_max <= 1.0:
            raise ValueError("need 0 < learning_rate_min <= learning_rate_max <= 1")
        if not 0.0 < self.learning_rate <= 1.0:
            raise ValueError("learning_rate must be in (0, 1]")
        if not 0.0 < self.preset_error < 1.0:
            raise ValueError("preset_error must be in (0, 1)")
        if not self.distrust_factor > 1.0:
            raise ValueError("distrust_factor must be > 1")
        if not 0.0 <= self.prediction_discount < 1.0:
            raise ValueError("prediction_discount must be in [0, 1)")
        if not (0.0 <= self.trace_decay <= 1.0 and 0.0 <= self.discount < 1.0):
            raise ValueError("need 0 <= trace_decay <= 1 and 0 <= discount < 1")
        if self.turn_steps < 0:
            raise ValueError("turn_steps must be >= 0")
        if self.snapshot_steps < 1:
            raise ValueError("snapshot_steps must be >= 1")
        if not (self.assist_decay_s > 0 and self.assist_cost >= 0):
            raise ValueError("need assist_decay_s > 0 and assist_cost >= 0")
        object.__setattr__(self, "role", Role(self.role))
        object.__setattr__(self, "reinforcement", Reinforcement(self.reinforcement))


def kept_per_period(period_s: float, decay_s: float) -> float:
    """The share of a quantity that fades with time constant ``decay_s`` left after one
    period, ``1 - dt / tau`` (0 for a period longer than it)."""
    return 1.0 - min(1.0, period_s / decay_s)


def _packed(n: int, h: int, cols: int) -> np.ndarray:
    """One network's block: per finger ``core.blocks.NET`` (weights, traces, good
    weights), each with both layers side by side: (n, 3, h * cols + h + 1), so a
    finger's network is one stretch of memory and an update of both layers one
    operation."""
    return np.zeros((n, len(blocks.NET), h * cols + h + 1))


def _layers(buf: np.ndarray, h: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """The two layer views of a ``_packed`` buffer: (n, h, cols) and (n, h + 1)."""
    k = h * cols
    w1 = buf[:, :k].reshape(len(buf), h, cols)
    assert np.shares_memory(w1, buf)
    return w1, buf[:, k:]


def _ones_column(n: int, cols: int) -> np.ndarray:
    """A (n, cols) buffer whose last column is the constant bias input 1."""
    buf = np.zeros((n, cols))
    buf[:, -1] = 1.0
    return buf


LEARNING_FIELDS = (
    "learning_rate",
    "adaptive_learning_rate",
    "learning_rate_min",
    "learning_rate_max",
    "preset_error",
)
"""The RLNN settings that can change while a session runs (``RLNN.set_learning``)."""


def learning_summary(cfg: RLNNConfig) -> str:
    """One line of the learning settings, e.g. ``manual 0.05, preset 5e-05``."""
    if cfg.adaptive_learning_rate:
        rate = f"self-adaptive {cfg.learning_rate_min:g}-{cfg.learning_rate_max:g}"
    else:
        rate = f"manual {cfg.learning_rate:g}"
    return f"{rate}, preset {cfg.preset_error:g}"


class RLNN:
    """``n`` fingers' actor and critic networks.

    ``wa1``, ``wa2``, ``wc1``, ``wc2`` and the traces are views into one buffer per
    network (each finger's two layers side by side, the layout the kernel reads);
    assigning one copies the values in. The per-period work is one call of the
    compiled ``core.command_kernels.rlnn_period`` (alone) or ``command_period`` (in a
    controller). The per-finger state (``u``, ``j``,
    ``td_error``, ``miss``, ``critic_error``, ``error``, ``learning_rate``; ``have_prev``,
    ``converged``) is the rows of two blocks, updated in place each period
    (``core.state_rows``): a caller's (the controller's state block) or new ones.
    """

    FIELDS = names(blocks.RLNN_OUT)
    """The float state's rows, in ``core.kernels.OUT_*``'s order."""
    BOOL_FIELDS = names(blocks.SB)
    u = row(blocks.RLNN_OUT.u, "Per finger: the actor's force estimate (/ force scale).")
    j = row(blocks.RLNN_OUT.j, "Per finger: the critic's J.")
    td_error = row(blocks.RLNN_OUT.td_error, "Per finger: the TD error.")
    miss = row(blocks.RLNN_OUT.miss, "Per finger: the actor's miss.")
    critic_error = row(blocks.RLNN_OUT.critic_error, "Per finger: the critic's error.")
    error = row(blocks.RLNN_OUT.error, "Per finger: the online error (NaN: none yet).")
    learning_rate = row(blocks.RLNN_OUT.learning_rate, "Per finger: the learning rate in use.")
    have_prev = row(
        blocks.SB.have_prev, "Per finger: has it a previous period to learn from?", "_bool_rows"
    )
    converged = row(
        blocks.SB.converged, "Per finger: has its error fallen below the preset?", "_bool_rows"
    )

    def __init__(
        self,
        cfg: RLNNConfig,
        n: int,
        period_s: float,
        rng: np.random.Generator,
        rows: np.ndarray | None = None,
        bool_rows: np.ndarray | None = None,
    ) -> None:
        self.cfg = cfg
        self.n = n
        self._rows = own_or_given(rows, len(self.FIELDS), n)
        self._bool_rows = own_or_given(bool_rows, len(self.BOOL_FIELDS), n, bool)
        h, i = cfg.hidden_units, N_INPUTS
        r = cfg.init_range
        # Buffers (the named arrays are views of them, see _make_views): a block per
        # network (``core.blocks.NET``: weights, traces, good weights), the critic's
        # trace one period ahead (core.kernels.rlnn_finger).
        self.actor = _packed(n, h, i + 1)
        self.critic = _packed(n, h, i + 2)
        self._xb = _ones_column(n, i + 1)  # actor input and bias
        self._period = (
            cmd.rlnn_period_batch if n >= kernels.PARALLEL_MIN_FINGERS else cmd.rlnn_period
        )
        self.scratch = np.empty((n, kernels.rlnn_scratch_width(h, i)))
        """The kernel's work space, a row per finger (made once: a block this large made
        each period costs its page faults)."""
        self._make_views()
        self.wa1[...] = rng.uniform(-r, r, (n, h, i + 1))
        self.wa2[...] = rng.uniform(-r, r, (n, h + 1))
        if cfg.role == Role.ASSIST:
            self.wa2[...] = 0.0  # no force before it has learned one
        self.wc1[...] = rng.uniform(-r, r, (n, h, i + 2))
        self.wc2[...] = rng.uniform(-r, r, (n, h + 1))
        self._alloc_state()
        self.period_s = period_s
        self.error_alpha = min(1.0, period_s / cfg.error_window_s)
        self._derive()
        self.steps = 0
        self.snapshot()
        self.initial = self.weights()

    def _derive(self) -> None:
        """The kernel's constants and flags for the settings in use."""
        cfg = self.cfg
        g = cfg.prediction_discount
        k = np.zeros(len(blocks.RLNN_K))
        k[blocks.RLNN_K.one_minus_g] = 1.0 - g
        k[blocks.RLNN_K.g] = g
        k[blocks.RLNN_K.lambda_critic] = cfg.discount * cfg.trace_decay
        k[blocks.RLNN_K.lambda_actor] = cfg.trace_decay
        k[blocks.RLNN_K.discount] = cfg.discount
        k[blocks.RLNN_K.critic_gain] = cfg.critic_gain
        k[blocks.RLNN_K.resume] = cfg.resume_factor * cfg.preset_error
        k[blocks.RLNN_K.preset] = cfg.preset_error
        k[blocks.RLNN_K.alpha] = self.error_alpha
        k[blocks.RLNN_K.one_minus_alpha] = 1.0 - self.error_alpha
        k[blocks.RLNN_K.rate_min] = cfg.learning_rate_min
        k[blocks.RLNN_K.rate_max] = cfg.learning_rate_max
        k[blocks.RLNN_K.half] = 10.0 * cfg.preset_error
        hi = cfg.distrust_factor * cfg.preset_error
        k[blocks.RLNN_K.distrust] = hi
        k[blocks.RLNN_K.trust_span] = hi - cfg.preset_error
        k[blocks.RLNN_K.output_keep] = kept_per_period(self.period_s, cfg.assist_decay_s)
        self._k = k
        self._flags = (
            (kernels.F_LEARNING if cfg.learning else 0)
            | (kernels.F_ADAPTIVE if cfg.adaptive_learning_rate else 0)
            | (kernels.F_REINFORCED if cfg.role == Role.ASSIST else 0)
        )
        ri = np.zeros(len(blocks.RLNN_I), dtype=np.int64)
        ri[blocks.RLNN_I.flags] = self._flags
        ri[blocks.RLNN_I.turn] = cfg.turn_steps
        ri[blocks.RLNN_I.snapshot] = cfg.snapshot_steps
        ri[blocks.RLNN_I.adaptive] = cfg.adaptive_learning_rate
        self._ri = ri

    @property
    def kernel_fixed(self) -> tuple[np.ndarray, ...]:
        """``core.command_kernels.command_period``'s arguments of the networks: the
        actor's and the critic's blocks, the input buffer, the work space, the
        constants and the integer settings."""
        return self.actor, self.critic, self._xb, self.scratch, self._k, self._ri

    def _make_views(self) -> None:
        """(Re)build every view of the buffers."""
        h, i = self.cfg.hidden_units, N_INPUTS
        net = blocks.NET
        self._v_wa, self._v_ta = self.actor[:, net.weights], self.actor[:, net.traces]
        self._v_wc, self._v_tc = self.critic[:, net.weights], self.critic[:, net.traces]
        self._v_good_wa, self._v_good_wc = self.actor[:, net.good], self.critic[:, net.good]
        self._v_wa1, self._v_wa2 = _layers(self._v_wa, h, i + 1)
        self._v_wc1, self._v_wc2 = _layers(self._v_wc, h, i + 2)
        self._v_trace_a1, self._v_trace_a2 = _layers(self._v_ta, h, i + 1)
        self._v_trace_c1, self._v_trace_c2 = _layers(self._v_tc, h, i + 2)
        self._v_x_in = self._xb[:, :N_INPUTS]

    def __getstate__(self) -> dict[str, object]:
        return {k: v for k, v in self.__dict__.items() if k[:3] != "_v_"}

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        self._make_views()

    @property
    def good_wa(self) -> np.ndarray:
        """The actor's last good weights, packed (n, parameters)."""
        return self._v_good_wa

    @property
    def good_wc(self) -> np.ndarray:
        """The critic's last good weights, packed (n, parameters)."""
        return self._v_good_wc

    # The weights, traces and last gradient: views into the buffers. Assigning one
    # copies the values in (the buffers stay the ones the per-period work uses).
    @property
    def wa1(self) -> np.ndarray:
        """Actor hidden layer, (n, hidden, N_INPUTS + 1)."""
        return self._v_wa1

    @wa1.setter
    def wa1(self, value: np.ndarray) -> None:
        self._v_wa1[...] = value

    @property
    def wa2(self) -> np.ndarray:
        """Actor output layer, (n, hidden + 1)."""
        return self._v_wa2

    @wa2.setter
    def wa2(self, value: np.ndarray) -> None:
        self._v_wa2[...] = value

    @property
    def wc1(self) -> np.ndarray:
        """Critic hidden layer, (n, hidden, N_INPUTS + 2)."""
        return self._v_wc1

    @wc1.setter
    def wc1(self, value: np.ndarray) -> None:
        self._v_wc1[...] = value

    @property
    def wc2(self) -> np.ndarray:
        """Critic output layer, (n, hidden + 1)."""
        return self._v_wc2

    @wc2.setter
    def wc2(self, value: np.ndarray) -> None:
        self._v_wc2[...] = value

    @property
    def trace_a1(self) -> np.ndarray:
        return self._v_trace_a1

    @trace_a1.setter
    def trace_a1(self, value: np.ndarray) -> None:
        self._v_trace_a1[...] = value

    @property
    def trace_a2(self) -> np.ndarray:
        return self._v_trace_a2

    @trace_a2.setter
    def trace_a2(self, value: np.ndarray) -> None:
        self._v_trace_a2[...] = value

    @property
    def trace_c1(self) -> np.ndarray:
        """The critic's trace, kept one period ahead: the one the next update uses."""
        return self._v_trace_c1

    @trace_c1.setter
    def trace_c1(self, value: np.ndarray) -> None:
        self._v_trace_c1[...] = value

    @property
    def trace_c2(self) -> np.ndarray:
        return self._v_trace_c2

    @trace_c2.setter
    def trace_c2(self, value: np.ndarray) -> None:
        self._v_trace_c2[...] = value

    def _alloc_state(self) -> None:
        self._v_ta[...] = 0.0
        self._v_tc[...] = 0.0
        self._rows[...] = 0.0
        self.error = np.nan
        self.learning_rate = self.cfg.learning_rate
        self._bool_rows[...] = False

    def check_learning(self, cfg: RLNNConfig) -> None:
        """A ValueError unless ``cfg`` differs from the settings in use only in what
        can change during a session: the learning rate, manual or self-adaptive, its
        bounds, the preset error (the networks' shape and the rest are fixed)."""
        if cfg.hidden_units != self.cfg.hidden_units:
            raise ValueError("the hidden-unit count is chosen before a session starts")
        if replace(cfg, **{k: getattr(self.cfg, k) for k in LEARNING_FIELDS}) != self.cfg:
            raise ValueError(
                "during a session only the learning rate, its mode, Min, Max and the "
                "preset error change"
            )

    def set_learning(self, cfg: RLNNConfig) -> None:
        """New learning settings (``check_learning``), from the next period."""
        self.check_learning(cfg)
        self.cfg = cfg
        self._derive()
        if not cfg.adaptive_learning_rate:
            self.learning_rate = cfg.learning_rate

    # -- weights --------------------------------------------------------------
    def weights(self) -> dict[str, np.ndarray]:
        return {
            "wa1": self.wa1.copy(),
            "wa2": self.wa2.copy(),
            "wc1": self.wc1.copy(),
            "wc2": self.wc2.copy(),
        }

    def snapshot(self, mask: np.ndarray | None = None) -> None:
        """Keep the weights as the good ones: every finger's, or those in ``mask``."""
        if mask is None:
            self._v_good_wa[...] = self._v_wa
            self._v_good_wc[...] = self._v_wc
        else:
            self._v_good_wa[mask] = self._v_wa[mask]
            self._v_good_wc[mask] = self._v_wc[mask]

    def good_weights(self) -> dict[str, np.ndarray]:
        """The last good weights (copies), named as ``weights`` names them."""
        h, i = self.cfg.hidden_units, N_INPUTS
        wa1, wa2 = _layers(self._v_good_wa, h, i + 1)
        wc1, wc2 = _layers(self._v_good_wc, h, i + 2)
        return {"wa1": wa1.copy(), "wa2": wa2.copy(), "wc1": wc1.copy(), "wc2": wc2.copy()}

    def restore(self, mask: np.ndarray) -> None:
        """Put back the last good weights of the fingers in ``mask`` and clear their
        traces (``core.command_kernels.rlnn_restore``)."""
        cmd.rlnn_restore(
            np.asarray(mask, dtype=bool), self.actor, self.critic, self._bool_rows, self._rows
        )

    def save(self, path: str | Path, meta: dict[str, str] | None = None) -> None:
        arrays = self.weights()
        extra = {k: np.array(v) for k, v in (meta or {}).items()}
        np.savez(
            path,
            format=np.array(WEIGHT_FORMAT),
            hidden=np.array(self.cfg.hidden_units),
            role=np.array(str(self.cfg.role)),
            **arrays,
            **extra,
        )

    def to_bytes(self, meta: dict[str, str] | None = None) -> bytes:
        """The ``.npz`` file ``save`` writes, as bytes (for a recording's attachment)."""
        buffer = io.BytesIO()
        self.save(buffer, meta)  # type: ignore[arg-type]
        return buffer.getvalue()

    def set_weights(self, weights: Mapping[str, object]) -> None:
        """Use these weights (five fingers, repeated over a batch, or all ``n``), once
        ``check_weights`` passes them; nothing changes if it does not."""
        arrays = check_weights(weights, self.cfg.hidden_units, self.n)
        fingers = len(arrays["wa1"])
        for name, arr in arrays.items():
            getattr(self, name)[...] = np.tile(arr, (self.n // fingers,) + (1,) * (arr.ndim - 1))
        self._alloc_state()
        self.snapshot()
        self.initial = self.weights()

    def load(self, source: str | Path | IO[bytes]) -> None:
        """Load weights saved by ``save`` (``read_weights``): five fingers (repeated over
        a batch) or all ``n``. A bad file changes nothing."""
        arrays = read_weights(source, self.cfg.hidden_units, role=self.cfg.role)
        try:
            self.set_weights(arrays)
        except WeightsFileError as exc:
            raise WeightsFileError(f"weights file {_where(source)}: {exc}") from None

    # -- forward --------------------------------------------------------------
    @property
    def input_buffer(self) -> np.ndarray:
        """(n, N_INPUTS) view the caller may fill with the actor's inputs and pass to
        ``step`` (saves a copy)."""
        return self._v_x_in

    # -- one period -----------------------------------------------------------
    def step(
        self, x: np.ndarray, outcome: np.ndarray, reinforcement: np.ndarray | None = None
    ) -> np.ndarray:
        """Learn from ``outcome`` (in the ``estimate`` role the force measured now, /
        scale; in the ``assist`` role the force that was needed) and estimate anew.

        ``x`` is (n, N_INPUTS) (it may be ``input_buffer``); ``reinforcement`` is the
        ``assist`` role's cost of this period (default: zero). Returns the new output
        ``u`` (n,). One call of ``core.command_kernels.rlnn_period`` does the work (the
        controller's period runs the same functions, ``command_period``).
        """
        if x is not self._v_x_in:
            self._v_x_in[...] = x
        self._period(
            self.steps,
            self._xb,
            np.asarray(outcome, dtype=float),
            np.zeros(self.n) if reinforcement is None else np.asarray(reinforcement, float),
            self._rows,
            self._bool_rows,
            self.actor,
            self.critic,
            self._k,
            self._ri,
            self.scratch,
            np.empty((len(blocks.RLNN_OUT), self.n)),
            np.empty(self.n, dtype=bool),
        )
        self.steps += 1
        return self.u.copy()

    def share_rows(self, rows: np.ndarray, bool_rows: np.ndarray) -> None:
        """Keep the state in these blocks from now on (their values are the state's)."""
        self._rows = own_or_given(rows, len(self.FIELDS), self.n)
        self._bool_rows = own_or_given(bool_rows, len(self.BOOL_FIELDS), self.n, bool)

    def counted(self, steps: int) -> None:
        """A controller's period ran (``core.command_kernels.command_period``, which
        updated this network's state in place): ``steps`` periods so far."""
        self.steps = steps

    def finite_fingers(self) -> np.ndarray:
        """Per finger: are its weights, ``u`` and ``J`` all finite?"""
        out = np.empty(self.n, dtype=bool)
        cmd.finite_fingers(self.actor, self.critic, self._rows, out)
        return out

    def all_finite(self) -> bool:
        """Are all weights, ``u`` and ``J`` finite?"""
        return bool(self.finite_fingers().all())
