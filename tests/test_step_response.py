"""The paper's Fig. 8 on the emulator: PID alone vs RLNN+PID on a 10 N force step."""

from __future__ import annotations

import numpy as np
import pytest

from amadeo_console.core.controllers import ControllerConfig
from amadeo_console.tui.experiments import TrainConfig, step_metrics, step_response, train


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
    """RLNN+PID has no overshoot; neither has the PID with the governor and hold rule
    alone (``pid+shared``), nor RLNN+PID with its estimate replaced by the measured
    force: the governor removes the overshoot, not the network."""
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
    for name in ("pid+shared", "rlnn+persistence"):
        ablation = result.ablations[name]
        assert ablation.overshoot_pct <= 1.0, name
        assert ablation.rise_time_s <= 1.5 * pid.rise_time_s, name


def test_training_stops_on_the_median_of_its_last_epochs_not_on_one() -> None:
    """Every epoch's error is below a preset of 0.9, yet training runs until the
    window of 4 epochs is full; each epoch's smoothed error is the median of the
    last 4 errors (of all of them before there are 4)."""
    from amadeo_console.core.rlnn import RLNNConfig

    config = ControllerConfig(rlnn=RLNNConfig(preset_error=0.9))
    res = train(config, TrainConfig(max_epochs=20, epoch_s=0.5, stop_window=4, seed=2))
    errors = [log.error for log in res.logs]
    assert res.reached_preset and len(res.logs) == 4 and max(errors) < 0.9
    for k, log in enumerate(res.logs):
        assert log.smoothed_error == float(np.median(errors[max(0, k - 3) : k + 1]))
    strict = train(
        ControllerConfig(rlnn=RLNNConfig(preset_error=1e-9)),
        TrainConfig(max_epochs=6, epoch_s=0.5, stop_window=4, seed=2),
    )
    assert not strict.reached_preset and len(strict.logs) == 6
