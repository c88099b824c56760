"""A disk that fills during a session, as a user meets it: ``amadeo run`` on a small
disk of its own. The recording stays readable to its last complete second, the summary
counts what the file holds, and the run fails (exit 1) with one line saying where the
readable part ends. The disk is a real one: a 150 kB tmpfs, or where it cannot be
mounted, a 150 kB file size limit on the process (both are the OS refusing a write)."""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from amadeo_console.core.recording import COMMAND, CONTROLLER, STATE, read_recording
from tests.conftest import ROOT
from tests.test_cli import amadeo
from tests.test_recording import READABLE, counts_by_topic

DISK_BYTES = 150_000
PERIODS_PER_S = 100  # the default 10 ms period
PAGE_BYTES = 4096
"""More room than the failure's note and the file's end need (about 0.5 kB)."""


LIMITED = [
    sys.executable,
    "-c",
    "import os, resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
    f"resource.setrlimit(resource.RLIMIT_FSIZE, ({DISK_BYTES}, {DISK_BYTES})); "
    "os.execv(sys.argv[1], sys.argv[1:])",
]
"""A command line prefix that runs the rest with no file beyond ``DISK_BYTES`` (a write
past it fails with EFBIG, SIGXFSZ ignored)."""


@contextmanager
def small_disk(tmp_path: Path) -> Iterator[tuple[Path, bool]]:
    """A folder on a disk of ``DISK_BYTES``, and whether the child must limit its file
    size instead (no tmpfs could be mounted)."""
    folder = tmp_path / "disk"
    folder.mkdir()
    size = f"size={DISK_BYTES // 1000}k"
    mount = ["mount", "-t", "tmpfs", "-o", size, "tmpfs", str(folder)]
    mounted = subprocess.run(mount, capture_output=True).returncode == 0
    try:
        yield folder, not mounted
    finally:
        if mounted:
            subprocess.run(["umount", str(folder)], check=True)


def spare_bytes(folder: Path, path: Path, limited: bool) -> int:
    """Room left for the recording: on the tmpfs, its free space; under the file size
    limit, what the file may still grow."""
    return DISK_BYTES - path.stat().st_size if limited else shutil.disk_usage(folder).free


def assert_readable_to_a_whole_second(path: Path, error: str, missed: int, spare: int) -> None:
    """``path`` holds the periods before the whole second ``error`` names, but for the
    ``missed`` the session itself never had (STATEs lost on the way, over UDP); it ends
    properly with the failure as its last event unless no room was left for them
    (``spare`` under a page: the cut fell at the very end of the last one); ``error``
    counts its messages."""
    where = READABLE.search(error)
    assert where is not None, error
    assert "No space left on device" in error or "File too large" in error, error
    readable = float(where[1])
    on_disk = counts_by_topic(path)  # the mcap package's own reader
    shown = amadeo("report", "--json", str(path))
    assert shown.returncode == 0, shown.stderr
    (report,) = json.loads(shown.stdout)
    steps = report["steps"]
    assert on_disk[STATE] == on_disk[COMMAND] == on_disk[CONTROLLER] == steps
    assert readable == int(readable) > 0
    whole = round(readable * PERIODS_PER_S)
    assert whole - missed <= steps <= whole, (steps, readable)
    assert report["duration_s"] == readable or missed > 0, report
    times = [m["t"] for m in read_recording(path, (STATE,)).messages[STATE]]
    assert max(times) < readable
    noted = report["alarms"][-1:] == [f"recording_failed: {error}"]
    assert (noted and report["complete"]) or spare < PAGE_BYTES, (report, spare)
    assert int(where[2]) == sum(on_disk.values()) - noted  # all but the failure's own note


@pytest.mark.parametrize(("device", "duration_s"), [("sim", 60), ("emulator", 10)])
def test_a_full_disk_leaves_the_recording_readable_to_its_last_complete_second(
    tmp_path: Path, device: str, duration_s: int
) -> None:
    with small_disk(tmp_path) as (folder, limited):
        res = subprocess.run(
            [*(LIMITED if limited else []), sys.executable, "-m", "amadeo_console.tui.cli", "run"]
            + ["--device", device, "--duration", str(duration_s), "--out", str(folder)]
            + ["--json"],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=300,
        )
        (path,) = folder.glob("*.mcap")
        # The run fails, with one line that says where the readable part ends ...
        assert res.returncode == 1, res.stderr
        assert "Traceback" not in res.stderr
        (line,) = [x for x in res.stderr.splitlines() if x.startswith("error:")]
        error = line.removeprefix("error: ")
        # ... while the session went on controlling to its end.
        summary = json.loads(res.stdout)
        missed = duration_s * PERIODS_PER_S - summary["steps"]
        assert missed <= (0 if device == "sim" else 3)
        assert [e["event"] for e in summary["events"]].count("recording_failed") == 1
        # The file reads to that whole second, and the summary counts what it holds.
        assert_readable_to_a_whole_second(path, error, missed, spare_bytes(folder, path, limited))
        recording = summary["recording"]
        assert recording["error"] == error
        assert recording["messages"] == counts_by_topic(path)
        assert recording["bytes"] == path.stat().st_size


@pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux")
def test_the_console_shows_a_full_disk_and_exits_1_saying_where_the_recording_ends(
    tmp_path: Path,
) -> None:
    name = f"amadeo-full-disk-{time.monotonic_ns()}"
    venv = ROOT / ".venv/bin/amadeo"
    duration_s = 8
    with small_disk(tmp_path) as (folder, limited):
        console = [str(venv) if venv.exists() else "amadeo", "console", "--device", "emulator"]
        console += ["--duration", str(duration_s), "--out", str(folder)]
        command = shlex.join([*(LIMITED if limited else []), *console])
        subprocess.run(
            ["tmux", "new-session", "-d", "-s", name, "-x", "100", "-y", "40"]
            + [f"{command}; echo exit=$?; sleep 60"],
            check=True,
            cwd=ROOT,
            env={"TERM": "xterm-256color", "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)},
        )

        def screen() -> str:
            return subprocess.run(
                ["tmux", "capture-pane", "-p", "-J", "-S", "-100", "-t", name],
                capture_output=True,
                text=True,
            ).stdout

        def until(text: str, within_s: float) -> str:
            deadline = time.monotonic() + within_s
            while text not in (shown := screen()) and time.monotonic() < deadline:
                time.sleep(0.2)
            assert text in shown, shown
            return shown

        try:
            until("link", 20.0)
            subprocess.run(["tmux", "send-keys", "-t", name, "s"], check=True)
            until("RECORDING FAILED", 20.0)  # the alarm line, while the session goes on
            subprocess.run(["tmux", "send-keys", "-t", name, "q"], check=True)
            shown = until("exit=", 30.0)
        finally:
            subprocess.run(["tmux", "kill-session", "-t", name], capture_output=True)
        (path,) = folder.glob("*.mcap")
        assert "exit=1" in shown and "Traceback" not in shown, shown
        (line,) = [x for x in shown.splitlines() if x.startswith("error: recording to")]
        # Quit before its end: the summary says how long it ran and how many periods it had.
        ran = re.search(r": ([\d.]+) s, (\d+) steps, seed", shown)
        assert ran is not None, shown
        missed = round(float(ran[1]) * PERIODS_PER_S) - int(ran[2])
        assert 0 <= missed <= 3, ran[0]
        spare = spare_bytes(folder, path, limited)
        assert_readable_to_a_whole_second(path, line.removeprefix("error: "), missed, spare)
