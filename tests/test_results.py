"""The results issue 2 must show, on the emulator, seeded (figures in the README)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from amadeo_console.core.controllers import ControllerConfig, ControllerKind
from amadeo_console.core.engine import SessionInfo, Summary
from amadeo_console.emulator.patient import preset
from amadeo_console.tui.sessions import SessionRequest, build_session, run_many
from amadeo_console.tui.traces import estimate_error_windows, window_means
from tests.conftest import EXAMPLES, traced

PRESET_ORDER = ("flaccid", "severe", "moderate", "mild", "healthy")
ALL_PRESETS = (*PRESET_ORDER, "spastic")
DURATION_S = 60.0
TRACKING_BOUND_MM = 5.0


def batch(kind: ControllerKind, names: tuple[str, ...], seed: int = 1) -> dict[str, Summary]:
    result = run_many([preset(n) for n in names], ControllerConfig(kind=kind), DURATION_S, seed)
    return {
        n: result.summary(i, SessionInfo(n, seed, str(kind), "sim")) for i, n in enumerate(names)
    }


def mean(summary: Summary, field: str) -> float:
    return float(np.mean([getattr(f, field) for f in summary.fingers]))


@pytest.fixture(scope="module")
def rlnn_runs() -> dict[str, Summary]:
    return batch(ControllerKind.RLNN, ALL_PRESETS)


@pytest.fixture(scope="module")
def constant_runs() -> dict[str, Summary]:
    return batch(ControllerKind.CONSTANT, ("mild", "moderate"))


def test_every_preset_tracks_within_5_mm(rlnn_runs: dict[str, Summary]) -> None:
    for name, s in rlnn_runs.items():
        worst = max(f.tracking_rms_mm for f in s.fingers)
        assert worst <= TRACKING_BOUND_MM, f"{name}: {worst:.2f} mm"


def test_a_healthy_hand_gets_almost_no_help(rlnn_runs: dict[str, Summary]) -> None:
    healthy = rlnn_runs["healthy"]
    assert max(f.mean_assist_n for f in healthy.fingers) <= 0.5
    assert min(f.participation for f in healthy.fingers) >= 0.9


def test_participation_rises_strictly_from_flaccid_to_healthy(
    rlnn_runs: dict[str, Summary],
) -> None:
    part = [mean(rlnn_runs[n], "participation") for n in PRESET_ORDER]
    assert all(a < b for a, b in zip(part, part[1:], strict=False)), part


def test_a_flaccid_hand_is_moved_with_friction_plus_passive_resistance() -> None:
    """The assistance matches what the slide and the passive hand need, no more."""
    trace, summary = traced("flaccid", DURATION_S)
    assert max(f.tracking_rms_mm for f in summary.fingers) <= TRACKING_BOUND_MM
    moving = np.abs(np.gradient(trace.position, axis=0)) > 0.02  # > 2 mm/s
    # What moving the slide and the relaxed hand takes: friction plus the hand's pull.
    needed = 2.0 - np.sign(np.gradient(trace.position, axis=0)) * trace.true_finger
    given = np.abs(trace.robot_force)
    ratio = given[moving].mean() / needed[moving].mean()
    assert 0.85 < ratio < 1.15, ratio
    assert 1.7 < mean(summary, "mean_assist_n") < 3.0


@pytest.mark.parametrize("patient", ["mild", "moderate"])
def test_rlnn_needs_30_percent_less_robot_work_than_the_standard_protocol(
    patient: str, rlnn_runs: dict[str, Summary], constant_runs: dict[str, Summary]
) -> None:
    aan, std = rlnn_runs[patient], constant_runs[patient]
    for s in (aan, std):
        assert max(f.tracking_rms_mm for f in s.fingers) <= TRACKING_BOUND_MM
    w_aan = sum(f.robot_work_j for f in aan.fingers)
    w_std = sum(f.robot_work_j for f in std.fingers)
    assert w_aan <= 0.7 * w_std, (w_aan, w_std)


def test_online_learning_halves_the_force_estimate_error() -> None:
    """From random weights on 'mild' (the paper's Figs. 10 and 12)."""
    trace, _ = traced("mild", 12.2)
    early, late = estimate_error_windows(trace, (0.0, 2.0), (10.0, 12.0))
    assert late < 0.5 * early, (early, late)


def test_robot_force_estimate_matches_the_emulators_motor() -> None:
    """The host's robot-force figure (used for assist and work) against ground truth."""
    trace, _ = traced("moderate", 20.0)
    diff = np.abs(trace.robot_force - trace.true_motor)
    assert diff.mean() < 0.5
    assert abs(trace.robot_force.mean() - trace.true_motor.mean()) < 0.1


def test_assistance_rises_as_a_patient_tires() -> None:
    trace, summary = traced(str(EXAMPLES / "fatiguing.toml"), 80.0)
    assist, cap = window_means(trace, 10.0)
    assert cap[-1] < 0.3 * cap[0]  # the patient really tired
    assert assist[-1] > 1.8 * assist[0]
    # Strength only falls, and the assistance never drops as it does (0.05 N noise).
    assert np.all(np.diff(cap) < 0)
    assert np.all(np.diff(assist) > -0.05), assist
    assert max(f.tracking_rms_mm for f in summary.fingers) <= TRACKING_BOUND_MM


def test_assistance_falls_as_a_tired_patient_recovers() -> None:
    trace, _ = traced(str(EXAMPLES / "tired_arrival.toml"), 40.0)
    assist, cap = window_means(trace, 5.0)
    assert cap[-1] > 2.0 * cap[0]
    assert assist[-1] < 0.85 * assist[0]


def test_the_same_seed_gives_the_identical_summary() -> None:
    def summary(seed: int) -> str:
        session, _ = build_session(SessionRequest(patient="moderate", duration_s=5.0, seed=seed))
        return json.dumps(session.run().to_json())

    assert summary(7) == summary(7)
    assert summary(7) != summary(8)


def test_a_batch_of_one_is_the_same_session_as_a_single_run() -> None:
    req = SessionRequest(patient="severe", duration_s=3.0, seed=4)
    session, _ = build_session(req)
    single = session.run()
    result = run_many([preset("severe")], ControllerConfig(), 3.0, 4)
    batched = result.summary(0, SessionInfo("severe", 4, "rlnn", "sim"))
    assert single.fingers == batched.fingers
