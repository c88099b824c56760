"""Bad files are refused, never half-used: weights, patients and recordings.

Each bad file is given to the real command line (``amadeo run --weights F``, ``run
--patient F.toml`` ...), which must refuse it with one line on stderr that
starts with ``error:`` and says why, exit code 2, and no traceback. The cases of one
kind run in one interpreter (``tests/cli_driver.py``: a process per case costs about a
second); each case is its own test.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import pytest

from amadeo_tui.sessions import SessionRequest, build_session
from core.rlnn import RLNN, WEIGHT_LIMIT, RLNNConfig, WeightsFileError, read_weights
from emulator.patient import (
    NAME_MAX_CHARS,
    PRESETS,
    RANGES,
    PatientFileError,
    PatientParams,
    load,
    preset,
)
from tests.conftest import EXAMPLES, ROOT

RUN = ("run", "--device", "sim", "--duration", "0.2", "--no-record")


@dataclass(frozen=True)
class Result:
    code: int
    stdout: str
    stderr: str


def run_cli(cases: list[list[str]]) -> list[Result]:
    """Each argument list through the CLI, all in one interpreter (``tests.cli_driver``)."""
    proc = subprocess.run(
        [sys.executable, "-m", "tests.cli_driver"],
        input=json.dumps(cases),
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    return [Result(**r) for r in json.loads(proc.stdout)]


def run_process(args: list[str]) -> Result:
    """One command line as a process of its own: ``python -m amadeo_tui.cli ARGS``."""
    proc = subprocess.run(
        [sys.executable, "-m", "amadeo_tui.cli", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    return Result(proc.returncode, proc.stdout, proc.stderr)


def assert_refused(result: Result, *words: str) -> None:
    """Exit 2, one non-empty line on stderr starting with ``error:`` that holds every
    one of ``words``, and no traceback anywhere."""
    everything = result.stdout + result.stderr
    assert "Traceback" not in everything, everything
    assert result.code == 2, everything
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error:") and lines[0][len("error:") :].strip(), lines[0]
    for word in words:
        assert word in lines[0], (word, lines[0])


# -- weights ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def learned(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The weights a real session learned (``amadeo run --save-weights`` saves them so)."""
    session, _ = build_session(SessionRequest(patient="mild", duration_s=5.0, seed=3))
    session.run()
    assert session.controller.rlnn is not None
    path = tmp_path_factory.mktemp("weights") / "learned.npz"
    session.controller.rlnn.save(path, meta={"patient": "mild"})
    return path


def arrays_of(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def with_array(name: str, change: Callable[[np.ndarray], np.ndarray]) -> Callable[[Path], bytes]:
    """A learned file with one array changed (written by numpy, as ``save`` does)."""

    def make(good: Path) -> bytes:
        arrays = arrays_of(good)
        arrays[name] = change(arrays[name])
        return npz_bytes(arrays)

    return make


def without(name: str) -> Callable[[Path], bytes]:
    def make(good: Path) -> bytes:
        arrays = arrays_of(good)
        del arrays[name]
        return npz_bytes(arrays)

    return make


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def flipped_in_member(good: Path) -> bytes:
    """One bit flipped in the data of the member wa1.npy (past its header)."""
    raw = bytearray(good.read_bytes())
    with zipfile.ZipFile(good) as zf:
        info = zf.getinfo("wa1.npy")
    data_start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    raw[data_start + 200] ^= 0x10
    return bytes(raw)


def one_weight(value: float) -> Callable[[np.ndarray], np.ndarray]:
    """The array with its eighth weight set to ``value``."""

    def change(a: np.ndarray) -> np.ndarray:
        a = a.copy()
        a.flat[7] = value
        return a

    return change


def other_hidden(_: Path) -> bytes:
    buffer = io.BytesIO()
    RLNN(RLNNConfig(hidden_units=12), 5, 0.01, np.random.default_rng(1)).save(buffer)
    return buffer.getvalue()


JUST_OVER = float(np.nextafter(WEIGHT_LIMIT, np.inf))

WEIGHTS_CASES: dict[str, tuple[str, Callable[[Path], bytes], tuple[str, ...]]] = {
    # name: (file name, its bytes from the learned file, words the error must hold)
    "truncated": ("w.npz", lambda g: g.read_bytes()[: len(g.read_bytes()) // 2], ("truncated",)),
    "corrupt member (CRC)": ("w.npz", flipped_in_member, ("wa1.npy", "CRC")),
    ".npy": ("w.npy", lambda g: _npy(arrays_of(g)["wa1"]), (".npy",)),
    "text": ("w.npz", lambda _: b"wa1 = [0.1, 0.2]\n", ("not an .npz",)),
    "empty": ("w.npz", lambda _: b"", ("empty",)),
    "missing array": ("w.npz", without("wc2"), ("lacks the array wc2",)),
    "missing format": ("w.npz", without("format"), ("lacks the array format",)),
    "complex": ("w.npz", with_array("wa1", lambda a: a.astype(complex)), ("wa1", "complex128")),
    "strings": ("w.npz", with_array("wa2", lambda a: a.astype(str)), ("wa2", "<U")),
    "booleans": ("w.npz", with_array("wc1", lambda a: a > 0), ("wc1", "bool")),
    "integers": ("w.npz", with_array("wc2", lambda a: a.astype(np.int64)), ("wc2", "int64")),
    "wrong shape": ("w.npz", with_array("wa1", lambda a: a[:, :, :-1]), ("wa1", "(5, 10, 7)")),
    "other fingers count": ("w.npz", with_array("wc2", lambda a: a[:3]), ("fingers",)),
    "other hidden units": ("w.npz", other_hidden, ("12 hidden units", "10")),
    "other format": ("w.npz", with_array("format", lambda a: np.array(2)), ("format 2",)),
    "NaN": ("w.npz", with_array("wa1", one_weight(np.nan)), ("wa1", "NaN")),
    "inf": ("w.npz", with_array("wc2", one_weight(-np.inf)), ("wc2", "infinite")),
    "1e308": ("w.npz", with_array("wa2", lambda a: np.full_like(a, 1e308)), ("wa2", "1e+308")),
    "just over the bound": (
        "w.npz",
        with_array("wc1", one_weight(-JUST_OVER)),
        ("wc1", "beyond the limit 1000"),
    ),
}


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


@pytest.fixture(scope="module")
def weights_files(learned: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("bad-weights")
    files = {}
    for k, (case, (file_name, make, _)) in enumerate(WEIGHTS_CASES.items()):
        path = folder / f"{k:02d}-{file_name}"
        path.write_bytes(make(learned))
        files[case] = path
    return files


@pytest.fixture(scope="module")
def weights_results(weights_files: dict[str, Path]) -> dict[str, Result]:
    cases = list(weights_files)
    results = run_cli([[*RUN, "--weights", str(weights_files[c])] for c in cases])
    return dict(zip(cases, results, strict=True))


@pytest.mark.parametrize("case", list(WEIGHTS_CASES))
def test_a_bad_weights_file_is_refused(
    case: str, weights_results: dict[str, Result], weights_files: dict[str, Path]
) -> None:
    assert_refused(weights_results[case], str(weights_files[case]), *WEIGHTS_CASES[case][2])


def test_step_response_refuses_a_bad_weights_file_too(weights_files: dict[str, Path]) -> None:
    (result,) = run_cli([["step-response", "--weights", str(weights_files["1e308"])]])
    assert_refused(result, "wa2", "1e+308")


def test_learned_weights_load_as_they_were_saved(learned: Path) -> None:
    rlnn = RLNN(RLNNConfig(), 5, 0.01, np.random.default_rng(9))
    rlnn.load(learned)
    saved = arrays_of(learned)
    for name, value in rlnn.weights().items():
        assert np.array_equal(value, saved[name])
    assert max(np.abs(v).max() for v in rlnn.weights().values()) < 1.0  # WEIGHT_LIMIT's claim


def test_weights_at_the_bound_load_and_past_it_change_nothing(learned: Path) -> None:
    arrays = arrays_of(learned)
    arrays["wc2"] = one_weight(-WEIGHT_LIMIT)(arrays["wc2"])
    assert read_weights(io.BytesIO(npz_bytes(arrays)), 10)["wc2"].flat[7] == -WEIGHT_LIMIT
    rlnn = RLNN(RLNNConfig(), 5, 0.01, np.random.default_rng(9))
    before = rlnn.weights()
    arrays["wc2"] = one_weight(JUST_OVER)(arrays["wc2"])
    with pytest.raises(WeightsFileError, match="beyond the limit"):
        rlnn.set_weights(arrays)
    assert all(np.array_equal(before[k], v) for k, v in rlnn.weights().items())


# -- patients --------------------------------------------------------------------------


def patient_file(**entries: object) -> str:
    """A ``[patient]`` table on the moderate preset with these entries (TOML values)."""
    lines = ["[patient]", 'base = "moderate"']
    lines += [f"{key} = {json.dumps(value)}" for key, value in entries.items()]
    return "\n".join(lines) + "\n"


def _above(key: str) -> float:
    return RANGES[key].high * 2 + 1


def _below(key: str) -> float:
    low = RANGES[key].low
    return low / 2 if low > 0 else -1.0


def _range_words(key: str, value: float, fingers: str = "every finger") -> tuple[str, ...]:
    unit = f" {RANGES[key].unit}" if RANGES[key].unit else ""
    return (key, f"{value:g}{unit} for {fingers}", f"outside {RANGES[key].text()}")


PATIENT_CASES: dict[str, tuple[str, tuple[str, ...]]] = {
    # name: (the file's text, words the error must hold)
    "rest 500 mm": (patient_file(rest_position_mm=500), _range_words("rest_position_mm", 500)),
    "tremor 1e6 N": (
        patient_file(tremor_amplitude_n=1e6),
        _range_words("tremor_amplitude_n", 1e6),
    ),
    "negative strength": (patient_file(strength_n=-1), _range_words("strength_n", -1)),
    "one finger's strength": (
        patient_file(strength_n=[6, 6, 6, 6, 500]),
        _range_words("strength_n", 500, "the little finger"),
    ),
    "name 42": (patient_file(name=42), ("name", "42", "text")),
    "name empty": (patient_file(name=""), ("name is empty",)),
    "name too long": (patient_file(name="x" * 65), ("name", "65 characters", "64")),
    "name with a line break": (patient_file(name="a\nb"), ("name", "control character")),
    "NaN": (
        '[patient]\nbase = "moderate"\ngain_n_per_mm = nan\n',
        ("gain_n_per_mm is nan N/mm for every finger", "finite"),
    ),
    "text for a number": (
        patient_file(effort_n="strong"),
        ("effort_n is 'strong' for every finger", "not a number"),
    ),
    "active range upside down": (
        patient_file(active_rom_min_mm=80, active_rom_max_mm=20),
        ("active range", "every finger (80 > 20 mm)"),
    ),
    **{
        f"{key} above": (patient_file(**{key: _above(key)}), _range_words(key, _above(key)))
        for key in RANGES
    },
    **{
        f"{key} below": (patient_file(**{key: _below(key)}), _range_words(key, _below(key)))
        for key in RANGES
    },
}


@pytest.fixture(scope="module")
def patient_results(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, Result]]:
    folder = tmp_path_factory.mktemp("bad-patients")
    paths = []
    for k, (text, _) in enumerate(PATIENT_CASES.values()):
        path = folder / f"patient{k:02d}.toml"
        path.write_text(text)
        paths.append(path)
    results = run_cli([[*RUN, "--patient", str(p)] for p in paths])
    return dict(zip(PATIENT_CASES, zip(paths, results, strict=True), strict=True))


@pytest.mark.parametrize("case", list(PATIENT_CASES))
def test_an_implausible_patient_is_refused(
    case: str, patient_results: dict[str, tuple[Path, Result]]
) -> None:
    path, result = patient_results[case]
    assert_refused(result, str(path), *PATIENT_CASES[case][1])


@pytest.mark.parametrize(
    "spec", [*PRESETS, *sorted(str(p) for p in EXAMPLES.glob("*.toml"))], ids=lambda s: Path(s).stem
)
def test_every_preset_and_example_patient_is_within_the_ranges(spec: str) -> None:
    p = load(spec)
    for key, rng in RANGES.items():
        assert all(rng.low <= v <= rng.high for v in getattr(p, key)), key
    assert isinstance(p.name, str) and 0 < len(p.name) <= NAME_MAX_CHARS


def test_patients_made_in_code_are_checked_too() -> None:
    healthy = preset("healthy")
    assert healthy.scaled(strength_n=2.0).strength_n == (30.0, 30.0, 30.0, 27.0, 24.0)
    with pytest.raises(
        PatientFileError, match=r"strength_n is 150 N for the thumb, 150 N for the index finger"
    ):
        healthy.scaled(strength_n=10.0)
    values = {f.name: getattr(healthy, f.name) for f in fields(healthy)}
    with pytest.raises(PatientFileError, match=r"rest_position_mm is 500 mm for the index finger:"):
        PatientParams(**{**values, "rest_position_mm": (45.0, 500.0, 45.0, 45.0, 45.0)})
    with pytest.raises(PatientFileError, match=r"name must be text"):
        PatientParams(**{**values, "name": 42})
