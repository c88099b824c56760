"""The long-running commands' log (``amadeo_tui.logs``, ``--log-file``)."""

from __future__ import annotations

import io
import re
from pathlib import Path

from rich.console import Console

from amadeo_console.tui.logs import open_log
from tests.test_cli import amadeo

LINE = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z (INFO|WARNING|ERROR) .+$")


def test_the_log_rotates_and_keeps_its_backups(tmp_path: Path) -> None:
    path = tmp_path / "a.log"
    log = open_log(path, max_bytes=300, backups=2)
    for k in range(40):
        log.info("line %d of the log, long enough to fill it", k)
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["a.log", "a.log.1", "a.log.2"]
    lines = path.read_text().splitlines()
    assert lines and all(LINE.match(line) for line in lines)
    assert lines[-1].endswith("line 39 of the log, long enough to fill it")
    open_log(None)  # closes the file


def test_the_proxy_logs_its_start_and_end(tmp_path: Path) -> None:
    path = tmp_path / "proxy.log"
    res = amadeo("proxy", "--loss", "10", "--duration", "0.5", "--log-file", str(path))
    assert res.returncode == 0, res.stderr
    start, end = path.read_text().splitlines()
    assert LINE.match(start) and "loss 10 %" in start and "seed 1" in start
    assert LINE.match(end) and "stopped: the duration is over; to device: 0 in" in end


def test_a_log_file_that_cannot_be_opened_is_one_line(tmp_path: Path) -> None:
    res = amadeo("emulator", "--duration", "0.5", "--log-file", str(tmp_path / "no" / "x.log"))
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        f"error: cannot open the log file {tmp_path / 'no' / 'x.log'}: No such file or directory"
    ]


def test_a_long_run_logs_its_status_and_a_failure(tmp_path: Path, monkeypatch) -> None:  # noqa: ANN001
    """A status line every STATUS_EVERY_S (0.3 s here), and a failure ends the run
    with an ERROR line that names it."""
    from amadeo_console.tui import cli

    monkeypatch.setattr(cli, "STATUS_EVERY_S", 0.3)
    path = tmp_path / "run.log"
    log = open_log(path)
    calls = iter(range(1000))
    failed = {"now": None}

    def failure() -> str | None:
        if next(calls) == 6:  # after about 1.5 s
            failed["now"] = "the socket closed"
        return failed["now"]

    cli.serve_until_interrupted(lambda: "all well", None, log, failure)
    open_log(None)
    lines = path.read_text().splitlines()
    assert sum(" INFO status: all well" in line for line in lines) >= 3
    assert lines[-1].endswith("ERROR failed: the socket closed; all well")


def test_the_consoles_alarms_are_logged_as_they_come_and_go(tmp_path: Path) -> None:
    """An alarm is logged once when it comes up (with its text; its seconds or counts
    may change while it lasts) and once when it goes."""
    from amadeo_console.tui.logs import log_alarms

    path = tmp_path / "console.log"
    log = open_log(path)
    shown: set[str] = set()
    for alarms in [
        (),
        ("SESSION NOT ANSWERING: no word from it for 0.8 s",),
        ("SESSION NOT ANSWERING: no word from it for 1.2 s", "PROTECTIVE STOP (press r)"),
        ("PROTECTIVE STOP (press r)",),
        (),
    ]:
        shown = log_alarms(log, shown, alarms)
    open_log(None)
    messages = [line.split(" ", 1)[1] for line in path.read_text().splitlines()]
    assert messages == [
        "WARNING alarm: SESSION NOT ANSWERING: no word from it for 0.8 s",
        "WARNING alarm: PROTECTIVE STOP (press r)",
        "INFO alarm cleared: SESSION NOT ANSWERING",
        "INFO alarm cleared: PROTECTIVE STOP",
    ]


def test_on_stderr_the_records_are_rich_on_a_terminal_and_bare_otherwise(tmp_path: Path) -> None:
    """The emulator's and the proxy's records reach stderr as well as the file: through
    rich's handler on a terminal (time and level), as the bare message in a pipe (a
    warning or an error named first)."""
    for terminal in (True, False):
        buffer = io.StringIO()
        stream = Console(file=buffer, force_terminal=terminal, width=100, color_system=None)
        log = open_log(tmp_path / f"{terminal}.log", stream=stream)
        log.info("emulator: moderate, listening on 127.0.0.1:47200")
        log.warning("listening on 0.0.0.0, not loopback")
        open_log(None)
        shown = buffer.getvalue().splitlines()
        if terminal:
            assert len(shown) == 2
            assert re.match(r"^\d\d:\d\d:\d\d INFO +emulator: moderate, listening", shown[0])
            # rich leaves out a time that repeats the line above's
            assert re.match(r"^(\d\d:\d\d:\d\d| {8}) WARNING +listening on 0.0.0.0", shown[1])
        else:
            assert shown == [
                "emulator: moderate, listening on 127.0.0.1:47200",
                "warning: listening on 0.0.0.0, not loopback",
            ]
        written = (tmp_path / f"{terminal}.log").read_text().splitlines()
        assert [line.split(" ", 1)[1] for line in written] == [
            "INFO emulator: moderate, listening on 127.0.0.1:47200",
            "WARNING listening on 0.0.0.0, not loopback",
        ]


def test_the_emulator_warns_in_its_log_when_it_listens_beyond_loopback(tmp_path: Path) -> None:
    path = tmp_path / "e.log"
    res = amadeo("emulator", "--bind", "0.0.0.0:0", "--duration", "0.3", "--log-file", str(path))
    assert res.returncode == 0, res.stderr
    assert res.stderr.splitlines()[0] == (
        "warning: listening on 0.0.0.0, not loopback: other machines can reach this port"
    )
    assert " WARNING listening on 0.0.0.0, not loopback" in path.read_text()
