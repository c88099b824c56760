"""Foxglove live (``--foxglove``, ``core.foxglove_live``): a WebSocket client, speaking
Foxglove's protocol, subscribes and receives the session's ``/amadeo/state`` and events
while it runs; the shipped layout (``examples/foxglove-layout.json``) parses and names
only topics and fields that exist."""

from __future__ import annotations

import json
import re
import struct
import threading
import time

import pytest

from amadeo_console.core.recording import SCHEMAS, TOPICS
from amadeo_console.core.tyros_link import TyrosDevice
from amadeo_console.tui.sessions import SessionRequest, attach_foxglove, session_on
from tests.conftest import ROOT
from tests.tyros_peer import Peer

websockets_client = pytest.importorskip("websockets.sync.client")  # the test extra's
websockets_exceptions = pytest.importorskip("websockets.exceptions")
pytest.importorskip("foxglove")

LAYOUT = ROOT / "examples" / "foxglove-layout.json"
PATH = re.compile(r"^(/amadeo/[a-z]+)\.([a-z_]+)(\[\d\])?$")


def panels(node: object) -> list[str]:
    if isinstance(node, str):
        return [node]
    assert isinstance(node, dict)
    return panels(node["first"]) + panels(node["second"])


def test_the_layout_names_only_topics_and_fields_that_exist() -> None:
    layout = json.loads(LAYOUT.read_text())
    ids = panels(layout["layout"])
    assert sorted(ids) == sorted(layout["configById"])
    seen = set()
    for config in layout["configById"].values():
        for path in config.get("paths", []):
            m = PATH.match(path["value"])
            assert m, path["value"]
            topic, field = m.group(1), m.group(2)
            assert topic in TOPICS and field in SCHEMAS[topic][1]["properties"], path["value"]
            seen.add(topic)
        if "topicToRender" in config:
            assert config["topicToRender"] in TOPICS
            seen.add(config["topicToRender"])
    assert seen == {"/amadeo/state", "/amadeo/controller", "/amadeo/events"}
    # Position and force per finger, thumb to little.
    for i in range(5):
        values = [p["value"] for c in layout["configById"].values() for p in c.get("paths", [])]
        assert f"/amadeo/state.position[{i}]" in values and f"/amadeo/state.force[{i}]" in values


def test_a_client_receives_the_state_and_the_events_while_the_session_runs() -> None:
    peer = Peer().start()
    try:
        device = TyrosDevice("127.0.0.1", peer.port, 0.05, url=peer.url)
        req = SessionRequest(device=peer.url, duration_s=3.0, period_s=0.05)
        session = session_on(device, req)
        url = attach_foxglove(session, ("127.0.0.1", 0))
        states: list[dict] = []
        logs: list[dict] = []
        with websockets_client.connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
            info = json.loads(ws.recv(timeout=5))
            assert info["op"] == "serverInfo"
            advertised = json.loads(ws.recv(timeout=5))
            channels = {c["topic"]: c for c in advertised["channels"]}
            assert set(channels) == set(TOPICS)
            assert channels["/amadeo/events"]["schemaName"] == "foxglove.Log"
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 1, "channelId": channels["/amadeo/state"]["id"]},
                {"id": 2, "channelId": channels["/amadeo/events"]["id"]},
            ]}))  # fmt: skip
            runner = threading.Thread(target=session.run)
            runner.start()
            time.sleep(1.0)
            session.protective_stop("test")
            end = time.monotonic() + 4.0
            while time.monotonic() < end and runner.is_alive():
                try:
                    frame = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                except websockets_exceptions.ConnectionClosed:
                    break  # the session ended and stopped its server
                if not isinstance(frame, bytes) or frame[0] != 1:
                    continue
                sub, _ = struct.unpack_from("<IQ", frame, 1)
                message = json.loads(frame[13:])
                (states if sub == 1 else logs).append(message)
            runner.join(timeout=10.0)
    finally:
        peer.stop()
    assert len(states) >= 20
    assert set(states[0]) == set(SCHEMAS["/amadeo/state"][1]["properties"])
    ts = [s["t"] for s in states]
    assert ts == sorted(ts) and len(states[0]["position"]) == 5
    assert any(m["message"] == "protective_stop: test" for m in logs)
    stats = session.summary().streams["foxglove"]
    assert stats["dropped"] == 0 and stats["failure"] is None


def test_a_taken_port_is_one_line_and_leaves_no_recording(tmp_path) -> None:  # noqa: ANN001
    import socket
    import subprocess
    import sys

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        res = subprocess.run(
            [sys.executable, "-m", "amadeo_console.tui.cli", "run", "--duration", "1",
             "--out", str(tmp_path), "--foxglove", f"127.0.0.1:{port}"],
            capture_output=True, text=True, cwd=ROOT, timeout=120,
        )  # fmt: skip
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert (
        res.stderr.strip()
        .splitlines()[-1]
        .startswith(f"error: cannot serve Foxglove on 127.0.0.1:{port}: ")
    )
    assert list(tmp_path.iterdir()) == []
