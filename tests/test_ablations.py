"""Controller variants and ablations (``core.variants``): every mechanism the RLNN path
uses is available to the other controllers, and each ablation removes one thing."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from amadeo_console.core.controllers import Controller, ControllerConfig, ControllerKind, Estimate
from amadeo_console.core.engine import Summary
from amadeo_console.core.variants import Variant
from amadeo_console.emulator.patient import preset
from amadeo_console.tui.sessions import SessionRequest, controller_config, run_many


def batch_summaries(spec: str, patients: tuple[str, ...], seconds: float) -> list[Summary]:
    """Sim sessions of one variant on ``patients`` (seed 3), in one batch."""
    from amadeo_console.core.engine import SessionInfo

    config = Variant.parse(spec).apply(ControllerConfig())
    params = [preset(p) for p in patients]
    result = run_many(params, config, seconds, seed=3)
    return [result.summary(i, SessionInfo(p, 3, spec, "sim")) for i, p in enumerate(patients)]


def figures(summary: Summary) -> list[tuple[float, ...]]:
    return [
        (f.tracking_rms_mm, f.mean_assist_n, f.robot_work_j, f.patient_work_j, f.peak_force_n)
        for f in summary.fingers
    ]


@pytest.mark.parametrize(
    ("ablation", "full"), [("rlnn+persistence", "rlnn"), ("rlnn+assist+frozen", "rlnn+assist")]
)
def test_the_network_acts_only_through_what_it_learned(ablation: str, full: str) -> None:
    """An RLNN controller without its network's part (``persistence``: the estimate
    replaced by the measured force, the network still learning; ``assist+frozen``: the
    assist network's zero output layer, never learned) commands exactly what a PID with
    the same mechanisms (governor, hold) commands; with it, something else. The
    governor and hold change the PID's commands too."""
    patients = ("moderate", "severe")
    without = batch_summaries(ablation, patients, 30.0)
    shared_pid = batch_summaries("pid+shared", patients, 30.0)
    with_network = batch_summaries(full, patients, 30.0)
    plain_pid = batch_summaries("pid", patients, 30.0)
    for a, b in zip(without, shared_pid, strict=True):
        assert figures(a) == figures(b)
    for a, b in zip(with_network, without, strict=True):
        assert figures(a) != figures(b)  # what the network does changes the commands
    for a, b in zip(shared_pid, plain_pid, strict=True):
        assert figures(a) != figures(b)


def test_each_modifier_changes_its_one_setting() -> None:
    base = ControllerConfig()
    frozen = Variant.parse("rlnn+frozen").apply(base)
    assert not frozen.rlnn.learning and frozen.rlnn.init_range == base.rlnn.init_range
    assert Variant.parse("rlnn+zero").apply(base).rlnn.init_range == 0.0
    assert Variant.parse("rlnn+persistence").apply(base).estimate == Estimate.PERSISTENCE
    pid = Variant.parse("pid").apply(base)
    assert pid.kind == ControllerKind.PID and not pid.uses_governor and not pid.uses_hold
    shared = Variant.parse("pid+shared").apply(base)
    assert shared.uses_governor and shared.uses_hold
    rlnn = Variant.parse("rlnn+no-governor").apply(base)
    assert not rlnn.uses_governor and rlnn.uses_hold
    assert Variant.parse(" RLNN+Frozen ").name == "rlnn+frozen"
    assert str(Variant.parse(ControllerKind.PID)) == "pid"


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("foo", "unknown controller 'foo'"),
        ("pid+frozen", "'frozen' is an rlnn modifier"),
        ("rlnn+fast", "unknown modifier 'fast'"),
        ("pid+shared+no-hold", "'shared' and 'no-hold' contradict"),
        ("rlnn+governor+no-governor", "'governor' and 'no-governor' contradict"),
    ],
)
def test_a_wrong_variant_is_refused_with_its_reason(spec: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Variant.parse(spec)


def test_frozen_weights_stay_and_zero_weights_start_at_zero() -> None:
    rng = np.random.default_rng(0)
    frozen = Controller(Variant.parse("rlnn+frozen").apply(ControllerConfig()), 1, 0.01, rng)
    learning = Controller(ControllerConfig(), 1, 0.01, np.random.default_rng(0))
    zero = Controller(Variant.parse("rlnn+zero").apply(ControllerConfig()), 1, 0.01, rng)
    assert frozen.rlnn is not None and learning.rlnn is not None and zero.rlnn is not None
    assert all(not w.any() for w in zero.rlnn.weights().values())
    before = frozen.rlnn.weights()
    from amadeo_console.core.safety import SafetyStage

    stages = [SafetyStage(c.cfg.safety, 1, 0.01) for c in (frozen, learning)]
    position = np.full(5, 30.0)
    for k in range(300):
        force = np.sin(0.05 * k + np.arange(5)) * 2.0
        for ctrl, stage in zip((frozen, learning), stages, strict=True):
            ctrl.command(k * 0.01, position, force, stage)
    after = frozen.rlnn.weights()
    assert all(np.array_equal(before[k], after[k]) for k in before)
    assert any(
        not np.array_equal(learning.rlnn.initial[k], v) for k, v in learning.rlnn.weights().items()
    )


def test_a_session_request_reads_its_controller_as_a_variant() -> None:
    req = SessionRequest(controller="rlnn+frozen")
    assert req.controller == Variant(ControllerKind.RLNN, ("frozen",))
    assert not controller_config(req).rlnn.learning
    assert SessionRequest(controller=ControllerKind.PID).controller.name == "pid"


def repetition_rms(trace: object, cycle_s: float) -> np.ndarray:
    """Tracking RMS (mm, all fingers) of each repetition of the exercise."""
    from amadeo_console.core.exercise import ExerciseConfig, GraspRelease

    target, _ = GraspRelease(ExerciseConfig(cycle_s=cycle_s))(trace.t)  # type: ignore[attr-defined]
    error = trace.position - target[:, None]  # type: ignore[attr-defined]
    reps = int(trace.t[-1] // cycle_s)  # type: ignore[attr-defined]
    return np.array(
        [
            np.sqrt(np.mean(error[(trace.t >= k * cycle_s) & (trace.t < (k + 1) * cycle_s)] ** 2))  # type: ignore[attr-defined]
            for k in range(reps)
        ]
    )


@pytest.mark.parametrize(
    ("kind", "gain", "drop"),
    [("emken", "emken_gain_n_per_mm", 0.85), ("wolbrecht", "wolbrecht_gain", 0.95)],
)
def test_a_learning_peer_learns_from_repetition_to_repetition_and_without_gain_is_pid(
    kind: str, gain: str, drop: float
) -> None:
    """On a patient who needs help at the ends of the range, the peer's tracking error
    in its last three repetitions is below ``drop`` times that of its first two
    (emken learns per repetition; wolbrecht already within the first) and at least
    10 % below pid's there, while pid's stays; with a zero gain it learns nothing and
    commands what pid does."""
    from amadeo_console.tui.traces import run_traced
    from tests.conftest import EXAMPLES

    patient = str(EXAMPLES / "end_range_weak.toml")
    cycle = ControllerConfig().exercise.cycle_s
    peer, _ = run_traced(SessionRequest(patient=patient, controller=kind, duration_s=60.0))
    pid, _ = run_traced(SessionRequest(patient=patient, controller="pid", duration_s=60.0))
    e, p = repetition_rms(peer, cycle), repetition_rms(pid, cycle)
    assert e[-3:].mean() < min(drop * e[:2].mean(), 0.9 * p[-3:].mean()), (e, p)
    assert p[-3:].mean() > 0.95 * p[:2].mean(), p
    no_gain = replace(ControllerConfig(kind=ControllerKind(kind)), **{gain: 0.0})
    params = [preset("moderate")] * 2
    a = run_many(params, no_gain, 20.0, seed=3)
    b = run_many(params, ControllerConfig(kind=ControllerKind.PID), 20.0, seed=3)
    from amadeo_console.core.engine import SessionInfo

    for i in range(2):
        sa, sb = (r.summary(i, SessionInfo("moderate", 3, "x", "sim")) for r in (a, b))
        assert figures(sa) == figures(sb)


def test_role_and_reinforcement_modifiers() -> None:
    from amadeo_console.core.rlnn import Reinforcement, Role

    base = ControllerConfig()
    assist = Variant.parse("rlnn+assist+binary").apply(base)
    assert assist.rlnn.role == Role.ASSIST and assist.rlnn.reinforcement == Reinforcement.BINARY
    assert base.rlnn.role == Role.ESTIMATE
    assert Variant.parse("rlnn+assist").apply(base).rlnn.reinforcement == "continuous"
    with pytest.raises(ValueError, match="rlnn modifier"):
        Variant.parse("pid+assist")
    for spec, message in (
        ("rlnn+assist+estimate", "'assist' and 'estimate' contradict"),
        ("rlnn+assist+binary+continuous", "'binary' and 'continuous' contradict"),
        ("rlnn+binary", "'binary' is a reinforcement of rlnn\\+assist only"),
    ):
        with pytest.raises(ValueError, match=message):
            Variant.parse(spec)
