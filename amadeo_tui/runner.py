"""The console's control thread: runs a ``Session`` off the UI thread and publishes the
latest state as an immutable ``Snapshot``.

The UI never drives the session, the device or the link: it reads ``snapshot()``
(built on the UI thread from what the control thread last wrote: its newest record,
immutable, and a ring of the last 10 s) and posts requests (knob, mode, pause, reset)
that the control thread applies before the next period's command. The protective stop
latches at once. Nothing here makes the control loop wait on the UI.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import fields, replace
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from amadeo_console.core.engine import Session, warm_up
from amadeo_console.core.protocol import N_FINGERS, Flag, Mode
from amadeo_console.core.rlnn import RLNNConfig
from amadeo_console.core.step_record import StepRecord
from amadeo_console.tui import lifeline
from amadeo_console.tui.cpus import keep_to_control
from amadeo_console.tui.snapshot import HISTORY_ROWS, HISTORY_S, Snapshot

if TYPE_CHECKING:
    from amadeo_console.tui.sessions import SessionRequest

FRAME_S = 1 / 20
REFUSED_SHOWN_S = 10.0
"""How long a refused request stays on the alarm line, s."""
STUCK_S = 0.3
"""How long ending a session waits for its control thread before it interrupts a
receive stuck on a lost link (``Device.interrupt``), s."""
HEARTBEAT_S = 0.1
"""The console tells its session process it is there at least this often, s."""
CONSOLE_SILENT_S = 1.0
"""A running session whose console has said nothing for this long (a console that is
frozen, stopped or hung, not dead) latches the protective stop, s."""
SESSION_SILENT_S = 0.5
"""A console that has had no frame for this long says its session is not answering, s
(not while the session process prepares its kernels, when it sends none)."""
SESSION_GONE = "SESSION GONE: {why}; this console drives nothing"
SESSION_SILENT = "SESSION NOT ANSWERING: no word from it for {seconds:.1f} s"
STOP_NOT_SENT = "STOP NOT SENT: no session (the device's watchdog frees its motors)"
"""The alarms of a console whose session process died (the watchdog: protocol v1 has
the device free its motors 50 ms after the last valid command)."""


def pack(snap: Snapshot) -> tuple[tuple[object, ...], ...]:
    """A snapshot as plain values for the pipe: arrays as lists (numpy arrays pickle at
    about 13 µs each, in the session process's interpreter; lists at a fraction)."""
    return tuple(
        (1, v.tolist(), v.shape) if isinstance(v, np.ndarray) else (0, v)
        for v in (getattr(snap, name) for name in _SNAPSHOT_FIELDS)
    )


def unpack(values: tuple[tuple[object, ...], ...]) -> Snapshot:
    """``pack``'s inverse."""
    kwargs = {
        name: np.array(v[1], dtype=float).reshape(v[2]) if v[0] else v[1]  # type: ignore[call-overload]
        for name, v in zip(_SNAPSHOT_FIELDS, values, strict=True)
    }
    return Snapshot(**kwargs)  # type: ignore[arg-type]


_SNAPSHOT_FIELDS = tuple(f.name for f in fields(Snapshot))


class History:
    """The last ``HISTORY_S`` of periods in a ring: time, then per finger position,
    force, desired assistance, target and online error. The control thread writes a
    row a period (``push``); readers copy rows out: the new ones (``since``: what the
    session process sends the console) or a graph's worth (``fields``)."""

    COLUMNS = 1 + 5 * N_FINGERS
    NAMES = ("position", "force", "desired", "target", "error")

    def __init__(self, rows: int) -> None:
        self.ring = np.full((max(2, rows), self.COLUMNS), np.nan)
        self.written = 0
        """Rows written since the start (the ring holds the newest of them)."""

    def push(self, t: float, *columns: np.ndarray) -> None:
        """One period: ``t`` and the five-finger arrays in ``NAMES`` order."""
        row = self.ring[self.written % len(self.ring)]
        row[0] = t
        for j, values in enumerate(columns):
            row[1 + j * N_FINGERS : 1 + (j + 1) * N_FINGERS] = values
        self.written += 1  # after the row: readers take rows below ``written`` only

    def clear(self) -> None:
        self.ring[:] = np.nan
        self.written = 0

    def since(self, k: int) -> tuple[int, np.ndarray]:
        """The rows written from the ``k``-th on (at most a ring's worth), and how many
        rows have been written."""
        written, n = self.written, len(self.ring)
        return written, self.ring[np.arange(max(k, written - n + 1), written) % n]

    def extend(self, written: int, rows: np.ndarray) -> None:
        """Take rows from ``since`` (another process's ring of the same size)."""
        if written < self.written:  # the session was built again: a new history
            self.clear()
        n = len(self.ring)
        self.ring[np.arange(written - len(rows), written) % n] = rows
        self.written = written

    def thinned(self) -> np.ndarray:
        """The ring's rows, oldest first, thinned to at most HISTORY_ROWS (a graph is a
        few dozen columns wide) with the newest kept: only those rows are copied."""
        n, written = len(self.ring), self.written
        k = min(written, n - 1)  # not the oldest slot of a full ring: it is written next
        step = max(1, -(-k // HISTORY_ROWS))
        ages = np.arange(0, k, step)[::-1]  # 0 = the newest row; oldest first
        return self.ring[(written - 1 - ages) % n]

    def fields(self) -> dict[str, np.ndarray]:
        """The ``Snapshot``'s ``history_*`` arrays."""
        hist = self.thinned()
        out = {"history_t": hist[:, 0].copy()}
        for j, name in enumerate(self.NAMES):
            out[f"history_{name}"] = hist[:, 1 + j * N_FINGERS : 1 + (j + 1) * N_FINGERS].copy()
        return out

    @staticmethod
    def empty() -> dict[str, np.ndarray]:
        out = {"history_t": np.zeros(0)}
        out.update({f"history_{name}": np.zeros((0, N_FINGERS)) for name in History.NAMES})
        return out


class SessionRunner:
    """Runs ``session`` in a thread; ``realtime`` paces an in-process ``sim`` device to
    the wall clock (a device over UDP is its own clock).

    With ``build`` and the ``request`` the session was built from, the patient and the
    RLNN's settings can be chosen again before start (``configure``): the session is
    built anew (its device released, its empty recording discarded)."""

    def __init__(
        self,
        session: Session,
        *,
        realtime: bool = False,
        clock: Callable[[], float] = time.monotonic,
        build: Callable[[SessionRequest], Session] | None = None,
        request: SessionRequest | None = None,
    ) -> None:
        self.session = session
        self._build_session = build
        self.request = request
        self.realtime = realtime
        self.clock = clock
        self._requests: deque[Callable[[], None]] = deque()
        self._stops = 0
        self._quit = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: str | None = None
        self.refused: tuple[float, str] | None = None
        """The newest operator request the session refused: (when, why)."""
        n = max(2, round(HISTORY_S / session.period_s))
        self.history = History(n)
        self._rate_marks: deque[float] = deque(maxlen=200)
        self._last: StepRecord | None = None
        self._state = "ready"
        self._period_done = threading.Event()
        self._abandoned: str | None = None
        """Why the session was abandoned (its console is gone), once it was."""
        self._abandoned_noted = False
        self._note_lock = threading.Lock()
        self.preparing = False
        """The session process is loading the kernels (compiling them on a machine's
        first run): shown as the state ``preparing`` until then."""

    # -- the UI thread -----------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None:
            return
        self._state = "running"
        self._thread = threading.Thread(target=self._run, name="amadeo-control", daemon=True)
        self._thread.start()

    def snapshot(self, history: bool = True) -> Snapshot:
        """The console's view now (the UI thread calls this 20-30 times a second);
        without ``history`` its ``history_*`` arrays are empty."""
        return self._build(history)

    def frame(self, since: int) -> tuple[Snapshot, int, np.ndarray]:
        """What the session process sends the console: the snapshot without its history,
        the rows written, and the history rows from the ``since``-th (all of them if
        the session was built again since)."""
        if self.history.written < since:
            since = 0
        written, rows = self.history.since(since)
        return self.snapshot(history=False), written, rows

    def set_sensitivity(self, finger: int, value: float) -> None:
        self._requests.append(lambda: self.session.set_sensitivity(finger, value))

    def set_mode(self, mode: Mode) -> None:
        self._requests.append(lambda: self.session.set_mode(mode))

    def set_paused(self, paused: bool) -> None:
        def apply() -> None:
            self.session.paused = paused
            self._state = "paused" if paused else "running"

        self._requests.append(apply)

    def configure(self, patient: str, rlnn: RLNNConfig) -> None:
        """Choose the patient and the RLNN's settings. Before start the session is built
        again with them; once started only the learning settings can change (from the
        next period), and a different patient or hidden-unit count is a ValueError."""
        if self.started or self._build_session is None or self.request is None:
            if patient != self._patient_source() or (
                rlnn.hidden_units != self.session.config.rlnn.hidden_units
            ):
                raise ValueError("the patient and the hidden units are chosen before start")
            rl = self.session.controller.rlnn
            if rl is None:
                raise ValueError("learning settings apply to the rlnn controller only")
            rl.check_learning(rlnn)  # refused here, not on the control thread
            self._requests.append(lambda: self.session.set_learning(rlnn))
            return
        ctrl = self.session.controller
        old = replace(
            self.request,
            sensitivity=tuple(float(v) for v in ctrl.sensitivity[:N_FINGERS]),
            mode=Mode(int(ctrl.mode[0])),
        )
        stopped = bool(self.session.safety.stop_latched.any())
        release(self.session)
        try:
            self._rebuild(replace(old, patient=patient, rlnn=rlnn))
        except Exception as exc:
            self._rebuild(old)  # the settings before, on a device of its own again
            if stopped:
                self.session.protective_stop()
            if isinstance(exc, ValueError):
                raise
            raise ValueError(str(exc) or type(exc).__name__) from exc
        if stopped:  # latched until the operator's reset, whatever was rebuilt
            self.session.protective_stop()

    def _rebuild(self, request: SessionRequest) -> None:
        assert self._build_session is not None
        self.session = self._build_session(request)
        self.request = request
        self.history.clear()

    def _patient_source(self) -> str:
        return self.request.patient if self.request is not None else self.session.info.patient

    def protective_stop(self, why: str = "operator") -> None:
        """Latched at once here (the next command carries STOP), whatever the queue; a
        reset asked for before it and not yet applied is void."""
        self._stops += 1
        self.session.protective_stop(why)

    def reset(self) -> None:
        stops = self._stops

        def apply() -> None:
            # No stop since the operator asked, and never once abandoned.
            if self._stops == stops and self._abandoned is None:
                self.session.reset()

        self._requests.append(apply)

    def stop(self, timeout: float = 5.0) -> None:
        """End the session: the device goes IDLE and the recording is finished. A
        control thread waiting for a lost link's next STATE (the link meanwhile sends
        only IDLE) is interrupted after ``STUCK_S``: the session ends with
        ``link_gave_up``."""
        self._quit.set()
        self._end(timeout)

    def abandon(self, why: str, timeout: float = 1.0) -> None:
        """The operator's console is gone, and nothing moves without an operator: the
        protective stop latches at once (the next command is IDLE with STOP), the
        session ends right after that command with a ``console_lost`` error event, the
        device is left IDLE and the recording is finished. A session waiting on a lost
        link is interrupted after ``STUCK_S`` (``console_lost`` first, then its
        ``link_gave_up``). Waits ``timeout`` at most."""
        if self._thread is None or self.finished:
            return
        self._abandoned = why
        self.protective_stop("console gone")
        self._quit.set()
        self._end(timeout)

    def _end(self, timeout: float) -> None:
        """Wait for the control thread to end; interrupt it if it waits on a lost link."""
        thread = self._thread
        if thread is None:
            return
        thread.join(min(timeout, STUCK_S))
        if thread.is_alive():
            if self._abandoned is not None:
                self._note_abandoned()
            self.session.device.interrupt()
            thread.join(max(0.0, timeout - STUCK_S))

    def console_silent(self, seconds: float) -> None:
        """The console has said nothing for ``seconds``: frozen, stopped or hung, it is
        no operator. The protective stop latches (until the operator's reset, once the
        console answers again)."""
        if self.started and not self.finished:
            self.protective_stop(f"console silent for {seconds:.1f} s")

    def wait(self, timeout: float | None = None) -> None:
        """Wait for the session to run to its end (it is not stopped)."""
        if self._thread is not None:
            self._thread.join(timeout)

    def after_period(self) -> None:
        """Wait (a period at most) until the control thread has sent a period's
        command, so that what follows (a snapshot, its pickling: they hold the
        interpreter lock) runs while the loop waits for the next STATE, not while it
        computes a command."""
        if self._state not in ("running", "paused"):
            return
        self._period_done.clear()
        self._period_done.wait(self.session.period_s)

    @property
    def finished(self) -> bool:
        return self._state == "finished"

    @property
    def started(self) -> bool:
        return self._thread is not None

    # -- the control thread ------------------------------------------------------------
    def _run(self) -> None:
        session = self.session
        start = self.clock()
        try:
            for rec in session.steps():
                while self._requests:
                    self._apply(self._requests.popleft())
                self._record(rec)
                if self._quit.is_set() and self._may_end(rec):
                    break
                if self.realtime:
                    delay = start + rec.t + session.period_s - self.clock()
                    if delay > 0:
                        time.sleep(delay)
        except Exception as exc:  # noqa: BLE001 - shown in the console, never silent
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self._state = "finished"

    def _may_end(self, rec: StepRecord) -> bool:
        """Asked to end: at once, but for an abandoned session, whose last command is
        the protective stop's (then its error event is the session's last)."""
        if self._abandoned is None:
            return True
        if not rec.command.flags & Flag.STOP:
            if not self.session.safety.stop_latched.any():  # a reset came in between
                self.session.protective_stop("console gone")
            return False
        self._note_abandoned()
        return True

    def _note_abandoned(self) -> None:
        """The ``console_lost`` event, once (the control thread or the ending one)."""
        with self._note_lock:
            if not self._abandoned_noted and self._abandoned is not None:
                self._abandoned_noted = True
                self.session.note("console_lost", self._abandoned)

    def _apply(self, request: Callable[[], None]) -> None:
        """One operator request, on the control thread: a refused one is shown as the
        session's error, never the end of the session."""
        try:
            request()
        except (ValueError, TypeError, IndexError) as exc:
            self.refused = (self.clock(), f"{exc}")

    def _record(self, rec: StepRecord) -> None:
        i = rec.internals
        self.history.push(
            rec.t,
            rec.state.position,
            rec.state.force,
            i.desired_assist_n,
            rec.target_mm,
            i.online_error,
        )
        self._rate_marks.append(self.clock())
        self._last = rec
        self._period_done.set()  # the period's command is out: the quiet part begins

    def _build(self, history: bool = True) -> Snapshot:
        s = self.session
        rec = self._last
        zeros = np.zeros(N_FINGERS)
        ctrl = s.controller
        rl = ctrl.rlnn
        glance = s.device.link_glance() if rec is not None else None
        link = "ok"
        if rec is not None and rec.state.stopped:
            link = "STOPPED"
        elif rec is not None and rec.state.safe:
            link = "SAFE"
        if getattr(s.device, "lost", False):
            link = "lost"
        marks = self._rate_marks
        span = marks[-1] - marks[0] if len(marks) > 2 else 0.0
        hz = (len(marks) - 1) / span if span > 0 else 0.0
        recorder = s.recorder
        rtt = None
        loss = None
        if glance is not None:
            loss, rtt = glance
        alarms = []
        if link == "lost":
            alarms.append("LINK LOST: no STATE from the device")
        elif link == "SAFE":
            why = getattr(s.device, "safe_reason", None) or "its watchdog latched"
            alarms.append(f"DEVICE SAFE: {why} (press r to reset)")
        if link == "STOPPED" or s.safety.stop_latched.any():
            alarms.append("PROTECTIVE STOP (press r to reset)")
        if recorder is not None and recorder.stats.error:
            alarms.append(f"RECORDING FAILED: {recorder.stats.error}")
        if recorder is not None and recorder.stats.dropped:
            alarms.append(f"RECORDING DROPPED {recorder.stats.dropped} periods")
        if self.error:
            alarms.append(f"SESSION ERROR: {self.error}")
        if self.refused is not None and self.clock() - self.refused[0] < REFUSED_SHOWN_S:
            alarms.append(f"REQUEST REFUSED: {self.refused[1]}")
        return Snapshot(
            t=rec.t if rec is not None else 0.0,
            duration_s=s.duration_s,
            state="preparing" if self.preparing and self._state == "ready" else self._state,
            mode=Mode(int(ctrl.mode[0])),
            position=rec.state.position if rec is not None else zeros,
            force=rec.state.force if rec is not None else zeros,
            desired=rec.internals.desired_assist_n if rec is not None else zeros,
            target=rec.target_mm if rec is not None else zeros,
            sensitivity=tuple(float(v) for v in ctrl.sensitivity[:N_FINGERS]),
            link=link,
            device=s.device.url,
            loop_hz=hz,
            loss_pct=loss,
            round_trip_ms=rtt,  # type: ignore[arg-type]
            recording=None if recorder is None else str(recorder.path),
            recording_bytes=0 if recorder is None else _size(recorder.path),
            alarms=tuple(alarms),
            learning_rate=rl.learning_rate.copy() if rl is not None else zeros,
            online_error=rl.error.copy() if rl is not None else zeros,
            **(self.history.fields() if history else History.empty()),
            patient=s.info.patient,
            device_mode=rec.state.mode if rec is not None else Mode.IDLE,
            patient_source=self._patient_source(),
            rlnn=s.config.rlnn,
            rebuildable=not self.started and self._build_session is not None,
            events=tuple(
                f"{t:.2f} s {k}: {d}" if d else f"{t:.2f} s {k}" for t, k, d in s.events[-5:]
            ),
        )


def release(session: Session) -> None:
    """A session that never started: free its device and policy, discard its empty
    recording."""
    session.release()
    if session.recorder is not None:
        session.recorder.discard()


def _size(path: object) -> int:
    try:
        return path.stat().st_size  # type: ignore[attr-defined]
    except OSError:
        return 0


class ProcessRunner:
    """A ``SessionRunner`` in a process of its own (forked), with the same interface: the
    console's process only draws, so its frames never hold up the control loop. The
    child sends a frame 20 times a second and takes requests as they come (a protective
    stop is latched when its turn comes: at once, or after a frame that waits at most
    one period for the quiet part of a period).

    The two are tied by a lifeline (``amadeo_tui.lifeline``): if this process dies, the
    session process sees its pipe close (and gets SIGTERM) and abandons the session
    (``SessionRunner.abandon``); if the session process dies, the next snapshot says so
    (``gone``), and a stop that cannot be sent says that too."""

    def __init__(
        self,
        build: Callable[[SessionRequest], Session],
        request: SessionRequest,
        *,
        realtime: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        # Not a daemon: it starts the bundled emulator's process itself.
        self._process, self._conn = lifeline.start(
            _serve_runner, (build, request, realtime), "amadeo-session"
        )
        self.clock = clock
        self.summary: object | None = None
        self.error: str | None = None
        self.gone: str | None = None
        """Why the session process is gone, if it ended without being told to."""
        self._stop_unsent = False
        """A protective stop was asked for and could not be sent (no session)."""
        self._quitting = False
        self._last_frame_at = clock()
        self._last_said_at = -math.inf
        self._snapshot: Snapshot | None = None
        self._history: History | None = None
        """The session's history, kept up to date from the rows each frame brings."""
        self._configured: list[str | None] = []
        self._started = False
        if not self._conn.poll(60.0):
            self.stop()
            raise RuntimeError("the session process did not start")
        self._drain()
        if self._snapshot is None:
            self.stop()
            raise RuntimeError(self.error or "the session process stopped while starting")

    def _send(self, *message: object) -> bool:
        """Send a request; False (and the session marked gone) if it cannot go."""
        if self.gone is not None:
            return False
        try:
            self._conn.send(message)
        except OSError:
            self._lost()
            return False
        self._last_said_at = self.clock()
        return True

    def _heartbeat(self) -> None:
        """Tell the session process the console is there (``HEARTBEAT_S``)."""
        if self.clock() - self._last_said_at >= HEARTBEAT_S:
            self._send("alive")

    def _drain(self) -> None:
        newest: Snapshot | None = None
        try:
            while self._conn.poll():
                kind, value = self._conn.recv()
                if kind == "frame":
                    self._last_frame_at = self.clock()
                    packed, written, rows, ring_rows = value
                    newest = unpack(packed)
                    if self._history is None or len(self._history.ring) != ring_rows:
                        self._history = History(ring_rows)
                    self._history.extend(written, rows)
                elif kind == "summary":
                    self.summary = value
                elif kind == "error":
                    self.error = value
                elif kind == "configured":
                    self._configured.append(value)
        except (EOFError, OSError):
            self._lost()
        if self.gone is None and not self._process.is_alive():
            self._lost()  # dead, though something still held its pipe open
        if newest is not None and self._history is not None:
            self._snapshot = replace(newest, **self._history.fields())

    def _lost(self) -> None:
        """The session process is gone: unexpectedly, unless it was told to quit."""
        if self.gone is not None or self._quitting:
            return
        end = time.monotonic() + 0.05  # its exit code, if it is ending
        while self._process.exitcode is None and time.monotonic() < end:
            time.sleep(0.005)
        how = lifeline.exit_description(self._process)
        self.gone = f"the session process ended ({how})"

    def snapshot(self) -> Snapshot:
        self._drain()
        self._heartbeat()
        snap = self._snapshot
        assert snap is not None
        if self.gone is None:
            silent = self.clock() - self._last_frame_at
            if silent < SESSION_SILENT_S or snap.state == "preparing":
                return snap
            alarm = SESSION_SILENT.format(seconds=silent)
            return replace(snap, link="silent", loop_hz=0.0, alarms=(alarm, *snap.alarms))
        alarms = [SESSION_GONE.format(why=self.gone)]
        if self._stop_unsent:  # first: the line is as wide as the terminal
            alarms.insert(0, STOP_NOT_SENT)
        return replace(snap, state="gone", link="gone", loop_hz=0.0, alarms=tuple(alarms))

    def start(self) -> None:
        self._started = True
        self._send("start")

    def set_sensitivity(self, finger: int, value: float) -> None:
        self._send("sensitivity", finger, value)

    def set_mode(self, mode: Mode) -> None:
        self._send("mode", int(mode))

    def set_paused(self, paused: bool) -> None:
        self._send("pause", paused)

    def configure(self, patient: str, rlnn: RLNNConfig, timeout: float = 30.0) -> None:
        """``SessionRunner.configure`` in the session process; its refusal is a
        ValueError here. Waits for the answer (building a session takes a moment)."""
        self._configured.clear()
        if not self._send("configure", patient, rlnn):
            raise ValueError(self.gone or "the session process has ended")
        end = time.monotonic() + timeout
        while not self._configured and time.monotonic() < end:
            self._drain()
            self._heartbeat()
            if self.gone is not None:
                raise ValueError(self.error or self.gone)
            self._conn.poll(0.05)
        if not self._configured:
            raise ValueError("the session process did not answer")
        refused = self._configured[-1]
        if refused is not None:
            raise ValueError(refused)

    def protective_stop(self) -> bool:
        """Ask for the protective stop; False if it could not be sent (the snapshot's
        alarms say so from then on)."""
        self._drain()
        if self._send("protective_stop"):
            return True
        self._stop_unsent = True
        return False

    def reset(self) -> None:
        self._send("reset")

    @property
    def started(self) -> bool:
        return self._started

    @property
    def finished(self) -> bool:
        self._drain()
        return self._snapshot is not None and self._snapshot.state == "finished"

    def stop(self, timeout: float = 10.0) -> None:
        """End the session (device IDLE, recording finished) and wait for its summary."""
        self._send("quit")
        self._quitting = True
        end = time.monotonic() + timeout
        while self.summary is None and self._process.is_alive() and time.monotonic() < end:
            if self._conn.poll(0.05):
                self._drain()
        self._process.join(timeout=max(0.1, end - time.monotonic()))
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout=3.0)
        lifeline.release(self._conn)


_UNSTARTED: list[Path] = []
"""In the session process, before its loop: the empty recording to discard if the
console dies now."""
_CONSOLE_SIGNAL: list[str] = []
"""In the session process, once its loop runs: the SIGTERM that said the console died."""


def _unstarted(session: Session) -> None:
    """``session``'s recording (if any) is the empty one to discard if the console dies
    before it starts."""
    _UNSTARTED[:] = [] if session.recorder is None else [session.recorder.path]


def _exit_unstarted(signum: int, frame: object) -> None:
    """SIGTERM before the session process's loop (building the session, loading its
    kernels): nothing has started, so the process ends at once (its emulator, if any,
    goes with it: ``lifeline``); only the empty recording is removed."""
    for path in _UNSTARTED:
        with contextlib.suppress(OSError):
            path.unlink()
    os._exit(0)


def _note_sigterm(signum: int, frame: object) -> None:
    """SIGTERM once the loop runs: noted, and the loop ends the session (no exception
    raised where the loop happens to be)."""
    _CONSOLE_SIGNAL.append(signal.Signals(signum).name)


def _serve_runner(
    conn: Connection,
    build: Callable[[SessionRequest], Session],
    request: SessionRequest,
    realtime: bool,
) -> None:
    """The session process: build the session, run it, answer the console; abandon it
    (``SessionRunner.abandon``) the moment the console is gone (its pipe closes, or the
    kernel's SIGTERM: ``lifeline``), and stop it when the console goes silent."""
    signal.signal(signal.SIGTERM, _exit_unstarted)
    keep_to_control()
    try:
        session = build(request)
    except Exception as exc:  # noqa: BLE001 - sent to the console as one line
        with contextlib.suppress(OSError):
            conn.send(("error", str(exc)))
        return
    runner = SessionRunner(session, realtime=realtime, build=build, request=request)
    _unstarted(session)
    runner.preparing = True
    with contextlib.suppress(OSError):
        conn.send(("frame", _frame(runner, 0)))  # the console draws at once
    # The kernels load (compile, on a first run) while the console reads that frame; a
    # failure here fails the start, which says why.
    with contextlib.suppress(Exception):
        warm_up(session.config, session.period_s)
    runner.preparing = False
    signal.signal(signal.SIGTERM, _note_sigterm)
    why = _answer(conn, runner)
    if why is not None:
        runner.abandon(f"the console's process is gone ({why})")
    runner.stop(timeout=0.5 if why else 5.0)
    if not runner.started:  # never started: release the device, no empty recording
        release(runner.session)
    if why is None:
        with contextlib.suppress(OSError):
            conn.send(("frame", _frame(runner, 0)))
            conn.send(("summary", runner.session.summary() if runner.started else None))


def _frame(runner: SessionRunner, since: int) -> tuple[object, ...]:
    snap, written, rows = runner.frame(since)
    return pack(snap), written, rows, len(runner.history.ring)


def _answer(conn: Connection, runner: SessionRunner) -> str | None:
    """Answer the console until it says quit (None), or is gone: its pipe closed, or
    the SIGTERM that says its process died (why, in words)."""
    sent = 0  # history rows the console has

    def send_frame() -> None:
        nonlocal sent
        frame = _frame(runner, sent)
        sent = int(frame[1])  # type: ignore[call-overload]
        conn.send(("frame", frame))

    def configure(patient: str, rlnn: RLNNConfig) -> None:
        try:
            runner.configure(patient, rlnn)
        except Exception as exc:  # noqa: BLE001 - the console shows it as one line
            send_frame()
            conn.send(("configured", str(exc) or type(exc).__name__))
            return
        _unstarted(runner.session)
        send_frame()
        conn.send(("configured", None))

    def start() -> None:
        _UNSTARTED.clear()  # a started session's recording is kept, whatever happens
        runner.start()

    actions: dict[str, Callable[..., None]] = {
        "start": start,
        "sensitivity": runner.set_sensitivity,
        "mode": lambda m: runner.set_mode(Mode(m)),
        "pause": runner.set_paused,
        "protective_stop": runner.protective_stop,
        "reset": runner.reset,
        "configure": configure,
        "alive": lambda: None,
    }
    heard = time.monotonic()
    silent_stopped = False
    next_frame = time.monotonic()
    try:
        while not _CONSOLE_SIGNAL:
            if conn.poll(max(0.0, next_frame - time.monotonic())):
                kind, *args = conn.recv()
                heard = time.monotonic()
                silent_stopped = False
                if kind == "quit":
                    return None
                try:
                    actions[kind](*args)
                except (KeyError, TypeError, ValueError) as exc:
                    runner.refused = (time.monotonic(), f"console request {kind!r}: {exc}")
                continue
            quiet = time.monotonic() - heard
            if quiet >= CONSOLE_SILENT_S and not silent_stopped:
                silent_stopped = True
                runner.console_silent(quiet)
            # The frame (building and pickling it hold the interpreter lock) waits for
            # the quiet part of a period, after its command has gone out: at most one
            # period, during which a request (a stop) waits too.
            runner.after_period()
            if conn.poll():
                continue  # a request came meanwhile: it goes first
            send_frame()
            next_frame = time.monotonic() + FRAME_S
    except (EOFError, OSError):
        return "its pipe closed"
    return _CONSOLE_SIGNAL[0]
