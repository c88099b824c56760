"""The emulator as a UDP device: the device side of protocol v1, in real time.

One ``EmulatorServer`` serves one emulated Amadeo (``Emulator`` with one session) on a
UDP socket, as ``../shared/protocol.md`` says the robot's research interface does:

* the first host whose valid COMMAND reaches it while it has no owner becomes the
  owner; commands from any other address are dropped and counted (``foreign``);
  ownership lapses after 1 s without a valid command from the owner;
* it is the clock: while it has an owner it sends one STATE per period, on absolute
  deadlines (``start + k * period``: no drift from repeated sleeps);
* at each deadline it applies the newest command received, sends the STATE at once,
  and then integrates the coming period ahead; so a command answering the STATE of period k
  is applied from period k+1 (the same one-period latency as ``SimulatedDevice``), and
  a session over UDP whose every command arrives in time sees exactly the physics of
  the in-process ``sim``;
* the device watchdog latches SAFE when no valid command has come for 50 ms; a command
  with STOP latches STOPPED; only a command with RESET clears either;
* every datagram that breaks a rule of the contract is counted by reason and changes
  nothing; a duplicate or older command is counted and never applied.

The physics starts at the first claim (the device "powers up" when a host first talks
to it) and then runs on, owned or not. The patient waits for each new owner's session
(``Emulator.hold_exercise``) and starts the exercise from its beginning at the STATE
the owner's first ACTIVE or PASSIVE command answers (``Emulator.begin_exercise``): a
host that measures the device's period first, over STATEs it answers with IDLE, has
the patient start with its session's first period, as in ``sim``.
"""

from __future__ import annotations

import select
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from amadeo_console.core.protocol import (
    OWNERSHIP_LAPSE_S,
    Command,
    Mode,
    Reject,
    SeqFilter,
    State,
    decode_command,
    encode_state,
    next_seq,
)
from amadeo_console.emulator.robot import Emulator, warm_up

DEFAULT_PORT = 47200
WATCHDOG_S = 0.050
"""The device watchdog: SAFE after this long without a valid command from the owner."""
STANDALONE_SPIN_S = 0.0002
"""How long a server in a process of its own (``amadeo emulator``) polls before each
deadline rather than sleep through it, s."""
_RECV_BYTES = 2048
RECEIVE_BUFFER_BYTES = 1 << 20
"""Room for a burst of datagrams (a flood of junk) so nothing valid is dropped."""
_JITTER_SAMPLES = 1 << 16


@dataclass
class ServerStats:
    """What the device counted (read them while it runs: plain ints and a ring)."""

    states_sent: int = 0
    commands_accepted: int = 0
    answered_in_time: int = 0
    """STATEs whose COMMAND (ack = that STATE's seq) was read before the next deadline
    (read, not arrived: a late-waking server counts against itself)."""
    rejects: Counter[str] = field(default_factory=Counter)
    missed_ticks: int = 0
    """Whole periods the server was too late for (the machine was too busy)."""
    safe_latches: list[float] = field(default_factory=list)
    """For each SAFE latch: time from the last valid command to the latch, s."""
    claims: list[str] = field(default_factory=list)
    jitter_s: np.ndarray = field(default_factory=lambda: np.full(_JITTER_SAMPLES, np.nan))
    """How late each STATE left after its deadline, s (a ring of the newest ticks)."""
    ticks: int = 0

    def jitter_percentiles_us(self) -> tuple[float, float]:
        j = self.jitter_s[np.isfinite(self.jitter_s)]
        if j.size == 0:
            return float("nan"), float("nan")
        p50, p99 = np.percentile(j, [50, 99])
        return float(p50 * 1e6), float(p99 * 1e6)


def bound_socket(bind: tuple[str, int]) -> socket.socket:
    """A UDP socket bound to ``bind``; a one-line OSError if it cannot be."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(bind)
    except OSError as exc:
        sock.close()
        raise OSError(f"cannot listen on {bind[0]}:{bind[1]}: {exc.strerror or exc}") from exc
    return sock


class EmulatorServer:
    """One emulated Amadeo on a UDP socket. ``serve`` runs it until ``stop()``."""

    def __init__(
        self,
        emulator: Emulator,
        bind: tuple[str, int] = ("127.0.0.1", DEFAULT_PORT),
        *,
        clock: Callable[[], float] = time.monotonic,
        watchdog_s: float = WATCHDOG_S,
        lapse_s: float = OWNERSHIP_LAPSE_S,
        spin_s: float = 0.0,
        sock: socket.socket | None = None,
    ) -> None:
        """``spin_s``: poll, not sleep, this long before each deadline (costs CPU: for a
        server in a process of its own, not in a thread beside the host's loop).
        ``sock``: a UDP socket already bound (then ``bind`` is not used), whose address
        a host may have had while the kernels compiled."""
        if emulator.n_sessions != 1:
            raise ValueError("an EmulatorServer serves exactly one emulated device")
        warm_up(emulator)  # the kernels are ready before the first deadline
        self.emulator = emulator
        self.period_s = emulator.period_s
        # At long periods a host answering once per period would trip 50 ms: the
        # watchdog waits at least two periods.
        self.watchdog_s = max(watchdog_s, 2.0 * self.period_s)
        self.lapse_s = lapse_s
        self.spin_s = spin_s
        self.clock = clock
        self.sock = sock if sock is not None else bound_socket(bind)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        self.sock.setblocking(False)
        self.address: tuple[str, int] = self.sock.getsockname()
        self.stats = ServerStats()
        self.owner: tuple[str, int] | None = None
        self.seq = 0
        """seq of the newest STATE sent."""
        self._filter = SeqFilter()
        self._last_owner: tuple[str, int] | None = None
        self._ahead: tuple[tuple[object, ...], np.ndarray] | None = None
        """The checkpoint before the period integrated ahead, and the motors it had."""
        self.failure: str | None = None
        """Why the serving thread stopped, if it stopped by itself."""
        self._last_command_at = 0.0
        self._answered = False
        self._session_begun = True
        """Has the owner's session begun (its first ACTIVE or PASSIVE command)?"""
        self._state_t = 0.0
        """The emulated time of the newest STATE sent, s."""
        self._start: float | None = None
        self._tick_index = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- running ------------------------------------------------------------------
    def start(self) -> EmulatorServer:
        """Serve in a background thread."""
        self._thread = threading.Thread(target=self.serve, name="amadeo-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self.sock.close()

    def serve(self) -> None:
        """The device loop: datagrams as they come, a tick at each deadline."""
        try:
            self._serve()
        except Exception as exc:  # noqa: BLE001 - reported, never silent
            self.failure = f"the emulator stopped: {type(exc).__name__}: {exc}"
            raise

    def _serve(self) -> None:
        # select() waits to the microsecond (epoll rounds its timeout up to 1 ms). The
        # last ``spin_s`` before a deadline it polls instead of sleeping: a sleeping
        # thread wakes some 100 us late.
        while not self._stop.is_set():
            now = self.clock()
            wait = self._next_wake(now) - now
            timeout = min(0.1, wait - self.spin_s) if wait > self.spin_s else 0.0
            readable, _, _ = select.select([self.sock], [], [], timeout)
            if readable:
                self._drain()
            now = self.clock()
            self._watchdog(now)
            deadline = self._deadline()
            if deadline is not None and now >= deadline:
                self._tick(now, deadline)

    def _deadline(self) -> float | None:
        if self._start is None:
            return None
        return self._start + self._tick_index * self.period_s

    def _next_wake(self, now: float) -> float:
        wake = now + 0.1
        deadline = self._deadline()
        if deadline is not None:
            wake = min(wake, deadline)
        if self.owner is not None and not self.emulator.safe[0]:
            wake = min(wake, self._last_command_at + self.watchdog_s)
        return wake

    # -- datagrams ------------------------------------------------------------------
    def _drain(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                # ICMP port unreachable from an earlier send to a host that left.
                continue
            self.handle(data, addr, self.clock())

    def handle(self, data: bytes, addr: tuple[str, int], now: float) -> None:
        """One datagram from ``addr`` at ``now``."""
        stats = self.stats
        if self.owner is not None and addr != self.owner:
            stats.rejects[Reject.FOREIGN] += 1
            return
        command = decode_command(data)
        if isinstance(command, Reject):
            stats.rejects[command] += 1
            return
        if self.owner is None:
            self._claim(addr, now)
        why = self._filter.check(command.seq)
        if why is not None:
            stats.rejects[why] += 1
            return
        stats.commands_accepted += 1
        self._last_command_at = now
        deadline = self._deadline()
        in_time = deadline is not None and now <= deadline
        if command.ack == self.seq and self.seq and in_time and not self._answered:
            self._answered = True
            stats.answered_in_time += 1
        self._apply(command)
        if not self._session_begun and command.mode != Mode.IDLE:
            self._session_begun = True
            self.emulator.begin_exercise(self._state_t)
            self._reintegrate(always=True)  # the period ahead, with the exercise begun
        elif command.flags:
            self._reintegrate()

    def _claim(self, addr: tuple[str, int], now: float) -> None:
        self.owner = addr
        self.stats.claims.append(f"{addr[0]}:{addr[1]}")
        if addr == self._last_owner:
            return  # the same host back (its ownership lapsed): its seqs go on
        self._last_owner = addr
        self._filter = SeqFilter()
        self._session_begun = False
        self.emulator.hold_exercise()
        if self._start is None:
            # The device powers up: the first tick (STATE 1, no physics yet) is now.
            self._start = now
            self._tick_index = 0

    def _reintegrate(self, always: bool = False) -> None:
        """A latch changed during the period integrated ahead (or, ``always``, the
        exercise began): integrate it again from its start with the motors as they are
        now (a STOP frees them for all of it)."""
        em = self.emulator
        if self._ahead is None:
            return
        checkpoint, motors = self._ahead
        powered = em.powered
        if not always and np.array_equal(powered, motors):
            return
        em.restore(checkpoint)
        em.integrate()
        self._ahead = (checkpoint, powered)

    def _apply(self, command: Command) -> None:
        self.emulator.receive(
            np.array([int(command.mode)]),
            np.array([command.flags]),
            command.position_setpoint,
            command.velocity_setpoint,
            np.array([command.seq]),
        )

    # -- time -----------------------------------------------------------------------
    def _watchdog(self, now: float) -> None:
        em = self.emulator
        if self.owner is None:
            return
        last = self._last_command_at
        # The same sums as _next_wake, so the loop wakes exactly when this trips.
        if not em.safe[0] and now >= last + self.watchdog_s:
            em.trip_watchdog(np.array([True]))
            self.stats.safe_latches.append(now - last)
            self._reintegrate()
        if now >= last + self.lapse_s:
            self.owner = None

    def _tick(self, now: float, deadline: float) -> None:
        """The period boundary: apply the newest command read, send the STATE (before the
        physics, so it leaves on time), then integrate the coming period ahead."""
        stats = self.stats
        # Deadlines the server was too late for pass silently (seq and physics move on,
        # so the host sees lost STATEs), and the latest one is served now.
        em = self.emulator
        behind = int((now - deadline) // self.period_s)
        for _ in range(behind):
            self.seq = next_seq(self.seq)
            em.apply_pending()
            em.integrate()
        stats.missed_ticks += behind
        self._tick_index += behind + 1
        deadline += behind * self.period_s
        # The command read in the period just ended applies from now: the STATE says so.
        em.apply_pending()
        self.seq = next_seq(self.seq)  # +1 per period, owned or not
        self._answered = False
        if self.owner is not None:
            try:
                self.sock.sendto(encode_state(self.state()), self.owner)
                stats.states_sent += 1
            except OSError:
                pass  # the owner's port is gone; its ownership will lapse
        stats.jitter_s[stats.ticks % _JITTER_SAMPLES] = self.clock() - deadline
        stats.ticks += 1
        self._state_t = em.t
        self._ahead = (em.checkpoint(), em.powered)
        em.integrate()

    def state(self) -> State:
        em = self.emulator
        pos, force = em.measured()
        return State(
            seq=self.seq,
            ack=int(em.applied_seq[0]),
            device_time_us=round(em.t * 1e6),
            status=int(em.status()[0]),
            mode=Mode(int(em.applied_mode[0])),
            position=pos,
            force=force,
        )

    def status_line(self) -> str:
        """One line for the terminal: owner, clock, latches, counts."""
        em, s = self.emulator, self.stats
        who = self.owner  # read once: the serving thread may let it lapse meanwhile
        owner = f"{who[0]}:{who[1]}" if who else "none"
        latch = "SAFE" if em.safe[0] else ("STOPPED" if em.stopped[0] else "ok")
        p50, p99 = s.jitter_percentiles_us()
        rejects = sum(s.rejects.values())
        return (
            f"t {em.t:8.2f} s  owner {owner}  mode {Mode(int(em.applied_mode[0])).name}  "
            f"{latch}  states {s.states_sent}  rejects {rejects}  "
            f"jitter p50 {p50:.0f} us p99 {p99:.0f} us"
        )
