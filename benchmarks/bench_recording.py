"""Benchmarks of session recording (issue 4): what it costs the control loop; prints markdown.

Run from the repository root::

    .venv/bin/python benchmarks/bench_recording.py              # about 2 minutes
    .venv/bin/python benchmarks/bench_recording.py --quick      # under a minute
    .venv/bin/python benchmarks/bench_recording.py --wait-load 0.8  # wait for a quiet machine

Every session is a moderate patient (seed 1), controller rlnn, ACTIVE mode, learning
online, 100 Hz, built with ``build_session`` as ``amadeo run`` builds it. Real-time
sessions use ``device="emulator"``: the bundled ``EmulatorServer``, in a process of its
own (since the console's issue), over UDP on loopback; the control thread and the
recorder's writer thread share one interpreter. The device's cycle success is out of
reach there and shows as nan. A ``sim`` session's recorder is lossless (the loop waits
for the writer when its queue is full), so its ``_record`` time includes that wait.
Recordings go to a temporary folder.
Measured:

* **recording cost on the control thread**: the time spent in ``Session._record`` each
  period (``Recorder.step``, i.e. building the queue item and ``put_nowait``, plus
  forwarding new controller events), wrapped with ``time.perf_counter_ns`` on the
  session instance; median, p99 and max over every period. In a real-time emulator
  session (recording to a real file, ``attach_recorder``) and in a ``sim`` session
  (faster than real time: the writer thread, JSON-encoding and compressing, competes
  with the control thread for the interpreter all the time). Target: <= 20 µs, judged
  on the p99;
* **control step timing with and without recording**: in real-time emulator sessions,
  the host reaction time (a STATE read from the socket -> its COMMAND sent: controller,
  safety stage, encode) p50 / p99 from ``summary.link["reaction_ms"]``, for: no
  recorder; a recorder to a real file; a recorder whose file sleeps 30 ms in every
  ``write`` (``SlowFile``, passed as ``open_file``) with the default queue (4096), with
  a 256-slot queue, and with a 2-slot queue. The writer only writes when it completes a
  chunk, in one write (at each whole second of session time, and ``flush_s`` = 0.5 s of
  wall time after the last chunk: in real time about two a second, each blocking it
  30 ms, 3 periods); so 256 slots never fill at 100 Hz and 2 do, which shows the drops
  being counted. Also the device's view: cycle success (``answered_in_time /
  states_sent``: the COMMAND was read before the next deadline), and the host's
  ``unanswered`` and ``loss_pct``. Must show: with the slow sink, step timing is
  unchanged, judged as reaction p99 <= max(1.25 x, +0.1 ms) and cycle success >= -0.1
  percentage points of the no-recorder session; and every period is either recorded or
  counted as dropped;
* **writer throughput**: the StepRecords of the sim session above, kept in a list, are
  put (``Recorder.step``) into a fresh ``Recorder`` with a queue that holds them all, to
  a real file; timed from the first put to ``close()`` returning (so including the
  index and footer); messages = 3 per record; best and median of 3 repetitions;
* **file size**: the recording of the sim session (60 s, ``--quick`` 20 s) and of the
  real-time emulator session, in bytes per period (without the two RLNN weights
  attachments, written once per session) and scaled to one session-hour at 100 Hz
  (attachments counted once). A chunk holds at most one second of session time in
  either (in real time also at most 0.5 s of wall time: about two chunks a second), so
  the two rows compress alike and both predict a clinic's disk use.

``Recorder.start`` lowers the interpreter's switch interval to 0.5 ms and leaves it
there; this script restores it after every session, so each session runs with the
interval its own configuration sets (5 ms without a recorder).

Benchmarks are never run by the tests.
"""

from __future__ import annotations

import argparse
import io
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks.tree import use_tree  # noqa: E402

use_tree()

from amadeo_console.core.engine import Session, Summary  # noqa: E402
from amadeo_console.core.recording import STATE, Recorder  # noqa: E402
from amadeo_console.core.step_record import StepRecord  # noqa: E402
from amadeo_console.tui.sessions import (  # noqa: E402
    SessionRequest,
    attach_recorder,
    build_session,
    session_metadata,
)
from benchmarks.machine import machine  # noqa: E402

PERIOD_S = 0.010
SLOW_WRITE_S = 0.030
TARGET_US = 20.0
P99_FACTOR, P99_SLACK_MS, SUCCESS_SLACK_PCT = 1.25, 0.1, 0.1
"""'Unchanged' step timing: reaction p99 <= max(factor x, + slack); success >= - slack."""
REPEATS = 3


class SlowFile(io.RawIOBase):
    """A sink that takes ``SLOW_WRITE_S`` per write (and keeps nothing)."""

    def __init__(self) -> None:
        super().__init__()
        self.size = 0
        self.writes = 0

    def writable(self) -> bool:
        return True

    def write(self, data: bytes) -> int:  # type: ignore[override]
        time.sleep(SLOW_WRITE_S)
        self.size += len(data)
        self.writes += 1
        return len(data)

    def tell(self) -> int:
        return self.size


@dataclass
class Run:
    name: str
    device: str
    duration_s: float
    queue_size: int | None
    """None: no recorder."""
    wall_s: float
    summary: Summary
    record_ns: np.ndarray
    """Time in ``Session._record`` per period, ns (empty without a recorder)."""
    server: dict[str, float] | None
    """The bundled emulator's counts (None for sim)."""
    switch_interval_s: float
    file_bytes: int = 0
    attachment_bytes: int = 0
    sink_writes: int | None = None
    records: list[StepRecord] | None = None

    @property
    def recording(self) -> dict[str, object]:
        assert self.summary.recording is not None
        return self.summary.recording

    @property
    def recorded(self) -> int:
        return int(self.recording["messages"][STATE])  # type: ignore[index]

    @property
    def dropped(self) -> int:
        return int(self.recording["dropped"])  # type: ignore[arg-type]

    @property
    def success_pct(self) -> float:
        """The device's cycle success, NaN where its statistics are out of reach (the
        bundled emulator runs in a process of its own)."""
        if self.server is None:
            return float("nan")
        return 100.0 * self.server["answered_in_time"] / max(1.0, self.server["states_sent"])

    def reaction_ms(self, p: str) -> float:
        assert self.summary.link is not None
        value = self.summary.link["reaction_ms"][p]  # type: ignore[index]
        return float("nan") if value is None else float(value)


def timed_record(session: Session) -> list[int]:
    """Wrap this session's ``_record`` with a timer; returns the list it fills, ns."""
    samples: list[int] = []
    inner = session._record
    clock = time.perf_counter_ns

    def record(recorder: Recorder, rec: StepRecord) -> None:
        start = clock()
        inner(recorder, rec)
        samples.append(clock() - start)

    session._record = record  # type: ignore[method-assign]
    return samples


def run_session(
    name: str,
    device: str,
    duration_s: float,
    folder: Path,
    sink: str,
    queue_size: int = 4096,
    keep: bool = False,
) -> Run:
    """One session; ``sink`` is none, file or slow. ``keep``: keep the StepRecords."""
    req = SessionRequest(device=device, duration_s=duration_s, period_s=PERIOD_S)
    session, _ = build_session(req)
    interval = sys.getswitchinterval()
    samples: list[int] = []
    slow: SlowFile | None = None
    path: Path | None = None
    if sink == "file":
        path = attach_recorder(session, req, folder / name, "bench").path
        samples = timed_record(session)
    elif sink == "slow":
        slow = SlowFile()
        meta = session_metadata(req, session, "bench", time.time())
        session.recorder = Recorder(
            folder / f"{name}.mcap",
            meta,
            queue_size=queue_size,
            open_file=lambda _: slow,  # type: ignore[arg-type,return-value]
        )
        samples = timed_record(session)
    records: list[StepRecord] = []
    try:
        start = time.perf_counter()
        for record in session.steps():
            if keep:
                records.append(record)
        wall = time.perf_counter() - start
        used_interval = sys.getswitchinterval()
    finally:
        sys.setswitchinterval(interval)
    summary = session.summary()
    server = None
    dev = session.device
    if hasattr(dev, "server"):
        s = dev.server.stats
        server = {"states_sent": s.states_sent, "answered_in_time": s.answered_in_time}
    run = Run(
        name,
        device,
        duration_s,
        None if sink == "none" else queue_size,
        wall,
        summary,
        np.asarray(samples, dtype=float),
        server,
        used_interval,
        records=records if keep else None,
    )
    if sink != "none":
        rl = session.controller.rlnn
        one = 0 if rl is None else len(rl.to_bytes({"patient": session.info.patient}))
        run.attachment_bytes = 2 * one  # at start and at end
        run.file_bytes = path.stat().st_size if path is not None else int(run.recording["bytes"])  # type: ignore[arg-type]
    if slow is not None:
        run.sink_writes = slow.writes
    if summary.ended:
        print(f"- {name} session ended early: {summary.ended}", file=sys.stderr)
    return run


def writer_throughput(records: list[StepRecord], folder: Path, k: int) -> tuple[float, int]:
    """Seconds from the first put to ``close()`` returning, and messages written."""
    recorder = Recorder(
        folder / f"throughput-{k}.mcap", {"patient": "bench"}, queue_size=len(records) + 16
    )
    interval = sys.getswitchinterval()
    try:
        recorder.start()
        start = time.perf_counter()
        for record in records:
            recorder.step(record)
        stats = recorder.close()
        wall = time.perf_counter() - start
    finally:
        sys.setswitchinterval(interval)
    if stats.dropped or stats.error:
        print(f"- throughput run {k}: dropped {stats.dropped}, {stats.error}", file=sys.stderr)
    return wall, sum(stats.messages.values())


def wait_for_load(limit: float, patience_s: float = 300.0) -> float:
    """Poll the 1-minute load average until it is below ``limit``; seconds waited."""
    start = time.monotonic()
    while os.getloadavg()[0] >= limit and time.monotonic() - start < patience_s:
        time.sleep(5.0)
    return time.monotonic() - start


def us(ns: np.ndarray, q: float) -> str:
    return "n/a" if ns.size == 0 else f"{np.percentile(ns, q) * 1e-3:.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="5 s real-time sessions, 20 s sim")
    parser.add_argument("--duration", type=float, default=None, help="s per real-time session")
    parser.add_argument(
        "--wait-load",
        type=float,
        default=0.0,
        metavar="LOAD",
        help="first wait (up to 5 min) until the 1-minute load average is below LOAD",
    )
    args = parser.parse_args()
    rt_s = args.duration if args.duration is not None else (5.0 if args.quick else 20.0)
    sim_s = 20.0 if args.quick else 60.0
    if not rt_s > 0:
        parser.error("--duration must be > 0")
    waited = wait_for_load(args.wait_load) if args.wait_load > 0 else 0.0

    for line in machine():
        print(f"- {line}")
    print(
        f"- mode: {'quick' if args.quick else 'full'}, {rt_s:g} s per real-time emulator "
        f"session, {sim_s:g} s sim session, 100 Hz, rlnn, moderate patient, seed 1"
    )
    load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
    note = f" (waited {waited:.0f} s for < {args.wait_load:g})" if args.wait_load > 0 else ""
    print(f"- load average before the run (1, 5, 15 min): {load}{note} (other work skews timings)")
    print(
        f"- slow sink: {SLOW_WRITE_S * 1e3:g} ms per write; chunks at each second of session "
        "time and 0.5 s (flush_s) of wall time after the last, each fsynced"
    )
    print(flush=True)

    wall_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-recording-") as tmp:
        folder = Path(tmp)
        base = run_session("no recorder", "emulator", rt_s, folder, "none")
        real = run_session("real file", "emulator", rt_s, folder, "file")
        slows = [
            run_session(f"slow sink, queue {q}", "emulator", rt_s, folder, "slow", q)
            for q in (4096, 256, 2)
        ]
        sim = run_session("sim", "sim", sim_s, folder, "file", keep=True)
        assert sim.records is not None
        throughput = [writer_throughput(sim.records, folder, k) for k in range(REPEATS)]
    total_s = time.perf_counter() - wall_start

    print("Recording cost on the control thread (time in `Session._record` per period):")
    print()
    print(
        "| session | sink | periods | median (µs) | p99 (µs) | max (µs) | target "
        "| switch interval (ms) | wall (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r, what in ((real, "emulator, real time"), (sim, "sim")):
        speed = f", {r.duration_s / r.wall_s:.1f}x real time" if r.device == "sim" else ""
        print(
            f"| {what}{speed} | real file | {r.record_ns.size} | {us(r.record_ns, 50)} "
            f"| {us(r.record_ns, 99)} | {us(r.record_ns, 100)} | <= {TARGET_US:g} µs p99 "
            f"| {r.switch_interval_s * 1e3:g} | {r.wall_s:.1f} |"
        )
    print()
    print(
        "Control step timing, real-time emulator sessions (host reaction = STATE read -> COMMAND sent):"
    )
    print()
    print(
        "| recorder | reaction p50 (ms) | reaction p99 (ms) | `_record` p50 (µs) "
        "| `_record` p99 (µs) | cycle success (%) | unanswered | loss (%) | periods "
        "| recorded | dropped | sink writes | switch interval (ms) | wall (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in (base, real, *slows):
        link = r.summary.link or {}
        rec = "n/a" if r.queue_size is None else str(r.recorded)
        drop = "n/a" if r.queue_size is None else str(r.dropped)
        print(
            f"| {r.name} | {r.reaction_ms('p50'):.3f} | {r.reaction_ms('p99'):.3f} "
            f"| {us(r.record_ns, 50)} | {us(r.record_ns, 99)} | {r.success_pct:.2f} "
            f"| {link.get('unanswered')} | {link.get('loss_pct')} | {r.summary.steps} "
            f"| {rec} | {drop} | {r.sink_writes if r.sink_writes is not None else 'n/a'} "
            f"| {r.switch_interval_s * 1e3:g} | {r.wall_s:.1f} |"
        )
    print()
    print("Writer throughput (records of the sim session, put as fast as possible, to close()):")
    print()
    walls = sorted(w for w, _ in throughput)
    messages = throughput[0][1]
    best, median = messages / walls[0], messages / walls[len(walls) // 2]
    print(
        "| records | messages | best (s) | median (s) | best (msg/s) | median (msg/s) | needed at 100 Hz |"
    )
    print("|---|---|---|---|---|---|---|")
    print(
        f"| {len(sim.records)} | {messages} | {walls[0]:.2f} | {walls[len(walls) // 2]:.2f} "
        f"| {best:,.0f} | {median:,.0f} | 300 msg/s ({median / 300:.0f}x headroom) |"
    )
    print()
    print("File size (MB = 10^6 bytes; two RLNN weights attachments per session):")
    print()
    print(
        "| session | periods recorded | file (bytes) | attachments (bytes) "
        "| bytes/period (excl. attachments) | MB per session-hour at 100 Hz |"
    )
    print("|---|---|---|---|---|---|")
    for r, what in ((sim, f"sim {sim_s:g} s"), (real, f"emulator {rt_s:g} s, real time")):
        per_period = (r.file_bytes - r.attachment_bytes) / max(1, r.recorded)
        hour = (per_period * round(3600 / PERIOD_S) + r.attachment_bytes) / 1e6
        print(
            f"| {what} | {r.recorded} | {r.file_bytes} | {r.attachment_bytes} "
            f"| {per_period:.0f} | {hour:.1f} |"
        )
    print()

    for r, what in ((real, "real-time emulator session"), (sim, "sim session")):
        p99 = np.percentile(r.record_ns, 99) * 1e-3
        verdict = "met" if p99 <= TARGET_US else "NOT met"
        print(
            f"- recording cost on the control thread <= {TARGET_US:g} µs p99, {what}: {verdict} "
            f"(median {us(r.record_ns, 50)} µs, p99 {p99:.1f} µs)"
        )
    ref99, ref_ok = base.reaction_ms("p99"), base.success_pct
    for r in (real, *slows):
        bound = max(ref99 * P99_FACTOR, ref99 + P99_SLACK_MS)
        ok = r.reaction_ms("p99") <= bound and not (
            r.success_pct < ref_ok - SUCCESS_SLACK_PCT  # False when either is NaN
        )
        print(
            f"- step timing unchanged, {r.name}: {'met' if ok else 'NOT met'} (reaction p99 "
            f"{r.reaction_ms('p99'):.3f} ms vs {ref99:.3f} ms without recording, bound "
            f"{bound:.3f}; cycle success {r.success_pct:.2f} % vs {ref_ok:.2f} %)"
        )
    for r in (real, *slows, sim):
        ok = r.recorded + r.dropped == r.summary.steps
        print(
            f"- every period recorded or counted as dropped, {r.name}: {'met' if ok else 'NOT met'} "
            f"({r.recorded} recorded + {r.dropped} dropped of {r.summary.steps})"
        )
    print(f"- total benchmark time: {total_s:.0f} s")


if __name__ == "__main__":
    main()
