"""Cohorts (``emulator.cohort``): a CSV table of patients, the seeded generator, and
their one-line errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from amadeo_console.emulator.cohort import JITTERED, generated, load_patients
from amadeo_console.emulator.patient import PARAMETER_NAMES, PatientFileError, preset
from tests.conftest import ROOT


def test_a_table_row_is_a_patient_with_its_base(tmp_path: Path) -> None:
    table = tmp_path / "cohort.csv"
    table.write_text(
        "name,base,strength_n,reaction_delay_s\np1,moderate,2.5,\np2,severe,1 2 3 4 5,0.4\n",
        encoding="utf-8",
    )
    p1, p2 = load_patients(str(table))
    assert (p1.name, p2.name) == ("p1", "p2")
    assert p1.strength_n == (2.5,) * 5
    assert p1.reaction_delay_s == preset("moderate").reaction_delay_s  # empty: the base's
    assert p2.strength_n == (1.0, 2.0, 3.0, 4.0, 5.0)
    assert p2.reaction_delay_s == (0.4,) * 5
    assert p2.gain_n_per_mm == preset("severe").gain_n_per_mm


def test_a_spreadsheet_s_table_with_a_byte_order_mark_and_spaces_reads(tmp_path: Path) -> None:
    """Excel's "CSV UTF-8" starts with a byte-order mark; headers may have spaces."""
    table = tmp_path / "cohort.csv"
    table.write_bytes(b"\xef\xbb\xbfname, base ,strength_n\np1, severe ,2.5\n")
    (p1,) = load_patients(str(table))
    assert p1.name == "p1" and p1.strength_n == (2.5,) * 5
    assert p1.gain_n_per_mm == preset("severe").gain_n_per_mm


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("name,base,strength_n\np1,moderate,strong\n", "cohort.csv:2: strength_n: 'strong'"),
        ("name,base,strength_n\np1,moderate,1 2\n", "needs one number or 5, got 2"),
        ("name,strength_n\np1,2\n", "cohort.csv:2: missing parameter"),
        ("name,base,grip\np1,mild,2\n", "unknown parameter 'grip'"),
        ("name,base\np1,nobody\n", "unknown patient preset 'nobody'"),
        ("name,base\np1,mild\np1,severe\n", "two patients have the same name"),
        ("name,base\n", "no patients"),
        ("name,base,strength_n\np1,mild,500\n", "strength_n"),
        ("name,base\np1,mild,extra\n", "do not match the header"),
    ],
)
def test_a_bad_table_is_one_line(tmp_path: Path, text: str, message: str) -> None:
    table = tmp_path / "cohort.csv"
    table.write_text(text, encoding="utf-8")
    with pytest.raises(PatientFileError) as caught:
        load_patients(str(table))
    assert message in str(caught.value) and "\n" not in str(caught.value)


def test_the_generator_is_seeded_and_between_healthy_and_severe() -> None:
    a, b = generated(30, 4), generated(30, 4)
    assert a == b and generated(30, 5) != a
    lo, hi = preset("healthy"), preset("severe")
    for key in PARAMETER_NAMES:
        bounds = np.sort(np.array([getattr(lo, key), getattr(hi, key)]), axis=0)
        values = np.array([getattr(p, key) for p in a])
        if key in JITTERED:
            bounds = bounds * np.array([[np.exp(-0.5)], [np.exp(0.5)]])  # 5 sigma
        assert (values >= bounds[0] - 1e-12).all() and (values <= bounds[1] + 1e-12).all(), key
    strengths = np.array([p.strength_n[0] for p in a])
    assert strengths.std() > 1.0  # they differ from one another


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("generate:x", "'generate:x': use generate:N or generate:N:SEED"),
        ("generate:3:1:2", "'generate:3:1:2': use generate:N"),
        ("generate:0", "holds 1-10000 patients, not 0"),
        ("generate:3:-1", "'generate:3:-1': use generate:N"),
    ],
)
def test_a_bad_generator_spec_is_one_line(spec: str, message: str) -> None:
    with pytest.raises(PatientFileError) as caught:
        load_patients(spec)
    assert message in str(caught.value) and "\n" not in str(caught.value)


def test_a_preset_or_file_is_a_cohort_of_one() -> None:
    assert [p.name for p in load_patients("mild")] == ["mild"]
    assert len(load_patients(str(ROOT / "examples/patients/tremor.toml"))) == 1
