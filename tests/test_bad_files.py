"""Bad files are refused, never half-used: weights, patients and recordings.

Each bad file is given to the real command line (``amadeo run --weights F``, ``run
--patient F.toml``, ``report F`` ...), which must refuse it with one line on stderr that
starts with ``error:`` and says why, exit code 2, and no traceback. The cases of one
kind run in one interpreter (``tests/cli_driver.py``: a process per case costs about a
second); each case is its own test, and ``test_the_driver_runs_as_a_process_does``
checks a case of each kind against a process of its own.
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
from mcap.reader import make_reader
from mcap.writer import Writer

from amadeo_console.core.recording import STATE, TOPICS, Recorder, read_recording, recover
from amadeo_console.core.rlnn import RLNN, WEIGHT_LIMIT, RLNNConfig, WeightsFileError, read_weights
from amadeo_console.emulator.patient import (
    NAME_MAX_CHARS,
    PRESETS,
    RANGES,
    PatientFileError,
    PatientParams,
    load,
    preset,
)
from amadeo_console.tui.sessions import SessionRequest, build_session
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
        [sys.executable, "-m", "amadeo_console.tui.cli", *args],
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


def encrypted_flag(good: Path) -> bytes:
    """One bit flipped in the central directory: the first member says it is encrypted."""
    raw = bytearray(good.read_bytes())
    entry = raw.find(b"PK\x01\x02")
    raw[entry + 8] |= 1
    return bytes(raw)


def lying_header(good: Path) -> bytes:
    """wa1.npy rewritten (with a right CRC) to claim 1e11 weights in its header."""
    out = io.BytesIO()
    with zipfile.ZipFile(good) as src, zipfile.ZipFile(out, "w") as dst:
        for name in src.namelist():
            data = src.read(name)
            if name == "wa1.npy":
                header = b"{'descr': '<f8', 'fortran_order': False, 'shape': (100000000000,), }"
                header = header.ljust(117) + b"\n"
                data = b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header
            dst.writestr(name, data)
    return out.getvalue()


def three_fingers(good: Path) -> bytes:
    arrays = arrays_of(good)
    return npz_bytes({k: v[:3] if k.startswith("w") else v for k, v in arrays.items()})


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
    "three fingers": ("w.npz", three_fingers, ("3 fingers", "5 fingers")),
    "encrypted flag": ("w.npz", encrypted_flag, ("encrypted",)),
    "header of 1e11 weights": ("w.npz", lying_header, ("corrupt", "allocate")),
    "objects": (
        "w.npz",
        with_array("wa1", lambda a: a.astype(object)),
        ("Python objects",),
    ),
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


# -- recordings ------------------------------------------------------------------------


def mcap_bytes(channels: list[tuple[str, list[bytes]]], profile: str = "ros2") -> bytes:
    """A whole, valid MCAP file with these channels (JSON encoding) and messages."""
    buffer = io.BytesIO()
    writer = Writer(buffer)
    writer.start(profile=profile, library="tests")
    for topic, messages in channels:
        schema = writer.register_schema(f"{topic}.schema", "jsonschema", b"{}")
        channel = writer.register_channel(topic, "json", schema)
        for k, data in enumerate(messages):
            writer.add_message(channel, k * 10_000_000, data, k * 10_000_000, k)
    writer.finish()
    return buffer.getvalue()


STATE_OK = {
    "t": 0.0,
    "device_time_us": 0,
    "seq": 1,
    "ack": 0,
    "status": 0,
    "mode": 2,
    "position": [50.0] * 5,
    "force": [0.0] * 5,
}


def ours(state: list[bytes]) -> bytes:
    """A file with the channels of a recording and these /amadeo/state messages."""
    return mcap_bytes([(STATE, state), *[(t, []) for t in TOPICS if t != STATE]], "amadeo")


def states(*messages: dict[str, object]) -> bytes:
    return ours([json.dumps(m).encode() for m in messages])


def state_at(k: int) -> dict[str, object]:
    """A good /amadeo/state message of period ``k``."""
    return {**STATE_OK, "t": k * 0.01, "seq": k + 1}


def torn_in_first_chunk(raw: bytes) -> bytes:
    """The file cut in the middle of its first chunk."""
    summary = make_reader(io.BytesIO(raw)).get_summary()
    assert summary is not None
    first = min(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    return raw[: first.chunk_start_offset + first.chunk_length // 2]


RECORDING_CASES: dict[str, tuple[bytes, tuple[str, ...]]] = {
    # name: (the file's bytes, words the error must hold)
    "foreign MCAP (/tf only)": (
        mcap_bytes([("/tf", [b'{"transforms": []}'] * 20), ("/odom", [b"{}"])]),
        ("no /amadeo/state channel", "its channels: /odom, /tf"),
    ),
    "our state channel only": (
        mcap_bytes([(STATE, [json.dumps(STATE_OK).encode()])], "amadeo"),
        ("no /amadeo/command channel", "its channels: /amadeo/state"),
    ),
    "no channels at all": (mcap_bytes([]), ("no channels",)),
    "state messages not JSON": (
        ours([b"\x08\x96\x01 protobuf, say"] * 3),
        ("message 1 of /amadeo/state is not JSON",),
    ),
    "a later state message not JSON": (
        ours([json.dumps(state_at(k)).encode() for k in range(4)] + [b"{'t': 0}"]),
        ("message 5 of /amadeo/state is not JSON",),
    ),
    "state message JSON but not an object": (states([1, 2, 3]), ("message 1", "not an object")),  # type: ignore[arg-type]
    "state message lacking a field": (
        states(STATE_OK, {k: v for k, v in STATE_OK.items() if k != "force"}),
        ("message 2 of /amadeo/state lacks the field 'force'",),
    ),
    "state message with four positions": (
        states({**STATE_OK, "position": [50.0] * 4}),
        ("message 1 of /amadeo/state", "position", "a list of 5"),
    ),
    "state message with text for a time": (
        states({**STATE_OK, "t": "noon"}),
        ("message 1 of /amadeo/state", 't = "noon"'),
    ),
    "ours, torn before its first whole chunk": (
        torn_in_first_chunk(states(*[state_at(k) for k in range(50)])),
        ("torn before its first whole chunk", "nothing of the session"),
    ),
    "state times that stand still": (
        states(state_at(0), state_at(0)),
        ("message 2 of /amadeo/state", "t = 0.0 after t = 0.0", "does not advance"),
    ),
    "a NaN time": (
        ours(
            [
                json.dumps(state_at(0)).encode(),
                json.dumps(state_at(1)).replace("0.01", "NaN").encode(),
            ]
        ),
        ("message 2 of /amadeo/state", "t = nan", "does not advance"),
    ),
    "text inside an array": (
        states({**STATE_OK, "force": [0.0, 0.0, "a", 0.0, 0.0]}),
        ("message 1 of /amadeo/state", "force", "a list of 5"),
    ),
    "nested lists": (
        states({**STATE_OK, "position": [[50.0, 1.0]] * 5}),
        ("message 1 of /amadeo/state", "position", "a list of 5"),
    ),
    "states without their commands": (
        states(*[state_at(k) for k in range(10)]),
        ("not a whole amadeo recording", "10 on /amadeo/state", "0 on /amadeo/command"),
    ),
    "random bytes": (np.random.default_rng(13).bytes(4096), ("not an MCAP recording",)),
    "empty file": (b"", ("not an MCAP recording", "empty")),
}
RECORDING_COMMANDS = {
    "report": lambda f: ["report", str(f)],
    "replay": lambda f: ["replay", str(f), "--plot"],
    "recover": lambda f: ["recover", str(f), str(f.with_suffix(".recovered.mcap"))],
}


@pytest.fixture(scope="module")
def recording_results(
    tmp_path_factory: pytest.TempPathFactory,
) -> dict[tuple[str, str], tuple[Path, Result]]:
    folder = tmp_path_factory.mktemp("bad-recordings")
    runs = []
    for k, (case, (content, _)) in enumerate(RECORDING_CASES.items()):
        path = folder / f"rec{k:02d}.mcap"
        path.write_bytes(content)
        runs += [
            ((case, command), path, make(path)) for command, make in RECORDING_COMMANDS.items()
        ]
    results = run_cli([args for _, _, args in runs])
    return {key: (path, r) for (key, path, _), r in zip(runs, results, strict=True)}


@pytest.mark.parametrize("command", list(RECORDING_COMMANDS))
@pytest.mark.parametrize("case", list(RECORDING_CASES))
def test_a_recording_not_of_this_project_is_refused(
    case: str, command: str, recording_results: dict[tuple[str, str], tuple[Path, Result]]
) -> None:
    path, result = recording_results[(case, command)]
    assert_refused(result, str(path), *RECORDING_CASES[case][1])
    assert not path.with_suffix(".recovered.mcap").exists()  # recover wrote nothing


def test_a_torn_recording_of_ours_is_read_to_its_last_whole_chunk(tmp_path: Path) -> None:
    """Cut in the middle of a chunk, a recording reads as if cut where that chunk
    begins: every message of the chunks before, none after (and recover keeps them)."""
    req = SessionRequest(patient="mild", duration_s=20.0, seed=2)
    session, _ = build_session(req)
    # flush_s 0: a chunk at every chance the writer has (many chunks, however fast it is).
    session.recorder = Recorder(tmp_path / "whole.mcap", {"patient": "mild"}, flush_s=0.0)
    session.run()
    whole_path = session.recorder.path
    whole = read_recording(whole_path)
    with whole_path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 3, len(chunks)
    raw = whole_path.read_bytes()
    for k in (1, len(chunks) // 2, len(chunks) - 1):
        chunk = chunks[k]
        torn_path = tmp_path / f"torn{k}.mcap"
        torn_path.write_bytes(raw[: chunk.chunk_start_offset + chunk.chunk_length // 2])
        torn = read_recording(torn_path)
        assert not torn.complete and torn.problem is not None
        last_whole = chunks[k - 1].message_end_time
        n = sum(1 for ns in whole.log_ns[STATE] if ns <= last_whole)
        assert 0 < n < len(whole.messages[STATE])
        assert torn.messages[STATE] == whole.messages[STATE][:n]
        fixed = tmp_path / f"fixed{k}.mcap"
        recover(torn_path, fixed)
        assert read_recording(fixed).messages[STATE] == torn.messages[STATE]


# -- the driver ------------------------------------------------------------------------


def test_the_driver_runs_as_a_process_does(weights_files: dict[str, Path], tmp_path: Path) -> None:
    """A case of each kind, and a good run: the driver's exit code and stderr are a
    process's own."""
    patient = tmp_path / "p.toml"
    patient.write_text(PATIENT_CASES["rest 500 mm"][0])
    foreign = tmp_path / "foreign.mcap"
    foreign.write_bytes(RECORDING_CASES["foreign MCAP (/tf only)"][0])
    cases = [
        [*RUN, "--weights", str(weights_files["1e308"])],
        [*RUN, "--patient", str(patient)],
        ["report", str(foreign)],
        [*RUN, "--json"],
    ]
    for args, driven in zip(cases, run_cli(cases), strict=True):
        alone = run_process(args)
        assert (driven.code, driven.stderr) == (alone.code, alone.stderr), args
        assert driven.stdout == alone.stdout, args
    assert driven.code == 0 and json.loads(driven.stdout)["steps"] == 20
