"""The tyroS data interface (``core.tyros``, ``core.tyros_link``, the emulator's
``--protocol tyros``): the records as the public description has them, and the host
driving a tyroS peer written from that description alone (``tests/tyros_peer.py``)
through whole sessions, faults and all. These run in real time (20 Hz)."""

from __future__ import annotations

import contextlib
import json
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from amadeo_console.core.choices import SafePolicy
from amadeo_console.core.link import LinkError
from amadeo_console.core.tyros import (
    Framer,
    Reject,
    RequestRom,
    Rom,
    Sample,
    Target,
    Velocity,
    format_target,
    format_velocity,
    parse_record,
)
from amadeo_console.core.tyros_link import TyrosConfig, TyrosDevice, parse_tyros_url
from amadeo_console.tui.runner import SessionRunner
from amadeo_console.tui.sessions import SessionRequest, session_on
from tests.conftest import ROOT
from tests.tyros_peer import Faults, Peer

# -- the records --------------------------------------------------------------------------


def test_a_sample_with_decimal_commas_and_its_unreliable_clock() -> None:
    line = "<Amadeo>14:12:07\t-0,5\t-1\t0\t-0,25\t-0,75\t1,5\t-2\t0\t3,25\t-0,5</Amadeo>"
    sample = parse_record(line)
    assert isinstance(sample, Sample)
    assert sample.position_au.tolist() == [-0.5, -1.0, 0.0, -0.25, -0.75]
    assert sample.force_n.tolist() == [1.5, -2.0, 0.0, 3.25, -0.5]
    # The mock's clock field (month for minutes) is not read; nor need it be there.
    other = parse_record(line.replace("14:12:07", "14:12:12"))  # the mock's month
    assert isinstance(other, Sample) and other.position_au.tolist() == sample.position_au.tolist()
    no_clock = parse_record("<Amadeo>" + line.split("\t", 1)[1])
    assert isinstance(no_clock, Sample) and no_clock.force_n.tolist() == sample.force_n.tolist()
    # A decimal point is taken for a comma.
    assert isinstance(parse_record(line.replace(",", ".")), Sample)


@pytest.mark.parametrize(
    ("line", "why"),
    [
        ("<Amadeo>12:00:00\t-0,5\t-0,5</Amadeo>", Reject.FIELDS),
        ("<Amadeo>12:00:00\t" + "\t".join(["x"] * 10) + "</Amadeo>", Reject.NUMBER),
        ("<Amadeo>12:00:00\t" + "\t".join(["nan"] * 10) + "</Amadeo>", Reject.NUMBER),
        ("<Amadeo>12:00:00\t" + "\t".join(["-1,5"] * 5 + ["0"] * 5) + "</Amadeo>",
         Reject.POSITION_RANGE),
        ("<Amadeo>12:00:00\t" + "\t".join(["0,1"] * 5 + ["0"] * 5) + "</Amadeo>",
         Reject.POSITION_RANGE),
        ("<Amadeo>12:00:00\t" + "\t".join(["-0,5"] * 5 + ["500"] * 5) + "</Amadeo>",
         Reject.FORCE_RANGE),
        ("<Pablo>12:00:00</Pablo>", Reject.MALFORMED),
        ("<Amadeo>12:00:00\t-0,5", Reject.MALFORMED),
        ("<Amadeo>é</Amadeo>", Reject.MALFORMED),
        ("<AmadeoROM>0\t0\t0\t0\t0\t0\t0\t0\t0\t0</AmadeoROM>", Reject.ROM_RANGE),
    ],
)  # fmt: skip
def test_a_bad_record_is_a_reason_not_an_exception(line: str, why: Reject) -> None:
    assert parse_record(line) == why


def test_the_rom_maps_extension_to_0_mm_and_flexion_to_100_mm() -> None:
    text = "<AmadeoROM>-0,1\t-0,1\t-0,2\t-0,1\t-0,1\t-0,9\t-0,9\t-0,8\t-0,9\t-0,9</AmadeoROM>"
    rom = parse_record(text)
    assert isinstance(rom, Rom)
    assert rom.to_mm(np.array([-0.1, -0.9, -0.2, -0.5, -0.1])).tolist() == pytest.approx(
        [0.0, 100.0, 0.0, 50.0, 0.0]
    )
    # Back, within -1 ... 0: 100 mm is the flexion limit, beyond is clipped to -1.
    assert rom.to_au(np.array([0.0, 100.0, 50.0, 200.0, -200.0])).tolist() == pytest.approx(
        [-0.1, -0.9, -0.5, -1.0, 0.0]
    )
    # 1 cm/s is 10 mm/s, a tenth of the span (0.8 au) per second; capped at 0.2 au/s.
    assert rom.velocity_au_s(np.array([1.0, 10.0, 0.0, 1.0, 1.0])).tolist() == pytest.approx(
        [0.08, 0.2, 0.0, 0.08, 0.08]
    )


def test_commands_are_ascii_with_three_decimals_and_a_point() -> None:
    target = format_target(np.array([-0.12345, -1.2, 0.3, -0.5, -0.0004]))
    assert target == (
        b"<AmadeoCmd><targetPos>-0.123\t-1.000\t0.000\t-0.500\t-0.000</targetPos></AmadeoCmd>\r\n"
    )
    velocity = format_velocity(np.array([0.05, 0.5, -1.0, 0.0, 0.1999]))
    assert velocity == (
        b"<AmadeoCmd><velocity>0.050\t0.200\t0.000\t0.000\t0.200</velocity></AmadeoCmd>\r\n"
    )
    assert isinstance(parse_record(target.decode().strip()), Target)
    assert isinstance(parse_record(velocity.decode().strip()), Velocity)
    assert isinstance(parse_record("<AmadeoCmd><requestROM/></AmadeoCmd>"), RequestRom)


def test_a_record_split_at_a_tcp_boundary_waits_for_its_rest() -> None:
    framer = Framer()
    line = b"<Amadeo>12:00:00\t" + b"\t".join([b"-0,5"] * 10) + b"</Amadeo>\r\n"
    assert framer.feed(line[:20]) == [] and framer.partial
    assert framer.feed(line[20:] + line + line[:5]) == [line.decode().strip()] * 2
    assert framer.partial
    # Junk with no end is dropped once it is longer than any record.
    assert framer.feed(b"x" * 5000) == [Reject.TOO_LONG] and not framer.partial


def test_the_url_takes_tyros_default_port() -> None:
    assert parse_tyros_url("tyros://10.0.0.7") == ("10.0.0.7", 61585)
    assert parse_tyros_url("tyros://lab-pc:4000") == ("lab-pc", 4000)
    for bad in ("udp://x:1", "tyros://", "tyros://x:port", "tyros://x:1/path"):
        with pytest.raises(LinkError, match="tyros://HOST"):
            parse_tyros_url(bad)


# -- the host against a tyroS peer -------------------------------------------------------


def session(peer: Peer, duration_s: float, policy: SafePolicy = SafePolicy.RESET, **config):  # noqa: ANN003, ANN201
    device = TyrosDevice("127.0.0.1", peer.port, 0.05, url=peer.url, config=TyrosConfig(**config))
    req = SessionRequest(
        device=peer.url, patient="moderate", duration_s=duration_s, period_s=0.05,
        safe_policy=policy,
    )  # fmt: skip
    return device, session_on(device, req)


@pytest.fixture
def peer() -> Peer:
    p = Peer().start()
    yield p
    p.stop()


def test_the_host_drives_tyros_through_a_whole_session(peer: Peer) -> None:
    device, s = session(peer, 3.0)
    summary = s.run()
    link = summary.link
    # 60 periods; a sample more than 1.5 periods late (a loaded machine) may skip one.
    assert summary.steps >= 58 and summary.ended is None
    assert peer.rom_requests == 1 and link["rom"] == {
        "extension_au": list(peer.extension), "flexion_au": list(peer.flexion)
    }  # fmt: skip
    assert link["rejects"] == {} and link["disconnects"] == 0
    assert 45.0 <= link["measured_period_ms"] <= 55.0
    # Every target within -1 ... 0 with three decimals, every velocity within 0 ... 0.2.
    assert len(peer.targets) >= 55
    assert all(re.fullmatch(r"(-?\d\.\d{3}\t){4}-?\d\.\d{3}", t) for t in peer.target_texts)
    assert all(-1.0 <= p <= 0.0 for t in peer.targets for p in t)
    assert all(0.0 <= v <= 0.2 for vs in peer.velocities for v in vs)


def test_states_carry_the_rom_mapping_and_our_force_sign(peer: Peer) -> None:
    device = TyrosDevice("127.0.0.1", peer.port, 0.05, url=peer.url)
    first = device.start()
    try:
        expected_mm = (
            100.0
            * (np.array(peer.extension) + 0.15)
            / (np.array(peer.extension) - np.array(peer.flexion))
        )
        assert first.position.tolist() == pytest.approx(expected_mm.tolist(), abs=1e-6)
        assert first.force.tolist() == pytest.approx([-f for f in peer.force_n])
        later = device.receive()
        assert later.seq == first.seq + 1 and later.device_time_us > first.device_time_us
    finally:
        device.close()


def test_partial_malformed_and_out_of_range_lines_are_counted_and_survived() -> None:
    peer = Peer(Faults(split_lines=True, malformed_every=7, out_of_range_every=11)).start()
    try:
        _, s = session(peer, 3.0)
        summary = s.run()
    finally:
        peer.stop()
    link = summary.link
    # Its whole length (60 periods); a line split late may cost a period.
    assert summary.steps >= 56 and summary.ended is None
    rejects = link["rejects"]
    assert rejects.get("number", 0) + rejects.get("fields", 0) >= peer.malformed_sent - 1
    assert rejects.get("position_range", 0) >= peer.out_of_range_sent - 1
    assert peer.malformed_sent >= 8 and peer.out_of_range_sent >= 5
    assert link["partial_reads"] >= 50  # nearly every line came in two reads


def test_a_dropped_connection_holds_the_session_reconnects_and_resumes() -> None:
    peer = Peer(Faults(close_after_s=1.0)).start()
    try:
        _, s = session(peer, 4.0)
        summary = s.run()
    finally:
        peer.stop()
    link = summary.link
    kinds = [e["event"] for e in link["events"]]
    # Its whole length (80 periods), the second or so without samples missing.
    assert summary.ended is None and 50 <= summary.steps <= 70
    assert link["disconnects"] == 1 and link["connects"] == 2 and peer.clients == 2
    for kind in ("tyros_disconnected", "link_lost", "tyros_reconnected", "link_recovered"):
        assert kind in kinds
    engine = [e["event"] for e in summary.events]
    # Back, the device is SAFE until a RESET (here the batch policy sends it).
    assert "device_safe" in engine and "resumed" in engine
    assert 10.0 <= link["loss_pct"] <= 40.0
    assert link["loss_pct"] == pytest.approx(100 * (80 - summary.steps) / 80, abs=2.0)


def test_a_second_client_is_refused_with_one_line(peer: Peer) -> None:
    first = TyrosDevice("127.0.0.1", peer.port, 0.05, url=peer.url)
    first.start()
    try:
        second = TyrosDevice("127.0.0.1", peer.port, 0.05, url=peer.url)
        with pytest.raises(LinkError, match="closed the connection at once: tyroS serves one"):
            second.start()
        assert peer.refused == 1
    finally:
        first.close()


def test_before_calibration_nothing_listens_and_the_message_says_so() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    device = TyrosDevice("127.0.0.1", port, 0.05)
    with pytest.raises(LinkError, match="only after the Amadeo is calibrated"):
        device.start()


def test_a_session_period_off_the_samples_is_refused_naming_the_right_one(peer: Peer) -> None:
    device = TyrosDevice("127.0.0.1", peer.port, 0.01, url=peer.url)
    # The peer sends every 50 ms; measured over 8 samples, give or take a few tenths.
    near_50 = "(4[5-9]|5[0-5])"
    with pytest.raises(LinkError, match=rf"every {near_50}\.\d ms.*--period-ms {near_50}$"):
        device.start()


def test_without_a_rom_answer_the_session_is_refused() -> None:
    peer = Peer(Faults(answer_rom=False)).start()
    device = TyrosDevice(
        "127.0.0.1", peer.port, 0.05, url=peer.url, config=TyrosConfig(rom_timeout_s=0.3)
    )
    try:
        with pytest.raises(LinkError, match=r"did not answer <requestROM/> within 0.3 s"):
            device.start()
        # Released, holding: velocity 0, the target the slides' own position (in au: no
        # map needed), nothing else.
        assert peer.velocities == [[0.0] * 5] and peer.targets == [[-0.15] * 5]
    finally:
        peer.stop()


def test_a_rom_that_changes_in_a_session_latches_safe_and_one_unasked_is_counted() -> None:
    device = TyrosDevice("127.0.0.1", 1, 0.05)
    first = Rom(np.full(5, -0.1), np.full(5, -0.9))
    device._rom_awaited = True  # noqa: SLF001 - as after a connection's requestROM
    device._take_rom(first, 0.0)  # noqa: SLF001
    assert device.rom == first and not device.safe
    device._take_rom(Rom(np.full(5, -0.2), np.full(5, -0.9)), 1.0)  # noqa: SLF001
    assert device.rom == first and device.rejects["rom_unasked"] == 1
    device._rom_awaited = True  # noqa: SLF001 - a reconnect asked again
    device._take_rom(Rom(np.full(5, -0.2), np.full(5, -0.9)), 2.0)  # noqa: SLF001
    assert device.safe and device.events[-1][1] == "tyros_rom_changed"
    assert device.safe_reason == "tyroS reported another ROM"


def test_a_position_far_beyond_the_rom_is_counted_and_taken() -> None:
    """With a ROM of -0.1 ... -0.9 au (0.8 au wide), 0 au is 12.5 % past the extension
    limit, beyond the protocol's measured range (-5 ... 105 mm): counted, and taken as
    where the slide is (-12.5 mm); -0.08 au (2.5 % past) is not counted."""
    device = TyrosDevice("127.0.0.1", 1, 0.05)
    device._rom_awaited = True  # noqa: SLF001 - as after a connection's requestROM
    device._take_rom(Rom(np.full(5, -0.1), np.full(5, -0.9)), 0.0)  # noqa: SLF001

    def line(thumb: str) -> bytes:
        rest = "\t-0,5" * 4 + "\t0,1" * 5
        return f"<Amadeo>12:00:00\t{thumb}{rest}</Amadeo>\r\n".encode()

    assert device._take(line("0,0"), 1.0)  # noqa: SLF001
    assert device.counts["beyond_rom"] == 1 and not device.rejects
    assert device._state(1.0).position[0] == pytest.approx(-12.5)  # noqa: SLF001
    assert device._take(line("-0,08"), 1.05)  # noqa: SLF001
    assert device.counts["samples"] == 2 and device.counts["beyond_rom"] == 1
    assert device._state(1.05).position[0] == pytest.approx(-2.5)  # noqa: SLF001


def run_in_thread(s) -> tuple[threading.Thread, dict]:  # noqa: ANN001
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(summary=s.run()))
    thread.start()
    return thread, result


def test_a_protective_stop_holds_the_slides_where_they_are(peer: Peer) -> None:
    device, s = session(peer, 3.0, policy=SafePolicy.WAIT)
    thread, _ = run_in_thread(s)
    time.sleep(1.5)
    moving = [v for v in peer.velocities if any(v)]
    s.protective_stop()
    stopped_at = time.monotonic()
    thread.join(timeout=10.0)
    assert moving, "the session drove the slides before the stop"
    # From one period after the stop: velocity 0, and targets where the slides are.
    later = [i for i, (at, _) in enumerate(peer.received_at) if at > stopped_at + 0.1]
    kinds = [peer.received_at[i][1] for i in later]
    velocities = peer.velocities[-kinds.count("velocity") :] if "velocity" in kinds else []
    assert velocities and all(v == [0.0] * 5 for v in velocities)
    targets = peer.targets[-kinds.count("target") :]
    assert len(targets) >= 20 and all(t == targets[0] for t in targets)
    assert targets[0] == pytest.approx(peer.positions, abs=1e-3)
    assert device.stopped


def test_a_stalled_tyros_gets_the_hold_and_the_session_resumes_safe() -> None:
    """Samples stop with the connection open (tyroS would go on to the last target):
    the device sends the hold at once and every 100 ms, and back it is SAFE."""
    peer = Peer(Faults(stall_at_s=1.5, stall_for_s=1.0)).start()
    try:
        _, s = session(peer, 4.0)
        thread, result = run_in_thread(s)
        thread.join(timeout=20.0)
    finally:
        peer.stop()
    summary = result["summary"]
    kinds = [e["event"] for e in summary.link["events"]]
    assert "link_lost" in kinds and "link_recovered" in kinds
    assert summary.link["disconnects"] == 0 and summary.link["losses"] == 1
    # The stall, as the peer sent it: the last sample before the gap, the first after.
    gaps = np.diff(peer.sent_at)
    i = int(np.argmax(gaps))
    stalled, resumed = peer.sent_at[i], peer.sent_at[i + 1]
    assert 0.9 <= resumed - stalled <= 1.2
    during = [(at, k) for at, k in peer.received_at if stalled < at < resumed]
    velocities = [at for at, k in during if k == "velocity"]
    # The hold: velocity 0 within 0.35 s (lost after 150 ms), then the same target again
    # every 100 ms.
    assert velocities and velocities[0] - stalled <= 0.35
    arrivals = [at for at, k in peer.received_at if k == "target"]  # peer.targets' order
    held = [peer.targets[j] for j, at in enumerate(arrivals) if stalled + 0.35 < at < resumed]
    assert len(held) >= 5 and all(h == held[0] for h in held)
    engine = [e["event"] for e in summary.events]
    assert "device_safe" in engine and "resumed" in engine


def test_the_console_names_why_tyros_is_safe_and_reset_clears_it() -> None:
    """tyroS has no watchdog: the console's alarm says the link was lost, not that a
    watchdog latched; r (``Session.reset``) clears it."""
    peer = Peer(Faults(close_after_s=1.0)).start()
    stack = contextlib.ExitStack()
    try:
        device, s = session(peer, 30.0, policy=SafePolicy.WAIT)
        runner = SessionRunner(s)
        stack.callback(runner.wait, timeout=10)
        stack.callback(runner.stop)
        runner.start()
        deadline = time.monotonic() + 10.0
        alarms: tuple[str, ...] = ()
        while time.monotonic() < deadline:
            snap = runner.snapshot()
            if snap.link == "SAFE":
                alarms = snap.alarms
                break
            time.sleep(0.05)
        assert alarms == ("DEVICE SAFE: the tyroS link was lost (press r to reset)",)
        runner.reset()
        deadline = time.monotonic() + 5.0
        while runner.snapshot().link != "ok" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert runner.snapshot().link == "ok" and device.safe_reason is None
    finally:
        stack.close()
        peer.stop()


# -- the emulator as tyroS ---------------------------------------------------------------


def test_amadeo_run_over_tyros_against_the_emulator(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cli = [sys.executable, "-m", "amadeo_console.tui.cli"]
    emulator = subprocess.Popen(
        [*cli, "emulator", "--protocol", "tyros", "--bind", f"127.0.0.1:{port}", "--duration",
         "40"],
        stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    try:
        # Ready once it says where it listens (its kernels compile first).
        assert emulator.stderr is not None
        deadline = time.monotonic() + 120.0
        seen = ""
        while "listening on" not in seen and time.monotonic() < deadline:
            seen = emulator.stderr.readline()
        assert "(tyros)" in seen
        url = f"tyros://127.0.0.1:{port}"
        res = subprocess.run(
            [*cli, "run", "--device", url, "--period-ms", "50", "--duration", "3", "--json",
             "--no-record"],
            capture_output=True, text=True, cwd=ROOT, timeout=120,
        )  # fmt: skip
        assert res.returncode == 0, res.stderr
        summary = json.loads(res.stdout)
        assert summary["steps"] == 60 and summary["link"]["rejects"] == {}
        assert summary["link"]["rom"]["extension_au"] == [-0.04, -0.05, -0.05, -0.06, -0.07]
        # A second client while the first is on: refused, in one line.
        held = TyrosDevice("127.0.0.1", port, 0.05)
        held.start()
        try:
            again = subprocess.run(
                [*cli, "run", "--device", url, "--period-ms", "50", "--duration", "1"],
                capture_output=True, text=True, cwd=ROOT, timeout=120,
            )  # fmt: skip
        finally:
            held.close()
        assert again.returncode == 2
        assert again.stderr.strip().splitlines()[-1].startswith("error: ")
        assert "tyroS serves one client" in again.stderr
    finally:
        emulator.terminate()
        _, err = emulator.communicate(timeout=10)
    assert "refused 1" in err


def test_the_recording_names_what_the_link_counted(tmp_path: Path) -> None:
    from amadeo_console.core.recording import read_recording
    from amadeo_console.tui.sessions import build_recorded_session

    peer = Peer(Faults(malformed_every=5)).start()
    try:
        req = SessionRequest(device=peer.url, duration_s=2.0, period_s=0.05)
        summary = build_recorded_session(req, tmp_path).run()
    finally:
        peer.stop()
    messages = [m["message"] for m in read_recording(Path(summary.recording["path"])).messages[
        "/amadeo/events"]]  # fmt: skip
    assert any(m.startswith("tyros_rom: ") for m in messages)
    (stats,) = [m for m in messages if m.startswith("link_stats: ")]
    counted = json.loads(stats.removeprefix("link_stats: "))
    assert counted["rejects"] == summary.link["rejects"] and sum(counted["rejects"].values()) >= 6
    assert counted["protocol"] == "tyros" and counted["samples"] >= 40


def test_a_tyros_session_runs_the_exercise_slowed_to_tyros_speed() -> None:
    from amadeo_console.core.controllers import ControllerConfig
    from amadeo_console.core.exercise import (
        ContinuousPassiveMotion,
        ExerciseConfig,
        GraspRelease,
        within_speed,
    )
    from amadeo_console.tui.sessions import at_tyros_speed, controller_config, emulator_for

    # 0.2 au/s over a full-range ROM (1 au in 100 mm) is 20 mm/s: targets keep to 18.
    usual = ExerciseConfig()
    slowed = within_speed(usual, 20.0)
    t = np.linspace(0.0, 3 * slowed.cycle_s, 20001)
    _, v = GraspRelease(slowed)(t)
    assert np.max(np.abs(v)) == pytest.approx(18.0, rel=1e-3)
    _, v_usual = GraspRelease(usual)(t)
    assert np.max(np.abs(v_usual)) > 44.0  # the usual exercise: too fast for tyroS
    _, v_cpm = ContinuousPassiveMotion(slowed)(t)
    assert np.max(np.abs(v_cpm)) == pytest.approx(18.0)
    assert within_speed(slowed, 20.0) == slowed  # slow enough already: unchanged
    # Host and emulated patient run the same slowed exercise; other devices the usual.
    req = SessionRequest(device="tyros://127.0.0.1", period_s=0.05)
    assert controller_config(req).exercise == slowed
    assert emulator_for(req).intention.cfg == slowed
    # What amadeo emulator --protocol tyros serves (tyros:// or not, its own request).
    assert at_tyros_speed(ControllerConfig()).exercise == slowed
    assert controller_config(SessionRequest(device="sim")).exercise == usual
