"""``--lsl``: a session's samples and events over Lab Streaming Layer (``core.lsl``), read
back with pylsl's own inlets, as LabRecorder would: found by name, 10 channels at the
session's rate with the public tyroS bridge's labels and units, values in its units and
signs, and the markers. Real time, against the tyroS peer (``tests/tyros_peer.py``)."""

from __future__ import annotations

import threading
import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from amadeo_console.core.tyros_link import TyrosDevice
from amadeo_console.tui.sessions import SessionRequest, attach_lsl, session_on
from tests.tyros_peer import Peer

pylsl = pytest.importorskip("pylsl")  # in the test extra: present wherever CI runs


def resolve(name: str, source_id: str, timeout: float = 10.0) -> object:
    """The stream named ``name`` that is this test's (other sessions on the machine may
    publish a ``tyroS`` too), found by name as a lab's recorder finds it."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for info in pylsl.resolve_byprop("name", name, timeout=1.0):
            if info.source_id() == source_id:
                return info
    raise AssertionError(f"no LSL stream {name!r} from {source_id!r}")


def test_the_session_streams_as_the_tyros_bridge_does() -> None:
    peer = Peer().start()
    try:
        device = TyrosDevice("127.0.0.1", peer.port, 0.05, url=peer.url)
        req = SessionRequest(device=peer.url, duration_s=4.0, period_s=0.05)
        session = session_on(device, req)
        attach_lsl(session, req, "P-0042")
        outlet = session.streams["lsl"]
        outlet.source_id = f"amadeo-test-{id(session)}"  # this test's streams alone
        result: dict[str, object] = {}
        runner = threading.Thread(target=lambda: result.update(summary=session.run()))
        runner.start()
        info = resolve("tyroS", outlet.source_id)
        markers_info = resolve("tyroS-markers", outlet.source_id + "-markers")
        inlet = pylsl.StreamInlet(info)
        markers = pylsl.StreamInlet(markers_info)
        full = inlet.info(timeout=5.0)
        marker_stream = markers.info(timeout=5.0)
        inlet.open_stream(timeout=5.0)
        markers.open_stream(timeout=5.0)
        time.sleep(0.5)
        session.protective_stop("test")
        samples, stamps = [], []
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            chunk, ts = inlet.pull_chunk(timeout=0.2)
            samples += chunk
            stamps += ts
        runner.join(timeout=10.0)
        texts = []
        end = time.monotonic() + 3.0
        while time.monotonic() < end and "session_end" not in texts:
            chunk, _ = markers.pull_chunk(timeout=0.2)
            texts += [c[0] for c in chunk]
    finally:
        peer.stop()
    assert full.name() == "tyroS" and full.type() == "mixed"
    assert full.channel_count() == 10 and full.nominal_srate() == pytest.approx(20.0)
    assert full.channel_format() == pylsl.cf_float32
    desc = ET.fromstring(full.as_xml()).find("desc")
    channels = [
        (c.findtext("label"), c.findtext("unit"), c.findtext("type"))
        for c in desc.find("channels").findall("channel")
    ]
    fingers = ("pollex", "index", "medius", "anularius", "minimus")
    assert channels == [(f"position_{f}", "a.u.", "extension") for f in fingers] + [
        (f"force_{f}", "N", "force") for f in fingers
    ]
    rom = desc.find("rom")
    assert [float(rom.find(f).findtext("extension_au")) for f in fingers] == list(peer.extension)
    assert desc.find("session").findtext("patient_id") == "P-0042"
    # At the session's rate, in the bridge's units and signs: the peer's own values.
    assert len(samples) >= 25
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    assert 16.0 <= rate <= 24.0
    data = np.array(samples)
    assert data[:, 5:].tolist()[0] == pytest.approx(list(peer.force_n), abs=1e-4)
    assert np.all((data[:, :5] >= -1.0) & (data[:, :5] <= 0.0))
    # Positions are the peer's au (3 decimals of its targets, 4 of its samples).
    assert np.all(np.abs(data[:, :5] * 1e4 - np.round(data[:, :5] * 1e4)) < 1e-2)
    assert marker_stream.name() == "tyroS-markers" and marker_stream.type() == "Markers"
    assert "protective_stop: test" in texts and texts[-1] == "session_end"
    summary = result["summary"]
    counts = summary.streams["lsl"]
    assert counts["dropped"] == 0 and counts["failure"] is None and counts["samples"] >= 60
