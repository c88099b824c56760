"""The protocol's deadlines, on injected clocks: the device watchdog (SAFE 50 ms after
the last valid command), ownership (1 s), the host watchdog (link lost after 100 ms),
the claim and loss IDLE cadence (100 ms) and giving up. No wall-clock time here: the
real-time link tests check the same behaviour end to end."""

from __future__ import annotations

import contextlib
import gc
import socket
import time
from collections import deque
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from amadeo_console.core.controllers import ControllerConfig
from amadeo_console.core.device import LinkEvent
from amadeo_console.core.engine import warm_up
from amadeo_console.core.link import PROBE, LinkConfig, LinkError, LinkLost, UdpDevice
from amadeo_console.core.protocol import (
    Command,
    Mode,
    State,
    decode_command,
    decode_state,
    encode_command,
    encode_state,
)
from amadeo_console.core.recording import EVENTS, WARNING, read_recording
from amadeo_console.emulator.patient import preset
from amadeo_console.emulator.robot import Emulator
from amadeo_console.emulator.robot import warm_up as warm_up_device
from amadeo_console.emulator.server import EmulatorServer
from amadeo_console.tui.sessions import SessionRequest, attach_recorder, emulator_for, session_on


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def command(seq: int, ack: int = 0, flags: int = 0) -> bytes:
    return encode_command(Command(seq, ack, Mode.ACTIVE, flags, np.full(5, 20.0), np.ones(5)))


@pytest.fixture
def sink() -> Iterator[socket.socket]:
    """Where the code under test sends: a socket nobody answers from."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    yield s
    s.close()


def drain(sock: socket.socket) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(sock.recv(200))
        except BlockingIOError:
            return out


@pytest.fixture
def server() -> Iterator[tuple[EmulatorServer, FakeClock]]:
    clock = FakeClock()
    # A 7 ms period: the watchdog's 50 ms falls between two ticks (49 and 56 ms).
    s = EmulatorServer(emulator_for(SessionRequest(period_s=0.007)), ("127.0.0.1", 0), clock=clock)
    yield s, clock
    s.stop()


def test_the_device_latches_safe_50_ms_after_the_last_valid_command(
    server: tuple[EmulatorServer, FakeClock], sink: socket.socket
) -> None:
    s, clock = server
    owner = sink.getsockname()
    t0 = clock.now
    s.handle(command(1), owner, t0)
    assert s.owner == owner
    s._tick(t0, t0)  # STATE 1
    s.handle(command(2, ack=1), owner, t0 + 0.001)  # the last command it gets
    last = t0 + 0.001
    # The loop wakes for the watchdog, not only for ticks: at exactly 50 ms.
    clock.now = last + 0.040
    assert s._next_wake(clock.now) == pytest.approx(t0 + 0.007)  # the next tick first
    for k in range(1, 8):
        s._tick(t0 + k * 0.007, t0 + k * 0.007)
    assert s._next_wake(t0 + 0.0495) == pytest.approx(last + 0.050)
    s._watchdog(last + 0.0499)
    assert not s.emulator.safe[0]
    s._watchdog(last + 0.050)
    assert s.emulator.safe[0]
    assert s.stats.safe_latches == [pytest.approx(0.050)]
    # Latched: commands are taken (they feed the watchdog) but only RESET clears it.
    s.handle(command(3), owner, last + 0.06)
    assert s.emulator.safe[0]
    s.handle(command(4, flags=2), owner, last + 0.07)
    assert not s.emulator.safe[0]


def test_a_stop_latches_at_once_and_only_reset_clears_it(
    server: tuple[EmulatorServer, FakeClock], sink: socket.socket
) -> None:
    s, clock = server
    owner = sink.getsockname()
    s.handle(command(1), owner, clock.now)
    s.handle(command(2, flags=1), owner, clock.now)
    assert s.emulator.stopped[0] and s.state().stopped
    s.handle(command(3), owner, clock.now)
    assert s.emulator.stopped[0]
    s.handle(command(4, flags=3), owner, clock.now)  # STOP and RESET: STOP wins
    assert s.emulator.stopped[0]
    s.handle(command(5, flags=2), owner, clock.now)
    assert not s.emulator.stopped[0]


def test_ownership_lapses_after_1_s_and_not_before(
    server: tuple[EmulatorServer, FakeClock], sink: socket.socket
) -> None:
    s, clock = server
    owner, other = sink.getsockname(), ("127.0.0.1", 9)
    t0 = clock.now
    s.handle(command(1), owner, t0)
    s._watchdog(t0 + 0.999)
    s.handle(command(1), other, t0 + 0.999)
    assert s.owner == owner and s.stats.rejects["foreign"] == 1
    s._watchdog(t0 + 1.0)
    assert s.owner is None
    s.handle(command(1), other, t0 + 1.001)  # a new owner, whose seq starts anew
    assert s.owner == other and s.stats.commands_accepted == 2


class QuietLink(UdpDevice):
    """A host link on a fake clock where no datagram ever arrives: waiting moves the
    clock to the end of the wait."""

    def __init__(self, device: tuple[str, int], clock: FakeClock, **config: float) -> None:
        super().__init__(*device, 0.01, config=LinkConfig(**config), clock=clock)
        self.fake = clock

    def _receive(self, until: float) -> State | None:
        self.fake.now = max(self.fake.now, until)
        return None


def test_the_host_declares_the_link_lost_after_100_ms_and_keeps_claiming(
    sink: socket.socket,
) -> None:
    clock = FakeClock()
    link = QuietLink(sink.getsockname(), clock, give_up_s=1.0)
    t0 = clock.now  # the last valid STATE, as far as the link knows
    with pytest.raises(LinkLost, match="lost for 1.0 s: gave up"):
        link.receive()
    assert link.lost_detected_s == [pytest.approx(0.100)]
    assert link.events[0][1] == "link_lost" and link.events[0][0] == pytest.approx(0.100)
    # IDLE every 100 ms while lost: at 0.1, 0.2, ... 0.9 s (then it gave up at 1 s).
    idle = [decode_command(d) for d in drain(sink)]
    assert len(idle) == 9
    assert all(c.mode == Mode.IDLE and c.flags == 0 for c in idle)  # type: ignore[union-attr]
    assert clock.now == pytest.approx(t0 + 1.0)
    link.close()


def test_claiming_sends_idle_every_100_ms_until_the_timeout(sink: socket.socket) -> None:
    clock = FakeClock()
    link = QuietLink(sink.getsockname(), clock, connect_timeout_s=0.35)
    with pytest.raises(LinkError, match=r"no STATE from udp://127\.0\.0\.1:\d+ within 0\.35 s"):
        link.start()
    got = drain(sink)
    assert PROBE in got  # (what asks whether anything listens: tests below)
    claims = [decode_command(d) for d in got if d != PROBE]
    # At 0, 0.1, 0.2 and 0.3 s; then one IDLE from close (leaving the device IDLE).
    assert len(claims) == 5
    assert [c.seq for c in claims] == [1, 2, 3, 4, 5]  # type: ignore[union-attr]
    assert all(c.mode == Mode.IDLE and c.ack == 0 for c in claims)  # type: ignore[union-attr]


def test_a_stop_frees_the_motors_for_the_whole_period_it_arrives_in(
    server: tuple[EmulatorServer, FakeClock], sink: socket.socket
) -> None:
    s, clock = server
    owner = sink.getsockname()
    t0 = clock.now
    s.handle(command(1), owner, t0)
    s._tick(t0, t0)
    s.handle(command(2, ack=1), owner, t0 + 0.001)
    s._tick(t0 + 0.007, t0 + 0.007)  # ACTIVE from here; this period integrated ahead
    assert np.any(s.emulator.truth().motor_force_n != 0.0)
    s.handle(command(3, ack=2, flags=1), owner, t0 + 0.008)  # STOP, mid-period
    # The period the STOP arrived in is integrated again with the motors free.
    assert np.all(s.emulator.truth().motor_force_n == 0.0)
    assert s.state().stopped


def test_a_host_back_after_its_ownership_lapsed_keeps_its_sequence(
    server: tuple[EmulatorServer, FakeClock], sink: socket.socket
) -> None:
    s, clock = server
    owner = sink.getsockname()
    t0 = clock.now
    s.handle(command(1), owner, t0)
    s.handle(command(50), owner, t0 + 0.01)
    s._watchdog(t0 + 1.01)  # SAFE, and the ownership lapses
    assert s.owner is None and s.emulator.safe[0]
    s.handle(command(50, flags=2), owner, t0 + 1.02)  # a stale duplicate asking RESET
    assert s.owner == owner and s.emulator.safe[0]
    assert s.stats.rejects["duplicate"] == 1
    s.handle(command(51, flags=2), owner, t0 + 1.03)  # newer: applied
    assert not s.emulator.safe[0]


def test_a_slow_host_has_not_lost_the_link(sink: socket.socket) -> None:
    """A STATE waiting in the socket while the host was busy for 130 ms is taken."""
    clock = FakeClock()
    link = UdpDevice(*sink.getsockname(), 0.01, clock=clock)
    state = State(7, 0, 0, 0, Mode.IDLE, np.zeros(5), np.zeros(5))
    sink.sendto(encode_state(state), link.address)
    time.sleep(0.05)  # the datagram is in the link's socket (no clock involved)
    clock.now += 0.130
    got = link.receive()
    assert got.seq == 7 and not link.lost and link.events == []
    link.close()


def test_warm_up_freezes_the_objects_so_far_for_the_collector() -> None:
    """A full garbage collection after the kernels are compiled scans some 340,000
    objects (about 250 ms): the warm-ups before a real-time clock collect once and
    freeze what is left, so later collections leave those objects alone."""
    gc.unfreeze()
    assert gc.get_freeze_count() == 0
    warm_up(ControllerConfig(), 0.01)
    frozen = gc.get_freeze_count()
    assert frozen > 1000
    em = Emulator([preset("mild")], lambda t: (t * 0.0, t * 0.0), seed=0)
    warm_up_device(em)
    assert gc.get_freeze_count() >= frozen


def idle(seq: int, ack: int = 0) -> bytes:
    return encode_command(Command(seq, ack, Mode.IDLE, 0, np.full(5, 10.0), np.zeros(5)))


def test_the_patient_begins_the_exercise_with_the_owners_session(
    server: tuple[EmulatorServer, FakeClock], sink: socket.socket
) -> None:
    """A host measuring the device's period answers its first STATEs with IDLE: the
    patient waits, and starts the exercise at the STATE the first ACTIVE command
    answers (the session's time 0), as in sim; a host back after its ownership lapsed
    finds the exercise going on."""
    s, clock = server
    owner = sink.getsockname()
    t0 = clock.now
    s.handle(idle(1), owner, t0)
    for k in range(1, 26):  # STATEs 1-25, each answered with IDLE
        s._tick(t0 + (k - 1) * 0.007, t0 + (k - 1) * 0.007)
        s.handle(idle(k + 1, ack=k), owner, t0 + (k - 1) * 0.007 + 0.001)
    assert s.emulator.exercise_t0 is None
    s._tick(t0 + 25 * 0.007, t0 + 25 * 0.007)  # STATE 26, at 175 ms of emulated time
    sent = decode_state(drain(sink)[-1])
    assert sent.seq == 26 and sent.device_time_us == 175_000  # type: ignore[union-attr]
    s.handle(command(27, ack=26), owner, t0 + 25 * 0.007 + 0.001)
    assert s.emulator.exercise_t0 == pytest.approx(0.175)
    s.handle(command(28, ack=26), owner, t0 + 25 * 0.007 + 0.002)
    assert s.emulator.exercise_t0 == pytest.approx(0.175)  # once per session
    s._watchdog(t0 + 25 * 0.007 + 1.01)  # the ownership lapses; the same host comes back
    s.handle(command(29), owner, t0 + 25 * 0.007 + 1.02)
    assert s.emulator.exercise_t0 == pytest.approx(0.175)


# -- the device is the clock, and the host checks it --------------------------------

Arrival = tuple[float, int, int]
"""A scripted STATE: (host time it arrives, s; seq; device_time_us)."""


class ScriptedLink(UdpDevice):
    """A host link on a fake clock, fed by a scripted device: each wait delivers the
    next STATE due by its end over a real socket (moving the clock to its arrival) or
    moves the clock to the end of the wait. The device ignores what the host sends."""

    def __init__(
        self,
        device: socket.socket,
        clock: FakeClock,
        period_s: float,
        script: list[Arrival],
        **config: float,
    ) -> None:
        super().__init__(*device.getsockname(), period_s, config=LinkConfig(**config), clock=clock)
        self.fake = clock
        self.device = device
        self.script = deque(script)

    def _receive(self, until: float) -> State | None:
        if self.script and self.script[0][0] <= until:
            at, seq, device_us = self.script.popleft()
            self.fake.now = max(self.fake.now, at)
            state = State(seq, 0, device_us, 0, Mode.IDLE, np.full(5, 10.0), np.zeros(5))
            self.device.sendto(encode_state(state), self.address)
            # On loopback the datagram is there at once (the wait is a real one).
            return super()._receive(self.fake.now + 1.0)
        self.fake.now = max(self.fake.now, until)
        return None


def steady(
    n: int,
    device_period_us: float,
    host_period_s: float,
    t0: float = 1000.0,
    seq0: int = 1,
    us0: int = 5_000_000,
) -> list[Arrival]:
    """``n`` STATEs of a device that has run for ``us0`` µs, one per ``host_period_s``
    of the host's clock, stamped ``device_period_us`` apart by the device's."""
    return [(t0 + k * host_period_s, seq0 + k, us0 + round(k * device_period_us)) for k in range(n)]


def commands(sock: socket.socket) -> list[Command]:
    return [c for c in map(decode_command, drain(sock)) if isinstance(c, Command)]


@pytest.mark.parametrize("jitter_us", [0, 1000])
@pytest.mark.parametrize("host_ms", [8.0, 9.9, 10.1, 12.0])
def test_the_host_measures_the_devices_period_and_refuses_a_mismatch(
    sink: socket.socket, host_ms: float, jitter_us: int
) -> None:
    """A 10 ms device (its clock's timestamps exact, or jittering by up to 1 ms): the
    host measures its period over its first 0.25 s, answering with IDLE only, and
    refuses a session period more than 2 % off in one line naming both."""
    clock = FakeClock()
    jitter = np.random.default_rng(13).uniform(-jitter_us, jitter_us, 200).round()
    script = [
        (t, seq, us + int(j))
        for (t, seq, us), j in zip(steady(200, 1e4, 0.01), jitter, strict=True)
    ]
    link = ScriptedLink(sink, clock, host_ms / 1e3, script)
    if host_ms in (8.0, 12.0):
        with pytest.raises(LinkError) as raised:
            link.start()
        message = str(raised.value)
        assert "\n" not in message
        assert f"but the session's is {host_ms:g} ms (more than 2 % apart)" in message
        if not jitter_us:
            assert message == (
                f"the device's period is 10 ms but the session's is {host_ms:g} ms "
                "(more than 2 % apart): pass --period-ms 10"
            )
    else:
        first = link.start()
        assert link.stats()["device_period_ms"] == pytest.approx(10.0, rel=0.003)
        # 0.25 s of STATEs (26), each answered with IDLE; the 26th is the session's.
        assert first.seq == 26 and clock.now == pytest.approx(1000.25)
        sent = commands(sink)
        assert [c.ack for c in sent] == list(range(26))
        assert all(c.mode == Mode.IDLE for c in sent)
    assert link.device_period_s == pytest.approx(0.010, rel=0.003)
    link.close()


def test_the_period_measurement_refuses_a_device_whose_clock_stands_still(
    sink: socket.socket,
) -> None:
    clock = FakeClock()
    link = ScriptedLink(sink, clock, 0.01, steady(50, 0.0, 0.01))
    with pytest.raises(LinkError, match="the device's clock does not advance"):
        link.start()


def run_script(link: ScriptedLink) -> list[LinkEvent]:
    """``start`` and the session's receives until the script ends (or the link gives up)."""
    link.start()
    with contextlib.suppress(LinkLost):
        while link.script:
            link.receive()
    link.close()
    return link.events


@pytest.mark.parametrize(
    ("device_us", "host_s", "figures"),
    [
        # Its period (by its clock) goes to 10.3 ms, STATEs coming every 10.3 ms.
        (10_300, 0.0103, "the device's period is 10.300 ms by its clock, the session's 10 ms"),
        # Its clock says 10 ms per period, but they come every 10.3 ms by the host's.
        (10_000, 0.0103, "its clock runs 2.9 % slow against the host's"),
        # Its clock says 9.7 ms per period, STATEs coming every 10 ms: its period by
        # its clock is off at once (its rate, a window later).
        (
            9_700,
            0.0100,
            "the device's period is 9.700 ms by its clock, the session's 10 ms (-3.0 %)",
        ),
    ],
)
def test_a_drift_of_the_device_clock_is_an_event_and_so_is_its_end(
    sink: socket.socket, device_us: int, host_s: float, figures: str
) -> None:
    """3 s as it should be, 3 s drifting by 3 %, 3 s as it should be again: one
    clock_drift event (with the figures) within two windows (about 2 s) of the drift,
    and one clock_recovered within two windows of its end."""
    clock = FakeClock()
    first = steady(300, 1e4, 0.01)
    t, seq, us = first[-1]
    drifting = steady(300, device_us, host_s, t + host_s, seq + 1, us + device_us)
    t, seq, us = drifting[-1]
    back = steady(300, 1e4, 0.01, t + 0.01, seq + 1, us + 10_000)
    link = ScriptedLink(sink, clock, 0.01, [*first, *drifting, *back])
    events = run_script(link)
    assert [kind for _, kind, _ in events] == ["clock_drift", "clock_recovered"]
    (drift_t, _, drift), (back_t, _, recovered) = events
    began, ended = 3.0 - 0.25, 3.0 - 0.25 + 300 * host_s  # session time (0 at 0.25 s)
    assert began < drift_t <= began + 2.1 * 1.03 and ended < back_t <= ended + 2.1 * 1.03
    assert figures in drift and "more than 2 % off" in drift
    assert "(+0.0 %)" in recovered and "within 2 % again" in recovered


def test_no_clock_event_when_the_host_reads_late(sink: socket.socket) -> None:
    """A host that reads STATEs late (a busy machine: delays of 0-3 ms, and every
    second a 60 ms stall after which they come in a burst) sees no drift: each
    window's least delayed STATE is the one compared."""
    clock = FakeClock()
    rng = np.random.default_rng(7)
    script, free_at = [], 0.0
    for t, seq, us in steady(1200, 1e4, 0.01):
        late = rng.exponential(0.001) + (0.060 if seq % 100 == 50 else 0.0)
        free_at = max(free_at, t + late)  # in order: a stalled host reads them all after
        script.append((free_at, seq, us))
    link = ScriptedLink(sink, clock, 0.01, script)
    assert run_script(link) == []
    reading = link.clock_watch.last
    assert reading is not None and reading.rate is not None
    assert reading.period_s == pytest.approx(0.01) and reading.rate == pytest.approx(1, abs=0.002)
    assert link.stats()["loss_pct"] == 0.0


# -- the loss figure counts the periods the host waited through ---------------------


def test_the_loss_counts_the_periods_a_device_stopped_sending(sink: socket.socket) -> None:
    """3 s of STATEs, then none for 2 s (the device stopped sending; its clock ran on),
    then 1 s more with its seq going on from where it stopped: 200 of 600 periods had
    no STATE (the seqs alone would say none)."""
    clock = FakeClock()
    before = steady(300, 1e4, 0.01)
    t, seq, us = before[-1]
    after = steady(100, 1e4, 0.01, t + 2.01, seq + 1, us + 2_010_000)
    link = ScriptedLink(sink, clock, 0.01, [*before, *after])
    events = run_script(link)
    assert [kind for _, kind, _ in events] == ["link_lost", "link_recovered"]
    stats = link.stats()
    assert stats["states_received"] == 400
    assert stats["loss_pct"] == pytest.approx(100 * 200 / 600, abs=0.001)


def test_the_loss_counts_the_outage_the_link_gave_up_on(sink: socket.socket) -> None:
    """1 s of STATEs and then none: the link gives up after 2 s, and 200 of the 300
    periods since the first STATE had none (the figure was 0.0 % before)."""
    clock = FakeClock()
    link = ScriptedLink(sink, clock, 0.01, steady(100, 1e4, 0.01), give_up_s=2.0)
    link.start()
    with pytest.raises(LinkLost):
        while True:
            link.receive()
    assert clock.now == pytest.approx(1000.99 + 2.0)
    link.close()  # (it waits 0.2 s for the device to say IDLE: not counted)
    assert link.stats()["loss_pct"] == pytest.approx(100 * 200 / 300, abs=0.001)


def test_the_loss_of_a_cut_link_is_counted_once(sink: socket.socket) -> None:
    """A device that went on sending while 50 of its STATEs were lost (a cut of 0.5 s):
    the seqs count them, the gap adds nothing: 50 of 400."""
    clock = FakeClock()
    script = [a for a in steady(400, 1e4, 0.01) if not 200 < a[1] <= 250]
    link = ScriptedLink(sink, clock, 0.01, script)
    events = run_script(link)
    assert [kind for _, kind, _ in events] == ["link_lost", "link_recovered"]
    assert link.stats()["loss_pct"] == 12.5


def test_a_clean_link_loses_nothing(sink: socket.socket) -> None:
    clock = FakeClock()
    link = ScriptedLink(sink, clock, 0.01, steady(1000, 1e4, 0.01))
    assert run_script(link) == []
    assert link.stats()["loss_pct"] == 0.0


# -- why no STATE came ---------------------------------------------------------------


def test_no_state_and_nothing_listens() -> None:
    """A port nobody listens on answers the probe with port-unreachable."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()
    clock = FakeClock()
    link = QuietLink(free, clock, connect_timeout_s=0.35)
    with pytest.raises(LinkError) as raised:
        link.start()
    assert str(raised.value) == (
        f"no STATE from udp://127.0.0.1:{free[1]} within 0.35 s: nothing listens at "
        f"udp://127.0.0.1:{free[1]} (port unreachable): is the device (or 'amadeo "
        "emulator') running there?"
    )


def test_no_state_but_something_listens(sink: socket.socket) -> None:
    """Something takes the datagrams and sends no STATE (a device serving another
    host): the message says so, and that its ownership lapses 1 s after that host's
    last command."""
    clock = FakeClock()
    link = QuietLink(sink.getsockname(), clock, connect_timeout_s=0.35, probe_s=0.2)
    with pytest.raises(LinkError) as raised:
        link.start()
    message = str(raised.value)
    assert message.startswith(f"no STATE from udp://127.0.0.1:{sink.getsockname()[1]} within")
    assert "something may listen there: a device serving another host" in message
    assert "a new one 1 s after its host's last command" in message
    assert "nothing listens" not in message and "\n" not in message


def test_a_drift_is_a_session_event_and_in_the_recording(
    sink: socket.socket, tmp_path: Path
) -> None:
    """The engine takes the link's clock events as session events, recorded in
    /amadeo/events (a drift as a warning)."""
    clock = FakeClock()
    first = steady(300, 1e4, 0.01)
    t, seq, us = first[-1]
    drifting = steady(300, 10_300, 0.0103, t + 0.0103, seq + 1, us + 10_300)
    t, seq, us = drifting[-1]
    back = steady(300, 1e4, 0.01, t + 0.01, seq + 1, us + 10_000)
    link = ScriptedLink(sink, clock, 0.01, [*first, *drifting, *back])
    req = SessionRequest(duration_s=8.0)
    session = session_on(link, req)
    recorder = attach_recorder(session, req, tmp_path, "P-0001")
    summary = session.run()
    assert summary.steps == 800 and summary.ended is None
    kinds = [e["event"] for e in summary.events if e["finger"] is None]
    assert kinds == ["clock_drift", "clock_recovered"]
    logged = {e["message"].split(":")[0]: e for e in read_recording(recorder.path).messages[EVENTS]}
    assert logged["clock_drift"]["level"] == WARNING
    assert "10.300 ms by its clock" in logged["clock_drift"]["message"]
    assert "within 2 % again" in logged["clock_recovered"]["message"]
