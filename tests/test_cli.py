"""The amadeo command line: outputs, files and one-line errors (never a traceback)."""

from __future__ import annotations

import csv
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import typer

from amadeo_console.tui.cli import app
from tests.conftest import ROOT

FINGER_KEYS = {
    "name",
    "tracking_rms_mm",
    "mean_assist_n",
    "participation",
    "peak_force_n",
    "robot_work_j",
    "patient_work_j",
}


RECORDINGS = Path(tempfile.mkdtemp(prefix="amadeo-test-recordings-"))
"""Where the tests' ``amadeo run`` sessions record (never the repository's sessions/)."""


def amadeo(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    if args and args[0] == "run" and not {"--out", "--no-record", "--record"} & set(args):
        args = (*args, "--out", str(RECORDINGS))
    return subprocess.run(
        [sys.executable, "-m", "amadeo_console.tui.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


def test_run_json_has_the_documented_shape() -> None:
    res = amadeo(
        "run",
        "--device",
        "sim",
        "--patient",
        "mild",
        "--controller",
        "pid",
        "--duration",
        "3",
        "--seed",
        "2",
        "--json",
    )
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    assert {"duration_s", "steps", "controller", "patient", "seed", "fingers"} <= doc.keys()
    assert doc["duration_s"] == 3.0 and doc["steps"] == 300
    assert doc["controller"] == "pid" and doc["patient"] == "mild" and doc["seed"] == 2
    assert [f["name"] for f in doc["fingers"]] == ["thumb", "index", "middle", "ring", "little"]
    for f in doc["fingers"]:
        assert set(f) == FINGER_KEYS
        assert 0.0 <= f["participation"] <= 1.0


def test_run_prints_a_table_per_finger() -> None:
    res = amadeo("run", "--patient", "healthy", "--duration", "2")
    assert res.returncode == 0, res.stderr
    for name in ("thumb", "index", "middle", "ring", "little", "participation"):
        assert name in res.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["run", "--patient", "superman"], "unknown patient 'superman'"),
        (["run", "--patient", "missing.toml"], "cannot read patient file"),
        (["run", "--device", "robot"], "unknown device 'robot'"),
        (["run", "--device", "udp://127.0.0.1"], "needs a port"),
        (["emulator", "--bind", "localhost"], "--bind takes HOST:PORT"),
        (["proxy", "--target", "127.0.0.1:http"], "--target takes HOST:PORT"),
        (["run", "--weights", "nowhere.npz"], "cannot read weights file"),
        (["run", "--sensitivity", "50,50"], "--sensitivity needs one or five"),
        (["run", "--sensitivity", "lots"], "--sensitivity takes percentages"),
        (
            ["run", "--controller", "pid", "--save-weights", "w.npz", "--duration", "0.1"],
            "needs --controller rlnn",
        ),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args: list[str], message: str, tmp_path: Path) -> None:
    res = amadeo(*args, cwd=tmp_path)
    assert res.returncode == 2
    assert message in res.stderr
    assert "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr


def test_a_corrupt_weights_file_is_refused(tmp_path: Path) -> None:
    (tmp_path / "bad.npz").write_bytes(b"not a zip at all")
    res = amadeo("run", "--weights", str(tmp_path / "bad.npz"))
    assert res.returncode == 2 and "cannot read weights file" in res.stderr
    assert "Traceback" not in res.stderr


def test_a_wrong_option_value_is_a_usage_error() -> None:
    res = amadeo("run", "--mode", "magic")
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    errors = [line for line in res.stderr.splitlines() if line.startswith("Error:")]
    assert len(errors) == 1 and "'magic' is not one of" in errors[0]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ("--controller", "magic"),
            "unknown controller 'magic' (known: rlnn, pid, constant, emken, wolbrecht)",
        ),
        (("--controller", "pid", "--frozen"), "'frozen' is an rlnn modifier, not pid's"),
        (("--controller", "rlnn+turbo"), "unknown modifier 'turbo'"),
    ],
)
def test_a_wrong_controller_is_one_error_line(args: tuple[str, ...], message: str) -> None:
    for command in ("run", "batch"):
        res = amadeo(command, *args, "--duration", "1")
        assert res.returncode == 2, res.stderr
        assert "Traceback" not in res.stderr
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: --controller: {message}")


COMMANDS = sorted(typer.main.get_command(app).commands)  # type: ignore[attr-defined]


def test_the_readme_lists_every_command() -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    listed = re.findall(r"^\| `amadeo ([a-z-]+)", readme, flags=re.M)
    assert sorted(listed) == COMMANDS


@pytest.mark.parametrize("command", ["", *COMMANDS])
def test_every_command_has_help(command: str) -> None:
    res = amadeo(*([command] if command else []), "--help")
    assert res.returncode == 0
    assert "Usage" in res.stdout
    assert "list[" not in res.stdout and "Traceback" not in res.stderr


def test_weights_saved_by_one_run_start_the_next(tmp_path: Path) -> None:
    w = tmp_path / "w.npz"
    first = amadeo(
        "run", "--patient", "mild", "--duration", "2", "--save-weights", str(w), "--json"
    )
    assert first.returncode == 0, first.stderr
    with np.load(w) as data:
        assert data["wa1"].shape == (5, 10, 8)
    again = amadeo("run", "--patient", "mild", "--duration", "2", "--weights", str(w), "--json")
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["fingers"] != json.loads(first.stdout)["fingers"]


def test_train_saves_weights_and_logs_epochs(tmp_path: Path) -> None:
    out = tmp_path / "trained.npz"
    res = amadeo("train", "--max-epochs", "3", "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert out.exists()
    assert "policy-update difference" in res.stdout
    assert "stopped at max epochs after 3 epochs" in res.stdout


def test_step_response_writes_its_csv(tmp_path: Path) -> None:
    out = tmp_path / "step.csv"
    res = amadeo("step-response", "--epochs", "2", "--csv", str(out))
    assert res.returncode == 0, res.stderr
    assert "PID alone" in res.stdout and "RLNN+PID" in res.stdout
    with out.open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["time_s", "target_n", "pid_n", "rlnn_n"]
    assert len(rows) == 501
    assert float(rows[-1][1]) == 10.0


def test_batch_runs_sessions_vectorised() -> None:
    res = amadeo(
        "batch", "--patients", "healthy,flaccid", "--sessions", "2", "--duration", "2", "--json"
    )
    assert res.returncode == 0, res.stderr
    docs = json.loads(res.stdout)
    assert [d["patient"] for d in docs] == ["healthy", "healthy", "flaccid", "flaccid"]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_emulator_and_proxy_commands_serve_a_session(tmp_path: Path) -> None:
    device, relay = free_udp_port(), free_udp_port()
    cli = [sys.executable, "-m", "amadeo_console.tui.cli"]
    emulator = subprocess.Popen(
        [*cli, "emulator", "--bind", f"127.0.0.1:{device}", "--patient", "mild", "--duration", "8"],
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    proxy = subprocess.Popen(
        [
            *cli,
            "proxy",
            "--listen",
            f"127.0.0.1:{relay}",
            "--target",
            f"127.0.0.1:{device}",
            "--loss",
            "20",
            "--duration",
            "8",
        ],
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        time.sleep(1.5)  # both up (interpreter start)
        res = amadeo(
            "run",
            "--device",
            f"udp://127.0.0.1:{relay}",
            "--patient",
            "mild",
            "--duration",
            "2",
            "--json",
        )
        assert res.returncode == 0, res.stderr
        link = json.loads(res.stdout)["link"]
        assert 10.0 < link["loss_pct"] < 30.0
    finally:
        _, emulator_err = emulator.communicate(timeout=20)
        _, proxy_err = proxy.communicate(timeout=20)
    assert emulator.returncode == 0 and proxy.returncode == 0
    assert f"listening on 127.0.0.1:{device}" in emulator_err
    assert "mild" in emulator_err and "owner" in emulator_err.splitlines()[-1]
    assert "loss 20 %" in proxy_err and "dropped" in proxy_err.splitlines()[-1]


def test_a_long_wait_before_any_progress_says_why(capsys: pytest.CaptureFixture[str]) -> None:
    """A first run compiles for seconds before the first progress: one line says so;
    work that shows progress in time prints nothing."""
    from amadeo_console.tui.cli import PREPARING, preparing_notice

    with preparing_notice(after_s=0.05):
        time.sleep(0.3)
    assert "compiling the controller on this machine's first run" in capsys.readouterr().err
    with preparing_notice(after_s=0.05) as started:
        started()
        time.sleep(0.3)
    assert PREPARING[:20] not in capsys.readouterr().err


def test_version_prints_the_installed_version() -> None:
    import importlib.metadata

    res = amadeo("--version")
    assert res.returncode == 0, res.stderr
    assert res.stdout == f"amadeo {importlib.metadata.version('amadeo-console')}\n"


def test_shell_completion_completes_the_commands() -> None:
    """bash's completion protocol (what ``--install-completion`` sets up): the commands
    that start with ``re``."""
    env = {**os.environ, "_AMADEO_COMPLETE": "complete_bash", "COMP_WORDS": "amadeo re"}
    env["COMP_CWORD"] = "1"
    res = subprocess.run(
        [str(Path(sys.executable).with_name("amadeo"))],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["report", "recover", "replay"]
