"""Recording sessions to MCAP: complete, readable by the mcap package, crash-safe, never
in the control loop's way, and reported the same every time."""

from __future__ import annotations

import errno
import io
import json
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import StreamReader, make_reader
from mcap.records import Channel, Message, MessageIndex

from amadeo_console.core import recording as recording_module
from amadeo_console.core.engine import Session, Summary
from amadeo_console.core.recording import (
    COMMAND,
    CONTROLLER,
    EVENTS,
    PERIODIC,
    SCHEMAS,
    STATE,
    TOPICS,
    WARNING,
    Recorder,
    RecordingError,
    create_exclusive,
    new_recording_path,
    read_recording,
    recover,
)
from amadeo_console.core.report import report
from amadeo_console.core.rlnn import RLNN
from amadeo_console.tui.sessions import SessionRequest, attach_recorder, build_session
from tests.conftest import ROOT
from tests.test_cli import amadeo


def counts_by_topic(path: Path) -> dict[str, int]:
    """Per-topic message counts with the mcap package's own (seeking) reader."""
    counts = {t: 0 for t in TOPICS}
    with path.open("rb") as fh:
        for _, channel, _ in make_reader(fh).iter_messages():
            counts[channel.topic] += 1
    return counts


def recorded_session(req: SessionRequest, folder: Path) -> tuple[Session, Summary, Path]:
    session, _ = build_session(req)
    recorder = attach_recorder(session, req, folder, "P-0001")
    summary = session.run()
    return session, summary, recorder.path


@pytest.mark.slow
def test_a_60_s_emulator_session_is_recorded_whole_and_matches_sim(tmp_path: Path) -> None:
    req = SessionRequest(device="emulator", patient="moderate", duration_s=60.0, seed=1)
    _, over_udp, udp_path = recorded_session(req, tmp_path / "udp")
    _, on_sim, sim_path = recorded_session(replace(req, device="sim"), tmp_path / "sim")
    assert on_sim.steps == 6000
    # Over UDP the session's clock runs all 6000 periods; a period whose STATE came
    # behind a newer one (the host held up past a period: on a loaded 2-core CI
    # machine, once in 6000) is answered with the newer one and counted, not lost.
    assert over_udp.duration_s == 60.0 and over_udp.link is not None
    missed = 6000 - over_udp.steps
    lost = round(float(over_udp.link["loss_pct"]) * 6000 / 100)  # type: ignore[arg-type]
    assert 0 <= missed <= 3, over_udp.link
    assert int(over_udp.link["unanswered"]) + lost >= missed, over_udp.link  # type: ignore[call-overload]
    for summary, path in ((over_udp, udp_path), (on_sim, sim_path)):
        counts = counts_by_topic(path)
        assert all(counts[t] == summary.steps for t in PERIODIC), counts
        assert summary.recording is not None and summary.recording["dropped"] == 0
        assert summary.recording["messages"] == counts
    # The same session over UDP (issue 3's bound is 5 %; every command came in time).
    for a, b in zip(over_udp.fingers, on_sim.fingers, strict=True):
        assert a.tracking_rms_mm == pytest.approx(b.tracking_rms_mm, rel=0.05)
        assert a.participation == pytest.approx(b.participation, rel=0.05)
    meta = read_recording(udp_path).metadata["session"]
    assert meta["device"] == "emulator" and meta["patient_id"] == "P-0001"


def test_a_recording_holds_the_session(tmp_path: Path) -> None:
    req = SessionRequest(patient="mild", duration_s=4.0, seed=2)
    session, _ = build_session(req)
    recorder = attach_recorder(session, req, tmp_path, "P-0042")
    for rec in session.steps():
        if rec.t == pytest.approx(1.0):
            session.set_sensitivity(1, 0.4)
        if rec.t == pytest.approx(2.0):
            session.protective_stop()
        if rec.t == pytest.approx(3.0):
            session.reset()
    summary = session.summary()
    rec = read_recording(recorder.path)
    assert rec.complete and rec.problem is None
    assert oct(os.stat(recorder.path).st_mode & 0o777) == "0o640"
    assert recorder.path.name.endswith("_mild.mcap")
    # One message per period on each periodic topic, in order, with the contract's fields.
    for topic in PERIODIC:
        assert len(rec.messages[topic]) == summary.steps == 400
        assert [m["t"] for m in rec.messages[topic]] == pytest.approx(
            [k * 0.01 for k in range(400)]
        )
        required = SCHEMAS[topic][1]["required"]
        assert all(set(required) <= set(m) for m in rec.messages[topic])
    assert len(rec.messages[STATE][0]["position"]) == 5
    assert rec.messages[COMMAND][250]["flags"] & 1  # STOP went out after 2 s
    assert len(rec.messages[CONTROLLER][0]["aan_case"]) == 5
    # Events, in the shape of foxglove.Log, with levels.
    events = rec.messages[EVENTS]
    texts = [e["message"] for e in events]
    assert "sensitivity: index 40 %" in texts
    assert "protective_stop: operator" in texts and "reset_requested: operator" in texts
    stop = events[texts.index("protective_stop: operator")]
    assert stop["level"] == WARNING and set(stop["timestamp"]) == {"sec", "nsec"}
    assert any(e.startswith("device_stopped") for e in texts)
    # Metadata and the RLNN's weights at start and at end, loadable.
    meta = rec.metadata["session"]
    assert meta["patient_id"] == "P-0042" and meta["seed"] == "2" and meta["device"] == "sim"
    assert meta["controller"] == "rlnn" and json.loads(meta["controller_config"])["kind"]
    assert meta["software_version"] and meta["start_time"].endswith("+00:00")
    start, end = rec.attachments["rlnn_weights_start.npz"], rec.attachments["rlnn_weights_end.npz"]
    holder = RLNN(session.config.rlnn, 5, 0.01, np.random.default_rng(0))
    holder.load(io.BytesIO(end))  # type: ignore[arg-type]
    learned = session.controller.rlnn.weights()  # type: ignore[union-attr]
    assert all(np.array_equal(holder.weights()[k], learned[k]) for k in learned)
    assert start != end


def test_the_report_of_a_recording_is_the_sessions_summary(tmp_path: Path) -> None:
    _, summary, path = recorded_session(
        SessionRequest(patient="moderate", duration_s=6.0), tmp_path
    )
    rep = report(read_recording(path))
    assert rep.steps == summary.steps and rep.duration_s == pytest.approx(6.0)
    # A recording keeps positions and forces to 0.01 (mm, N): each recorded value is
    # within 0.005 of the session's, so is an RMS or a mean of them.
    for f, s in zip(rep.fingers, summary.fingers, strict=True):
        assert f.tracking_rms_mm == pytest.approx(s.tracking_rms_mm, abs=0.005)
        assert f.mean_assist_n == pytest.approx(s.mean_assist_n, abs=0.005)
        assert f.participation == pytest.approx(s.participation, abs=1e-3)
        assert max(f.peak_grasp_force_n, f.peak_extension_force_n) == pytest.approx(
            s.peak_force_n, abs=1e-3
        )


def test_reports_are_repeatable_and_tell_patients_apart(tmp_path: Path) -> None:
    paths = {}
    for name in ("healthy", "severe"):
        _, _, paths[name] = recorded_session(
            SessionRequest(patient=name, duration_s=20.0, seed=3), tmp_path
        )
    first = amadeo("report", "--json", str(paths["healthy"]), str(paths["severe"]))
    again = amadeo("report", "--json", str(paths["healthy"]), str(paths["severe"]))
    assert first.returncode == 0, first.stderr
    assert first.stdout == again.stdout
    healthy, severe = json.loads(first.stdout)
    rom = {
        r["patient"]: np.mean([f["active_rom_mm"] for f in r["fingers"]]) for r in (healthy, severe)
    }
    # The severe hand cannot move the slide against its friction (1-1.2 N of strength):
    # it has no range of its own. The passive spring's one-way work does not count.
    assert rom["healthy"] > 70.0 and rom["severe"] < 10.0
    for h, s in zip(healthy["fingers"], severe["fingers"], strict=True):
        assert h["participation"] > s["participation"] + 0.3
        assert h["active_rom_mm"] > 60.0
        assert h["repetitions"] >= 3 and h["repetition_frequency_hz"] == pytest.approx(
            0.2, abs=0.06
        )
    # A severe hand is moved through the range by the robot: the ROM is reached, but with
    # far more assistance.
    assert np.mean([f["mean_assist_n"] for f in severe["fingers"]]) > 5 * np.mean(
        [f["mean_assist_n"] for f in healthy["fingers"]]
    )
    out = tmp_path / "csv"
    res = amadeo("report", str(paths["healthy"]), "--csv", str(out))
    assert res.returncode == 0 and "participation" not in res.stderr
    (written,) = out.glob("*.csv")
    lines = written.read_text().splitlines()
    assert lines[0].startswith("t_s,mode,position_mm_thumb") and len(lines) == 2001


class SlowFile(io.RawIOBase):
    """A sink that takes 30 ms per write, and remembers which threads wrote."""

    def __init__(self) -> None:
        self.buffer = io.BytesIO()
        self.writers: set[int] = set()

    def writable(self) -> bool:
        return True

    def write(self, data: bytes) -> int:  # type: ignore[override]
        self.writers.add(threading.get_ident())
        time.sleep(0.03)
        return self.buffer.write(data)

    def tell(self) -> int:
        return self.buffer.tell()


def test_a_slow_sink_never_holds_up_the_loop_and_drops_are_counted(tmp_path: Path) -> None:
    req = SessionRequest(patient="moderate", duration_s=5.0, seed=4)
    plain, _ = build_session(req)
    reference = plain.run()
    session, _ = build_session(req)
    sink = SlowFile()
    recorder = Recorder(
        tmp_path / "slow.mcap", {"patient": "moderate"}, queue_size=50, open_file=lambda _: sink
    )
    session.recorder = recorder
    control = threading.get_ident()
    summary = session.run()
    # Every write happened off the control thread, and control was not changed by it.
    assert sink.writers and control not in sink.writers
    assert [f.tracking_rms_mm for f in summary.fingers] == [
        f.tracking_rms_mm for f in reference.fingers
    ]
    rec = summary.recording
    assert rec is not None and rec["dropped"] > 0
    assert rec["messages"][STATE] + rec["dropped"] == summary.steps
    alarms = [e for e in summary.events if e["event"] == "recording_dropped"]
    assert len(alarms) == 1


class HungFile(io.RawIOBase):
    """A sink whose writes, after the first ``good``, block until ``release`` is set
    (a disk that hangs: a dead NFS server, a failing drive)."""

    def __init__(self, good: int) -> None:
        self.good = good
        self.release = threading.Event()
        self.buffer = io.BytesIO()

    def writable(self) -> bool:
        return True

    def write(self, data: bytes) -> int:  # type: ignore[override]
        if self.good <= 0:
            self.release.wait()
        self.good -= 1
        return self.buffer.write(data)

    def tell(self) -> int:
        return self.buffer.tell()


def test_a_hung_disk_costs_a_sim_session_one_wait_and_its_end_one_more(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A lossless (sim) recorder whose disk hangs waits for room once, then drops and
    counts; closing waits once more and says the file did not finish: the session ends,
    with its results, instead of waiting for the disk period after period."""
    monkeypatch.setattr(recording_module, "LOSSLESS_WAIT_S", 0.2)
    monkeypatch.setattr(recording_module, "CLOSE_WAIT_S", 0.3)
    req = SessionRequest(patient="moderate", duration_s=10.0, seed=4)
    reference, _ = build_session(req)
    expected = reference.run()
    session, _ = build_session(req)
    sink = HungFile(good=1)  # the file's start, then it hangs
    session.recorder = Recorder(
        tmp_path / "hung.mcap", {"patient": "moderate"}, lossless=True, open_file=lambda _: sink
    )
    try:
        summary = session.run()
    finally:
        sink.release.set()
    assert session.recorder.lossless is False  # it waited once, then stopped waiting
    assert [f.tracking_rms_mm for f in summary.fingers] == [
        f.tracking_rms_mm for f in expected.fingers
    ]
    rec = summary.recording
    # The writer hung at its first chunk (a second); the queue filled (two blocks of a
    # second) and the rest was dropped: 1000 - 200 (the writer's) - 200 = 600 periods.
    assert rec is not None and rec["dropped"] >= 500
    assert "did not finish" in str(rec["error"])


class Disk(io.RawIOBase):
    """A real file on a disk with ``room`` bytes: a write past it is cut short, then
    fails with ENOSPC, as a full disk does (cutting the file back frees the room again);
    from its ``fail_from``-th write on, every write fails with EIO (a dying disk)."""

    def __init__(self, path: Path, room: int = 1 << 40, fail_from: int | None = None) -> None:
        self.fh = path.open("wb", buffering=0)
        self.room = room
        self.fail_from = fail_from
        self.writes = 0

    def writable(self) -> bool:
        return True

    def write(self, data: bytes) -> int:  # type: ignore[override]
        self.writes += 1
        if self.fail_from is not None and self.writes >= self.fail_from:
            raise OSError(errno.EIO, "Input/output error")
        space = self.room - self.fh.tell()
        if space <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        return self.fh.write(bytes(data[:space]))

    def tell(self) -> int:
        return self.fh.tell()

    def seek(self, offset: int, whence: int = 0) -> int:
        return self.fh.seek(offset, whence)

    def truncate(self, size: int | None = None) -> int:
        return self.fh.truncate(size)

    def close(self) -> None:
        self.fh.close()
        super().close()


READABLE = re.compile(r"readable to t = (\d+\.\d\d) s \((\d+) messages\)$")


def test_a_failing_disk_raises_an_alarm_keeps_control_and_loses_nothing_written(
    tmp_path: Path,
) -> None:
    req = SessionRequest(patient="moderate", duration_s=20.0, seed=5)
    plain, _ = build_session(req)
    reference = plain.run()
    session, _ = build_session(req)
    path = tmp_path / "full.mcap"
    room = 300_000
    session.recorder = Recorder(path, {"patient": "moderate"}, open_file=lambda p: Disk(p, room))
    summary = session.run()
    assert [f.participation for f in summary.fingers] == [
        f.participation for f in reference.fingers
    ]
    assert summary.recording is not None
    error = str(summary.recording["error"])
    assert "No space left on device" in error
    assert [e["event"] for e in summary.events].count("recording_failed") == 1
    # What was written before the disk filled is all there, to the end of its last whole
    # second; and the file ends properly in the room the cut freed, with the failure as
    # its last event (unless the cut left less room than they take, about 0.5 kB).
    rec = read_recording(path)
    where = READABLE.search(error)
    assert where is not None, error
    periods = len(rec.messages[STATE])
    assert periods >= 200 and periods % 100 == 0
    assert float(where[1]) == periods / 100 and int(where[2]) == 3 * periods
    assert [m["t"] for m in rec.messages[STATE]] == pytest.approx(
        [k * 0.01 for k in range(periods)]
    )
    noted = [e["message"] for e in rec.messages[EVENTS]] == [f"recording_failed: {error}"]
    size = path.stat().st_size
    assert (noted and rec.complete) or room - size < 4096, (rec.problem, room - size)
    assert summary.recording["messages"] == counts_by_topic(path)
    assert summary.recording["bytes"] == size


def recorded_through(sink: Callable[[Path], io.RawIOBase], path: Path) -> Summary:
    """A 5 s sim session, recorded through ``sink``; chunks end at whole seconds only."""
    session, _ = build_session(SessionRequest(patient="mild", duration_s=5.0, seed=7))
    session.recorder = Recorder(path, {"patient": "mild"}, flush_s=3600.0, open_file=sink)
    return session.run()


def test_a_dying_disk_leaves_whole_seconds_even_with_no_room_for_the_end(tmp_path: Path) -> None:
    # Write 1 is the header, metadata and weights; 2 and 3 the first two seconds; from
    # 4 on every write fails: the third second is lost, the file cannot even be ended.
    path = tmp_path / "eio.mcap"
    summary = recorded_through(lambda p: Disk(p, fail_from=4), path)
    assert summary.recording is not None
    assert summary.recording["error"] == (
        f"recording to {path} failed: Input/output error; readable to t = 2.00 s (600 messages)"
    )
    rec = read_recording(path)
    assert not rec.complete and rec.problem is not None
    assert [len(rec.messages[t]) for t in TOPICS] == [200, 200, 200, 0]
    assert summary.recording["messages"] == {t: len(rec.messages[t]) for t in TOPICS}
    assert summary.recording["bytes"] == path.stat().st_size
    assert summary.steps == 500  # the session went on controlling


def test_a_disk_that_fails_from_the_start_leaves_nothing_and_says_so(tmp_path: Path) -> None:
    path = tmp_path / "dead.mcap"
    summary = recorded_through(lambda p: Disk(p, fail_from=1), path)
    assert summary.recording is not None
    assert summary.recording["error"] == (
        f"recording to {path} failed: Input/output error; nothing readable"
    )
    assert sum(summary.recording["messages"].values()) == 0  # type: ignore[attr-defined]
    assert summary.recording["bytes"] == path.stat().st_size == 0
    assert summary.steps == 500


def chunks_of(path: Path) -> list[dict[str, list[float]]]:
    """Per chunk, in file order: per periodic topic, the session times ``t`` of its
    messages (a chunk ends where its message index follows)."""
    chunks: list[dict[str, list[float]]] = []
    current: dict[str, list[float]] | None = None
    topics: dict[int, str] = {}
    with path.open("rb") as fh:
        for record in StreamReader(fh, skip_magic=False).records:
            if isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Message) and topics[record.channel_id] in PERIODIC:
                current = current or {t: [] for t in PERIODIC}
                current[topics[record.channel_id]].append(json.loads(record.data)["t"])
            elif isinstance(record, MessageIndex) and current is not None:
                chunks.append(current)
                current = None
    return chunks


def test_a_sim_session_faster_than_real_time_completes_a_chunk_each_second(
    tmp_path: Path,
) -> None:
    _, summary, path = recorded_session(SessionRequest(patient="mild", duration_s=6.0), tmp_path)
    chunks = chunks_of(path)
    # Six seconds of session time in well under a second of wall time: still (at least)
    # one chunk per second, none across a whole second, none splitting a period.
    assert len(chunks) >= 6
    for chunk in chunks:
        t = chunk[STATE]
        assert t and chunk[COMMAND] == chunk[CONTROLLER] == t
        assert int(t[0] + 1e-6) == int(t[-1] + 1e-6), (t[0], t[-1])
    assert sum(len(c[STATE]) for c in chunks) == summary.steps == 600


def test_a_second_slower_than_the_wall_clock_is_still_written_after_flush_s(
    tmp_path: Path,
) -> None:
    """Half a second of periods, then nothing (a session waiting on its device): no
    whole second ends, and the chunk reaches the file once flush_s (0.5 s) has passed
    on the recorder's clock (injected), not before."""
    session, _ = build_session(SessionRequest(patient="mild", duration_s=0.5, seed=8))
    records = list(session.steps())
    path = tmp_path / "slow-second.mcap"
    now = [1000.0]
    recorder = Recorder(path, {"patient": "mild"}, clock=lambda: now[0]).start()

    def counted_after(seconds: float) -> int:
        """What the file holds after the writer had ``seconds`` (real) to act."""
        time.sleep(seconds)
        return sum(recorder.stats.messages.values())

    try:
        for record in records:
            recorder.step(record)
        assert counted_after(0.3) == 0  # the writer has them, the clock has not moved
        now[0] += 0.49
        assert counted_after(0.3) == 0  # 0.49 s: not yet
        now[0] += 0.02
        deadline = time.monotonic() + 10.0
        while counted_after(0.02) < 150 and time.monotonic() < deadline:
            pass
        assert sum(recorder.stats.messages.values()) == 3 * len(records) == 150
        assert len(read_recording(path, (STATE,)).messages[STATE]) == 50
    finally:
        recorder.close()


def test_a_killed_session_loses_at_most_its_last_second(tmp_path: Path) -> None:
    out = tmp_path / "rec"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "amadeo_console.tui.cli",
            "run",
            "--duration",
            "3000",
            "--out",
            str(out),
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    delay = random.Random(6).uniform(2.5, 5.0)
    time.sleep(delay)
    killed_at = time.time()
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    (path,) = out.glob("*.mcap")
    rec = read_recording(path)
    assert not rec.complete and rec.problem is not None
    newest = max(rec.publish_ns[STATE]) / 1e9
    assert newest >= killed_at - 1.0, (killed_at - newest, rec.problem)
    with path.open("rb") as fh, pytest.raises(Exception):  # noqa: B017
        make_reader(fh).get_summary()  # the seeking reader cannot open a torn file
    fixed = tmp_path / "fixed.mcap"
    res = amadeo("recover", str(path), str(fixed))
    assert res.returncode == 0, res.stderr
    counts = counts_by_topic(fixed)
    assert counts[STATE] == len(rec.messages[STATE])
    with fixed.open("rb") as fh:
        summary = make_reader(fh).get_summary()
        assert summary is not None and summary.statistics.message_count == sum(counts.values())
    assert read_recording(fixed).complete


def test_recordings_are_never_overwritten(tmp_path: Path) -> None:
    first = new_recording_path(tmp_path, "mild", 0.0)
    create_exclusive(first).close()
    second = new_recording_path(tmp_path, "mild", 0.0)
    assert second != first and second.name == "19700101T000000Z_mild_2.mcap"
    with pytest.raises(RecordingError, match="never overwritten"):
        create_exclusive(first)
    _, _, whole = recorded_session(SessionRequest(duration_s=0.1), tmp_path)
    with pytest.raises(RecordingError, match="never overwritten"):
        recover(whole, whole)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "is not an MCAP recording"),
        (b"not an mcap file at all, just words", "is not an MCAP recording"),
        (b"\x89MCAP0\r\n" + b"\x01" * 50, "is not an MCAP recording"),
    ],
)
def test_bad_recordings_are_one_line_errors(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    for command in (["report", str(path)], ["replay", str(path)], ["recover", str(path), "o"]):
        res = amadeo(*command, cwd=tmp_path)
        assert res.returncode == 2, (command, res.stderr)
        assert message in res.stderr and "Traceback" not in res.stderr
        assert len(res.stderr.strip().splitlines()) == 1


def test_an_unwritable_folder_is_a_one_line_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("a file, not a folder")
    res = amadeo("run", "--duration", "0.5", "--out", str(blocker / "sub"))
    assert res.returncode == 2 and "cannot create the recordings folder" in res.stderr
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1


def test_run_records_into_sessions_by_default_and_replay_plots_it(tmp_path: Path) -> None:
    res = amadeo("run", "--duration", "1", "--patient", "healthy", "--record", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    (path,) = (tmp_path / "sessions").glob("*_healthy.mcap")
    assert f"recording: sessions/{path.name}" in res.stdout
    shown = amadeo("replay", str(path), "--plot", cwd=tmp_path)
    assert shown.returncode == 0, shown.stderr
    assert "middle position" in shown.stdout and "middle force" in shown.stdout
    assert "ROM mm" in shown.stdout
    none = amadeo("run", "--duration", "0.5", "--no-record", cwd=tmp_path)
    assert none.returncode == 0 and "recording:" not in none.stdout
    assert len(list((tmp_path / "sessions").glob("*.mcap"))) == 1


def test_a_recording_without_a_whole_period_reports_empty(tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    recorder = Recorder(path, {"patient": "mild"})
    recorder.start()
    recorder.close()
    rep = report(read_recording(path))
    assert rep.steps == 0 and rep.duration_s == 0.0
    assert all(f.repetitions == 0 and f.tracking_rms_mm == 0.0 for f in rep.fingers)


def test_recover_of_a_whole_file_keeps_one_channel_per_topic(tmp_path: Path) -> None:
    _, _, whole = recorded_session(SessionRequest(duration_s=0.2), tmp_path)
    fixed = tmp_path / "again.mcap"
    recover(whole, fixed)
    with fixed.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    assert sorted(c.topic for c in summary.channels.values()) == sorted(TOPICS)


def test_non_finite_values_are_json_null_and_the_report_stays_finite(tmp_path: Path) -> None:
    from amadeo_console.core.recording import Recording

    five = [10.0, None, 30.0, 40.0, 50.0]
    state = {"t": 0.0, "device_time_us": 0, "seq": 1, "ack": 0, "status": 0, "mode": 2}
    ctrl_keys = ("target_mm", "velocity_mm_s", "robot_force_n", "desired_assist_n")
    messages = {
        STATE: [{**state, "t": k * 0.01, "position": five, "force": five} for k in range(3)],
        COMMAND: [{"t": k * 0.01} for k in range(3)],
        CONTROLLER: [{"t": k * 0.01, **{c: five for c in ctrl_keys}} for k in range(3)],
        EVENTS: [],
    }
    rec = Recording(tmp_path / "x.mcap", messages, {}, {}, {}, True)
    rep = report(rec)
    for f in rep.fingers:
        values = [v for v in vars(f).values() if isinstance(v, float)]
        assert all(np.isfinite(values)), f


def test_a_lossless_recorder_keeps_every_period_and_event_through_a_slow_sink(
    tmp_path: Path,
) -> None:
    # The sim device's recorder: the loop waits for the writer instead of dropping.
    req = SessionRequest(patient="moderate", duration_s=2.0, seed=4)
    session, _ = build_session(req)
    sink = SlowFile()
    recorder = Recorder(
        tmp_path / "slow.mcap",
        {"patient": "moderate"},
        queue_size=10,
        lossless=True,
        open_file=lambda _: sink,
    )
    session.recorder = recorder
    for rec in session.steps():
        recorder.event(rec.t, WARNING, "probe")  # an event every period, beside its step
    stats = recorder.stats
    assert stats.dropped == 0 and stats.dropped_events == 0
    assert stats.messages[STATE] == session.summary().steps == 200


class HungSink(io.RawIOBase):
    """A sink whose writes never return until released (a hung network mount)."""

    def __init__(self) -> None:
        self.release = threading.Event()

    def writable(self) -> bool:
        return True

    def write(self, data: bytes) -> int:  # type: ignore[override]
        self.release.wait()
        return len(data)

    def tell(self) -> int:
        return 0


def test_a_lossless_recorder_never_waits_for_good_on_a_hung_sink(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(recording_module, "LOSSLESS_WAIT_S", 0.05)
    sink = HungSink()
    recorder = Recorder(
        tmp_path / "hung.mcap", {}, queue_size=4, lossless=True, open_file=lambda _: sink
    ).start()
    session, _ = build_session(SessionRequest(patient="mild", duration_s=0.5, seed=1))
    records = list(session.steps())  # unrecorded: the records to put
    try:
        put = [recorder.step(r) for r in records]
        # The writer is stuck in its first write: 4 records fit, the rest are dropped
        # after the bounded wait, and counted.
        assert put.count(True) <= 4 + 1 and recorder.stats.dropped == put.count(False) > 0
    finally:
        sink.release.set()
        recorder.close()


def messages_of(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    """Per topic, each message's log time (from the recording's start) and data, in
    the file's order."""
    out: dict[str, list[tuple[int, bytes]]] = {}
    with path.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append((message.log_time, message.data))
    start = out[STATE][0][0]
    return {topic: [(log - start, data) for log, data in msgs] for topic, msgs in out.items()}


@pytest.mark.parametrize(
    ("controller", "period_s"), [("rlnn", 0.01), ("pid", 0.01), ("rlnn", 0.003)]
)
def test_a_sim_session_records_the_same_in_one_go_as_period_by_period(
    tmp_path: Path, controller: str, period_s: float
) -> None:
    """The closed loop hands the recorder its periods a second at a time: the file holds
    the same messages as the period-by-period loop's, byte for byte, at the same log
    times from the recording's start, and each chunk holds one second's (a 3 ms period
    does not divide a second)."""
    req = SessionRequest(
        patient="moderate", duration_s=3.0, seed=2, controller=controller, period_s=period_s
    )
    paths, summaries = [], []
    for name, whole in (("closed", True), ("steps", False)):
        session, _ = build_session(req)
        recorder = attach_recorder(session, req, tmp_path / name, "P-0001")
        if whole:
            summaries.append(session.run())
        else:
            for _ in session.steps():
                pass
            summaries.append(session.summary())
        paths.append(recorder.path)
    closed, steps = (messages_of(p) for p in paths)
    assert set(closed) == set(steps)
    for topic in steps:
        assert closed[topic] == steps[topic], topic
    assert len(steps[CONTROLLER]) == round(3.0 / period_s)
    for path in paths:
        with path.open("rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None
        start = min(c.message_start_time for c in summary.chunk_indexes)
        for c in summary.chunk_indexes:
            first, last = ((x - start) / 1e9 for x in (c.message_start_time, c.message_end_time))
            assert int(first + 1e-6) == int(last + 1e-6), (path.name, first, last)
    ctrl = json.loads(steps[CONTROLLER][-1][1])
    learning = np.array(ctrl["online_error"])
    assert (learning == 0).all() if controller == "pid" else (learning > 0).all()
    a, b = (s.recording for s in summaries)
    assert a is not None and b is not None
    assert a["messages"] == b["messages"]  # (the files differ in publish times, chunks)


def test_a_period_with_a_non_finite_value_is_written_with_nulls() -> None:
    """The fast encoder's templates cannot write NaN: such a period's messages go
    through json, with null for each value that is not finite."""
    from amadeo_console.core.recording import encode_periods
    from amadeo_console.core.step_record import PeriodBlock

    k = 2
    five = np.full((k, 5), 12.345)
    ints = np.arange(k)
    block = PeriodBlock(
        t=np.array([0.0, 0.01]), device_time_us=ints, seq=ints + 1, ack=ints, status=ints * 0,
        mode=ints * 0 + 2, position=five.copy(), force=five.copy(), command_seq=ints + 1,
        command_ack=ints + 1, command_mode=ints * 0 + 2, command_flags=ints * 0,
        position_setpoint=five.copy(), velocity_setpoint=five.copy(), target_mm=five.copy(),
        internals=np.full((k, 10, 5), 1.2345678e-4), aan_case=np.zeros((k, 5), dtype=np.int64),
    )  # fmt: skip
    block.force[1, 3] = np.nan
    block.internals[1, 0, 0] = np.inf
    block.internals[1, 3, 1] = -1.7976931348623157e308  # finite, but "%.4g" of it is inf
    (t0, s0, c0, x0), (t1, s1, c1, x1) = encode_periods(block)
    first, second = json.loads(s0), json.loads(s1)
    assert first["force"] == [12.35] * 5 and first["position"] == [12.35] * 5
    assert second["force"] == [12.35, 12.35, 12.35, None, 12.35]
    second_ctrl = json.loads(x1)
    assert second_ctrl["desired_assist_n"][0] is None
    assert second_ctrl["critic_j"][1] == -1.7976931348623157e308  # not -Infinity
    assert json.loads(x0)["online_error"] == [0.0001235] * 5  # 4 significant digits
    assert json.loads(c0) == json.loads(c1) | {"t": 0.0, "seq": 1, "ack": 1}
