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
* the session's time is the host's clock at each sample's arrival, in periods (the
  samples' own clock field is not reliable): a sample that comes late skips periods,
  as a lost STATE does;
* with no sample for ``lost_after_s`` the link is lost (an event; the engine holds the
  session); a closed connection is lost at once, and the device reconnects every
  ``reconnect_every_s`` (without blocking: the engine's wait is where it happens);
  once back it is SAFE, which only the operator's RESET clears; lost for ``give_up_s``,
  the session ends with ``LinkLost``.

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
from amadeo_console.core.link import LinkError, LinkLost
from amadeo_console.core.protocol import END_STOP_SHIFT, Command, Mode, State, Status
from amadeo_console.core.tyros import (
    DEFAULT_PORT,
    FULL_ROM,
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
    """Without a ROM answer this long after asking, the whole mechanical range is used
    (an event says so), s."""
    measure_samples: int = 8
    """``start`` measures the samples' period over this many."""
    period_tolerance: float = 0.25
    """The samples' period may differ from the session's by this share (tyroS's rate is
    "about 20 Hz")."""
    lost_after_s: float = 0.15
    """The link is lost after this long without a sample (and at least three periods)."""
    reconnect_every_s: float = 1.0
    give_up_s: float = 10.0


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


class _Ring:
    """The newest values of a measure, for percentiles (ms)."""

    def __init__(self, size: int = 4096) -> None:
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
        self.stopped = False
        self.mode = Mode.IDLE
        self.seq = 0
        self._command_seq = 0
        self._t0 = clock()
        self._last_sample_at = self._t0
        self._last_attempt_at = -math.inf
        self._newest: tuple[Sample, float] | None = None
        self._position_au = np.zeros(N_FINGERS)
        self._velocity_sent: np.ndarray | None = None
        self.period = _Ring()
        """The time between samples as they arrive, s."""
        self.reaction = _Ring()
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
                    self.rom = FULL_ROM
                    self._event(now, "tyros_no_rom", "no ROM answer: the whole range is used")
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
                    arrivals.append(self._newest[1] if self._newest else now)
            self._check_period(arrivals)
        except BaseException:
            self.close()
            raise
        assert self._newest is not None
        _, at = self._newest
        self._t0 = self._last_sample_at = at
        self._samples_before = self.counts["samples"] - 1  # the first STATE's is counted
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
        self.counts["measured_period_us"] = round(measured * 1e6)

    def send(self, command: Command) -> None:
        """The engine's answer to the newest sample: a velocity and a target, or, while
        IDLE, stopped or SAFE, the slides held where they are."""
        if command.reset:
            self.stopped = self.safe = False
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
        if self.stopped or self.safe or command.mode == Mode.IDLE:
            velocity = np.zeros(N_FINGERS)
            target = self._position_au
        else:
            velocity = self.rom.velocity_au_s(command.velocity_setpoint)
            target = self.rom.to_au(command.position_setpoint)
        payload = format_target(target)
        velocity = np.round(velocity, 3)
        if self._velocity_sent is None or not np.array_equal(velocity, self._velocity_sent):
            payload = format_velocity(velocity) + payload
            self._velocity_sent = velocity
        self._send(payload)
        self.counts["commands_sent"] += 1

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
            if self._read(max(now, wake)):
                break
            if self._interrupted:
                raise LinkLost(f"no sample from {self._url}; the session was ended meanwhile")
            now = self.clock()
            quiet = now - self._last_sample_at
            if not self.lost and (quiet >= self.lost_after_s or self.sock is None):
                self.lost = True
                self.counts["losses"] += 1
                why = "the connection closed" if self.sock is None else "no sample"
                self._event(now, "link_lost", f"{why} for {quiet * 1e3:.0f} ms")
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
        self.period.add(at - self._last_sample_at)
        self._last_sample_at = at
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
            try:
                self.sock.setblocking(True)
                self.sock.settimeout(0.2)
                self.sock.sendall(format_velocity(np.zeros(N_FINGERS)))
                self.sock.sendall(format_target(self._position_au))
            except OSError:
                pass
            finally:
                self.sock.close()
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
        self.safe = True  # after a lost link, the operator resumes (RESET)
        self._event(now, "tyros_reconnected", "SAFE until reset")

    def _connected(self, sock: socket.socket, now: float) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self.sock = sock
        self._framer = Framer()
        self._velocity_sent = None
        self.counts["connects"] += 1
        self._rom_asked_at = now
        self._send(REQUEST_ROM)

    def _disconnected(self, now: float, why: str) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        self.counts["disconnects"] += 1
        self._event(now, "tyros_disconnected", why)
        self._last_attempt_at = now  # the first reconnect a second from now

    def _send(self, payload: bytes) -> None:
        assert self.sock is not None
        try:
            sent = self.sock.send(payload)
        except BlockingIOError:
            sent = 0
        except OSError as exc:
            self._disconnected(self.clock(), f"send failed: {exc.strerror or exc}")
            return
        if sent < len(payload):
            self.counts["send_incomplete"] += 1  # tyroS is not reading: never wait on it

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
                self.rom = record
                self._event(now, "tyros_rom", str(record.to_json()))
            elif isinstance(record, Sample):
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

    def _state(self, at: float) -> State:
        assert self._newest is not None and self.rom is not None
        sample, _ = self._newest
        # Session time is the host's clock in periods: a late sample skips periods.
        self.seq = max(self.seq + 1, 1 + round((at - self._t0) / self._period_s))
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
            "loss_pct": round(self._loss_pct(), 3),
            "sample_period_ms": self.period.percentiles_ms(),
            "measured_period_ms": c["measured_period_us"] / 1e3 or None,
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
