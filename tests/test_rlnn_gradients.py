"""A finite-difference check of the RLNN's learning: one period's actor and critic
updates against the formulas (``core.rlnn``'s docstring) with every gradient taken by
central differences of a forward pass written here from the paper's equations."""

from __future__ import annotations

import numpy as np
import pytest

from amadeo_console.core.rlnn import N_INPUTS, RLNN, RLNNConfig, Role

H = 4
EPS = 1e-6


def sigma(q: np.ndarray | float) -> np.ndarray | float:
    """The bipolar sigmoid (1 - e^-q) / (1 + e^-q) (the paper's eq. 15)."""
    return (1.0 - np.exp(-q)) / (1.0 + np.exp(-q))


def actor(w: dict[str, np.ndarray], x: np.ndarray) -> float:
    hidden = sigma(w["wa1"] @ np.append(x, 1.0))
    return float(sigma(w["wa2"][:H] @ hidden + w["wa2"][H]))


def critic(w: dict[str, np.ndarray], x: np.ndarray, u: float) -> float:
    hidden = sigma(w["wc1"] @ np.concatenate([x, [u, 1.0]]))
    return float(w["wc2"][:H] @ hidden + w["wc2"][H])


def gradient(fn, w: dict[str, np.ndarray], names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """d fn(w) / d w for the arrays ``names``, by central differences."""
    out = {}
    for name in names:
        g = np.zeros_like(w[name])
        for idx in np.ndindex(w[name].shape):
            plus = {k: v.copy() for k, v in w.items()}
            minus = {k: v.copy() for k, v in w.items()}
            plus[name][idx] += EPS
            minus[name][idx] -= EPS
            g[idx] = (fn(plus) - fn(minus)) / (2 * EPS)
        out[name] = g
    return out


@pytest.mark.parametrize("role", [Role.ESTIMATE, Role.ASSIST])
def test_one_period_updates_both_networks_along_their_gradients(role: Role) -> None:
    cfg = RLNNConfig(
        role=role, hidden_units=H, learning_rate=0.5, critic_gain=0.3, assist_decay_s=0.5
    )
    rng = np.random.default_rng(7)
    net = RLNN(cfg, 1, 0.01, rng)
    shapes = {"wa1": (H, N_INPUTS + 1), "wa2": (H + 1,), "wc1": (H, N_INPUTS + 2), "wc2": (H + 1,)}
    w = {k: rng.uniform(-0.8, 0.8, s) for k, s in shapes.items()}
    net.set_weights({k: v[None] for k, v in w.items()})
    x1, x2 = rng.uniform(-1, 1, N_INPUTS), rng.uniform(-1, 1, N_INPUTS)
    o2, r2 = 0.7, 0.42  # a large miss: no convergence, learning on
    net.step(x1[None], np.array([0.1]), np.array([0.3]))  # no previous period: no update
    assert all(np.array_equal(v[0], w[k]) for k, v in net.weights().items())
    net.step(x2[None], np.array([o2]), np.array([r2]))
    new = {k: v[0] for k, v in net.weights().items()}

    g, gamma, lr = cfg.prediction_discount, cfg.discount, cfg.learning_rate
    u1, u2 = actor(w, x1), actor(w, x2)
    j1, j2 = critic(w, x1, u1), critic(w, x2, u2)
    delta = (1 - g) * o2 + g * u2 - u1
    cost = r2 if role == Role.ASSIST else (o2 - u1) ** 2
    critic_error = j1 - cost - gamma * j2
    dj_du = (critic(w, x2, u2 + EPS) - critic(w, x2, u2 - EPS)) / (2 * EPS)
    trace_a = gradient(lambda v: actor(v, x1), w, ("wa1", "wa2"))  # the trace: grad u(t-1)
    grad_a = gradient(lambda v: actor(v, x2), w, ("wa1", "wa2"))
    trace_c = gradient(lambda v: critic(v, x1, u1), w, ("wc1", "wc2"))
    # The assist role's force-reducing term: its output layer fades by 1 - dt / tau.
    fade = {"wa1": 1.0, "wa2": 1.0 - 0.01 / cfg.assist_decay_s if role == Role.ASSIST else 1.0}
    for name in ("wa1", "wa2"):
        step = lr * delta * trace_a[name] - lr * cfg.critic_gain * j2 * dj_du * grad_a[name]
        want = (w[name] + step) * fade[name]
        np.testing.assert_allclose(new[name], want, rtol=0, atol=1e-8, err_msg=name)
        assert not np.allclose(new[name], w[name])
    for name in ("wc1", "wc2"):
        want = w[name] - lr * critic_error * trace_c[name]
        np.testing.assert_allclose(new[name], want, rtol=0, atol=1e-8, err_msg=name)
        assert not np.allclose(new[name], w[name])
