"""Patient presets and the TOML patient file format."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from amadeo_console.emulator.patient import PARAMETER_NAMES, PRESETS, PatientFileError, load, preset
from tests.conftest import EXAMPLES, traced


@pytest.mark.parametrize("name", PRESETS)
def test_every_preset_loads_with_five_values_per_parameter(name: str) -> None:
    p = preset(name)
    assert p.name == name
    for key in PARAMETER_NAMES:
        assert len(getattr(p, key)) == 5


def test_presets_weaken_from_healthy_to_flaccid() -> None:
    strength = [
        preset(n).array("strength_n").mean()
        for n in ("healthy", "mild", "moderate", "severe", "flaccid")
    ]
    assert strength == sorted(strength, reverse=True)
    assert strength[-1] == 0.0


def test_example_files_load_and_fill_the_rest_from_their_base() -> None:
    p = load(str(EXAMPLES / "per_finger.toml"))
    assert p.strength_n == (6.0, 6.0, 5.5, 2.5, 1.5)
    assert p.gain_n_per_mm == preset("mild").gain_n_per_mm
    assert load(str(EXAMPLES / "fatiguing.toml")).fatigue_per_j == (0.4,) * 5


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[patient\nname=", "not valid TOML"),
        ("name = 'x'", "needs a [patient] table"),
        ("[patient]\nbase='mild'\nstrenght_n = 3", "unknown parameter 'strenght_n'"),
        ("[patient]\nbase='mild'\nstrength_n = [1, 2]", "needs 5 values"),
        ("[patient]\nbase='mild'\nstrength_n = -1", "outside 0-100 N"),
        (
            "[patient]\nbase='mild'\nstrength_n = 'strong'",
            "'strong' for every finger: not a number",
        ),
        ("[patient]\nbase='mild'\nstrength_n = nan", "finite"),
        ("[patient]\nbase='mild'\nactive_rom_min_mm = 90\nactive_rom_max_mm = 10", "active range"),
        ("[patient]\nstrength_n = 3", "missing parameter"),
        ("[patient]\nbase='superman'", "unknown patient preset"),
    ],
)
def test_a_broken_patient_file_gets_a_clear_error(tmp_path: Path, text: str, message: str) -> None:
    f = tmp_path / "p.toml"
    f.write_text(text)
    with pytest.raises(PatientFileError, match=re.escape(message)) as info:
        load(str(f))
    assert "\n" not in str(info.value)
    assert str(f) in str(info.value)


def test_missing_and_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(PatientFileError, match="cannot read"):
        load(str(tmp_path / "absent.toml"))
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(PatientFileError, match="cannot read"):
        load(str(tmp_path / "bin.toml"))
    with pytest.raises(PatientFileError, match="unknown patient"):
        load("strongest")


def test_scaled_copies_only_change_what_is_asked() -> None:
    p = preset("moderate")
    q = p.scaled(strength_n=0.5)
    assert np.allclose(q.array("strength_n"), 0.5 * p.array("strength_n"))
    assert q.gain_n_per_mm == p.gain_n_per_mm


def ends_to_middle(patient: str) -> float:
    """The robot's mean force on the slide (the emulator's truth) near the ends of the
    travel (< 20 or > 75 mm) over that in mid-range (35-55 mm), after 4 s."""
    trace, _ = traced(patient, 20.0)
    after = trace.t > 4.0
    x, motor = trace.position[after], np.abs(trace.true_motor[after])
    middle = (x > 35.0) & (x < 55.0)
    ends = (x < 20.0) | (x > 75.0)
    return float(motor[ends].mean() / motor[middle].mean())


def test_the_end_range_weak_patient_needs_help_at_the_ends_not_in_the_middle() -> None:
    """``end_range_weak`` (strong inside 30-60 mm, nothing beyond) needs the robot most
    near the ends; ``moderate`` (active over 15-80 mm) about evenly (measured: 2.6
    against 1.0)."""
    weak_ends = ends_to_middle(str(EXAMPLES / "end_range_weak.toml"))
    assert weak_ends > 2.0 * ends_to_middle("moderate"), weak_ends


def test_a_patient_who_slacks_does_less_the_more_the_robot_helps() -> None:
    """The same sessions (3 seeds of 40 s) with the moderate patient and with the same
    patient slacking: under pid the slacking one does at least 15 % less work and the
    robot at least 15 % more; the slack ends within 0-0.9, and under the constant 3 N
    protocol, which helps more, it ends higher than under pid."""
    from amadeo_console.core.controllers import ControllerConfig, ControllerKind
    from amadeo_console.core.engine import SessionInfo, run_batch
    from amadeo_console.tui.sessions import build_batch

    def session(patient: str, kind: ControllerKind) -> tuple[float, float, np.ndarray]:
        config = ControllerConfig(kind=kind)
        device = build_batch([load(patient)] * 3, config, seed=2)
        result = run_batch(device, config, 40.0, np.random.default_rng([2, 1]))
        info = SessionInfo("p", 2, "c", "sim")
        fingers = [f for i in range(3) for f in result.summary(i, info).fingers]
        slack = device.emulator.patient.slack.copy()
        return sum(f.patient_work_j for f in fingers), sum(f.robot_work_j for f in fingers), slack

    slacking = str(EXAMPLES / "slacking.toml")
    mod_patient, mod_robot, no_slack = session("moderate", ControllerKind.PID)
    slack_patient, slack_robot, slack = session(slacking, ControllerKind.PID)
    assert not no_slack.any()
    assert slack_patient < 0.85 * mod_patient
    assert slack_robot > 1.15 * mod_robot
    assert 0.0 < slack.max() <= 0.9 and slack.min() >= 0.0
    _, _, helped = session(slacking, ControllerKind.CONSTANT)
    assert helped.mean() > slack.mean()
