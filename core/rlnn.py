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
  5e-5 is an RMS error of 0.14 N at the default 20 N scale).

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

The weights of the last step on which every value was finite are kept; a finger whose
networks produce a NaN or infinity is restored from them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

N_INPUTS = 7
"""Actor inputs: position, velocity, force, force change, tracking error, target
velocity, last setpoint offset (each normalised to about -1..1)."""

WEIGHT_FORMAT = 1


class WeightsFileError(ValueError):
    """A weights file that cannot be read or does not fit the networks."""


@dataclass(frozen=True)
class RLNNConfig:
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
        if not 0.0 < self.learning_rate_min <= self.learning_rate_max:
            raise ValueError("need 0 < learning_rate_min <= learning_rate_max")
        if not self.learning_rate > 0:
            raise ValueError("learning_rate must be > 0")
        if not self.preset_error > 0:
            raise ValueError("preset_error must be > 0")
        if not self.distrust_factor > 1.0:
            raise ValueError("distrust_factor must be > 1")
        if not 0.0 <= self.prediction_discount < 1.0:
            raise ValueError("prediction_discount must be in [0, 1)")
        if not (0.0 <= self.trace_decay <= 1.0 and 0.0 <= self.discount < 1.0):
            raise ValueError("need 0 <= trace_decay <= 1 and 0 <= discount < 1")
        if self.turn_steps < 0:
            raise ValueError("turn_steps must be >= 0")


def bipolar_sigmoid(q: np.ndarray) -> np.ndarray:
    """(1 - e^-q) / (1 + e^-q), the paper's eq. 15 (equal to tanh(q / 2))."""
    return np.tanh(0.5 * q)


class RLNN:
    """``n`` fingers' actor and critic networks."""

    def __init__(self, cfg: RLNNConfig, n: int, period_s: float, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.n = n
        h, i = cfg.hidden_units, N_INPUTS
        r = cfg.init_range
        self.wa1 = rng.uniform(-r, r, (n, h, i + 1))
        self.wa2 = rng.uniform(-r, r, (n, h + 1))
        self.wc1 = rng.uniform(-r, r, (n, h, i + 2))
        self.wc2 = rng.uniform(-r, r, (n, h + 1))
        self._alloc_state()
        self.error_alpha = min(1.0, period_s / cfg.error_window_s)
        self.steps = 0
        self.snapshot()
        self.initial = self.weights()

    def _alloc_state(self) -> None:
        n = self.n
        self.trace_a1 = np.zeros_like(self.wa1)
        self.trace_a2 = np.zeros_like(self.wa2)
        self.trace_c1 = np.zeros_like(self.wc1)
        self.trace_c2 = np.zeros_like(self.wc2)
        self.u = np.zeros(n)
        self.j = np.zeros(n)
        self.grad_c1 = np.zeros_like(self.wc1)
        self.grad_c2 = np.zeros_like(self.wc2)
        self.have_prev = np.zeros(n, dtype=bool)
        self.td_error = np.zeros(n)
        self.miss = np.zeros(n)
        self.critic_error = np.zeros(n)
        self.error = np.full(n, np.nan)
        self.converged = np.zeros(n, dtype=bool)
        self.learning_rate = np.full(n, self.cfg.learning_rate)

    # -- weights --------------------------------------------------------------
    def weights(self) -> dict[str, np.ndarray]:
        return {
            "wa1": self.wa1.copy(),
            "wa2": self.wa2.copy(),
            "wc1": self.wc1.copy(),
            "wc2": self.wc2.copy(),
        }

    def snapshot(self) -> None:
        self._good = self.weights()

    def restore(self, mask: np.ndarray) -> None:
        """Put back the last good weights of the fingers in ``mask`` and clear their traces."""
        for name, good in self._good.items():
            getattr(self, name)[mask] = good[mask]
        for tr in (self.trace_a1, self.trace_a2, self.trace_c1, self.trace_c2):
            tr[mask] = 0.0
        self.have_prev[mask] = False
        self.u[mask] = 0.0
        self.j[mask] = 0.0

    def save(self, path: str | Path, meta: dict[str, str] | None = None) -> None:
        arrays = self.weights()
        extra = {k: np.array(v) for k, v in (meta or {}).items()}
        np.savez(
            path,
            format=np.array(WEIGHT_FORMAT),
            hidden=np.array(self.cfg.hidden_units),
            **arrays,
            **extra,
        )

    def set_weights(self, weights: dict[str, np.ndarray]) -> None:
        """Use these weights (five fingers, repeated over a batch, or all ``n``)."""
        for name in ("wa1", "wa2", "wc1", "wc2"):
            arr = np.asarray(weights[name], dtype=float)
            mine = getattr(self, name)
            if arr.shape[1:] != mine.shape[1:] or self.n % arr.shape[0] != 0:
                raise WeightsFileError(
                    f"weights of shape {arr.shape} do not fit networks of {mine.shape[1:]}"
                )
            if not np.all(np.isfinite(arr)):
                raise WeightsFileError("weights hold non-finite values")
            mine[...] = np.tile(arr, (self.n // arr.shape[0],) + (1,) * (arr.ndim - 1))
        self._alloc_state()
        self.snapshot()
        self.initial = self.weights()

    def load(self, path: str | Path) -> None:
        """Load weights saved by ``save``: five fingers (repeated over a batch) or all ``n``."""
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: np.asarray(data[k], dtype=float) for k in ("wa1", "wa2", "wc1", "wc2")}
        except (OSError, ValueError, KeyError, EOFError) as exc:
            raise WeightsFileError(f"cannot read weights file {path}: {exc}") from None
        try:
            self.set_weights(arrays)
        except WeightsFileError as exc:
            raise WeightsFileError(f"weights file {path}: {exc}") from None

    # -- forward --------------------------------------------------------------
    def _actor(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        xb = np.concatenate([x, np.ones((self.n, 1))], axis=1)
        g = bipolar_sigmoid(np.einsum("nhi,ni->nh", self.wa1, xb))
        gb = np.concatenate([g, np.ones((self.n, 1))], axis=1)
        u = bipolar_sigmoid(np.einsum("nh,nh->n", self.wa2, gb))
        du = 0.5 * (1.0 - u * u)
        grad2 = du[:, None] * gb
        dq = du[:, None] * self.wa2[:, :-1] * 0.5 * (1.0 - g * g)
        grad1 = dq[:, :, None] * xb[:, None, :]
        return u, grad1, grad2

    def _critic(
        self, x: np.ndarray, u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        cb = np.concatenate([x, u[:, None], np.ones((self.n, 1))], axis=1)
        p = bipolar_sigmoid(np.einsum("nhi,ni->nh", self.wc1, cb))
        pb = np.concatenate([p, np.ones((self.n, 1))], axis=1)
        j = np.einsum("nh,nh->n", self.wc2, pb)
        dp = self.wc2[:, :-1] * 0.5 * (1.0 - p * p)
        grad1 = dp[:, :, None] * cb[:, None, :]
        dj_du = np.einsum("nh,nh->n", dp, self.wc1[:, :, N_INPUTS])
        return j, grad1, pb, dj_du

    # -- one period -----------------------------------------------------------
    def step(self, x: np.ndarray, outcome: np.ndarray) -> np.ndarray:
        """Learn from ``outcome`` (the force measured now, / scale) and estimate anew.

        ``x`` is (n, N_INPUTS). Returns the new output ``u`` (n,).
        """
        cfg = self.cfg
        u, ga1, ga2 = self._actor(x)
        j, gc1, gc2, dj_du = self._critic(x, u)
        g = cfg.prediction_discount
        delta = np.where(self.have_prev, (1.0 - g) * outcome + g * u - self.u, 0.0)
        miss = np.where(self.have_prev, outcome - self.u, 0.0)
        cost = miss * miss
        a = self.error_alpha
        first = self.have_prev & np.isnan(self.error)
        self.error = np.where(first, cost, self.error)
        self.error = np.where(self.have_prev, (1 - a) * self.error + a * cost, self.error)
        if cfg.adaptive_learning_rate:
            half = 10.0 * cfg.preset_error
            e = np.nan_to_num(self.error, nan=1.0)
            frac = e / (e + half)
            self.learning_rate = (
                cfg.learning_rate_min + (cfg.learning_rate_max - cfg.learning_rate_min) * frac
            )
        error = np.nan_to_num(self.error, nan=1.0)
        self.converged = np.where(
            self.converged,
            error <= cfg.resume_factor * cfg.preset_error,
            error < cfg.preset_error,
        )
        learn = self.have_prev & ~self.converged & cfg.learning
        lr = np.where(learn, self.learning_rate, 0.0)
        if cfg.turn_steps:
            critic_turn = (self.steps // cfg.turn_steps) % 2 == 1
            actor_turn = not critic_turn
        else:
            critic_turn = actor_turn = True
        self.critic_error = np.where(self.have_prev, self.j - cost - cfg.discount * j, 0.0)
        if critic_turn:
            lam = cfg.discount * cfg.trace_decay
            self.trace_c1 = lam * self.trace_c1 + self.grad_c1
            self.trace_c2 = lam * self.trace_c2 + self.grad_c2
            k = lr * self.critic_error
            self.wc1 -= k[:, None, None] * self.trace_c1
            self.wc2 -= k[:, None] * self.trace_c2
        if actor_turn:
            k = lr * delta
            adhdp = lr * cfg.critic_gain * j * dj_du
            self.wa1 += k[:, None, None] * self.trace_a1 - adhdp[:, None, None] * ga1
            self.wa2 += k[:, None] * self.trace_a2 - adhdp[:, None] * ga2
        lam = cfg.trace_decay
        self.trace_a1 = lam * self.trace_a1 + ga1
        self.trace_a2 = lam * self.trace_a2 + ga2
        self.grad_c1, self.grad_c2 = gc1, gc2
        self.u, self.j, self.td_error = u, j, delta
        self.miss = miss
        self.have_prev[:] = True
        self.steps += 1
        if self.steps % cfg.snapshot_steps == 0 and self.all_finite():
            self.snapshot()
        return u

    @property
    def trust(self) -> np.ndarray:
        """How far the controller relies on each finger's estimate, 0-1: fully once the
        online error is at the preset, not at all above ``distrust_factor`` times it."""
        cfg = self.cfg
        e = np.nan_to_num(self.error, nan=np.inf)
        hi = cfg.distrust_factor * cfg.preset_error
        return np.clip((hi - e) / (hi - cfg.preset_error), 0.0, 1.0)

    def finite_fingers(self) -> np.ndarray:
        ok = np.isfinite(self.wa1).all(axis=(1, 2)) & np.isfinite(self.wa2).all(axis=1)
        ok &= np.isfinite(self.wc1).all(axis=(1, 2)) & np.isfinite(self.wc2).all(axis=1)
        return ok & np.isfinite(self.u) & np.isfinite(self.j)

    def all_finite(self) -> bool:
        return bool(self.finite_fingers().all())
