"""The host side of protocol v1: a ``Device`` spoken to over UDP.

``UdpDevice`` claims the device (an IDLE command every 100 ms until a STATE comes),
then answers every STATE with one COMMAND. It accepts a STATE only from the device's
address, only when it passes every rule of the contract, and only when its seq is
newer than the newest accepted one: a duplicate or older STATE is counted and never
handed to the engine. If STATEs pile up (the host was slow), the newest is answered
and the others are counted as unanswered.

The device is the clock, and the host checks it (``core.device_clock``): ``start``
measures the device's period by its own clock over its first STATEs, answering them
with IDLE, and refuses a session whose period is more than 2 % off; during the
session a drift of the device's clock beyond 2 % (its period by its clock, or its rate
against the host's clock, over windows of about 1 s) is an event, and so is its return.

The host watchdog: with no valid STATE for 100 ms the link is lost. The link raises the
alarm (an event and ``lost``), sends IDLE commands every 100 ms until STATE resumes,
and then hands the engine the device's STATE as it is (SAFE, if its own watchdog
latched): clearing that takes a RESET, which the link sends only when the engine asks.
A link lost for longer than ``give_up_s`` ends the session with ``LinkLost``.

The socket is bound to the local address that routes to the device (loopback for a
loopback device), never to every interface.
"""

from __future__ import annotations

import math
import select
import socket
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, replace
from urllib.parse import urlsplit

import numpy as np

from amadeo_console.core.device import LinkEvent
from amadeo_console.core.device_clock import (
    PERIOD_TOLERANCE,
    ClockWatch,
    measured_period_s,
    period_mismatch,
)
from amadeo_console.core.protocol import (
    N_FINGERS,
    OWNERSHIP_LAPSE_S,
    Command,
    Mode,
    Reject,
    SeqFilter,
    State,
    decode_state,
    encode_command,
    local_address_for,
    next_seq,
    seq_diff,
    seq_newer,
)

_RECV_BYTES = 2048
PROBE = b"amadeo link probe"
"""What ``nothing_listens`` sends: no protocol-v1 message (wrong length)."""
RECEIVE_BUFFER_BYTES = 1 << 20
_SAMPLES = 1 << 16


class LinkError(RuntimeError):
    """The link cannot be set up (no device answering, wrong period, bad URL)."""


class LinkLost(LinkError):
    """The link was lost for longer than ``give_up_s``: the session cannot go on."""


@dataclass(frozen=True)
class LinkConfig:
    lost_after_s: float = 0.100
    """Host watchdog: the link is lost after this long without a valid STATE, s."""
    claim_interval_s: float = 0.100
    """IDLE commands while claiming or while the link is lost, one per this, s."""
    connect_timeout_s: float = 5.0
    """How long to wait for the first STATE, s."""
    give_up_s: float = 10.0
    """A link lost for this long ends the session, s."""
    measure_s: float = 0.25
    """``start`` measures the device's period over its first STATEs, until they span this
    long by the device's clock or this many session periods by seq, s: the start-up
    delay it adds, for a device of the session's period. Timestamps with 1 ms of
    random jitter (standard deviation) give the period to 0.26 % (one standard
    deviation, at 10 ms), against the 2 % tolerance."""
    period_tolerance: float = PERIOD_TOLERANCE
    """The device's period may differ from the session's by this share, at the start
    and during the session (and its clock's rate from the host's)."""
    drift_window_s: float = 1.0
    """The device's clock is checked over windows of about this long, s."""
    probe_s: float = 1.2
    """With no STATE in ``connect_timeout_s``: how long a probe waits for the port-
    unreachable that says nothing listens, s (a remote host rate-limits them to about
    one a second; loopback answers at once)."""


def nothing_listens(address: tuple[str, int], local: str, wait_s: float) -> bool:
    """Does a junk datagram to ``address`` come back port-unreachable within ``wait_s``?

    Linux tells an unconnected UDP socket (the link's) nothing of the ICMP that says
    no one listens; a connected one of its own gets ``ConnectionRefusedError``. The
    datagram (too short for any message) is one a protocol-v1 device rejects, counts and
    otherwise ignores. It goes out a few times: a remote host sends about one ICMP a
    second, and the claims before may have used it. False also when a reply comes
    (something listens, whatever it speaks). Other errors (no route) are raised."""
    tries = 4
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind((local, 0))
        probe.connect(address)
        for _ in range(tries):
            try:
                probe.send(PROBE)
                if select.select([probe], [], [], wait_s / tries)[0]:
                    probe.recv(_RECV_BYTES)
                    return False
            except ConnectionRefusedError:
                return True
    return False


def parse_udp_url(url: str) -> tuple[str, int]:
    """``udp://HOST:PORT`` to (host, port), or a one-line ``LinkError``."""
    parts = urlsplit(url)
    if parts.scheme != "udp" or not parts.hostname or parts.path not in ("", "/"):
        raise LinkError(f"device URL {url!r} is not of the form udp://HOST:PORT")
    try:
        port = parts.port
    except ValueError:
        port = None
    if port is None:
        raise LinkError(f"device URL {url!r} needs a port, e.g. udp://127.0.0.1:47200")
    return parts.hostname, port


class Ring:
    """The newest ``size`` samples of a measure (s), for percentiles in ms."""

    def __init__(self, size: int = _SAMPLES) -> None:
        self.values = np.full(size, np.nan)
        self.count = 0

    def add(self, value: float) -> None:
        self.values[self.count % self.values.size] = value
        self.count += 1

    def percentiles_ms(self) -> dict[str, float | None]:
        v = self.values[np.isfinite(self.values)]
        if v.size == 0:
            return {"p50": None, "p99": None}
        p50, p99 = np.percentile(v, [50, 99])
        return {"p50": round(float(p50) * 1e3, 3), "p99": round(float(p99) * 1e3, 3)}


class UdpDevice:
    """A protocol-v1 device at ``host:port``, behind the engine's ``Device`` interface."""

    def __init__(
        self,
        host: str,
        port: int,
        period_s: float,
        *,
        config: LinkConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        url: str | None = None,
    ) -> None:
        self.config = config or LinkConfig()
        self._period_s = period_s
        # At periods above 33 ms, 100 ms is less than three periods: one lost STATE
        # would be a lost link. The watchdog then waits three periods.
        self.lost_after_s = max(self.config.lost_after_s, 3.0 * period_s)
        self._url = url or f"udp://{host}:{port}"
        self.clock = clock
        try:
            self.device_address = (socket.gethostbyname(host), port)
        except OSError as exc:
            raise LinkError(f"cannot resolve {host!r}: {exc.strerror or exc}") from exc
        try:
            local = local_address_for(*self.device_address)
        except OSError as exc:
            raise LinkError(f"cannot reach {self._url}: {exc.strerror or exc}") from exc
        self._local = local
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((local, 0))
        # Room for a burst (a slow period, a flood of junk) so nothing valid is dropped.
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        self.sock.setblocking(False)
        self.address: tuple[str, int] = self.sock.getsockname()
        """The host's own address: what the device sees as its owner."""
        self.seq = 0
        """seq of the newest COMMAND sent."""
        self.answered_seq = 0
        """seq of the newest STATE answered by the engine."""
        self._filter = SeqFilter()
        self.events: list[LinkEvent] = []
        self.lost = False
        self._t0 = clock()
        """When the first STATE came (the session's time 0; until then, construction)."""
        self._last_state_at = self._t0
        self._last_state_recv = self._t0
        self._first_seq: int | None = None
        self.device_period_s: float | None = None
        """The device's period by its clock, as ``start`` measured it, s."""
        self._measuring: list[tuple[int, int]] | None = None
        """While ``start`` measures: (period number, device_time_us) of each STATE."""
        self._measure_us = round(self.config.measure_s * 1e6)
        self._measure_periods = max(2, math.ceil(self.config.measure_s / period_s - 1e-9))
        window = round(self.config.drift_window_s / period_s)
        self.clock_watch = ClockWatch(period_s, window, self.config.period_tolerance)
        self._silent_periods = 0
        """Periods of past link losses that passed on the host's clock beyond the seqs."""
        self._closed_at: float | None = None
        self._newest_ack = 0
        self._sent_at: dict[int, float] = {}
        self._last_idle_at = -np.inf
        self._position = np.zeros(N_FINGERS)
        self.counts: Counter[str] = Counter()
        self.rejects: Counter[str] = Counter()
        self.lost_detected_s: list[float] = []
        """For each loss: time from the last valid STATE to declaring the link lost, s."""
        self.reaction = Ring()
        self.round_trip = Ring()
        self._closed = False
        self._interrupted = False

    # -- the Device interface ---------------------------------------------------------
    def link_events(self) -> list[LinkEvent]:
        return self.events

    def link_stats(self) -> dict[str, object]:
        return self.stats()

    @property
    def period_s(self) -> float:
        return self._period_s

    @property
    def url(self) -> str:
        return self._url

    def start(self) -> State:
        """Claim the device (IDLE every 100 ms until its first STATE), then measure its
        period by its clock over its first STATEs (``measure_s``), answering each with
        IDLE; refuse a period more than ``period_tolerance`` off the session's
        (``LinkError``, one line naming both). The newest STATE is the session's
        first, which the engine answers."""
        cfg = self.config
        deadline = self.clock() + cfg.connect_timeout_s
        samples: list[tuple[int, int]] = []
        self._measuring = samples
        try:
            while True:
                now = self.clock()
                if now - self._last_idle_at >= cfg.claim_interval_s:
                    self._send_idle(now)
                if now >= deadline and not samples:
                    raise self._no_state_error()
                if now >= deadline:
                    raise LinkError(
                        f"{self._url} sent {len(samples)} STATEs and then none for "
                        f"{cfg.connect_timeout_s:g} s: too few to measure its period"
                    )
                state = self._receive(min(deadline, self._last_idle_at + cfg.claim_interval_s))
                if state is None:
                    continue
                if self._measured(samples):
                    break
                deadline = self._last_state_recv + cfg.connect_timeout_s
                self._send_idle(self._last_state_recv)  # the answer, before any other
            self._check_period(samples)
        except BaseException:
            self.close()
            raise
        finally:
            self._measuring = None
        self._last_state_at = self._t0 = self._last_state_recv
        return state

    def _no_state_error(self) -> LinkError:
        """Why no STATE came, as far as a probe can tell: nothing listens there, or
        something does (a device serving another host, or another protocol)."""
        wait = f"no STATE from {self._url} within {self.config.connect_timeout_s:g} s"
        try:
            refused = nothing_listens(self.device_address, self._local, self.config.probe_s)
        except OSError as exc:
            return LinkError(f"{wait}: cannot reach it ({exc.strerror or exc})")
        if refused:
            return LinkError(
                f"{wait}: nothing listens at {self._url} (port unreachable): is the device "
                "(or 'amadeo emulator') running there?"
            )
        return LinkError(
            f"{wait}, though something may listen there: a device serving another host "
            f"(it takes a new one {OWNERSHIP_LAPSE_S:g} s after its host's last command), "
            "or something that does not speak protocol v1"
        )

    def _measured(self, samples: list[tuple[int, int]]) -> bool:
        """Do the STATEs so far span ``measure_s``, by the device's clock or in session
        periods by seq (whichever comes first: a slow clock, or a stopped one, ends it
        too)?"""
        if len(samples) < 3:
            return False
        (k0, us0), (k1, us1) = samples[0], samples[-1]
        return us1 - us0 >= self._measure_us or k1 - k0 >= self._measure_periods

    def _check_period(self, samples: list[tuple[int, int]]) -> None:
        periods, times_us = zip(*samples, strict=True)
        self.device_period_s = measured_period_s(periods, times_us)
        why = period_mismatch(self.device_period_s, self._period_s, self.config.period_tolerance)
        if why is not None:
            raise LinkError(why)

    def send(self, command: Command) -> None:
        """Answer the newest STATE with ``command``."""
        self._send(command, answering=True)
        self.answered_seq = self._filter.newest or 0

    def receive(self) -> State:
        """The next valid, newer STATE (the host watchdog runs while it waits)."""
        return self._await_state()

    def interrupt(self) -> None:
        """From another thread: a ``receive`` that waits in vain gives up at its next wake
        (within 100 ms) with ``LinkLost`` (``core.device.Device.interrupt``)."""
        self._interrupted = True

    def close(self) -> None:
        """Leave the device IDLE (waits up to 0.2 s for it to say so) and release it."""
        if self._closed:
            return
        self._closed = True
        self._closed_at = self.clock()
        try:
            end = self.clock() + 0.2
            self._send_idle(self.clock())
            first_idle = self.seq
            for _ in range(20):  # and at most 20 waits of two periods, whatever the clock
                if self.clock() >= end:
                    break
                state = self._receive(min(end, self.clock() + 2 * self._period_s))
                if state is not None:
                    if state.mode == Mode.IDLE and seq_diff(state.ack, first_idle) >= 0:
                        break
                    self._send_idle(self.clock())  # answer it, with IDLE again
        except OSError:
            pass
        finally:
            self.sock.close()

    # -- sending ----------------------------------------------------------------------
    def _send(self, command: Command, answering: bool = False) -> None:
        self.seq = next_seq(self.seq)
        ack = self._filter.newest or 0
        wire = replace(command, seq=self.seq, ack=ack)
        now = self.clock()
        try:
            self.sock.sendto(encode_command(wire), self.device_address)
        except OSError:
            self.counts["send_errors"] += 1
            return
        self.counts["commands_sent"] += 1
        self._sent_at[self.seq] = now
        if len(self._sent_at) > 256:
            for seq in sorted(self._sent_at, key=self._sent_at.__getitem__)[:128]:
                del self._sent_at[seq]
        if answering:
            self.reaction.add(now - self._last_state_recv)

    def _send_idle(self, now: float) -> None:
        self._last_idle_at = now
        idle = Command(
            seq=0,
            ack=0,
            mode=Mode.IDLE,
            flags=0,
            position_setpoint=np.clip(self._position, 0.0, 100.0),
            velocity_setpoint=np.zeros(N_FINGERS),
        )
        self._send(idle)
        self.counts["idle_commands"] += 1

    # -- receiving --------------------------------------------------------------------
    def _await_state(self) -> State:
        cfg = self.config
        newest_before = self._filter.newest
        # What is already waiting first: a host that was slow itself has not lost the link.
        state = self._receive(self.clock())
        while state is None:
            if self._interrupted:
                raise LinkLost(f"no STATE from {self._url}; the session was ended meanwhile")
            now = self.clock()
            quiet = now - self._last_state_at
            if not self.lost and quiet >= self.lost_after_s:
                self.lost = True
                self.counts["losses"] += 1
                self.lost_detected_s.append(quiet)
                self.clock_watch.restart()  # a gap says nothing of the device's clock
                self._event(now, "link_lost", f"no valid STATE for {quiet * 1e3:.0f} ms")
            if self.lost:
                if quiet >= cfg.give_up_s:
                    raise LinkLost(f"link to {self._url} lost for {quiet:.1f} s: gave up")
                if now - self._last_idle_at >= cfg.claim_interval_s:
                    self._send_idle(now)
                wake = min(self._last_idle_at + cfg.claim_interval_s, now + 0.1)
            else:
                wake = self._last_state_at + self.lost_after_s
            state = self._receive(wake)
        if self.lost:
            self.lost = False
            gap = self._last_state_recv - self._last_state_at
            step = seq_diff(state.seq, newest_before) if newest_before is not None else 1
            self._silent_periods += max(0, round(gap / self._period_s) - step)
            self._event(self._last_state_recv, "link_recovered", f"after {gap * 1e3:.0f} ms")
        self._last_state_at = self._last_state_recv
        return state

    def _receive(self, until: float) -> State | None:
        """The newest valid STATE that arrives before ``until`` (all waiting ones are
        read: the older of them are counted as unanswered), or None."""
        timeout = max(0.0, until - self.clock())
        # select() waits to the microsecond (epoll rounds its timeout up to 1 ms).
        if not select.select([self.sock], [], [], timeout)[0]:
            return None
        newest: State | None = None
        read_at = self.clock()
        while True:
            try:
                data, addr = self.sock.recvfrom(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue  # ICMP port unreachable: the device is not there (yet)
            state = self._accept(data, addr, read_at)
            if state is not None:
                if newest is not None:
                    self.counts["unanswered"] += 1
                newest = state
        if newest is not None:
            self._last_state_recv = self.clock()
            self._position = newest.position
        return newest

    def _accept(self, data: bytes, addr: tuple[str, int], read_at: float) -> State | None:
        self.counts["datagrams"] += 1
        if addr != self.device_address:
            self.rejects[Reject.FOREIGN] += 1
            return None
        state = decode_state(data)
        if isinstance(state, Reject):
            self.rejects[state] += 1
            return None
        why = self._filter.check(state.seq)
        if why is not None:
            self.counts[why] += 1
            return None
        self.counts["states_received"] += 1
        if self._first_seq is None:
            self._first_seq = state.seq
        self._watch_clock(state, read_at)
        if seq_newer(state.ack, self._newest_ack):
            self._newest_ack = state.ack
            sent = self._sent_at.pop(state.ack, None)
            if sent is not None:
                self.round_trip.add(self.clock() - sent)
        return state

    def _watch_clock(self, state: State, read_at: float) -> None:
        """The device is the clock, and the host checks it: each valid STATE goes to
        ``start``'s measurement (while it runs) and to the clock watch."""
        assert self._first_seq is not None
        period = seq_diff(state.seq, self._first_seq)
        if self._measuring is not None:
            self._measuring.append((period, state.device_time_us))
        event = self.clock_watch.add(period, state.device_time_us, read_at)
        if event is not None:
            self._event(read_at, *event)

    def _event(self, now: float, kind: str, detail: str) -> None:
        self.events.append((round(now - self._t0, 4), kind, detail))

    # -- statistics -------------------------------------------------------------------
    def link_glance(self) -> tuple[float, float | None]:
        """Loss % and the median round trip of the last 256 commands, ms (cheap)."""
        ring = self.round_trip
        recent = ring.values[(ring.count - np.arange(1, min(ring.count, 256) + 1)) % _SAMPLES]
        rtt = float(np.median(recent)) * 1e3 if len(recent) else None
        return self._loss_pct(), rtt

    def _distinct(self) -> int:
        """Distinct STATEs seen, late ones included."""
        return self.counts["states_received"] + self.counts[Reject.LATE]

    def _loss_pct(self) -> float:
        """The share of the periods since the first STATE whose STATE never came, %.

        The periods are the seq span (newest seq - first seq + 1) and, for each link
        loss, the periods that passed on the host's clock beyond the seqs: a device that
        stopped sending (or stopped, or restarted) sent no seqs for them. A loss over
        adds round(gap / period) - (seq step across it), at least 0; a loss going on
        adds the whole periods since the last STATE (to the close, once closed). The
        STATEs that came are the distinct ones (late ones included). Short of a link
        loss only seqs count, so a clean link gives exactly 0."""
        if self._first_seq is None:
            return 0.0
        periods = seq_diff(self._filter.newest, self._first_seq) + 1 + self._silent_periods
        if self.lost:
            end = self.clock() if self._closed_at is None else self._closed_at
            periods += max(0, math.floor((end - self._last_state_at) / self._period_s + 1e-6))
        return 100.0 * max(0, periods - self._distinct()) / periods if periods > 0 else 0.0

    def stats(self) -> dict[str, object]:
        c = self.counts
        received = c["states_received"]
        distinct = self._distinct()
        loss = self._loss_pct()
        return {
            "states_received": received,
            "commands_sent": c["commands_sent"],
            "idle_commands": c["idle_commands"],
            "rejects": {str(k): v for k, v in sorted(self.rejects.items())},
            "duplicates": c[Reject.DUPLICATE],
            "late": c[Reject.LATE],
            "unanswered": c["unanswered"],
            "loss_pct": round(loss, 3),
            "device_period_ms": (
                None if self.device_period_s is None else round(self.device_period_s * 1e3, 4)
            ),
            "duplicate_pct": round(100.0 * c[Reject.DUPLICATE] / distinct, 3) if distinct else 0.0,
            "late_pct": round(100.0 * c[Reject.LATE] / distinct, 3) if distinct else 0.0,
            "round_trip_ms": self.round_trip.percentiles_ms(),
            "reaction_ms": self.reaction.percentiles_ms(),
            "losses": c["losses"],
            "lost_detected_ms": [round(q * 1e3, 2) for q in self.lost_detected_s],
            "events": [{"t_s": t, "event": k, "detail": d} for t, k, d in self.events],
        }
