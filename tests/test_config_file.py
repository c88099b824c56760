"""The user's config file (``amadeo_tui/config_file.py``): defaults for ``run`` and
``console`` from a TOML file, overridden by ``AMADEO_*`` variables and by flags, shown
by ``amadeo config``; a bad file or variable is one line, before anything starts."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from amadeo_console.core.recording import read_recording
from amadeo_console.tui.config_file import (
    ConfigError,
    config_path,
    environment,
    load,
    with_prefix,
)
from tests.conftest import ROOT


def amadeo(*args: str, **env: str) -> subprocess.CompletedProcess[str]:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("AMADEO_")}
    return subprocess.run(
        [sys.executable, "-m", "amadeo_console.tui.cli", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**clean, **env},
        timeout=300,
    )


def steps_of(res: subprocess.CompletedProcess[str]) -> int:
    assert res.returncode == 0, res.stderr
    return int(json.loads(res.stdout)["steps"])


# -- the file ----------------------------------------------------------------------------


def test_the_file_is_where_the_platform_keeps_config(tmp_path: Path) -> None:
    assert config_path({"AMADEO_CONFIG": str(tmp_path / "x.toml")}) == tmp_path / "x.toml"
    xdg = os.environ.get("XDG_CONFIG_HOME")
    try:
        os.environ["XDG_CONFIG_HOME"] = str(tmp_path)
        assert config_path({}) == tmp_path / "amadeo" / "config.toml"
    finally:
        if xdg is None:
            del os.environ["XDG_CONFIG_HOME"]
        else:
            os.environ["XDG_CONFIG_HOME"] = xdg


def test_no_file_sets_nothing(tmp_path: Path) -> None:
    cfg = load(tmp_path / "none.toml")
    assert not cfg.found and cfg.default_map() == {}


def test_top_level_keys_are_both_commands_and_a_table_one(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('out = "/data"\nperiod_ms = 20\n[console]\ndevice = "udp://10.0.0.2:5"\n')
    cfg = load(path)
    assert cfg.default_map() == {
        "run": {"out_dir": "/data", "period_ms": 20},
        "console": {"device": "udp://10.0.0.2:5", "out_dir": "/data", "period_ms": 20},
    }
    assert cfg.value("console", "device") == ("udp://10.0.0.2:5", "[console]")
    assert cfg.value("run", "out") == ("/data", "file")
    assert cfg.value("run", "device") is None


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("devise = 'sim'\n", "unknown key 'devise' (known: device, out, period_ms,"),
        ("[console]\nperiod = 5\n", "unknown key [console] 'period'"),
        ("[emulator]\nbind = 'x'\n", "unknown key 'emulator'"),
        ("period_ms = 'fast'\n", "period_ms must be a number, not 'fast'"),
        ("period_ms = true\n", "period_ms must be a number, not True"),
        ("lsl = 1\n", "lsl must be true or false, not 1"),
        ("period_ms = 80\n", "period_ms must be 1-50 (ms), not 80"),
        ("period_ms = nan\n", "period_ms must be 1-50 (ms), not nan"),
        ("device = 3\n", "device must be a string, not 3"),
        ("out = ''\n", "out must not be empty"),
        ("patient_id_prefix = 'Z H'\n", "patient_id_prefix must be at most 32 printable"),
        ("period_ms = \n", "not valid TOML (Invalid value (at line 1, column 13))"),
    ],
)
def test_a_bad_file_is_one_line_naming_file_and_key(
    tmp_path: Path, text: str, message: str
) -> None:
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load(path)
    assert str(exc.value).startswith(f"{path}: ") and message in str(exc.value)
    assert "\n" not in str(exc.value)


def test_a_file_not_utf8_or_unreadable_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_bytes(b"device = '\xff'\n")
    with pytest.raises(ConfigError, match="not UTF-8 text"):
        load(path)
    with pytest.raises(ConfigError, match="cannot be read"):
        load(tmp_path)  # a folder


def test_variables_are_checked_like_the_file() -> None:
    assert environment({"AMADEO_PERIOD_MS": "20", "HOME": "/"}) == {"period_ms": "20"}
    assert environment({"AMADEO_LSL": "yes"}) == {"lsl": "yes"}
    with pytest.raises(ConfigError, match=r"AMADEO_LSL must be true or false, not 'maybe'"):
        environment({"AMADEO_LSL": "maybe"})
    with pytest.raises(ConfigError, match=r"AMADEO_PERIOD_MS must be a number, not 'x'"):
        environment({"AMADEO_PERIOD_MS": "x"})
    with pytest.raises(ConfigError, match=r"AMADEO_PERIOD_MS must be 1-50 \(ms\), not '0.5'"):
        environment({"AMADEO_PERIOD_MS": "0.5"})


def test_the_prefix_goes_before_a_given_id_once() -> None:
    assert with_prefix("ZH-", "0042") == "ZH-0042"
    assert with_prefix("ZH-", "ZH-0042") == "ZH-0042"
    assert with_prefix("ZH-", "unassigned") == "unassigned"
    assert with_prefix("", "0042") == "0042"


# -- what the commands get ---------------------------------------------------------------


def test_flag_over_variable_over_table_over_file_over_default(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("period_ms = 20\n[run]\nperiod_ms = 25\n")
    run = ("run", "--device", "sim", "--duration", "1", "--no-record", "--json")
    assert steps_of(amadeo(*run)) == 100  # the built-in 10 ms
    assert steps_of(amadeo(*run, AMADEO_CONFIG=str(path))) == 40  # [run]: 25 ms
    path.write_text("period_ms = 20\n")
    assert steps_of(amadeo(*run, AMADEO_CONFIG=str(path))) == 50  # top level: 20 ms
    env = {"AMADEO_CONFIG": str(path), "AMADEO_PERIOD_MS": "5"}
    assert steps_of(amadeo(*run, **env)) == 200  # the variable
    assert steps_of(amadeo(*run, "--period-ms", "10", **env)) == 100  # the flag


def test_the_file_sets_the_folder_and_the_prefix(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    out = tmp_path / "recordings"
    path.write_text(f'out = "{out}"\npatient_id_prefix = "ZH-"\ndevice = "sim"\n')
    res = amadeo("run", "--duration", "0.5", "--patient-id", "0042", AMADEO_CONFIG=str(path))
    assert res.returncode == 0, res.stderr
    (file,) = out.glob("*.mcap")
    assert read_recording(file).metadata["session"]["patient_id"] == "ZH-0042"
    res = amadeo(
        "run", "--duration", "0.5", "--patient-id", "7", "--patient-id-prefix", "BE-",
        "--out", str(tmp_path / "other"), AMADEO_CONFIG=str(path),
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    (file,) = (tmp_path / "other").glob("*.mcap")
    assert read_recording(file).metadata["session"]["patient_id"] == "BE-7"


def test_a_bad_file_stops_run_and_console_in_one_line(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("period_ms = 80\n")
    for command in ("run", "console"):
        res = amadeo(command, "--duration", "1", AMADEO_CONFIG=str(path))
        assert res.returncode == 2 and res.stdout == ""
        assert res.stderr == f"error: {path}: period_ms must be 1-50 (ms), not 80\n"
    res = amadeo("run", "--duration", "1", AMADEO_PERIOD_MS="fast")
    assert (res.returncode, res.stderr) == (2, "error: AMADEO_PERIOD_MS must be a number, "
                                               "not 'fast'\n")  # fmt: skip
    # Other commands do not read it.
    assert amadeo("batch", "--duration", "0.1", AMADEO_CONFIG=str(path)).returncode == 0


# -- amadeo config -----------------------------------------------------------------------


def test_config_shows_each_value_and_where_it_comes_from(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('out = "/data"\n[console]\ndevice = "udp://10.0.0.2:5"\nlsl = true\n')
    res = amadeo("config", "--json", AMADEO_CONFIG=str(path), AMADEO_PERIOD_MS="20")
    assert res.returncode == 0, res.stderr
    shown = json.loads(res.stdout)
    assert shown["file"] == str(path) and shown["found"] is True
    got = {(r["command"], r["key"]): (r["value"], r["from"]) for r in shown["settings"]}
    assert got == {
        ("run", "device"): ("sim", "built-in"),
        ("console", "device"): ("udp://10.0.0.2:5", "[console]"),
        ("run", "out"): ("/data", "file"),
        ("console", "out"): ("/data", "file"),
        ("run", "period_ms"): ("20", "AMADEO_PERIOD_MS"),
        ("console", "period_ms"): ("20", "AMADEO_PERIOD_MS"),
        ("run", "patient_id_prefix"): ("", "built-in"),
        ("console", "patient_id_prefix"): ("", "built-in"),
        ("run", "lsl"): (False, "built-in"),
        ("console", "lsl"): (True, "[console]"),
        ("run", "foxglove"): (None, "built-in"),
        ("console", "foxglove"): (None, "built-in"),
    }
    table = amadeo("config", AMADEO_CONFIG=str(path))
    assert table.returncode == 0 and str(path) in table.stdout
    assert "udp://10.0.0.2:5" in table.stdout and "[console]" in table.stdout
    assert amadeo("config", "--path", AMADEO_CONFIG=str(path)).stdout == f"{path}\n"


def test_config_init_writes_a_template_that_loads_and_never_overwrites(tmp_path: Path) -> None:
    path = tmp_path / "new" / "config.toml"
    res = amadeo("config", "--init", AMADEO_CONFIG=str(path))
    assert res.returncode == 0, res.stderr
    assert load(path).found and load(path).default_map() == {}  # all commented out
    # Uncommenting the template's lines gives a file that loads.
    text = path.read_text().replace("# device = ", "device = ").replace("# [console]", "[console]")
    path.write_text(text)
    assert load(path).value("console", "device") == ("udp://192.168.0.20:5005", "[console]")
    again = amadeo("config", "--init", AMADEO_CONFIG=str(path))
    assert again.returncode == 2 and again.stderr == f"error: {path} exists: not overwritten\n"
    assert path.read_text() == text


def test_config_reports_a_bad_file(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("devise = 'sim'\n")
    res = amadeo("config", AMADEO_CONFIG=str(path))
    assert res.returncode == 2 and res.stderr.startswith(f"error: {path}: unknown key")
