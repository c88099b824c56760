"""``examples/train_policy.py``, shortened: it trains the linear policy on the vector
environment, the trained weights beat zero weights on held-out sessions, and
``amadeo run --controller python:examples/linear_policy.py:policy`` runs them."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT

pytest.importorskip("gymnasium")


def test_the_example_trains_a_policy_that_amadeo_run_runs(tmp_path: Path) -> None:
    weights = tmp_path / "weights.json"
    train = subprocess.run(
        [sys.executable, "examples/train_policy.py", "--generations", "3", "--population",
         "6", "--sessions", "2", "--duration", "2", "--eval-seeds", "3", "--out",
         str(weights)],
        capture_output=True, text=True, cwd=ROOT, timeout=600,
    )  # fmt: skip
    assert train.returncode == 0, train.stderr
    assert train.stderr.count("generation ") == 3
    rows = dict(re.findall(r"^\| ([^|]+?) \| ([\d.]+) \[", train.stdout, re.MULTILINE))
    assert set(rows) == {"trained", "zero (no assistance)", "pid's assistance"}
    # Learning: the trained weights need less of the objective than no assistance.
    assert float(rows["trained"]) < 0.8 * float(rows["zero (no assistance)"])
    saved = json.loads(weights.read_text())
    assert len(saved["weights"]) == 4 and any(w != 0.0 for w in saved["weights"])
    run = subprocess.run(
        [sys.executable, "-m", "amadeo_console.tui.cli", "run", "--controller",
         "python:examples/linear_policy.py:policy", "--duration", "1", "--no-record",
         "--json"],
        capture_output=True, text=True, cwd=ROOT, timeout=600,
        env={**os.environ, "AMADEO_LINEAR_POLICY": str(weights)},
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout)
    assert summary["controller"] == "python:examples/linear_policy.py:policy"
    assert summary["safety"]["policy_calls"] == summary["steps"] == 100
    assert summary["safety"]["policy_errors"] == summary["safety"]["policy_rejected"] == 0
