"""Shared test helpers."""

from __future__ import annotations

from pathlib import Path

from amadeo_tui.sessions import SessionRequest
from amadeo_tui.traces import Trace, run_traced

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples" / "patients"


def traced(patient: str, duration_s: float, seed: int = 1) -> tuple[Trace, object]:
    return run_traced(SessionRequest(patient=patient, duration_s=duration_s, seed=seed))
