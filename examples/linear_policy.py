"""A small assist-as-needed policy, linear in four features of each finger, for
``amadeo run --controller python:examples/linear_policy.py:policy``.

Its four weights come from ``examples/train_policy.py`` (saved in
``linear_policy.json`` beside this file, or the file ``AMADEO_LINEAR_POLICY`` names).
Per finger, from the observation (``amadeo_console.core.policy.OBSERVATION``), the
robot force asked for is::

    w0 * lag + w1 * (v_target - v) / 10 + w2 * direction + w3 * force

``lag`` is the tracking error beyond a 1 mm dead band (mm, toward the target),
``direction`` the target's (+1 grasp, -1 release, 0 at rest) and ``force`` the
finger's own (N). Batched: one call answers every session of a batch.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

WEIGHTS = Path(__file__).with_name("linear_policy.json")
N_WEIGHTS = 4
DEAD_BAND_MM = 1.0


def features(obs: np.ndarray) -> np.ndarray:
    """(..., 5, 6) observations to (..., 5, 4) features."""
    x, v, force, x_ref, v_ref = (obs[..., i] for i in range(5))
    error = x_ref - x
    lag = np.sign(error) * np.maximum(0.0, np.abs(error) - DEAD_BAND_MM)
    direction = np.where(np.abs(v_ref) > 1.0, np.sign(v_ref), 0.0)
    return np.stack([lag, (v_ref - v) / 10.0, direction, force], axis=-1)


class LinearPolicy:
    action = "force"
    batched = True

    def __init__(self, weights: np.ndarray) -> None:
        """``weights``: (4,), or (sessions, 4), a set for each session of a batch."""
        self.weights = np.asarray(weights, dtype=float)
        assert self.weights.shape[-1] == N_WEIGHTS

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        f = features(np.asarray(obs, dtype=float))
        return (f * self.weights[..., None, :]).sum(axis=-1)


def policy() -> LinearPolicy:
    """The factory ``--controller`` calls: the trained weights."""
    path = Path(os.environ.get("AMADEO_LINEAR_POLICY", WEIGHTS))
    return LinearPolicy(np.array(json.loads(path.read_text(encoding="utf-8"))["weights"]))
