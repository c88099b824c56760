"""The host side of the tyroS data interface: a ``Device`` spoken to over TCP.

``TyrosDevice`` connects to tyroS (``tyros://HOST[:PORT]``, port 61585 by default),
asks for the ROM, measures the samples' rate and hands the engine one ``State`` per
sample: positions mapped from au onto the slide's mm by the ROM (``core.tyros.Rom``),
forces with this project's sign (+ = grasping, so tyroS's sign turned). Each COMMAND
the engine sends becomes a ``<velocity>`` (when it changes) and a ``<targetPos>``:
tyroS controls position only, so a force the controller wants reaches the slide as
the admittance's setpoint, at most ``VELOCITY_MAX_AU_S``.

tyroS has no mode, no latches and no watchdog of its own; this device keeps them for
the engine, as a protocol-v1 device would:

* IDLE, a protective stop (STOPPED, latched until a RESET) and SAFE hold the slides
  where they are (velocity 0, the target the position last measured);
* the session's time counts samples, one period each (the samples' own clock field
  is not reliable); a gap of more than 1.5 periods skips the periods it spans, as lost
  STATEs do;
* with no sample for ``lost_after_s`` the link is lost (an event; the engine holds the
  session) and the device itself sends the hold at once and every ``hold_every_s``
  while it lasts (the engine waits in ``receive``: tyroS has no watchdog); a closed
  connection is lost at once, and the device reconnects every ``reconnect_every_s``
  (without blocking: the engine's wait is where it happens); once back it is SAFE,
  cleared by a RESET (the console's operator; ``run --on-safe reset`` sends it
  itself); lost for ``give_up_s``, the session ends with ``LinkLost``;
* the ROM is asked for at each connection and must come (else the session is
  refused); one that differs during a session latches SAFE, with an event.

Every record that breaks a rule (``core.tyros.Reject``), every partial read, closed
connection, refused or failed connect is counted and shown in ``stats``; none raises.
"""

from __future__ import annotations

import errno
import math
import select
import socket
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from urllib.parse import urlsplit

import numpy as np

from amadeo_console.core.device import LinkEvent
from amadeo_console.core.link import LinkError, LinkLost, Ring
from amadeo_console.core.protocol import (
    END_STOP_SHIFT,
    MEASURED_POSITION_RANGE_MM,
    Command,
    Mode,
    State,
    Status,
)
from amadeo_console.core.tyros import (
    DEFAULT_PORT,
    N_FINGERS,
    REQUEST_ROM,
    Framer,
    Reject,
    Rom,
    Sample,
    format_target,
    format_velocity,
    parse_record,
)

_RECV_BYTES = 65536
END_STOP_AU = 0.002
"""A finger this close to a mechanical limit (au) is at an end stop."""


@dataclass(frozen=True)
class TyrosConfig:
    connect_timeout_s: float = 5.0
    """How long ``start`` waits for the connection, the ROM and the first samples, s."""
    rom_timeout_s: float = 2.0
    """Without a ROM answer this long after asking, the session is refused: without it
    positions cannot be mapped onto the slides, s."""
    measure_samples: int = 8
    """``start`` measures the samples' period over this many."""
    period_tolerance: float = 0.10
    """The samples' period may differ from the session's by this share (tyroS's rate is
    "about 20 Hz"; the session's time counts samples, so it runs this much off)."""
    lost_after_s: float = 0.15
    """The link is lost after this long without a sample (and at least three periods)."""
    reconnect_every_s: float = 1.0
    hold_every_s: float = 0.1
    """While the link is lost with the connection open, the hold is sent again this
    often (tyroS has no watchdog: the host stops the slides)."""
    give_up_s: float = 10.0
    max_unsent_bytes: int = 65536
    """Commands tyroS has not read, beyond which the connection counts as lost."""


def parse_tyros_url(url: str) -> tuple[str, int]:
    """``tyros://HOST[:PORT]`` to (host, port), or a one-line ``LinkError``."""
    parts = urlsplit(url)
    if parts.scheme != "tyros" or not parts.hostname or parts.path not in ("", "/"):
        raise LinkError(f"device URL {url!r} is not of the form tyros://HOST[:PORT]")
    try:
        port = parts.port
    except ValueError:
        raise LinkError(
            f"device URL {url!r}: the port of tyros://HOST[:PORT] is not 1-65535"
        ) from None
    return parts.hostname, DEFAULT_PORT if port is None else port


class TyrosDevice:
    """tyroS at ``host:port``, behind the engine's ``Device`` interface."""

    def __init__(
        self,
        host: str,
        port: int,
        period_s: float,
        *,
        config: TyrosConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        url: str | None = None,
    ) -> None:
        self.config = config or TyrosConfig()
        self._period_s = period_s
        self.lost_after_s = max(self.config.lost_after_s, 3.0 * period_s)
        self._url = url or f"tyros://{host}:{port}"
        self.clock = clock
        try:
            self.address = (socket.gethostbyname(host), port)
        except OSError as exc:
            raise LinkError(f"cannot resolve {host!r}: {exc.strerror or exc}") from exc
        self.sock: socket.socket | None = None
        self._connecting: socket.socket | None = None
        self._framer = Framer()
        self.rom: Rom | None = None
        self._rom_asked_at = 0.0
        self.counts: Counter[str] = Counter()
        self.rejects: Counter[str] = Counter()
        self.events: list[LinkEvent] = []
        self.lost = False
        self.safe = False
        self.safe_reason: str | None = None
        """Why SAFE latched, for the console's alarm (tyroS has no watchdog of its own)."""
        self.stopped = False
        self.mode = Mode.IDLE
        self.seq = 0
        self._command_seq = 0
        self._t0 = clock()
        self._last_sample_at = self._t0
        self._last_attempt_at = -math.inf
        self._newest: tuple[Sample, float] | None = None
        self._position_au: np.ndarray | None = None
        """The newest sample's positions (None before any)."""
        self._velocity_sent: np.ndarray | None = None
        self._unsent = b""
        """Commands not yet taken by the socket: sent first, whole, in order."""
        self._last_hold_at = -math.inf
        self._rom_awaited = False
        self.measured_period_s: float | None = None
        """The samples' period as ``start`` measured it; the session's time counts it."""
        self.period = Ring(4096)
        """The time between samples as they arrive, s."""
        self.reaction = Ring(4096)
        self._samples_before = 0
        """Samples read before the session's first (``start``'s), not in its periods."""
        self._interrupted = False
        self._closed = False

    # -- the Device interface ---------------------------------------------------------
    @property
    def period_s(self) -> float:
        return self._period_s

    @property
    def url(self) -> str:
        return self._url

    def link_events(self) -> list[LinkEvent]:
        return self.events

    def link_stats(self) -> dict[str, object]:
        return self.stats()

    def link_glance(self) -> tuple[float, float | None]:
        return self._loss_pct(), None

    def interrupt(self) -> None:
        self._interrupted = True

    def start(self) -> State:
        """Connect, ask for the ROM, measure the samples' period; the newest sample is
        the session's first STATE. A one-line ``LinkError`` says what failed."""
        cfg = self.config
        try:
            self._connect_now()
            deadline = self.clock() + cfg.connect_timeout_s
            arrivals: list[float] = []
            while len(arrivals) < cfg.measure_samples or self.rom is None:
                now = self.clock()
                if self.rom is None and now - self._rom_asked_at >= cfg.rom_timeout_s:
                    raise LinkError(
                        f"{self._url} did not answer <requestROM/> within "
                        f"{cfg.rom_timeout_s:g} s: without the ROM the slides' positions "
                        "cannot be mapped"
                    )
                if now >= deadline:
                    raise LinkError(
                        f"{self._url} sent {len(arrivals)} samples in "
                        f"{cfg.connect_timeout_s:g} s: is the Amadeo calibrated and "
                        "tyroS's data interface on?"
                    )
                got = self._read(min(deadline, now + 0.1))
                if self.sock is None:
                    raise LinkError(self._closed_at_start(len(arrivals)))
                if got:
                    assert self._newest is not None
                    arrivals.append(self._newest[1])
            self._check_period(arrivals)
        except BaseException:
            self.close()
            raise
        assert self._newest is not None
        _, at = self._newest
        self._t0 = self._last_sample_at = at
        self._samples_before = self.counts["samples"] - 1  # the first STATE's is counted
        self.counts["unanswered"] = 0  # start() reads many: none is the engine's to answer
        self.seq = 0
        return self._state(at)

    def _closed_at_start(self, samples: int) -> str:
        if samples == 0 and not self.counts["bytes"]:
            return (
                f"{self._url} closed the connection at once: tyroS serves one client at a "
                "time; is another one connected?"
            )
        return f"{self._url} closed the connection after {samples} samples"

    def _check_period(self, arrivals: list[float]) -> None:
        measured = float(np.median(np.diff(arrivals)))
        off = abs(measured - self._period_s) / self._period_s
        if off > self.config.period_tolerance:
            raise LinkError(
                f"{self._url} sends a sample every {measured * 1e3:.1f} ms; the session's "
                f"period is {self._period_s * 1e3:g} ms: use --period-ms "
                f"{round(measured * 1e3):d}"
            )
        self.measured_period_s = measured

    def _latch_safe(self, why: str) -> None:
        self.safe = True
        self.safe_reason = why

    def send(self, command: Command) -> None:
        """The engine's answer to the newest sample: a velocity and a target, or, while
        IDLE, stopped or SAFE, the slides held where they are."""
        if command.reset:
            self.stopped = self.safe = False
            self.safe_reason = None
        if command.stop:
            self.stopped = True
        self.mode = command.mode
        self._command_seq = command.seq
        now = self.clock()
        if self._newest is not None:
            self.reaction.add(now - self._newest[1])
        if self.sock is None or self.rom is None:
            self.counts["commands_unsent"] += 1
            return
        if self.stopped or self.safe or self.lost or command.mode == Mode.IDLE:
            self._hold()
        else:
            velocity = self.rom.velocity_au_s(command.velocity_setpoint)
            self._command(velocity, self.rom.to_au(command.position_setpoint))
        self.counts["commands_sent"] += 1

    def _command(self, velocity_au_s: np.ndarray, target_au: np.ndarray | None) -> None:
        """A velocity (when it changed) then a target (None: none)."""
        payload = b"" if target_au is None else format_target(target_au)
        velocity = np.round(velocity_au_s, 3)
        if self._velocity_sent is None or not np.array_equal(velocity, self._velocity_sent):
            payload = format_velocity(velocity) + payload
            self._velocity_sent = velocity
        self._send(payload)

    def _hold(self) -> None:
        """Velocity 0 and, once a sample came, the newest position as the target."""
        self._last_hold_at = self.clock()
        self._command(np.zeros(N_FINGERS), self._position_au)

    def receive(self) -> State:
        """The next sample as a STATE (the watchdog and the reconnects run meanwhile)."""
        cfg = self.config
        self._newest = None
        while True:
            now = self.clock()
            wake = now + 0.1  # at least every 100 ms: an interrupt is seen in time
            if not self.lost:
                wake = min(wake, self._last_sample_at + self.lost_after_s)
            elif self.sock is None and self._connecting is None:
                wake = min(wake, self._last_attempt_at + cfg.reconnect_every_s)
            else:
                wake = min(wake, self._last_hold_at + cfg.hold_every_s)
            if self._read(max(now, wake)):
                break
            if self._interrupted:
                raise LinkLost(f"no sample from {self._url}; the session was ended meanwhile")
            now = self.clock()
            quiet = now - self._last_sample_at
            if not self.lost and (quiet >= self.lost_after_s or self.sock is None):
                self.lost = True
                self._latch_safe("the tyroS link was lost")  # back: resumes on a RESET only
                self.counts["losses"] += 1
                why = "the connection closed" if self.sock is None else "no sample"
                self._event(now, "link_lost", f"{why} for {quiet * 1e3:.0f} ms")
            held_late = now - self._last_hold_at >= cfg.hold_every_s
            if self.lost and self.sock is not None and held_late:
                self._hold()  # tyroS goes on to the last target otherwise
            if self.lost and quiet >= cfg.give_up_s:
                raise LinkLost(f"link to {self._url} lost for {quiet:.1f} s: gave up")
            idle = self.sock is None and self._connecting is None
            if idle and now - self._last_attempt_at >= cfg.reconnect_every_s:
                self._connect_later(now)
        assert self._newest is not None
        _, at = self._newest
        if self.lost:
            self.lost = False
            gap = at - self._last_sample_at
            self._event(at, "link_recovered", f"after {gap * 1e3:.0f} ms")
        gap = at - self._last_sample_at
        self.period.add(gap)
        self._last_sample_at = at
        # One period per sample; a gap of more than 1.5 periods spans the periods lost.
        period = self.measured_period_s or self._period_s
        self.seq += max(1, round(gap / period)) if gap > 1.5 * period else 1
        return self._state(at)

    def close(self) -> None:
        """Hold the slides where they are (velocity 0) and close the connection."""
        if self._closed:
            return
        self._closed = True
        if self._connecting is not None:
            self._connecting.close()
            self._connecting = None
        if self.sock is not None:
            sock = self.sock
            try:
                sock.setblocking(True)
                sock.settimeout(0.2)
                hold = format_velocity(np.zeros(N_FINGERS))
                if self._position_au is not None:
                    hold += format_target(self._position_au)
                sock.sendall(self._unsent + hold)
                # Half-close and read what tyroS still sends: closing with unread data
                # resets the connection, and a reset may discard the hold.
                sock.shutdown(socket.SHUT_WR)
                end = self.clock() + 0.2
                while self.clock() < end and sock.recv(_RECV_BYTES):
                    pass
            except OSError:
                pass
            finally:
                sock.close()
                self.sock = None

    # -- connecting -------------------------------------------------------------------
    def _connect_now(self) -> None:
        """The first connection, waited for (``start``)."""
        try:
            sock = socket.create_connection(self.address, timeout=self.config.connect_timeout_s)
        except ConnectionRefusedError:
            raise LinkError(
                f"nothing listens at {self._url} (connection refused): tyroS starts its "
                "data interface only after the Amadeo is calibrated; calibrate it in tyroS "
                "(or start 'amadeo emulator --protocol tyros'), then start again"
            ) from None
        except TimeoutError:
            raise LinkError(
                f"no answer from {self._url} within {self.config.connect_timeout_s:g} s"
            ) from None
        except OSError as exc:
            raise LinkError(f"cannot reach {self._url}: {exc.strerror or exc}") from None
        self._connected(sock, self.clock())

    def _connect_later(self, now: float) -> None:
        """A reconnect, begun without waiting (``_read`` completes it)."""
        self._last_attempt_at = now
        self.counts["reconnect_attempts"] += 1
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setblocking(False)
        code = sock.connect_ex(self.address)
        if code not in (0, errno.EINPROGRESS, errno.EWOULDBLOCK):
            sock.close()
            self.counts["reconnects_refused"] += 1
            return
        self._connecting = sock

    def _connect_done(self, now: float) -> None:
        sock, self._connecting = self._connecting, None
        assert sock is not None
        if sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) != 0:
            sock.close()
            self.counts["reconnects_refused"] += 1
            return
        self._connected(sock, now)
        self._latch_safe("the tyroS link was lost")  # the operator resumes (RESET)
        self._event(now, "tyros_reconnected", "SAFE until reset")

    def _connected(self, sock: socket.socket, now: float) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self.sock = sock
        self._framer = Framer()
        self._velocity_sent = None
        self._unsent = b""
        self._rom_awaited = True
        self.counts["connects"] += 1
        self._rom_asked_at = now
        self._send(REQUEST_ROM)

    def _disconnected(self, now: float, why: str) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        self._unsent = b""
        # Where the slides are now is unknown until a sample says: a hold on the next
        # connection is velocity 0 alone, never a target from before.
        self._position_au = None
        self.counts["disconnects"] += 1
        self._event(now, "tyros_disconnected", why)
        self._last_attempt_at = now  # the first reconnect a second from now

    def _send(self, payload: bytes) -> None:
        """Queue ``payload`` after what is not sent yet and send what the socket takes
        (never waiting: tyroS may not be reading)."""
        assert self.sock is not None
        self._unsent += payload
        try:
            sent = self.sock.send(self._unsent)
        except BlockingIOError:
            sent = 0
        except OSError as exc:
            self._disconnected(self.clock(), f"send failed: {exc.strerror or exc}")
            return
        self._unsent = self._unsent[sent:]
        if self._unsent:
            self.counts["send_incomplete"] += 1
            if len(self._unsent) > self.config.max_unsent_bytes:
                self._disconnected(self.clock(), "tyroS does not read the commands")

    # -- receiving --------------------------------------------------------------------
    def _read(self, until: float) -> bool:
        """Read what arrives before ``until``; True once a sample came (the newest is
        kept, the others counted as unanswered)."""
        while True:
            timeout = max(0.0, until - self.clock())
            readers = [self.sock] if self.sock is not None else []
            writers = [self._connecting] if self._connecting is not None else []
            if not readers and not writers:
                time.sleep(timeout)
                return False
            readable, writable, _ = select.select(readers, writers, [], timeout)
            now = self.clock()
            if writable:
                self._connect_done(now)
                continue
            if not readable:
                return False
            assert self.sock is not None
            try:
                data = self.sock.recv(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError as exc:
                self._disconnected(now, f"{exc.strerror or exc}")
                return False
            if not data:
                self._disconnected(now, "tyroS closed the connection")
                return False
            if self._take(data, now):
                return True

    def _take(self, data: bytes, now: float) -> bool:
        self.counts["bytes"] += len(data)
        got = False
        for text in self._framer.feed(data):
            record = text if isinstance(text, Reject) else parse_record(text)
            if isinstance(record, Reject):
                self.rejects[record] += 1
            elif isinstance(record, Rom):
                self._take_rom(record, now)
            elif isinstance(record, Sample):
                if self._beyond_rom(record):
                    self.counts["beyond_rom"] += 1  # taken: the slide is there
                if self._newest is not None:
                    self.counts["unanswered"] += 1
                self._newest = (record, now)
                self._position_au = record.position_au
                self.counts["samples"] += 1
                got = True
            else:
                self.rejects["unexpected"] += 1  # a command, from tyroS
        if self._framer.partial:
            self.counts["partial_reads"] += 1
        return got

    def _beyond_rom(self, sample: Sample) -> bool:
        """Is a position so far beyond the session's ROM that it maps outside the
        protocol's measured range (``MEASURED_POSITION_RANGE_MM``: 5 % of the ROM past
        either limit)? Such a sample is counted, and taken: within tyroS's own range
        (``parse_record`` refuses the rest) it is where the slide is, and the session
        brings it back into the ROM (the safety stage keeps every setpoint within)."""
        if self.rom is None:
            return False
        lo, hi = MEASURED_POSITION_RANGE_MM
        mm = self.rom.to_mm(sample.position_au)
        return bool(np.any((mm < lo) | (mm > hi)))

    def _take_rom(self, rom: Rom, now: float) -> None:
        """A ROM answer: the mapping, as asked for; one that differs from the session's
        latches SAFE (positions would jump); one not asked for is counted."""
        if not self._rom_awaited:
            self.rejects["rom_unasked"] += 1
            return
        self._rom_awaited = False
        same = (
            self.rom is not None
            and np.array_equal(rom.extension_au, self.rom.extension_au)
            and np.array_equal(rom.flexion_au, self.rom.flexion_au)
        )
        if self.rom is not None and not same:
            self._latch_safe("tyroS reported another ROM")
            self._event(now, "tyros_rom_changed", f"{rom.to_json()}: SAFE until reset")
        elif self.rom is None:
            self._event(now, "tyros_rom", str(rom.to_json()))
        self.rom = rom

    def _state(self, at: float) -> State:
        assert self._newest is not None and self.rom is not None
        sample, _ = self._newest
        if self.seq == 0:
            self.seq = 1  # the session's first STATE (start)
        latched = self.safe or self.stopped
        status = (Status.SAFE if self.safe else 0) | (Status.STOPPED if self.stopped else 0)
        p = sample.position_au
        at_stop = (p <= -1.0 + END_STOP_AU) | (p >= -END_STOP_AU)
        status |= int(np.sum((1 << (END_STOP_SHIFT + np.arange(N_FINGERS)))[at_stop]))
        return State(
            seq=self.seq,
            ack=self._command_seq,
            device_time_us=round((at - self._t0) * 1e6),
            status=int(status),
            mode=Mode.IDLE if latched else self.mode,
            position=self.rom.to_mm(p),
            force=-sample.force_n,
        )

    def _event(self, now: float, kind: str, detail: str) -> None:
        self.events.append((round(now - self._t0, 4), kind, detail))

    # -- statistics -------------------------------------------------------------------
    def _loss_pct(self) -> float:
        """The share of the session's periods without a sample, %."""
        periods, came = self.seq, self.counts["samples"] - self._samples_before
        return 100.0 * max(0, periods - came) / periods if periods else 0.0

    def stats(self) -> dict[str, object]:
        c = self.counts
        return {
            "protocol": "tyros",
            "samples": c["samples"],
            "commands_sent": c["commands_sent"],
            "commands_unsent": c["commands_unsent"],
            "rejects": {str(k): v for k, v in sorted(self.rejects.items())},
            "partial_reads": c["partial_reads"],
            "unanswered": c["unanswered"],
            "beyond_rom": c["beyond_rom"],
            "loss_pct": round(self._loss_pct(), 3),
            "sample_period_ms": self.period.percentiles_ms(),
            "measured_period_ms": (
                None if self.measured_period_s is None else round(self.measured_period_s * 1e3, 3)
            ),
            "reaction_ms": self.reaction.percentiles_ms(),
            "losses": c["losses"],
            "connects": c["connects"],
            "disconnects": c["disconnects"],
            "reconnect_attempts": c["reconnect_attempts"],
            "reconnects_refused": c["reconnects_refused"],
            "send_incomplete": c["send_incomplete"],
            "rom": None if self.rom is None else self.rom.to_json(),
            "events": [{"t_s": t, "event": k, "detail": d} for t, k, d in self.events],
        }
