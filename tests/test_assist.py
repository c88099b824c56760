"""The RLNN's ``assist`` role: the network learns an assistive force along the exercise.

The learning test compares the network with its own ablations on a patient whose need
varies along the range, paired over seeds: it fails for a network that learns nothing
(frozen: it adds no force) and for one that learns only a constant (zero weights: only
the output bias can learn, the force cannot depend on where the exercise is)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from amadeo_console.core import blocks, kernels
from amadeo_console.core.controllers import Controller, ControllerConfig
from amadeo_console.core.rlnn import RLNN, RLNNConfig, Role, WeightsFileError
from amadeo_console.core.safety import SafetyStage
from amadeo_console.core.variants import Variant
from amadeo_console.tui.compare import MEASURES, compare

EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "patients"
TRACKING = [m.name for m in MEASURES].index("tracking RMS")


def test_the_learned_force_tracks_better_than_its_ablations() -> None:
    """End-range weakness, 6 paired seeds of 60 s: the learning network's tracking RMS
    (the mean of the fingers') is at least 10 % below its frozen and its zero-weight
    ablation's, the paired 95 % interval of each difference above zero."""
    learning = Variant.parse("rlnn+assist")
    ablations = [Variant.parse(s) for s in ("rlnn+assist+frozen", "rlnn+assist+zero")]
    patient = str(EXAMPLES / "end_range_weak.toml")
    result = compare([patient], ablations, learning, seeds=6, duration_s=60.0)
    base = result.interval("end_range_weak", learning.name, TRACKING).mean
    for ablation in ablations:
        diff = result.difference("end_range_weak", ablation.name, TRACKING)
        assert diff.low > 0.0, ablation.name
        assert diff.mean >= 0.1 * (base + diff.mean), ablation.name


def constants() -> np.ndarray:
    cfg = Variant.parse("rlnn+assist").apply(ControllerConfig())
    return Controller(cfg, 1, 0.01, np.random.default_rng(0))._k  # noqa: SLF001


@pytest.mark.parametrize("error", [-9.0, -2.5, 0.0, 1.0, 2.5, 7.0])
def test_the_reinforcement_signals(error: float) -> None:
    """Binary (the paper's): 1 outside the tunnel, 0 inside. Continuous: the squared lag
    beyond the tunnel over 20 mm, plus the cost weight times the squared force over
    the force scale."""
    c = constants()
    tunnel, scale = c[blocks.CTRL_K.tunnel], c[blocks.CTRL_K.scale]
    weight = RLNNConfig().assist_cost
    lag = max(0.0, abs(error) - tunnel)
    assert kernels.assist_cost(error, 3.0, True, c) == (1.0 if abs(error) > tunnel else 0.0)
    want = (lag / 20.0) ** 2 + weight * (3.0 / scale) ** 2
    assert kernels.assist_cost(error, 3.0, False, c) == pytest.approx(want, rel=1e-12)


def test_weights_of_one_role_are_refused_by_the_other(tmp_path: Path) -> None:
    assist = RLNN(RLNNConfig(role=Role.ASSIST), 5, 0.01, np.random.default_rng(0))
    assert not assist.wa2.any()  # no force before it has learned one
    path = tmp_path / "assist.npz"
    assist.save(path)
    estimate = RLNN(RLNNConfig(), 5, 0.01, np.random.default_rng(1))
    with pytest.raises(WeightsFileError, match="the 'assist' role; these are for 'estimate'$"):
        estimate.load(path)
    again = RLNN(RLNNConfig(role=Role.ASSIST), 5, 0.01, np.random.default_rng(2))
    again.load(path)
    assert all(np.array_equal(v, assist.weights()[k]) for k, v in again.weights().items())


def drive(
    ctrl: Controller, seconds: float, lag_mm: float, t0: float = 0.0, hold: bool = False
) -> float:
    """Periods of ``ctrl`` whose finger follows the target ``lag_mm`` behind it (the
    target one period old: the finger moves as the target did), no force measured;
    ``hold``: the session is held (IDLE commands). Returns the time reached."""
    stage = SafetyStage(ctrl.cfg.safety, 1, 0.01)
    position = np.full(5, 10.0)
    t = t0
    for _ in range(round(seconds / 0.01)):
        hold_now = np.array([hold]) if hold else None
        _, internals = ctrl.command(t, position, np.zeros(5), stage, hold=hold_now)
        target = internals.target_mm
        direction = np.sign(internals.target_velocity_mm_s)
        position = target - lag_mm * direction
        t += 0.01
    return t


def controller(spec: str, **rlnn: float) -> Controller:
    cfg = Variant.parse(spec).apply(ControllerConfig())
    if rlnn:
        from dataclasses import replace

        cfg = replace(cfg, rlnn=replace(cfg.rlnn, **rlnn))
    return Controller(cfg, 1, 0.01, np.random.default_rng(3))


def learned_rows(ctrl: Controller) -> np.ndarray:
    return ctrl.learned_state.copy()


def test_the_learned_force_fades_where_nothing_renews_it() -> None:
    """10 s lagging 6 mm (beyond the 3 mm tunnel): the assist network learns a force.
    Then on target for three of its fade's time constants (2 s here): the force falls
    to under half of what it was (the force-reducing term)."""
    ctrl = controller("rlnn+assist", assist_decay_s=2.0)
    t = drive(ctrl, 10.0, 6.0)
    assert ctrl.rlnn is not None
    learned = np.abs(ctrl.rlnn.u).max()
    assert learned > 0.05  # 0.5 N at the 10 N scale
    drive(ctrl, 6.0, 0.0, t0=t)
    assert np.abs(ctrl.rlnn.u).max() < 0.5 * learned


@pytest.mark.parametrize("spec", ["rlnn+assist", "emken", "wolbrecht"])
def test_nothing_is_learned_while_a_session_is_held(spec: str) -> None:
    """A held session (paused, latched: IDLE commands) lags its moving target by 20 mm
    for 5 s: no learned force or weight changes, and the first period after the hold
    asks for no more than the AAN's force."""
    ctrl = controller(spec)
    t = drive(ctrl, 3.0, 1.0)  # within the tunnel: next to nothing to learn
    rows = learned_rows(ctrl)
    weights = None if ctrl.rlnn is None else ctrl.rlnn.weights()
    t = drive(ctrl, 5.0, 20.0, t0=t, hold=True)
    np.testing.assert_array_equal(learned_rows(ctrl)[3:], rows[3:])  # emken's bin moves on
    if weights is not None:
        assert all(np.array_equal(v, ctrl.rlnn.weights()[k]) for k, v in weights.items())
    stage = SafetyStage(ctrl.cfg.safety, 1, 0.01)
    _, internals = ctrl.command(t, np.full(5, 50.0), np.zeros(5), stage)
    assert np.all(np.abs(internals.desired_assist_n) < 8.0)


def test_the_reinforcement_reaches_the_critic() -> None:
    """A finger kept 20 mm behind its target fails every period: under the binary
    reinforcement the critic's cost-to-go rises toward 1 / (1 - 0.9) = 10; under the
    continuous cost ((17 mm / 20 mm)^2 = 0.72 per period, plus the force's) it rises
    too, and differs."""
    j = {}
    for spec in ("rlnn+assist+binary", "rlnn+assist"):
        ctrl = controller(spec)
        drive(ctrl, 20.0, 20.0)
        assert ctrl.rlnn is not None
        j[spec] = float(np.median(ctrl.rlnn.j))
    assert j["rlnn+assist+binary"] > 3.0
    assert j["rlnn+assist"] > 1.0
    assert abs(j["rlnn+assist+binary"] - j["rlnn+assist"]) > 0.5


def test_a_non_finite_learned_weight_starts_again() -> None:
    """A NaN in a wolbrecht weight: the NaN guard drops the finger to friction for one
    period and zeroes the weight; after that the finger is sound again."""
    ctrl = controller("wolbrecht")
    t = drive(ctrl, 2.0, 6.0)
    ctrl.state_block[blocks.ST_WOLBRECHT : blocks.ST_WOLBRECHT + 20, 2] = np.nan
    stage = SafetyStage(ctrl.cfg.safety, 1, 0.01)
    recovered = 0
    for k in range(200):
        _, internals = ctrl.command(t + 0.01 * k, np.full(5, 30.0), np.zeros(5), stage)
        recovered += int(internals.nan_recovered.sum())
    assert recovered == 1
    assert np.isfinite(ctrl.learned_state).all()


@pytest.mark.parametrize(
    ("u", "direction", "learns", "force", "teacher"),
    [
        (0.3, 1.0, True, 3.0, -2.0),  # pushed 5 mm ahead: the spring on 2 mm corrects it
        (-0.3, 1.0, True, 0.0, -2.0),  # a force against the motion is not given
        (-0.3, -1.0, True, -3.0, 2.0),  # toward extension, mirrored
        (0.3, 1.0, False, 3.0, 0.0),  # a held or PASSIVE period keeps no correction
    ],
)
def test_the_learned_force_and_its_correction(
    u: float, direction: float, learns: bool, force: float, teacher: float
) -> None:
    """The finger 5 mm ahead of its target (beyond the 3 mm tunnel: the AAN gives
    nothing): the learned force is 10 N times ``u`` along the motion only, times the
    sensitivity 0.5; the correction is the AAN's force (0) less the 1 N/mm spring on
    the 2 mm beyond the tunnel, against the motion."""
    c = constants()
    st = np.zeros((len(blocks.ST), 1))
    error = -5.0 * direction
    desired, _ = kernels.learned_assistance(
        0, u, error, 0.0, 50.0 * direction, direction, 0.0, 0.5, learns, st, c, 0
    )
    assert st[blocks.ST.assist_force, 0] == pytest.approx(force)
    assert st[blocks.ST.assist_teacher, 0] == pytest.approx(teacher)
    assert desired == pytest.approx(0.5 * force)
