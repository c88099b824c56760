"""Reproduce every result the README quotes (issue 2's "must show"), as markdown tables.

    .venv/bin/python benchmarks/results.py            # all of it, ~10 s on 2 cores (kernels compiled)
    .venv/bin/python benchmarks/results.py --skip-step  # without the 150-epoch training

Everything is seeded (seed 1) and runs on the bundled emulator.
"""

from __future__ import annotations

import argparse
import datetime as dt
import platform
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.tree import use_tree  # noqa: E402

use_tree()

from amadeo_console.core.controllers import ControllerConfig, ControllerKind  # noqa: E402
from amadeo_console.core.engine import SessionInfo, Summary  # noqa: E402
from amadeo_console.emulator.patient import preset  # noqa: E402
from amadeo_console.tui.experiments import TrainConfig, step_response, train  # noqa: E402
from amadeo_console.tui.sessions import SessionRequest, run_many  # noqa: E402
from amadeo_console.tui.traces import (  # noqa: E402
    estimate_error_windows,
    persistence_error_windows,
    run_traced,
    window_means,
)

PRESETS = ("healthy", "mild", "moderate", "severe", "flaccid", "spastic")
EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "patients"


def batch(kind: ControllerKind, names: tuple[str, ...]) -> dict[str, Summary]:
    result = run_many([preset(n) for n in names], ControllerConfig(kind=kind), 60.0, 1)
    return {n: result.summary(i, SessionInfo(n, 1, str(kind), "sim")) for i, n in enumerate(names)}


def avg(s: Summary, field: str) -> float:
    return float(np.mean([getattr(f, field) for f in s.fingers]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-step", action="store_true", help="skip the step response (training)")
    args = ap.parse_args()
    print(
        f"# Results, {dt.date.today().isoformat()}, {platform.machine()} "
        f"{platform.processor() or ''}, Python {platform.python_version()}, numpy {np.__version__}\n"
    )

    runs = {k: batch(k, PRESETS) for k in ControllerKind}
    print(
        "## Assist-as-needed per preset (60 s grasp/release, ACTIVE, seed 1; mean of 5 fingers)\n"
    )
    print(
        "| patient | controller | worst tracking RMS (mm) | mean assist (N) | participation | robot work (J) |"
    )
    print("|---|---|---:|---:|---:|---:|")
    for name in PRESETS:
        for kind in ControllerKind:
            s = runs[kind][name]
            worst = max(f.tracking_rms_mm for f in s.fingers)
            work = sum(f.robot_work_j for f in s.fingers)
            print(
                f"| {name} | {kind} | {worst:.2f} | {avg(s, 'mean_assist_n'):.2f} | "
                f"{avg(s, 'participation'):.3f} | {work:.2f} |"
            )
    print("\n## Robot work, rlnn against the standard protocol (constant)\n")
    print("| patient | rlnn (J) | constant (J) | rlnn needs less by |")
    print("|---|---:|---:|---:|")
    for name in ("mild", "moderate"):
        a = sum(f.robot_work_j for f in runs[ControllerKind.RLNN][name].fingers)
        c = sum(f.robot_work_j for f in runs[ControllerKind.CONSTANT][name].fingers)
        print(f"| {name} | {a:.2f} | {c:.2f} | {100 * (1 - a / c):.0f} % |")

    trace, summary = run_traced(SessionRequest(patient="mild", duration_s=30.0, seed=1))
    early, late = estimate_error_windows(trace, (0.0, 2.0), (10.0, 12.0))
    p_early, p_late = persistence_error_windows(trace, (0.0, 2.0), (10.0, 12.0))
    print("\n## Online learning from random weights (mild, seed 1)\n")
    print(
        "| MAE estimate vs measured, 0-2 s (N) | 10-12 s (N) | ratio | online error first stays below preset (s, per finger) |"
    )
    print("|---:|---:|---:|---|")
    conv = ", ".join("never" if c is None else f"{c:.1f}" for c in summary.converged_s)
    print(f"| {early:.3f} | {late:.3f} | {late / early:.2f} | {conv} (in 30 s) |")
    print(
        f"\npersistence (the last measured force as the estimate): {p_early:.3f} N (0-2 s), "
        f"{p_late:.3f} N (10-12 s)"
    )

    print("\n## Fatigue: assistance follows the need (mean of 5 fingers, 10 s windows)\n")
    print("| patient file | window | strength cap (N) | mean assist (N) |")
    print("|---|---|---:|---:|")
    for name, duration, width in (("fatiguing", 80.0, 10.0), ("tired_arrival", 40.0, 10.0)):
        tr, _ = run_traced(
            SessionRequest(patient=str(EXAMPLES / f"{name}.toml"), duration_s=duration)
        )
        assist, cap = window_means(tr, width)
        for i, (a, c) in enumerate(zip(assist, cap, strict=True)):
            print(f"| {name} | {i * width:.0f}-{(i + 1) * width:.0f} s | {c:.2f} | {a:.2f} |")

    if not args.skip_step:
        config = ControllerConfig()
        trained = train(config, TrainConfig(max_epochs=150, seed=1))
        assert trained.rig.controller.rlnn is not None
        res = step_response(trained.rig.controller.rlnn.weights(), config, seed=1)
        print(
            "\n## Step response, 10 N on an isometric finger (mean of 5 fingers; RLNN trained 150 epochs)\n"
        )
        print(
            "| controller | rise 10-90 % (s) | overshoot (%) | settling 2 % (s) | steady state (N) |"
        )
        print("|---|---:|---:|---:|---:|")
        rows = (
            ("PID alone", res.pid),
            ("RLNN+PID", res.rlnn),
            ("PID + governor and hold (pid+shared)", res.ablations["pid+shared"]),
            (
                "RLNN+PID, estimate = measured force (rlnn+persistence)",
                res.ablations["rlnn+persistence"],
            ),
        )
        for label, m in rows:
            print(
                f"| {label} | {m.rise_time_s:.3f} | {m.overshoot_pct:.2f} | {m.settling_time_s:.2f} | {m.final_n:.2f} |"
            )
        print(
            f"\ntraining error: epoch 1 {trained.logs[0].error:.2e}, epoch {len(trained.logs)} "
            f"{trained.logs[-1].error:.2e}"
        )


if __name__ == "__main__":
    main()
