"""The package as a user installs it: non-editable, into a fresh venv, used from a folder
that holds packages of its own named ``core`` and ``emulator`` (as a researcher's
project may, and as PyPI's ``emulator`` does)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from tests.conftest import ROOT

NOT_SOURCE = shutil.ignore_patterns(
    ".venv", ".git", "sessions", "__pycache__", "*.egg-info", "build", ".*_cache",
    ".hypothesis", "snapshot_report.html", "__snapshots__",
)  # fmt: skip


def run(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    done = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"{args}: {done.returncode}\n{done.stdout}\n{done.stderr}"
    return done


@pytest.mark.slow
def test_a_regular_install_works_beside_a_users_own_core_and_emulator(tmp_path: Path) -> None:
    source = tmp_path / "source"
    shutil.copytree(ROOT, source, ignore=NOT_SOURCE)
    venv = tmp_path / "venv"
    run([sys.executable, "-m", "venv", str(venv)], tmp_path)
    python, amadeo = venv / "bin" / "python", venv / "bin" / "amadeo"
    constraints = str(ROOT / "constraints.txt")
    run([str(python), "-m", "pip", "install", "-q", "-c", constraints, str(source)], tmp_path)

    # What the distribution put into site-packages: one package, amadeo_console.
    site = Path(
        run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
            tmp_path).stdout.strip()
    )  # fmt: skip
    record = next(site.glob("amadeo_console-*.dist-info")) / "RECORD"
    tops = {
        line.split(",")[0].split("/")[0]
        for line in record.read_text().splitlines()
        if not line.startswith(("..", "amadeo_console-"))
    }
    assert tops == {"amadeo_console"}

    user = tmp_path / "project"
    for name in ("core", "emulator"):
        (user / name).mkdir(parents=True)
        (user / name / "__init__.py").write_text(
            f'raise ImportError("the user\'s own {name}/ was imported")\n'
        )
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert run([str(amadeo), "--version"], user).stdout == f"amadeo {version}\n"
    # From the folder itself on sys.path (python -m puts the current folder first).
    module = [str(python), "-m", "amadeo_console.tui.cli"]
    assert run([*module, "--version"], user).stdout == f"amadeo {version}\n"

    session = run([str(amadeo), "run", "--device", "sim", "--duration", "2", "--no-record",
                   "--json"], user)  # fmt: skip
    summary = json.loads(session.stdout)
    assert summary["steps"] == 200 and len(summary["fingers"]) == 5
    assert not list(user.rglob("*.mcap"))

    # The public API from Python, there: the documented example, whole.
    shutil.copy(ROOT / "examples" / "python_api.py", user)
    example = run([str(python), "python_api.py"], user).stdout
    assert "mild: tracking rlnn+assist - pid+shared" in example
    assert "500 periods, complete=True" in example
    where = run([str(python), "-c", "import amadeo_console.core as c; print(c.__file__)"], user)
    assert Path(where.stdout.strip()).is_relative_to(site)
