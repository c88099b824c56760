"""The UDP link end to end: the host (core.link) and the emulator as a UDP device
(emulator.server), with and without the impairment proxy. These run in real time."""

from __future__ import annotations

import json
import random
import socket
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from dataclasses import replace

import numpy as np
import pytest

from amadeo_console.core.engine import SafePolicy, Summary
from amadeo_console.core.link import LinkConfig, LinkError, UdpDevice
from amadeo_console.core.protocol import (
    STATE_STRUCT,
    Command,
    Mode,
    Reject,
    encode_command,
    seq_newer,
)
from amadeo_console.core.step_record import StepRecord
from amadeo_console.emulator.junk import junk_commands, junk_states
from amadeo_console.emulator.proxy import Impairment
from amadeo_console.emulator.server import EmulatorServer
from amadeo_console.tui.linkrig import LinkRig, open_rig
from amadeo_console.tui.sessions import SessionRequest, build_session, emulator_for, session_on

FINGER_FIELDS = ("tracking_rms_mm", "mean_assist_n", "participation", "peak_force_n")


@pytest.fixture
def rig() -> Iterator[Callable[..., LinkRig]]:
    made: list[LinkRig] = []

    def make(*args: object, **kwargs: object) -> LinkRig:
        r = open_rig(*args, **kwargs)  # type: ignore[arg-type]
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def sim_summary(req: SessionRequest) -> Summary:
    session, _ = build_session(replace(req, device="sim"))
    return session.run()


def assert_fingers_close(a: Summary, b: Summary, rel: float) -> None:
    for fa, fb in zip(a.fingers, b.fingers, strict=True):
        for name in FINGER_FIELDS:
            x, y = getattr(fa, name), getattr(fb, name)
            assert x == pytest.approx(y, rel=rel), (fa.name, name, x, y)


def assert_never_older(records: list[StepRecord]) -> None:
    """No STATE handed to the engine repeats or precedes the one before it."""
    seqs = [r.state.seq for r in records]
    assert all(seq_newer(b, a) for a, b in zip(seqs, seqs[1:], strict=False))


# A session over --device emulator against --device sim (issue 3's 5 % bound): the 60 s
# recorded session of tests/test_recording.py checks both at once.


@pytest.mark.slow
def test_a_session_survives_an_impaired_link(rig: Callable[..., LinkRig]) -> None:
    """30 s in real time (3000 periods: the loss figure's binomial spread is 0.55 %,
    the bound 2 %); ``benchmarks/link_results.py`` runs the 60 s of docs/results.md."""
    req = SessionRequest(patient="moderate", duration_s=30.0, seed=1)
    imp = Impairment(loss=0.10, duplicate=0.05, reorder=0.05, delay_ms=2.0, jitter_ms=2.0)
    r = rig(req, imp)
    records = list(r.session.steps())
    summary = r.session.summary()
    assert summary.duration_s == pytest.approx(30.0, abs=0.05)
    assert_never_older(records)
    acks = [rec.state.ack for rec in records if rec.state.ack]
    assert all(not seq_newer(a, b) for a, b in zip(acks, acks[1:], strict=False))
    clean = sim_summary(req)
    for f, c in zip(summary.fingers, clean.fingers, strict=True):
        assert f.tracking_rms_mm == pytest.approx(c.tracking_rms_mm, rel=0.20)
    link = summary.link
    assert link is not None
    assert link["loss_pct"] == pytest.approx(10.0, abs=2.0)
    assert link["duplicate_pct"] == pytest.approx(5.0, abs=2.0)
    assert link["late_pct"] == pytest.approx(5.0, abs=2.0)
    # The device counted the uplink's duplicates and reorderings and applied none.
    up = r.proxy.stats["to_device"]
    rejected = r.server.stats.rejects
    assert rejected[Reject.DUPLICATE] + rejected[Reject.LATE] >= 0.8 * (
        up["duplicated"] + up["reordered"]
    )


def test_a_cut_makes_the_device_safe_and_only_reset_resumes(rig: Callable[..., LinkRig]) -> None:
    req = SessionRequest(patient="moderate", duration_s=6.0, seed=2, safe_policy=SafePolicy.WAIT)
    r = rig(req, proxied=True)
    cut_done = reset_done = False
    after_cut: list[StepRecord] = []
    for rec in r.session.steps():
        if rec.t >= 2.0 and not cut_done:
            r.proxy.cut(0.2)
            cut_done = True
        elif cut_done:
            after_cut.append(rec)
        if rec.t >= 4.0 and not reset_done:
            r.session.reset()  # the operator: RESET goes with the next command
            reset_done = True
    summary = r.session.summary()
    assert summary.duration_s == pytest.approx(6.0, abs=0.02) and summary.ended is None
    # The device latched SAFE once and the host declared the link lost once (how soon:
    # tests/test_watchdogs.py on an injected clock; benchmarks/link_results.py in real
    # time).
    assert len(r.server.stats.safe_latches) == 1
    assert summary.link is not None and summary.link["losses"] == 1
    kinds = [e["event"] for e in summary.events]
    for kind in ("link_lost", "link_recovered", "device_safe", "resumed"):
        assert kinds.count(kind) == 1, (kind, kinds)
    # After the link came back the device stayed SAFE, and got IDLE, until the reset.
    back = [rec for rec in after_cut if rec.state.safe]
    assert back and all(rec.command.mode == Mode.IDLE for rec in back)
    assert back[-1].t == pytest.approx(4.01, abs=0.015)
    assert back[-1].command.reset and not any(rec.command.reset for rec in back[:-1])
    resumed = [rec for rec in after_cut if rec.t > back[-1].t]
    assert resumed and not any(rec.state.safe for rec in resumed)
    assert resumed[0].command.mode == Mode.ACTIVE
    assert r.session.steps_done < 600  # the periods lost in the cut were not stepped


def test_a_flood_of_bad_datagrams_changes_nothing(rig: Callable[..., LinkRig]) -> None:
    req = SessionRequest(patient="moderate", duration_s=25.0, seed=4)
    r = rig(req, proxied=True)
    rng = random.Random(4)
    n = 100_000
    to_device, expect_device = junk_commands(n, rng)
    to_host, expect_host = junk_states(n, rng)
    done = threading.Event()

    def fire() -> None:
        # Both floods over 20 s, in bursts of 50 each way every 10 ms, on absolute
        # deadlines: the flood ends at 20.5 s of the 25 s session however long the
        # bursts take (a fixed sleep after each burst let a slow run inject its last
        # bursts after the session had closed its socket, uncounted).
        start = time.monotonic()
        for burst, i in enumerate(range(0, n, 50)):
            time.sleep(max(0.0, start + burst * 0.010 - time.monotonic()))
            for a, b in zip(to_device[i : i + 50], to_host[i : i + 50], strict=True):
                r.proxy.inject_to_device(a)
                r.proxy.inject_to_host(b)
        done.set()

    records: list[StepRecord] = []
    firing = threading.Thread(target=fire)
    flood_done_at = None
    for rec in r.session.steps():
        if rec.t == pytest.approx(0.5):
            firing.start()
        if flood_done_at is None and done.is_set():
            flood_done_at = rec.t
        records.append(rec)
    firing.join()
    assert flood_done_at is not None and flood_done_at < 24.0  # all of it while running
    summary = r.session.summary()
    assert_never_older(records)
    got_device = r.server.stats.rejects
    for reason, count in expect_device.items():
        assert got_device[reason] == count, (reason, got_device, expect_device)
    link = summary.link
    assert link is not None
    for reason, count in expect_host.items():
        got = link["late"] if reason == Reject.LATE else link["rejects"].get(str(reason), 0)
        assert got == count, (reason, link, expect_host)
    # No stray STOP got through, nothing latched, and the session is the clean one.
    assert not any(rec.state.stopped or rec.state.safe for rec in records)
    assert not [e for e in summary.events if e["event"].startswith(("device_", "link_"))]
    assert_fingers_close(summary, sim_summary(req), rel=0.05)


def test_a_second_host_cannot_command_an_owned_device(rig: Callable[..., LinkRig]) -> None:
    req = SessionRequest(patient="mild", duration_s=3.0, seed=5)
    r = rig(req)
    owner = r.device.address
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    intruder.bind(("127.0.0.1", 0))
    sent = 0
    records = []
    try:
        for rec in r.session.steps():
            records.append(rec)
            if rec.t >= 0.5 and sent < 100:
                # Valid, newer, and asking for a protective stop: must be ignored.
                stop = Command(
                    seq=10_000 + sent,
                    ack=rec.state.seq,
                    mode=Mode.IDLE,
                    flags=1,
                    position_setpoint=np.full(5, 0.0),
                    velocity_setpoint=np.zeros(5),
                )
                intruder.sendto(encode_command(stop), r.server.address)
                sent += 1
    finally:
        intruder.close()
    assert sent == 100
    assert r.server.stats.rejects[Reject.FOREIGN] == 100
    assert not any(rec.state.stopped for rec in records)
    assert r.server.owner == owner


def test_the_protective_stop_latches_at_the_device_and_needs_reset(
    rig: Callable[..., LinkRig],
) -> None:
    req = SessionRequest(patient="moderate", duration_s=2.0, seed=6)
    r = rig(req)
    stop_t = reset_t = None
    stopped_seen: list[float] = []
    times: list[float] = []
    for rec in r.session.steps():
        times.append(rec.t)
        if rec.state.stopped:
            stopped_seen.append(rec.t)
        if stop_t is None and rec.t >= 0.5:
            r.session.protective_stop()
            stop_t = rec.t
        elif reset_t is None and rec.t >= 1.0:
            r.session.reset()
            reset_t = rec.t
    assert stop_t is not None and reset_t is not None
    # STOP goes with the next command and latches at once: the STATE after it (one
    # period later) says STOPPED, and so does every one until the RESET has gone.
    assert stopped_seen[0] == pytest.approx(stop_t + 0.02, abs=1e-9)
    assert stopped_seen[-1] == pytest.approx(reset_t + 0.01, abs=1e-9)
    between = [t for t in times if stop_t + 0.015 < t < reset_t + 0.015]
    assert between == stopped_seen


def test_a_period_mismatch_is_named(rig: Callable[..., LinkRig]) -> None:
    req = SessionRequest(patient="moderate", duration_s=1.0, period_s=0.02)
    server = EmulatorServer(emulator_for(req), ("127.0.0.1", 0)).start()
    try:
        session = session_on(UdpDevice(*server.address, 0.01), replace(req, period_s=0.01))
        with pytest.raises(LinkError, match="device's period is 20 ms .* --period-ms 20"):
            session.run()
    finally:
        server.stop()


def test_nothing_listens_beyond_loopback(rig: Callable[..., LinkRig]) -> None:
    r = rig(SessionRequest(duration_s=0.1), proxied=True)
    for sock in (r.server.sock, r.device.sock, r.proxy.host_sock, r.proxy.device_sock):
        assert sock.getsockname()[0] == "127.0.0.1"
    r.session.run()
    bundled, _ = build_session(SessionRequest(device="emulator", duration_s=0.1))
    # The bundled emulator (in its own process) listens on loopback; so does its host.
    assert bundled.device.device_address[0] == "127.0.0.1"  # type: ignore[attr-defined]
    assert bundled.device.address[0] == "127.0.0.1"  # type: ignore[attr-defined]
    bundled.run()


def test_ownership_lapses_and_a_new_host_must_reset(rig: Callable[..., LinkRig]) -> None:
    req = SessionRequest(patient="healthy", duration_s=0.3, seed=7, safe_policy=SafePolicy.WAIT)
    r = rig(req)
    first_owner = r.device.address
    r.session.run()
    time.sleep(1.15)  # SAFE at 50 ms, ownership gone after 1 s
    assert r.server.owner is None and r.server.emulator.safe[0]
    second = UdpDevice(*r.server.address, req.period_s)
    session = session_on(second, replace(req, duration_s=0.5))
    records = list(session.steps())
    assert second.address != first_owner
    assert all(rec.state.safe for rec in records)  # WAIT: nobody sent RESET
    assert all(rec.command.mode == Mode.IDLE for rec in records)
    assert r.server.stats.claims == [f"{a}:{p}" for a, p in (first_owner, second.address)]


def test_run_over_the_emulator_reports_the_link() -> None:
    from tests.test_cli import amadeo

    res = amadeo("run", "--device", "emulator", "--duration", "1", "--json")
    assert res.returncode == 0, res.stderr
    link = json.loads(res.stdout)["link"]
    assert link["states_received"] >= 95 and link["loss_pct"] < 5.0
    assert set(link) >= {
        "commands_sent",
        "rejects",
        "duplicates",
        "late",
        "loss_pct",
        "round_trip_ms",
        "reaction_ms",
    }


def test_states_are_encoded_on_the_wire_from_the_emulator(rig: Callable[..., LinkRig]) -> None:
    """A plain socket can be a host: the device speaks the contract's bytes."""
    req = SessionRequest(duration_s=0.1)
    server = EmulatorServer(emulator_for(req), ("127.0.0.1", 0)).start()
    host = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    host.bind(("127.0.0.1", 0))
    host.settimeout(1.0)
    try:
        claim = Command(1, 0, Mode.IDLE, 0, np.zeros(5), np.zeros(5))
        host.sendto(encode_command(claim), server.address)
        data, addr = host.recvfrom(200)
        assert addr == server.address and len(data) == 108
        fields = STATE_STRUCT.unpack(data)
        assert fields[0] == b"AMS1" and fields[-1] == zlib.crc32(data[:104])
        # STATE 1 acknowledges the claim (seq 1), applied at the device's first tick.
        assert fields[1] == 1 and fields[2] == 1 and fields[5] == Mode.IDLE
    finally:
        host.close()
        server.stop()


def test_run_warns_of_a_stopped_device_and_reset_clears_it(
    rig: Callable[..., LinkRig],
) -> None:
    from tests.test_cli import amadeo

    r = rig(SessionRequest(patient="mild", duration_s=0.3, seed=8))
    for rec in r.session.steps():
        if rec.t >= 0.1:
            r.session.protective_stop()  # and the session ends without a reset
    assert r.server.emulator.stopped[0]
    url = f"udp://127.0.0.1:{r.server.address[1]}"
    time.sleep(1.1)  # the first host's ownership lapses
    held = amadeo("run", "--device", url, "--duration", "0.5", "--json")
    assert held.returncode == 0, held.stderr
    assert "was STOPPED" in held.stderr and "--reset" in held.stderr
    assert r.server.emulator.stopped[0]
    time.sleep(1.1)
    cleared = amadeo("run", "--device", url, "--duration", "0.5", "--reset", "--json")
    assert cleared.returncode == 0 and "STOPPED" not in cleared.stderr
    assert not r.server.emulator.stopped[0]


@pytest.mark.parametrize("host_ms", ["8", "9.9", "10.1", "12"])
def test_run_refuses_a_period_more_than_2_percent_off_the_devices(host_ms: str) -> None:
    """The real command against a 10 ms device: 8 and 12 ms are refused in one line
    naming both periods (exit 2); 9.9 and 10.1 ms run, with no clock event."""
    from tests.test_cli import amadeo

    server = EmulatorServer(emulator_for(SessionRequest()), ("127.0.0.1", 0)).start()
    url = f"udp://127.0.0.1:{server.address[1]}"
    try:
        res = amadeo(
            "run",
            "--device",
            url,
            "--period-ms",
            host_ms,
            "--duration",
            "1",
            "--no-record",
            "--json",
        )
    finally:
        server.stop()
    assert "Traceback" not in res.stderr
    if host_ms in ("8", "12"):
        assert res.returncode == 2
        assert res.stderr.strip() == (
            f"error: the device's period is 10 ms but the session's is {host_ms} ms "
            "(more than 2 % apart): pass --period-ms 10"
        )
        assert server.emulator.exercise_t0 is None  # no ACTIVE command reached it
    else:
        assert res.returncode == 0, res.stderr
        doc = json.loads(res.stdout)
        assert doc["steps"] == round(1.0 / (float(host_ms) / 1e3))
        assert doc["link"]["device_period_ms"] == 10.0
        assert not [e for e in doc["events"] if str(e["event"]).startswith("clock_")]


def test_no_state_from_a_device_serving_another_host() -> None:
    """A device owned by another host ignores this one and sends it nothing: the
    message says it may serve another host (not that nothing listens)."""
    server = EmulatorServer(emulator_for(SessionRequest()), ("127.0.0.1", 0)).start()
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other.bind(("127.0.0.1", 0))
    done = threading.Event()

    def own() -> None:
        seq = 0
        while not done.wait(0.05):
            seq += 1
            idle = Command(seq, 0, Mode.IDLE, 0, np.zeros(5), np.zeros(5))
            other.sendto(encode_command(idle), server.address)

    owner = threading.Thread(target=own)
    owner.start()
    try:
        time.sleep(0.2)
        assert server.owner == other.getsockname()
        link = UdpDevice(
            *server.address, 0.01, config=LinkConfig(connect_timeout_s=0.5, probe_s=0.3)
        )
        with pytest.raises(LinkError, match="may listen there: a device serving another host"):
            link.start()
        # The claims, the IDLE of the close and the probe, all counted and dropped.
        assert server.stats.rejects[Reject.FOREIGN] >= link.counts["commands_sent"] + 1
        assert server.owner == other.getsockname()
    finally:
        done.set()
        owner.join()
        other.close()
        server.stop()


def test_no_clock_event_and_no_loss_over_loopback(rig: Callable[..., LinkRig]) -> None:
    """A clean 10 s session over loopback: no clock event, the clock's figures within
    0.5 %, and the only STATEs lost are periods the device itself was too late to send
    (none, on a quiet machine). (A host reading late, as on a loaded machine: the
    injected-clock test in tests/test_watchdogs.py.)"""
    r = rig(SessionRequest(patient="mild", duration_s=10.0, seed=9))
    summary = r.session.run()
    assert not [e for e in summary.events if str(e["event"]).startswith("clock_")]
    reading = r.device.clock_watch.last
    assert reading is not None and reading.rate is not None
    assert reading.period_s == pytest.approx(0.01, rel=0.005)
    assert reading.rate == pytest.approx(1.0, abs=0.005)
    link = summary.link
    assert link is not None and link["losses"] == 0
    loss = float(link["loss_pct"]) / 100  # type: ignore[arg-type]
    distinct = int(link["states_received"]) + int(link["late"])  # type: ignore[call-overload]
    assert round(distinct * loss / (1 - loss)) == r.server.stats.missed_ticks
