"""The recording's contract: every message of every kind of recording validates against
its channel's JSON Schema (as written into the file) with a strict Draft 2020-12
validator, and ``/amadeo/events`` also against ``foxglove.Log`` as Foxglove documents it
(written here from its documented fields, not copied from the file Foxglove ships)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from jsonschema import Draft202012Validator
from mcap.reader import make_reader

from amadeo_console.core.protocol import State
from amadeo_console.core.recording import FORMAT_VERSION, read_recording
from amadeo_console.core.report import REPORT_FORMAT, report
from amadeo_console.emulator.device import SimulatedDevice
from amadeo_console.tui.sessions import SessionRequest, attach_recorder, emulator_for, session_on
from tests.test_cli import amadeo

FOXGLOVE_LOG = {
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
            },
        },
        "level": {"enum": [0, 1, 2, 3, 4, 5]},  # UNKNOWN, DEBUG, INFO, WARNING, ERROR, FATAL
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}


class NaNDevice(SimulatedDevice):
    """The sim device, period by period, whose force sensor reads NaN now and then."""

    def run_closed_loop(self, *args: object, **kwargs: object) -> bool:
        return False

    def _state(self) -> State:
        state = super()._state()
        if self._seq % 97 == 0:
            force = state.force.copy()
            force[self._seq % 5] = np.nan
            state = State(**{**vars(state), "force": force})
        return state


def validate_file(path: Path) -> dict[str, int]:
    """Every message of the file against the schema its channel names, strictly;
    events also against ``FOXGLOVE_LOG``. Returns the messages per topic."""
    counts: dict[str, int] = {}
    validators: dict[int, Draft202012Validator] = {}
    log = Draft202012Validator(FOXGLOVE_LOG, format_checker=Draft202012Validator.FORMAT_CHECKER)
    with path.open("rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages():
            assert schema is not None and schema.encoding == "jsonschema"
            if schema.id not in validators:
                loaded = json.loads(schema.data)
                Draft202012Validator.check_schema(loaded)
                validators[schema.id] = Draft202012Validator(loaded)
            data = json.loads(message.data)
            errors = list(validators[schema.id].iter_errors(data))
            assert not errors, (channel.topic, errors[0].message)
            if channel.topic == "/amadeo/events":
                assert not list(log.iter_errors(data)), data
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def record(req: SessionRequest, folder: Path, device: SimulatedDevice | None = None) -> Path:
    device = device or SimulatedDevice(emulator_for(req))
    session = session_on(device, req, patient_name=req.patient)
    recorder = attach_recorder(session, req, folder, "P-0007")
    for k, _ in enumerate(session.steps()):
        if k == 100:
            session.set_sensitivity(2, 0.5)  # an event
    return recorder.path


@pytest.mark.parametrize("controller", ["rlnn", "rlnn+assist", "wolbrecht"])
def test_every_message_of_a_sim_recording_validates(tmp_path: Path, controller: str) -> None:
    """Sim sessions with events (a knob change); the first controller message holds
    nulls (the RLNN's online error before any period)."""
    path = record(SessionRequest(controller=controller, duration_s=2.0), tmp_path)
    counts = validate_file(path)
    assert counts["/amadeo/state"] == counts["/amadeo/controller"] == 200
    assert counts["/amadeo/events"] >= 1
    rec = read_recording(path)
    assert rec.format_version == FORMAT_VERSION
    if controller.startswith("rlnn"):
        assert None in rec.messages["/amadeo/controller"][0]["online_error"]


def test_a_recording_with_nan_recoveries_validates(tmp_path: Path) -> None:
    req = SessionRequest(duration_s=3.0)
    path = record(req, tmp_path, NaNDevice(emulator_for(req)))
    validate_file(path)
    rec = read_recording(path)
    forces = [v for m in rec.messages["/amadeo/state"] for v in m["force"]]
    assert None in forces
    texts = [e["message"] for e in rec.messages["/amadeo/events"]]
    assert any("nan" in t.lower() for t in texts), texts


def test_an_emulator_recording_validates_and_reports_its_formats(tmp_path: Path) -> None:
    res = amadeo("run", "--device", "emulator", "--duration", "1", "--out", str(tmp_path))
    assert res.returncode == 0, res.stderr
    (path,) = tmp_path.glob("*.mcap")
    counts = validate_file(path)
    assert counts["/amadeo/state"] >= 90
    out = amadeo("report", str(path), "--json")
    assert out.returncode == 0, out.stderr
    (rep,) = json.loads(out.stdout)
    assert rep["report_format"] == REPORT_FORMAT and rep["recording_format"] == FORMAT_VERSION
    assert report(read_recording(path)).recording_format == FORMAT_VERSION
