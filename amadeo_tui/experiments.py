"""The paper's force-control experiments on the emulator: offline training (Figs. 5-6)
and the step response of PID alone vs RLNN+PID (Fig. 8).

Both drive the finger slides against an *isometric* finger: a hand that holds its
fingers still at mid-travel with a stiffness of 2 N/mm, so the robot's force turns into
interaction force. The robot-force target is the controller's reference.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from amadeo_console.core.controllers import Controller, ControllerConfig, ControllerKind
from amadeo_console.core.protocol import N_FINGERS
from amadeo_console.core.safety import SafetyStage
from amadeo_console.core.variants import Variant
from amadeo_console.emulator.patient import PatientParams
from amadeo_console.emulator.robot import Emulator

HOLD_POSITION_MM = 50.0


def isometric_patient() -> PatientParams:
    """A finger held still at 50 mm: stiff (2 N/mm), strong, no tremor or effort."""

    def five(v: float) -> tuple[float, ...]:
        return (float(v),) * N_FINGERS

    return PatientParams(
        name="isometric",
        strength_n=five(40.0),
        effort_n=five(0.0),
        gain_n_per_mm=five(2.0),
        damping_n_s_per_mm=five(0.02),
        reaction_delay_s=five(0.0),
        active_rom_min_mm=five(0.0),
        active_rom_max_mm=five(100.0),
        passive_stiffness_n_per_mm=five(0.0),
        rest_position_mm=five(HOLD_POSITION_MM),
        spasticity_n_s_per_mm=five(0.0),
        spastic_threshold_mm_s=five(20.0),
        tremor_amplitude_n=five(0.0),
        tremor_frequency_hz=five(5.0),
        fatigue_per_j=five(0.0),
        recovery_s=five(60.0),
        initial_fatigue=five(0.0),
        slacking_per_n=five(0.0),
        slacking_s=five(10.0),
    )


def hold_still(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    shape = np.shape(t)
    return np.full(shape, HOLD_POSITION_MM), np.zeros(shape)


class ForceRig:
    """A controller driving the emulator with force targets instead of the AAN."""

    def __init__(self, config: ControllerConfig, seed: int, period_s: float = 0.01) -> None:
        self.emulator = Emulator(
            [isometric_patient()],
            hold_still,
            seed=seed,
            period_s=period_s,
            initial_position_mm=HOLD_POSITION_MM,
        )
        self.controller = Controller(config, 1, period_s, np.random.default_rng(seed))
        self.safety = SafetyStage(config.safety, 1, period_s)
        self.period_s = period_s
        self.t = 0.0

    def run(self, targets: np.ndarray, on_step: Callable[[int], None] | None = None) -> np.ndarray:
        """Apply one target (N, all fingers) per period; return the force each finger
        received from its slide (N, shape (len(targets), 5))."""
        em, ctrl = self.emulator, self.controller
        out = np.empty((len(targets), N_FINGERS))
        for k, target in enumerate(targets):
            position, force = em.measured()
            out[k] = -force
            (mode, flags, setpoint, speed), _ = ctrl.command(
                self.t, position, force, self.safety, force_target=np.full(N_FINGERS, target)
            )
            em.receive(mode, flags, setpoint, speed)
            em.advance()
            self.t += self.period_s
            if on_step is not None:
                on_step(k)
        return out


# -- training (Figs. 5 and 6) ----------------------------------------------------


@dataclass(frozen=True)
class TrainConfig:
    max_epochs: int = 1000
    epoch_s: float = 2.0
    target_max_n: float = 10.0
    """Targets are drawn uniformly in [-1, 1] times this, N."""
    hold_s: tuple[float, float] = (0.2, 1.0)
    """Each target is held for a random time in this range, s."""
    settle_s: float = 0.1
    """The training error skips this long after each target switch (unforeseeable), s."""
    stop_window: int = 10
    """Training stops when the median error of this many last epochs is below the
    preset error (one lucky epoch is not convergence: epoch errors scatter by 2x)."""
    seed: int = 1

    def __post_init__(self) -> None:
        if self.max_epochs < 1:
            raise ValueError("max_epochs must be >= 1")
        if not self.epoch_s > 0 or not self.target_max_n > 0:
            raise ValueError("epoch_s and target_max_n must be > 0")
        if not 0 < self.hold_s[0] <= self.hold_s[1]:
            raise ValueError("hold_s needs 0 < min <= max")
        if self.stop_window < 1:
            raise ValueError("stop_window must be >= 1")


@dataclass(frozen=True)
class EpochLog:
    epoch: int
    error: float
    """Mean squared prediction error (the preset error's units) on settled samples."""
    reward_difference: float
    """Change of the critic's mean value J from the previous epoch."""
    policy_difference: float
    """RMS change of the actor's weights over the epoch."""
    smoothed_error: float
    """The median error of the last ``TrainConfig.stop_window`` epochs (of all so far
    before there are that many): what the stopping criterion reads."""


@dataclass(frozen=True)
class TrainResult:
    logs: list[EpochLog]
    reached_preset: bool
    rig: ForceRig


def random_targets(
    rng: np.random.Generator, n_steps: int, period_s: float, cfg: TrainConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Piecewise-constant targets in [-max, max] and a mask of settled samples."""
    targets = np.empty(n_steps)
    settled = np.empty(n_steps, dtype=bool)
    k = 0
    while k < n_steps:
        hold = min(max(1, round(rng.uniform(*cfg.hold_s) / period_s)), n_steps - k)
        targets[k : k + hold] = rng.uniform(-1.0, 1.0) * cfg.target_max_n
        settled[k : k + hold] = np.arange(hold) * period_s >= cfg.settle_s
        k += hold
    return targets, settled


def train(
    config: ControllerConfig,
    tcfg: TrainConfig,
    on_epoch: Callable[[EpochLog], None] | None = None,
) -> TrainResult:
    """Pre-train the RLNN on the emulator until the median error of the last
    ``stop_window`` epochs is below the preset error, or max epochs."""
    if config.kind != ControllerKind.RLNN:
        config = replace(config, kind=ControllerKind.RLNN)
    rig = ForceRig(config, tcfg.seed)
    rl = rig.controller.rlnn
    assert rl is not None
    rng = np.random.default_rng(tcfg.seed + 1)
    n = max(1, round(tcfg.epoch_s / rig.period_s))
    logs: list[EpochLog] = []
    prev_j = None
    reached = False
    for epoch in range(1, tcfg.max_epochs + 1):
        targets, settled = random_targets(rng, n, rig.period_s, tcfg)
        before = rl.weights()
        costs = np.empty(n)
        values = np.empty(n)

        def record(k: int) -> None:
            costs[k] = float(np.mean(rl.miss * rl.miss))  # noqa: B023
            values[k] = float(np.mean(rl.j))  # noqa: B023

        rig.run(targets, record)
        after = rl.weights()
        change = np.sqrt(
            np.mean(np.concatenate([(after[k] - before[k]).ravel() for k in ("wa1", "wa2")]) ** 2)
        )
        mean_j = float(values.mean())
        error = float(costs[settled].mean()) if settled.any() else float(costs.mean())
        recent = [e.error for e in logs[-(tcfg.stop_window - 1) :]] if tcfg.stop_window > 1 else []
        log = EpochLog(
            epoch=epoch,
            error=error,
            reward_difference=0.0 if prev_j is None else abs(mean_j - prev_j),
            policy_difference=float(change),
            smoothed_error=float(np.median([*recent, error])),
        )
        prev_j = mean_j
        logs.append(log)
        if on_epoch is not None:
            on_epoch(log)
        if epoch >= tcfg.stop_window and log.smoothed_error < config.rlnn.preset_error:
            reached = True
            break
    return TrainResult(logs, reached, rig)


# -- step response (Fig. 8) ------------------------------------------------------


@dataclass(frozen=True)
class StepMetrics:
    rise_time_s: float
    """10 % to 90 % of the steady state, s."""
    overshoot_pct: float
    """Peak above the steady state, % of the steady state."""
    settling_time_s: float
    """Until the response stays within 2 % of the steady state, s."""
    final_n: float
    """Steady state: the mean of the last fifth of the record, N."""


@dataclass(frozen=True)
class StepResult:
    time_s: np.ndarray
    target_n: np.ndarray
    pid_n: np.ndarray
    rlnn_n: np.ndarray
    pid: StepMetrics
    rlnn: StepMetrics
    ablations: dict[str, StepMetrics]
    """What the mechanisms do apart (``core.variants``): ``pid+shared`` (the PID with
    the governor and the hold rule ``rlnn`` has) and ``rlnn+persistence`` (the trained
    RLNN with its estimate replaced by the measured force)."""


STEP_ABLATIONS = ("pid+shared", "rlnn+persistence")


SMOOTH_SAMPLES = 5
"""The response is read through a centred moving average this long (50 ms at 100 Hz),
so single sensor-noise samples do not count as overshoot."""


def step_metrics(time_s: np.ndarray, response: np.ndarray, step_at_s: float) -> StepMetrics:
    """Rise time (10-90 %), overshoot and 2 % settling time, all against the steady
    state (the mean of the last fifth of the record), as in textbook step analysis."""
    after = time_s >= step_at_s - 1e-9
    t = time_s[after] - step_at_s
    kernel = np.ones(SMOOTH_SAMPLES) / SMOOTH_SAMPLES
    smooth = np.convolve(np.pad(response, SMOOTH_SAMPLES // 2, mode="edge"), kernel, "valid")
    y = smooth[after]
    final = float(y[-max(1, len(y) // 5) :].mean())

    def first(level: float) -> float:
        hit = np.flatnonzero(y >= level)
        return float(t[hit[0]]) if hit.size else float("nan")

    rise = first(0.9 * final) - first(0.1 * final)
    overshoot = max(0.0, (float(y.max()) - final) / final * 100.0)
    outside = np.flatnonzero(np.abs(y - final) > 0.02 * abs(final))
    settle = 0.0 if outside.size == 0 else float(t[min(outside[-1] + 1, len(t) - 1)])
    return StepMetrics(rise, overshoot, settle, final)


def step_response(
    rlnn_weights: dict[str, np.ndarray] | None,
    config: ControllerConfig,
    *,
    target_n: float = 10.0,
    step_at_s: float = 0.5,
    duration_s: float = 5.0,
    seed: int = 1,
) -> StepResult:
    """PID alone vs RLNN+PID on a force step, and the ablations (``STEP_ABLATIONS``);
    curves are the mean over the five fingers.

    ``rlnn_weights`` are trained weights (``train``); the RLNN keeps learning online.
    """
    period = 0.01
    n = round(duration_s / period)
    time_s = np.arange(n) * period
    targets = np.where(time_s >= step_at_s - 1e-9, target_n, 0.0)
    curves = {}
    for name in ("pid", "rlnn", *STEP_ABLATIONS):
        rig = ForceRig(Variant.parse(name).apply(config), seed)
        rl = rig.controller.rlnn
        if rl is not None and rlnn_weights is not None:
            rl.set_weights(rlnn_weights)
        curves[name] = rig.run(targets).mean(axis=1)
    pid, rlnn = curves["pid"], curves["rlnn"]
    return StepResult(
        time_s,
        targets,
        pid,
        rlnn,
        step_metrics(time_s, pid, step_at_s),
        step_metrics(time_s, rlnn, step_at_s),
        {name: step_metrics(time_s, curves[name], step_at_s) for name in STEP_ABLATIONS},
    )
