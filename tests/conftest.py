"""Shared test helpers."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

import amadeo_console.core
from amadeo_console.tui.sessions import SessionRequest
from amadeo_console.tui.traces import Trace, run_traced

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples" / "patients"


def pytest_configure(config: pytest.Config) -> None:
    """The tests import ``amadeo_console`` as installed: it must be this tree's."""
    installed = Path(amadeo_console.core.__file__).resolve().parent
    if installed != ROOT / "core":
        pytest.exit(
            f"amadeo_console is installed from {installed.parent}, not this tree: "
            f"run `pip install -e .` in {ROOT}",
            returncode=4,
        )
    # No user's config file or AMADEO_* variable reaches the tests (nor their commands).
    for name in [n for n in os.environ if n.startswith("AMADEO_")]:
        del os.environ[name]
    os.environ["AMADEO_CONFIG"] = os.devnull


def traced(patient: str, duration_s: float, seed: int = 1) -> tuple[Trace, object]:
    return run_traced(SessionRequest(patient=patient, duration_s=duration_s, seed=seed))
