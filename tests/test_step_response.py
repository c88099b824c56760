"""The paper's Fig. 8 on the emulator: PID alone vs RLNN+PID on a 10 N force step."""

from __future__ import annotations

import numpy as np
import pytest

from amadeo_tui.experiments import TrainConfig, step_metrics, step_response, train
from core.controllers import ControllerConfig


def test_step_metrics_of_known_curves() -> None:
    t = np.arange(0, 3, 0.01)
    first_order = np.where(t >= 0.5, 1 - np.exp(-(t - 0.5) / 0.1), 0.0)
    m = step_metrics(t, first_order, 0.5)
    assert m.overshoot_pct < 1e-6
    assert abs(m.rise_time_s - 0.1 * np.log(9)) < 0.02  # 2.2 time constants
    assert abs(m.settling_time_s - 0.1 * np.log(50)) < 0.03
    zeta, wn = 0.3, 20.0
    wd = wn * np.sqrt(1 - zeta**2)
    tt = np.clip(t - 0.5, 0, None)
    second = 1 - np.exp(-zeta * wn * tt) * (
        np.cos(wd * tt) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * tt)
    )
    expected = 100 * np.exp(-zeta * np.pi / np.sqrt(1 - zeta**2))
    assert abs(step_metrics(t, second, 0.5).overshoot_pct - expected) < 2.0


@pytest.mark.slow
def test_rlnn_removes_the_pids_overshoot() -> None:
    config = ControllerConfig()
    trained = train(config, TrainConfig(max_epochs=150, seed=1))
    assert trained.logs[-1].error < 0.05 * trained.logs[0].error  # it learned
    rl = trained.rig.controller.rlnn
    assert rl is not None
    result = step_response(rl.weights(), config, seed=1)
    pid, rlnn = result.pid, result.rlnn
    print(f"\nPID alone: {pid}\nRLNN+PID:  {rlnn}")
    assert pid.overshoot_pct > 10.0  # PID alone overshoots, as in the paper
    assert rlnn.overshoot_pct <= 1.0  # issue 2
    assert rlnn.overshoot_pct < pid.overshoot_pct / 10
    assert rlnn.rise_time_s <= 1.5 * pid.rise_time_s  # the stretch goal
    assert abs(rlnn.final_n - 10.0) < 0.2 and abs(pid.final_n - 10.0) < 0.2
