"""Warm start: does the ``assist`` network start better from weights it learned on
other patients? Paired over seeds, as a markdown table.

    .venv/bin/python benchmarks/warm_start.py              # 10 seeds x 20 s, ~25 s

The weights are learned by ``rlnn+assist`` in one 60 s session on ``mild`` then one on
``severe`` (seed 0), and saved as ``--save-weights`` would. Each test patient
(none of them seen in training) then runs ``--seeds`` sessions per start: cold (the
network's zero output), warm (the saved weights, learning on) and warm+frozen (the
saved weights, learning off: what the transferred force does alone). Per window, the
tracking RMS (all fingers), and the session's robot work (J, all fingers); for the
warm starts, the paired difference against the cold one, in per cent of the cold
mean, with its 95 % interval.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.tree import use_tree  # noqa: E402

use_tree()

from amadeo_console.core.exercise import ExerciseConfig, GraspRelease  # noqa: E402
from amadeo_console.core.stats import paired_percent  # noqa: E402
from amadeo_console.emulator.device import SimulatedDevice  # noqa: E402
from amadeo_console.tui.sessions import SessionRequest, emulator_for, session_on  # noqa: E402
from amadeo_console.tui.traces import run_traced  # noqa: E402
from benchmarks.machine import machine  # noqa: E402

TRAINING = ("mild", "severe")
PATIENTS = (
    "examples/patients/end_range_weak.toml",
    "examples/patients/late_reaction.toml",
    "examples/patients/slacking.toml",
)
WINDOWS = ((0.0, 4.0), (4.0, 8.0), (0.0, 20.0))


def learn(path: Path, seconds: float) -> None:
    """``rlnn+assist`` on each ``TRAINING`` patient in turn, carrying the weights on."""
    weights = None
    for patient in TRAINING:
        req = SessionRequest(
            patient=patient, controller="rlnn+assist", duration_s=seconds, seed=0, weights=weights
        )
        device = SimulatedDevice(emulator_for(req))
        session = session_on(device, req, patient_name=patient)
        for _ in session.steps():
            pass
        assert session.controller.rlnn is not None
        session.controller.rlnn.save(path)
        weights = path


def measures(req: SessionRequest) -> list[float]:
    """Tracking RMS (mm, all fingers) of the session in each of ``WINDOWS``, then its
    robot work (J, all fingers)."""
    trace, summary = run_traced(req)
    target, _ = GraspRelease(ExerciseConfig())(trace.t)
    error = trace.position - target[:, None]
    rms = [
        float(np.sqrt(np.mean(error[(trace.t >= lo) & (trace.t < hi)] ** 2))) for lo, hi in WINDOWS
    ]
    return [*rms, sum(f.robot_work_j for f in summary.fingers)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--train", type=float, default=60.0, help="seconds per training patient")
    args = ap.parse_args()
    started = time.perf_counter()
    for line in machine():
        print(f"- {line}")
    print(
        f"- weights: rlnn+assist, {args.train:g} s on each of {', '.join(TRAINING)} (seed 0); "
        f"{args.seeds} seeds x {args.duration:g} s per test patient and start"
    )
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "assist.npz"
        learn(path, args.train)
        names = [f"tracking RMS {lo:g}-{hi:g} s (mm)" for lo, hi in WINDOWS]
        names.append(f"robot work 0-{args.duration:g} s (J)")
        print("\n| patient | start | " + " | ".join(names) + " |")
        print("|---|---|" + "---:|" * len(names))
        for patient in PATIENTS:
            runs: dict[str, np.ndarray] = {}
            for start in ("cold", "warm", "warm+frozen"):
                base = SessionRequest(
                    patient=patient,
                    controller="rlnn+assist+frozen" if start == "warm+frozen" else "rlnn+assist",
                    duration_s=args.duration,
                    weights=None if start == "cold" else path,
                )
                runs[start] = np.array(
                    [measures(replace(base, seed=seed)) for seed in range(1, args.seeds + 1)]
                )
            name = Path(patient).stem
            for start, values in runs.items():
                cells = []
                for w in range(len(names)):
                    mean = values[:, w].mean()
                    if start == "cold":
                        cells.append(f"{mean:.3f}")
                        continue
                    cold = runs["cold"][:, w]
                    d = paired_percent(values[:, w], cold)
                    mark = " *" if d.excludes_zero else ""
                    cells.append(
                        f"{mean:.3f} ({d.mean:+.1f} % [{d.low:+.1f}, {d.high:+.1f}]{mark})"
                    )
                print(f"| {name} | {start} | " + " | ".join(cells) + " |")
    print("\n(* : the paired 95 % interval of the difference against cold excludes zero)")
    print(f"\nwall: {time.perf_counter() - started:.1f} s")


if __name__ == "__main__":
    main()
