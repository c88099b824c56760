"""Session recording to MCAP: JSON messages with JSON Schemas, written off the control
thread, readable to its last complete second whatever stops it.

The engine hands each period's ``StepRecord`` (and each event) to ``Recorder``, which
only appends it to a bounded deque: the control loop never waits on the disk. A writer
thread turns them into JSON messages on four topics and writes them with the ``mcap``
package in zstd chunks. A chunk ends at each whole second of *session* time (the
records' ``t``, so in every mode: a ``sim`` session faster than real time too), and
also when it has been open ``flush_s`` (default 0.5 s) of wall time; a period's three
messages are never split. Each completed chunk goes to the OS in one write at once (a
SIGKILL keeps it) and is fsynced (a power cut keeps it). ``read_recording`` (the one
reader of the project) reads a torn file up to its last whole chunk.

If the queue is ever full, the record is dropped and counted (the session raises an
alarm). If a write fails (a full disk, an I/O error), the file is cut back to the end
of its last whole second of session time (freeing what the torn chunk took) and ended
properly (DataEnd, Footer, magic: readers see a clean, unindexed file); the error says
where the readable part ends; the writer stops and the session goes on controlling.
The statistics count only messages in chunks the file holds whole.

Topics (one message per control period, but for events):

* ``/amadeo/state``: ``t``, ``device_time_us``, ``seq``, ``ack``, ``status``, ``mode``,
  ``position`` [5] (mm), ``force`` [5] (N);
* ``/amadeo/command``: ``t``, ``seq``, ``ack``, ``mode``, ``flags``,
  ``position_setpoint`` [5] (mm), ``velocity_setpoint`` [5] (cm/s);
* ``/amadeo/controller``: per finger the desired assist force, AAN case, PID output,
  RLNN force estimate, critic J, TD error, learning rate, online error, the exercise
  target now and where the controller aims (one latency ahead), velocity and the
  estimated robot force;
* ``/amadeo/events``: ``foxglove.Log``-shaped (timestamp, level, message, name, file,
  line).

``log_time`` is the session's start (wall clock) plus the session time ``t``, so a
sim session faster than real time still plots on its own time axis; ``publish_time``
is the wall-clock time the period was computed (for a block of a ``sim`` session's
periods, the time the block was handed over).
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import struct
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.exceptions import McapError
from mcap.reader import StreamReader
from mcap.records import (
    Attachment,
    Channel,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from amadeo_console.core.blocks import INTERNALS
from amadeo_console.core.step_record import PeriodBlock, StepRecord

STATE = "/amadeo/state"
COMMAND = "/amadeo/command"
CONTROLLER = "/amadeo/controller"
EVENTS = "/amadeo/events"
PERIODIC = (STATE, COMMAND, CONTROLLER)
TOPICS = (*PERIODIC, EVENTS)
PROFILE = "amadeo"
FILE_MODE = 0o640
SWITCH_INTERVAL_S = 0.0005
"""The interpreter's thread switch interval while a recording runs, s."""

DEBUG, INFO, WARNING, ERROR, FATAL = 1, 2, 3, 4, 5
"""``foxglove.Log`` levels."""
EVENT_LEVELS = {
    "device_safe": WARNING,
    "device_stopped": WARNING,
    "protective_stop": WARNING,
    "nan_recovery": WARNING,
    "link_lost": ERROR,
    "clock_drift": WARNING,
    "link_gave_up": FATAL,
    "recording_dropped": ERROR,
    "recording_failed": ERROR,
    "console_lost": ERROR,
    "tyros_disconnected": ERROR,
    "tyros_reconnected": WARNING,
    "tyros_rom_changed": WARNING,
    "stream_failed": ERROR,
    "policy_held": WARNING,
}
"""The level of each session event kind (INFO for the others)."""

_RECORDED = [(i.recorded, i.name, i.doc) for i in INTERNALS if i.recorded is not None]
CONTROLLER_FIELDS = (
    _RECORDED[0],
    ("aan_case", "aan_case", "AAN case: 0 TRACK, 1 SUPPLY, 2 FRICTION, 3 ADEQUATE"),
    *_RECORDED[1:],
)
"""``/amadeo/controller``'s per-finger fields: (key, ``Internals`` attribute,
description), from ``core.blocks.INTERNALS``."""


def _five(description: str) -> dict[str, object]:
    """Five numbers, one per finger; a value that was not finite is ``null``."""
    return {
        "type": "array",
        "items": {"type": ["number", "null"]},
        "minItems": 5,
        "maxItems": 5,
        "description": description + " (thumb, index, middle, ring, little)",
    }


def _schema(title: str, properties: dict[str, dict[str, object]]) -> dict[str, object]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": properties,
        "required": list(properties),
    }


FORMAT_VERSION = 1
"""The version of the recordings' layout (topics, schemas, metadata), in each file's
``session`` metadata as ``format_version``."""

_T = {"type": "number", "description": "session time, s"}
SCHEMAS: dict[str, tuple[str, dict[str, object]]] = {
    STATE: (
        "amadeo.State",
        _schema(
            "amadeo.State",
            {
                "t": _T,
                "device_time_us": {"type": "integer"},
                "seq": {"type": "integer"},
                "ack": {"type": "integer"},
                "status": {"type": "integer", "description": "bit 0 SAFE, 1 STOPPED, 2 FAULT"},
                "mode": {"type": "integer", "description": "0 IDLE, 1 PASSIVE, 2 ACTIVE"},
                "position": _five("measured position, mm"),
                "force": _five("measured force, N, + grasping"),
            },
        ),
    ),
    COMMAND: (
        "amadeo.Command",
        _schema(
            "amadeo.Command",
            {
                "t": _T,
                "seq": {"type": "integer"},
                "ack": {"type": "integer"},
                "mode": {"type": "integer", "description": "0 IDLE, 1 PASSIVE, 2 ACTIVE"},
                "flags": {"type": "integer", "description": "bit 0 STOP, bit 1 RESET"},
                "position_setpoint": _five("position setpoint, mm"),
                "velocity_setpoint": _five("velocity setpoint, cm/s"),
            },
        ),
    ),
    CONTROLLER: (
        "amadeo.Controller",
        _schema(
            "amadeo.Controller",
            {
                "t": _T,
                "target_mm": _five("exercise target position now, mm"),
                **{key: _five(doc) for key, _, doc in CONTROLLER_FIELDS},
            },
        ),
    ),
    EVENTS: (
        "foxglove.Log",
        _schema(
            "foxglove.Log",
            {
                "timestamp": {
                    "type": "object",
                    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
                },
                "level": {"type": "integer", "description": "1 DEBUG .. 5 FATAL"},
                "message": {"type": "string"},
                "name": {"type": "string"},
                "file": {"type": "string"},
                "line": {"type": "integer"},
            },
        ),
    ),
}


# How each recorded number is written: to the sensors' resolution (0.01 mm, 0.01 N)
# where it is a position, force or speed, to 4 significant digits where it is a
# learning quantity.
_FORMATS = {
    "aan_case": "%d",
    "pid_output_mm": "%.3f",
    "critic_j": "%.4g",
    "td_error": "%.4g",
    "learning_rate": "%.4g",
    "online_error": "%.4g",
}
_FIVE = ", ".join(["%s"] * 5)
_TEMPLATE_MAX = 1e300
"""Values at least this large (or not finite) are written by ``json`` instead."""


def _template(head: str, fields: list[tuple[str, str]]) -> str:
    """A message's JSON with ``%`` placeholders: ``head`` (the scalar fields), then
    five values of each of ``fields`` (key, format)."""
    parts = [f'"{key}": [' + _FIVE.replace("%s", fmt) + "]" for key, fmt in fields]
    return "{" + head + ", " + ", ".join(parts) + "}"


_STATE_TEMPLATE = _template(
    '"t": %r, "device_time_us": %d, "seq": %d, "ack": %d, "status": %d, "mode": %d',
    [("position", "%.2f"), ("force", "%.2f")],
)
_COMMAND_TEMPLATE = _template(
    '"t": %r, "seq": %d, "ack": %d, "mode": %d, "flags": %d',
    [("position_setpoint", "%.2f"), ("velocity_setpoint", "%.2f")],
)
_CONTROLLER_KEYS = ["target_mm", *(key for key, _, _ in CONTROLLER_FIELDS)]
_CONTROLLER_TEMPLATE = _template(
    '"t": %r', [(key, _FORMATS.get(key, "%.2f")) for key in _CONTROLLER_KEYS]
)


def _rounded(values: np.ndarray, fmt: str) -> list[float | int | None]:
    """Values as their message writes them; a NaN or infinity is null (JSON has no NaN;
    Foxglove and every JSON parser but Python's would refuse the message)."""
    if fmt == "%d":
        return [int(v) for v in values]
    out: list[float | int | None] = []
    for v in values:
        if not math.isfinite(v):
            out.append(None)
            continue
        rounded = float(fmt % v)
        out.append(rounded if math.isfinite(rounded) else float(v))  # 1.8e308 is inf
    return out


def encode_periods(block: PeriodBlock) -> list[tuple[float, bytes, bytes, bytes]]:
    """Each period's ``/amadeo/state``, ``/amadeo/command`` and ``/amadeo/controller``
    messages: (t, the three JSON texts)."""
    ints = np.stack(
        [block.device_time_us, block.seq, block.ack, block.status, block.mode]
    ).T.tolist()
    cmd_ints = np.stack(
        [block.command_seq, block.command_ack, block.command_mode, block.command_flags]
    ).T.tolist()
    state_f = np.concatenate([block.position, block.force], axis=1)
    command_f = np.concatenate([block.position_setpoint, block.velocity_setpoint], axis=1)
    ctrl_rows = [block.target_mm, block.internals[:, 0], block.aan_case]
    ctrl_rows += [block.internals[:, i] for i in range(1, block.internals.shape[1])]
    ctrl_f = np.concatenate(ctrl_rows, axis=1)
    # A template writes finite values of a sane size (rounding 1.8e308 gives inf).
    finite = [(np.abs(a) < _TEMPLATE_MAX).all(axis=1) for a in (state_f, command_f, ctrl_f)]
    times = block.t.tolist()
    out = []
    for k, t in enumerate(times):
        if finite[0][k]:
            state = _STATE_TEMPLATE % (t, *ints[k], *state_f[k].tolist())
        else:
            state = _message(_STATE_KEYS, (t, *ints[k]), state_f[k], ["%.2f"] * 2)
        if finite[1][k]:
            command = _COMMAND_TEMPLATE % (t, *cmd_ints[k], *command_f[k].tolist())
        else:
            command = _message(_COMMAND_KEYS, (t, *cmd_ints[k]), command_f[k], ["%.2f"] * 2)
        row = ctrl_f[k].tolist()
        if finite[2][k]:
            ctrl = _CONTROLLER_TEMPLATE % (t, *row)
        else:
            formats = [_FORMATS.get(key, "%.2f") for key in _CONTROLLER_KEYS]
            ctrl = _message(_CONTROLLER_HEAD, (t,), ctrl_f[k], formats)
        out.append((t, state.encode(), command.encode(), ctrl.encode()))
    return out


_STATE_KEYS = (
    ("t", "device_time_us", "seq", "ack", "status", "mode"),
    ("position", "force"),
)
_COMMAND_KEYS = (("t", "seq", "ack", "mode", "flags"), ("position_setpoint", "velocity_setpoint"))
_CONTROLLER_HEAD = (("t",), tuple(_CONTROLLER_KEYS))


def _message(
    keys: tuple[tuple[str, ...], tuple[str, ...]],
    head: tuple[object, ...],
    values: np.ndarray,
    formats: list[str],
) -> str:
    """A message with a non-finite value, written by ``json`` (nulls for them)."""
    msg: dict[str, object] = dict(zip(keys[0], head, strict=True))
    for i, (key, fmt) in enumerate(zip(keys[1], formats, strict=True)):
        msg[key] = _rounded(values[5 * i : 5 * i + 5], fmt)
    return json.dumps(msg)


def encode_step(rec: StepRecord) -> tuple[float, bytes, bytes, bytes]:
    """``encode_periods`` of one period's record, without making a block of it (the
    real-time writer's: less of the interpreter's time per period)."""
    s, c, i = rec.state, rec.command, rec.internals
    t = float(rec.t)
    state_f = [*s.position.tolist(), *s.force.tolist()]
    command_f = [*c.position_setpoint.tolist(), *c.velocity_setpoint.tolist()]
    ctrl_f = [*np.asarray(rec.target_mm, dtype=float).tolist()]
    for _, attr, _ in CONTROLLER_FIELDS:
        ctrl_f += getattr(i, attr).tolist()
    head = (t, s.device_time_us, s.seq, s.ack, s.status, int(s.mode))
    if all(abs(v) < _TEMPLATE_MAX for v in state_f):  # False for NaN too
        state = _STATE_TEMPLATE % (*head, *state_f)
    else:
        state = _message(_STATE_KEYS, head, np.array(state_f), ["%.2f"] * 2)
    cmd_head = (t, c.seq, c.ack, int(c.mode), c.flags)
    if all(abs(v) < _TEMPLATE_MAX for v in command_f):
        command = _COMMAND_TEMPLATE % (*cmd_head, *command_f)
    else:
        command = _message(_COMMAND_KEYS, cmd_head, np.array(command_f), ["%.2f"] * 2)
    if all(abs(v) < _TEMPLATE_MAX for v in ctrl_f):
        ctrl = _CONTROLLER_TEMPLATE % (t, *ctrl_f)
    else:
        formats = [_FORMATS.get(key, "%.2f") for key in _CONTROLLER_KEYS]
        ctrl = _message(_CONTROLLER_HEAD, (t,), np.array(ctrl_f, dtype=float), formats)
    return t, state.encode(), command.encode(), ctrl.encode()


class RecordingError(OSError):
    """A recording that cannot be made or read (one line: the path and why)."""


@dataclass(frozen=True)
class Event:
    t: float
    level: int
    message: str


@dataclass
class RecordingStats:
    messages: Counter[str] = field(default_factory=Counter)
    """Per topic, the messages in chunks the file holds whole (what reached the disk)."""
    dropped: int = 0
    """Periods not recorded because the queue was full."""
    dropped_events: int = 0
    error: str | None = None
    bytes: int = 0
    """The file's size: what reached the disk."""


def create_exclusive(path: Path, *, buffering: int = -1) -> IO[bytes]:
    """Open a new file for writing with mode 0640; never one that exists. ``buffering``
    as for ``open`` (0: every write goes to the OS at once)."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, FILE_MODE)
    except FileExistsError as exc:
        raise RecordingError(f"{path} exists: a recording is never overwritten") from exc
    except OSError as exc:
        raise RecordingError(f"cannot create {path}: {exc.strerror or exc}") from exc
    os.fchmod(fd, FILE_MODE)  # whatever the umask
    return os.fdopen(fd, "wb", buffering=buffering)


def create_unbuffered(path: Path) -> IO[bytes]:
    """``create_exclusive`` without a buffer: the recorder's file, whose every write (a
    whole chunk) goes to the OS at once."""
    return create_exclusive(path, buffering=0)


def new_recording_path(folder: Path, patient: str, now: float) -> Path:
    """``folder/<UTC time>_<patient>.mcap``; a suffix if that name is taken."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(now))
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in patient)[:40] or "patient"
    path = folder / f"{stamp}_{safe}.mcap"
    k = 1
    while path.exists():
        k += 1
        path = folder / f"{stamp}_{safe}_{k}.mcap"
    return path


LOSSLESS_QUEUE = 256
"""Most periods a lossless recorder queues (about 0.1 s of the writer's work)."""

LOSSLESS_WAIT_S = 5.0
"""Longest a lossless recorder waits for room before it drops (and counts) an item;
from then on it drops rather than wait."""
BLOCKS_QUEUED = 2
"""A lossless recorder holds at most this many blocks of periods (``periods``: a
simulated second each)."""

CLOSE_WAIT_S = 10.0
"""Longest ``Recorder.close`` waits for the writer to finish the file, s."""

CHUNK_BYTES_LIMIT = 1 << 40
"""The mcap Writer's own chunk size limit, set out of reach: only the recorder ends a
chunk (never inside a period)."""

SECOND_SLACK_S = 1e-6
"""A ``t`` this close below a whole second is in that second (``k * period`` rounding)."""


def second_of(t: float) -> int:
    """The whole second of session time ``t`` is in: each second is a chunk of its own."""
    return math.floor(t + SECOND_SLACK_S)


def _file_end() -> bytes:
    """DataEnd, a Footer with no summary, and the closing magic: what ends an MCAP file."""
    records = RecordBuilder()
    DataEnd(data_section_crc=0).write(records)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(records)
    return records.end() + MCAP0_MAGIC


FILE_END = _file_end()


class ChunkFile:
    """What the mcap Writer writes into: its bytes wait in memory until ``commit`` sends
    them to the file in one go, a whole chunk at a time, so the file can only end inside
    a chunk if that write failed; and ``back_to`` takes such a file back to a whole
    chunk."""

    def __init__(self, file: IO[bytes]) -> None:
        self.file = file
        self.offset = 0
        """Bytes committed: the file's size while no write failed."""
        self._pending = bytearray()
        try:
            self.fd: int | None = file.fileno()
        except (OSError, ValueError):  # a sink that is no file (io.UnsupportedOperation)
            self.fd = None

    # The mcap Writer's side: a stream that only collects.
    def write(self, data: bytes) -> int:
        self._pending += data
        return len(data)

    def tell(self) -> int:
        return self.offset + len(self._pending)

    def flush(self) -> None:
        """Nothing: ``commit`` writes."""

    # The recorder's side.
    def commit(self) -> None:
        """Write what is pending (OSError if the file did not take it all)."""
        data = bytes(self._pending)
        self._pending.clear()
        self._write_all(data)
        self.offset += len(data)

    def sync(self) -> None:
        """Through to the storage (a power cut keeps it), for a file with a descriptor."""
        if self.fd is not None:
            os.fsync(self.fd)

    def back_to(self, offset: int) -> None:
        """Take the file back to ``offset``: what a torn write left after it goes, and
        the space it took (a full disk has room again)."""
        self._pending.clear()
        self.file.truncate(offset)
        self.file.seek(offset)
        self.offset = offset

    def commit_or_drop(self) -> bool:
        """Commit and sync what is pending if the file takes it whole; else take the file
        back to where it was. Whether it went."""
        start = self.offset
        try:
            self.commit()
            self.sync()
        except OSError:
            self.back_to(start)
            return False
        return True

    def _write_all(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = self.file.write(view)  # a short write (a disk filling) goes on where it stopped
            if not n:
                raise OSError(errno.EIO, "the file took no bytes")
            view = view[n:]


def _sync_folder(folder: Path) -> None:
    """fsync a folder (its entries: a new file's name), where the OS allows it."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@dataclass(frozen=True)
class CutPoint:
    """The end of a whole second of session time in the file: where a failed recording
    is cut back to."""

    offset: int
    messages: Counter[str]
    """Per topic, the messages before ``offset``."""
    t: float
    """Session time the readable part reaches (the end of its last period), s."""

    def where(self) -> str:
        return f"readable to t = {self.t:.2f} s ({sum(self.messages.values())} messages)"


class Recorder:
    """Records one session to ``path``. ``step`` and ``event`` are for the control
    thread (they only enqueue); everything else happens in the writer thread."""

    def __init__(
        self,
        path: Path,
        metadata: dict[str, str],
        *,
        queue_size: int = 4096,
        flush_s: float = 0.5,
        poll_s: float = 0.005,
        wall_clock: Callable[[], float] = time.time,
        open_file: Callable[[Path], IO[bytes]] = create_unbuffered,
        lossless: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """``lossless``: when the queue is full, ``step`` waits for the writer instead of
        dropping the period: for a session faster than real time (the ``sim`` device),
        which nothing waits on; its queue holds at most ``LOSSLESS_QUEUE`` periods (or
        ``BLOCKS_QUEUED`` blocks of a simulated second), so what a killed session has
        not written is a few seconds of session time at most. A real-time
        session drops and counts (the default). ``clock`` (monotonic, s) times
        ``flush_s``; ``wall_clock`` (epoch, s) stamps the messages."""
        self.path = path
        self.lossless = lossless
        if lossless:
            queue_size = min(queue_size, LOSSLESS_QUEUE)
        self.metadata = metadata
        self.flush_s = flush_s
        self.poll_s = poll_s
        self.wall_clock = wall_clock
        self.clock = clock
        self.stats = RecordingStats()
        # A deque, not a queue.Queue: appending is one atomic call with no lock or
        # condition to signal (a few us on the control thread); the writer polls it.
        self._queue: deque[tuple[str, Any, float]] = deque()
        self._queue_size = queue_size
        self._closing: list[tuple[str, bytes]] | None = None
        self._file = open_file(path)  # errors here are the caller's: before any control
        self._start_ns = int(wall_clock() * 1e9)
        self._thread: threading.Thread | None = None
        self._attachments: list[tuple[str, bytes]] = []
        self._switch_interval: float | None = None
        self._gone = False
        """The writer thread has ended (closed, or failed)."""
        # The writer thread's own: the open chunk, and where a failure cuts back to.
        self._chunk: Counter[str] = Counter()
        """Per topic, the messages in the open chunk (not in the file yet)."""
        self._second = -1
        """The second of session time the open chunk is in."""
        self._last_t: float | None = None
        """Session time of the last period written, s."""
        self._period = 0.0
        """The shortest step between two periods' ``t`` seen, s (0: none yet)."""
        self._committed_at = 0.0
        self._cut: CutPoint | None = None
        self._t = 0.0
        """Session time of the last item taken from the queue, s."""
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self.alarm: Callable[[str], None] | None = None
        """Called (from the writer thread) once when writing fails."""

    # -- the control thread -------------------------------------------------------------
    def start(self, attachments: list[tuple[str, bytes]] | None = None) -> Recorder:
        """Start the writer; ``attachments`` (name, bytes) go in first (weights at start)."""
        self._attachments = list(attachments or [])
        # The writer holds the interpreter while it encodes: a control thread woken by
        # its socket must not wait the default 5 ms for it (restored at close).
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch_interval, SWITCH_INTERVAL_S))
        self._thread = threading.Thread(target=self._write_all, name="amadeo-recorder", daemon=True)
        self._thread.start()
        return self

    @property
    def started(self) -> bool:
        return self._thread is not None

    def discard(self) -> None:
        """For a session that never started: close and remove the empty file."""
        if self._thread is None and not self._file.closed:
            self._file.close()
            self.path.unlink(missing_ok=True)

    def step(self, record: StepRecord) -> bool:
        """Enqueue one period (never blocks unless ``lossless``). False if it was
        dropped (queue full)."""
        if self._gone:
            return True  # the writer failed (reported as the error): nothing to queue for
        if not self._room():
            self.stats.dropped += 1
            return False
        self._queue.append(("step", record, self.wall_clock()))
        return True

    def periods(self, block: PeriodBlock) -> bool:
        """Enqueue a block of periods (a ``sim`` session's closed loop). A lossless
        recorder holds ``BLOCKS_QUEUED`` blocks and waits for room as ``step`` does; any
        other holds as many as its queue's periods make (one at least) and drops the
        block when full. False if it was dropped."""
        if self._gone:
            return True
        size = BLOCKS_QUEUED if self.lossless else max(1, self._queue_size // len(block))
        if not self._room(size):
            self.stats.dropped += len(block)
            return False
        self._queue.append(("block", block, self.wall_clock()))
        return True

    def event(self, t: float, level: int, message: str) -> bool:
        if self._gone:
            return True
        if not self._room():
            self.stats.dropped_events += 1
            return False
        self._queue.append(("event", Event(t, level, message), self.wall_clock()))
        return True

    def _room(self, size: int | None = None) -> bool:
        """Is there room in the queue (for ``size`` items: its size by default)? A
        lossless recorder waits for the writer, at most
        ``LOSSLESS_WAIT_S``, once: a writer stuck in a hung sink never stops the loop
        for good, so past that the item is dropped and counted, and from then on the
        recorder drops (and counts) rather than wait."""
        size = self._queue_size if size is None else size
        if len(self._queue) < size:
            return True
        if not self.lossless:
            return False
        give_up = time.monotonic() + LOSSLESS_WAIT_S
        while len(self._queue) >= size and not self._gone:
            if time.monotonic() > give_up:
                self.lossless = False
                return False
            time.sleep(self.poll_s)  # the writer catches up
        return True

    def close(self, attachments: list[tuple[str, bytes]] | None = None) -> RecordingStats:
        """Finish: write what is queued, the final attachments and the index. A writer
        that has not finished after ``CLOSE_WAIT_S`` (a hung sink) is left behind, and
        the error says so: the file holds what its whole chunks hold."""
        if self._thread is not None:
            self._closing = list(attachments or [])
            self._thread.join(CLOSE_WAIT_S)
            if self._thread.is_alive() and self.stats.error is None:
                self.stats.error = (
                    f"recording to {self.path} did not finish: its writer was still "
                    f"writing after {CLOSE_WAIT_S:g} s (a hung disk?); "
                    f"{sum(self.stats.messages.values())} messages are in whole chunks"
                )
            self._thread = None
            if self._switch_interval is not None:
                sys.setswitchinterval(self._switch_interval)
        return self.stats

    def summary(self) -> dict[str, object]:
        s = self.stats
        return {
            "path": str(self.path),
            "messages": {t: s.messages[t] for t in TOPICS},
            "dropped": s.dropped,
            "dropped_events": s.dropped_events,
            "bytes": s.bytes,
            "error": s.error,
        }

    # -- the writer thread --------------------------------------------------------------
    def _write_all(self) -> None:
        out = ChunkFile(self._file)
        try:
            self._write_until_closed(out)
        except Exception as exc:  # noqa: BLE001 - reported as the recording's failure
            self._lose(out, exc)
        finally:
            self._gone = True  # failed or closed: the session queues nothing more
            self._queue.clear()
            try:
                self._file.close()
            except (OSError, ValueError) as exc:
                self._fail(exc)

    def _write_until_closed(self, out: ChunkFile) -> None:
        """Write until closed; the first failure raises (and ends the writer)."""
        writer = Writer(out, chunk_size=CHUNK_BYTES_LIMIT, compression=CompressionType.ZSTD)
        self._writer = writer
        channels = self._channels = self._begin(writer, out)
        queue = self._queue
        while True:
            closing = self._closing  # read before draining: what follows is all queued
            while queue:
                kind, item, wall = queue.popleft()
                if kind == "step":
                    self._write_periods(writer, out, channels, [encode_step(item)], wall)
                elif kind == "block":
                    self._write_periods(writer, out, channels, encode_periods(item), wall)
                else:
                    self._chunk_for(writer, out, item.t)
                    self._write_event(writer, channels, item, wall)
            if closing is not None:
                self._end(writer, out, closing)
                return
            if self._chunk and self._wall_due():
                self._complete(writer, out, cut_point=False)
            time.sleep(self.poll_s)

    def _begin(self, writer: Writer, out: ChunkFile) -> dict[str, int]:
        """Header, schemas, channels, metadata and the first attachments, in the file
        before any chunk: a file cut back to its first second is still a recording."""
        writer.start(profile=PROFILE, library="amadeo-console")
        channels: dict[str, int] = {}
        ahead = RecordBuilder()
        for topic in TOPICS:
            name, schema = SCHEMAS[topic]
            data = json.dumps(schema).encode()
            sid = writer.register_schema(name, "jsonschema", data)
            channels[topic] = writer.register_channel(topic, "json", sid)
            # The Writer puts them in the first chunk; the same records (MCAP allows
            # identical repeats) also go out here, before it.
            Schema(id=sid, name=name, encoding="jsonschema", data=data).write(ahead)
            Channel(
                id=channels[topic], topic=topic, message_encoding="json", schema_id=sid, metadata={}
            ).write(ahead)
        out.write(ahead.end())
        writer.add_metadata("session", {**self.metadata, "format_version": str(FORMAT_VERSION)})
        for name, data in self._attachments:
            self._attach(writer, name, data)
        self._complete(writer, out, cut_point=True)
        if out.fd is not None:
            _sync_folder(self.path.parent)  # the file's name survives a power cut too
        return channels

    def _chunk_for(self, writer: Writer, out: ChunkFile, t: float) -> None:
        """Complete the open chunk before an item at session time ``t`` if ``t`` starts a
        new second, or if ``flush_s`` of wall time have passed since the last chunk."""
        self._t = t
        second = second_of(t)
        if second > self._second:
            if self._chunk:
                # It ends the whole second it holds, even if that second's last period
                # never came (a STATE lost over UDP).
                self._complete(writer, out, cut_point=True, end=float(self._second + 1))
            self._second = second
        elif self._chunk and self._wall_due():
            self._complete(writer, out, cut_point=False)

    def _wall_due(self) -> bool:
        return self.clock() - self._committed_at >= self.flush_s

    def _complete(
        self, writer: Writer, out: ChunkFile, *, cut_point: bool, end: float | None = None
    ) -> None:
        """End the open chunk and write it, whole, to the file (its messages count from
        now). ``cut_point``: it ends a whole second (or the session, or the preamble):
        where a failure cuts the file back to, readable to session time ``end``
        (default: the newest period's end)."""
        writer.flush()
        out.commit()
        # Every chunk: about 1-2 ms each on this project's machine, one or two a second
        # in real time, one per session second in sim, off the control thread.
        out.sync()
        self._committed_at = self.clock()
        self.stats.messages.update(self._chunk)
        self._chunk.clear()
        self.stats.bytes = out.offset
        if cut_point:
            if end is None:  # the preamble, or the session's end
                end = 0.0 if self._last_t is None else self._last_t + self._period
            self._cut = CutPoint(out.offset, Counter(self.stats.messages), end)

    def _end(self, writer: Writer, out: ChunkFile, closing: list[tuple[str, bytes]]) -> None:
        """The session's last chunk, the final attachments, the index and the footer."""
        self._complete(writer, out, cut_point=True)
        for name, data in closing:
            self._attach(writer, name, data)
        writer.finish()
        out.commit()
        out.sync()
        self.stats.bytes = out.offset

    def _lose(self, out: ChunkFile, exc: Exception) -> None:
        """Writing failed: cut the file back to its last whole second, note the failure
        there and end the file, as far as there is room; the error says where the
        readable part ends."""
        self._chunk.clear()  # the open (or torn) chunk is not in the file
        cut = self._cut
        if cut is None:  # not even the preamble reached the file
            with contextlib.suppress(OSError, ValueError):
                out.back_to(0)
            self._fail(exc, "nothing readable")
            return
        try:
            out.back_to(cut.offset)
        except (OSError, ValueError):  # a sink that cannot be cut: whole chunks, a torn one
            held = sum(self.stats.messages.values())
            self._fail(exc, f"readable to its last whole chunk ({held} messages)")
            return
        self.stats.messages = Counter(cut.messages)
        self.stats.bytes = out.offset
        self._fail(exc, cut.where())
        with contextlib.suppress(OSError, ValueError):  # what fits goes; the rest stays off
            # Only after a failure of the file itself is the mcap Writer whole (its
            # chunk already handed over): anything else, and no note.
            writer = self._writer
            noted = isinstance(exc, OSError) and writer is not None and self._note(writer, cut)
            out.write(FILE_END)
            if out.commit_or_drop():
                self.stats.messages[EVENTS] += int(noted)
            elif noted:  # no room for both: the end alone
                out.write(FILE_END)
                out.commit_or_drop()
        self.stats.bytes = out.offset

    def _note(self, writer: Writer, cut: CutPoint) -> bool:
        """The failure as the recording's last event, in a chunk of its own after the
        cut (the session's ``recording_failed`` event comes too late for the file): a
        reader sees why it ends there. Whether the chunk is ready to go."""
        t = max(cut.t, self._t)
        msg = f"recording_failed: {self.stats.error}"
        try:
            self._write_event(writer, self._channels, Event(t, ERROR, msg), self.wall_clock())
            writer.flush()
        except (McapError, ValueError):
            return False
        finally:
            self._chunk.clear()  # counted by the caller if it goes
        return True

    def _fail(self, exc: Exception, where: str | None = None) -> None:
        if self.stats.error is None:
            why = getattr(exc, "strerror", None) or str(exc)
            self.stats.error = f"recording to {self.path} failed: {why}" + (
                f"; {where}" if where else ""
            )
            if self.alarm is not None:
                self.alarm(self.stats.error)

    def _times(self, t: float, wall: float) -> tuple[int, int]:
        return self._start_ns + round(t * 1e9), int(wall * 1e9)

    def _add(
        self, writer: Writer, channel: int, topic: str, msg: dict[str, Any], t: float, wall: float
    ) -> None:
        self._add_bytes(writer, channel, topic, json.dumps(msg).encode(), t, wall)

    def _add_bytes(
        self, writer: Writer, channel: int, topic: str, data: bytes, t: float, wall: float
    ) -> None:
        log, publish = self._times(t, wall)
        n = self._chunk[topic]
        sequence = self.stats.messages[topic] + n
        writer.add_message(channel, log, data, publish, sequence=sequence)
        self._chunk[topic] = n + 1

    def _write_periods(
        self,
        writer: Writer,
        out: ChunkFile,
        ch: dict[str, int],
        encoded: list[tuple[float, bytes, bytes, bytes]],
        wall: float,
    ) -> None:
        """Each period's three messages (``encode_periods``), in its second's chunk."""
        for t, state, command, ctrl in encoded:
            self._chunk_for(writer, out, t)
            if self._last_t is not None and t > self._last_t:
                step = t - self._last_t
                self._period = step if self._period == 0.0 else min(self._period, step)
            self._last_t = t
            self._add_bytes(writer, ch[STATE], STATE, state, t, wall)
            self._add_bytes(writer, ch[COMMAND], COMMAND, command, t, wall)
            self._add_bytes(writer, ch[CONTROLLER], CONTROLLER, ctrl, t, wall)

    def _write_event(self, writer: Writer, ch: dict[str, int], ev: Event, wall: float) -> None:
        log, _ = self._times(ev.t, wall)
        msg = {
            "timestamp": {"sec": log // 1_000_000_000, "nsec": log % 1_000_000_000},
            "level": ev.level,
            "message": ev.message,
            "name": "amadeo",
            "file": "",
            "line": 0,
        }
        self._add(writer, ch[EVENTS], EVENTS, msg, ev.t, wall)

    def _attach(self, writer: Writer, name: str, data: bytes) -> None:
        now = int(self.wall_clock() * 1e9)
        writer.add_attachment(now, now, name, "application/x-npz", data)


# -- reading ---------------------------------------------------------------------------


@dataclass
class Recording:
    """What a recording holds, read to its end or to its last whole chunk."""

    path: Path
    messages: dict[str, list[dict[str, Any]]]
    publish_ns: dict[str, list[int]]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    complete: bool
    """The file ended properly (footer read); False for a torn file."""
    problem: str | None = None
    """Why reading stopped early, for a torn file."""
    log_ns: dict[str, list[int]] = field(default_factory=dict)
    """Per topic, the messages' log times, ns (session time ``t`` after the start)."""

    @property
    def format_version(self) -> int:
        """The file's ``FORMAT_VERSION`` (a file written before it was recorded: 1)."""
        raw = self.metadata.get("session", {}).get("format_version", "1")
        return int(raw) if raw.isdigit() else 0

    def event_times(self) -> list[float]:
        """Session time of each event, s (from the log times: those of the periodic
        topics are the start plus their ``t``)."""
        states, logs = self.messages.get(STATE, []), self.log_ns.get(STATE, [])
        events = self.log_ns.get(EVENTS, [])
        if not states or not logs:
            return [0.0] * len(events)
        start = logs[0] - round(float(states[0]["t"]) * 1e9)
        return [(ns - start) * 1e-9 for ns in events]


_CORRUPT = (McapError, EOFError, ValueError, KeyError, IndexError, TypeError, struct.error, OSError)
"""What a corrupt or torn file raises while being read."""

_JSON_TYPES: dict[str, tuple[tuple[type, ...], str]] = {
    "number": ((int, float), "a number"),
    "integer": ((int,), "a whole number"),
    "string": ((str,), "text"),
    "object": ((dict,), "an object"),
    "array": ((list,), "a list"),
}
"""A JSON Schema type: the Python types ``json`` decodes it to, and its name in words."""


def _fields(topic: str) -> tuple[tuple[str, tuple[type, ...], int | None, str], ...]:
    """Each field a message of ``topic`` must have (its JSON Schema in ``SCHEMAS``): name,
    the Python types JSON decodes it to, for an array its length, and what it is in
    words."""
    schema = SCHEMAS[topic][1]
    props = schema["properties"]
    assert isinstance(props, dict)
    out = []
    for name in schema["required"]:  # type: ignore[attr-defined]
        types, words = _JSON_TYPES[props[name]["type"]]
        items = props[name].get("maxItems")
        out.append((name, types, items, words if items is None else f"a list of {items}"))
    return tuple(out)


_FIELDS = {topic: _fields(topic) for topic in TOPICS}
_NUMBER_OR_NULL = (int, float, type(None))
"""What each item of a recorded array may be (null: a value that was not finite)."""


class _File:
    """The whole records of a recording in file order (``records``), each message of
    our topics decoded and checked, and how far they got: a torn file (a crash, a full
    disk) ends at its last whole record."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.channels: dict[int, str] = {}
        """Channel id -> topic, of the channels read so far."""
        self.counts: Counter[str] = Counter()
        """Messages read so far per topic of ours."""
        self.seen = 0
        self.complete = False
        """The footer was read."""
        self.problem: str | None = None
        """Why reading stopped early, for a torn file."""
        self.profile: str | None = None
        """The header's profile (``amadeo`` for this project's files)."""
        self.last_t: dict[str, float] = {}
        """Per periodic topic, the session time of its newest message."""

    def records(self) -> Iterator[tuple[object, dict[str, Any] | None]]:
        """Each whole record, with the message it holds if it is one of our topics'
        (``decode``; None for any other record). Ends with ``check_ours``."""
        path = self.path
        try:
            with path.open("rb") as fh:
                for record in StreamReader(fh, skip_magic=False).records:
                    self.seen += 1
                    msg = None
                    if isinstance(record, Channel):
                        self.channels[record.id] = record.topic
                    elif isinstance(record, Message):
                        topic = self.channels.get(record.channel_id)
                        if topic in _FIELDS:
                            self.counts[topic] += 1
                            msg = self.decode(topic, self.counts[topic], record.data)
                    elif isinstance(record, Footer):
                        self.complete = True
                    elif isinstance(record, Header):
                        self.profile = record.profile
                    yield record, msg
        except RecordingError:
            raise  # a message not of ours (an OSError, but no torn record)
        except FileNotFoundError as exc:
            raise RecordingError(f"cannot read {path}: no such file") from exc
        except IsADirectoryError as exc:
            raise RecordingError(f"cannot read {path}: it is a folder") from exc
        except PermissionError as exc:
            raise RecordingError(f"cannot read {path}: permission denied") from exc
        except _CORRUPT as exc:
            if self.seen == 0:
                why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                if path.stat().st_size == 0:
                    why = "the file is empty"
                raise RecordingError(f"{path} is not an MCAP recording ({why})") from exc
            self.problem = (
                f"stopped at a torn record after {self.seen} records ({type(exc).__name__})"
            )
        self.check_ours()

    def decode(self, topic: str, k: int, data: bytes) -> dict[str, Any]:
        """Message ``k`` (from 1) of one of our topics, decoded and checked against the
        topic's schema; a one-line RecordingError naming the file, the message and
        what is wrong otherwise (a file that is not this project's)."""
        where = f"{self.path}: message {k} of {topic}"
        try:
            msg = json.loads(data)
        except (ValueError, UnicodeDecodeError) as exc:
            raise RecordingError(f"{where} is not JSON ({exc}): not an amadeo recording") from None
        if not isinstance(msg, dict):
            raise RecordingError(
                f"{where} is JSON but not an object ({type(msg).__name__}): not an amadeo recording"
            )
        for name, types, items, words in _FIELDS[topic]:
            if name not in msg:
                raise RecordingError(f"{where} lacks the field {name!r}: not an amadeo recording")
            value = msg[name]
            if (
                type(value) not in types
                or (items is not None and len(value) != items)
                or (items is not None and not all(type(v) in _NUMBER_OR_NULL for v in value))
            ):
                raise RecordingError(
                    f"{where} has {name} = {json.dumps(value)[:40]}, not {words}: "
                    "not an amadeo recording"
                )
        if topic in PERIODIC:
            t = msg["t"]
            before = self.last_t.get(topic, -math.inf)
            if not t > before or math.isinf(t):  # NaN and infinities too
                raise RecordingError(
                    f"{where} has t = {t} after t = {before}: its session time does not "
                    "advance, not an amadeo recording"
                )
            self.last_t[topic] = t
        return msg

    def check_ours(self) -> None:
        """A RecordingError unless the file has every channel of ``TOPICS`` (a recording
        registers them all before its first period)."""
        have = set(self.channels.values())
        missing = [t for t in TOPICS if t not in have]
        if not missing:
            counts = [self.counts[t] for t in PERIODIC]
            if max(counts) - min(counts) > 1:  # a period's messages are written together
                each = ", ".join(f"{self.counts[t]} on {t}" for t in PERIODIC)
                raise RecordingError(
                    f"{self.path} is not a whole amadeo recording: its periods' messages "
                    f"do not match ({each})"
                )
            return
        if have:
            raise RecordingError(
                f"{self.path} is not an amadeo session recording: it has no {missing[0]} "
                f"channel (its channels: {', '.join(sorted(have))})"
            )
        if self.problem and self.profile == PROFILE:
            raise RecordingError(
                f"{self.path} is a recording torn before its first whole chunk (it breaks off "
                f"after {self.seen} record{'s' if self.seen != 1 else ''}): nothing of the "
                "session in it is readable"
            )
        raise RecordingError(f"{self.path} is not an amadeo session recording: it has no channels")


def read_recording(path: Path | str, topics: tuple[str, ...] = TOPICS) -> Recording:
    """Read every message of ``topics`` in file order. A torn file (a crash, a full disk)
    is read up to its last whole record; a file that is not an MCAP recording, or not
    this project's (without one of the channels of ``TOPICS``, or with a message of
    ours that is not JSON or lacks a field of its schema), is a one-line
    ``RecordingError``."""
    messages: dict[str, list[dict[str, Any]]] = {t: [] for t in topics}
    publish: dict[str, list[int]] = {t: [] for t in topics}
    logs: dict[str, list[int]] = {t: [] for t in topics}
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, bytes] = {}
    file = _File(Path(path))
    for record, msg in file.records():
        if isinstance(record, Message):
            topic = file.channels.get(record.channel_id)
            if msg is not None and topic in messages:
                messages[topic].append(msg)
                publish[topic].append(record.publish_time)
                logs[topic].append(record.log_time)
        elif isinstance(record, Metadata):
            metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Attachment):
            attachments[record.name] = bytes(record.data)
    return Recording(
        path, messages, publish, metadata, attachments, file.complete, file.problem, logs
    )


def recover(source: Path, target: Path) -> tuple[int, bool]:
    """Rewrite ``source`` (a torn or whole recording) into a complete, indexed file at
    ``target`` (never overwritten). Returns (messages kept, whether the source was
    already complete)."""
    file = _File(source)  # every message of ours checked: a foreign file is refused
    kept = [
        record
        for record, _ in file.records()
        if isinstance(record, Schema | Channel | Message | Metadata | Attachment)
    ]
    complete = file.complete
    out = create_exclusive(target)
    messages = 0
    try:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library="amadeo-console recover")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for r in kept:
            # A whole file repeats its schemas and channels in the summary: once each.
            if isinstance(r, Schema) and r.id not in schema_ids:
                schema_ids[r.id] = writer.register_schema(r.name, r.encoding, r.data)
            elif isinstance(r, Channel) and r.id not in channel_ids:
                channel_ids[r.id] = writer.register_channel(
                    r.topic, r.message_encoding, schema_ids.get(r.schema_id, 0), dict(r.metadata)
                )
            elif isinstance(r, Message) and r.channel_id in channel_ids:
                writer.add_message(
                    channel_ids[r.channel_id], r.log_time, r.data, r.publish_time, r.sequence
                )
                messages += 1
            elif isinstance(r, Metadata):
                writer.add_metadata(r.name, dict(r.metadata))
            elif isinstance(r, Attachment):
                writer.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
        writer.finish()
    except OSError as exc:
        raise RecordingError(f"cannot write {target}: {exc.strerror or exc}") from exc
    finally:
        out.close()
    return messages, complete
