"""What each mechanism of the ``rlnn`` controller does: its ablations and the controllers
that share its mechanisms, paired over seeds, as markdown tables.

    .venv/bin/python benchmarks/ablations.py                  # 10 seeds x 60 s, ~1 min
    .venv/bin/python benchmarks/ablations.py --seeds 20 --patients mild,severe

Every variant (``core.variants``) runs the same patients with the same seeds: session
``i`` of a patient meets the same sensor noise and intention whatever the controller,
and an RLNN starts from the same random weights. Per patient and variant the table
gives the mean of each measure over the seeds with its 95 % interval; then each
variant's paired difference against the baseline (``--baseline``, default ``rlnn``),
mean and 95 % interval (paired t), marked * where the interval excludes zero.

The measures are the session summary's: tracking RMS (mm, mean of the five fingers),
robot work (J, the five fingers' sum), participation (mean), mean assistance (N) and
peak force (N, the largest finger's).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from amadeo_tui.sessions import run_many  # noqa: E402
from benchmarks.machine import machine  # noqa: E402
from core.controllers import ControllerConfig  # noqa: E402
from core.engine import SessionInfo  # noqa: E402
from core.stats import mean_interval, paired  # noqa: E402
from core.variants import Variant  # noqa: E402
from emulator.patient import load  # noqa: E402

VARIANTS = (
    "rlnn",
    "rlnn+frozen",
    "rlnn+zero",
    "rlnn+persistence",
    "pid+shared",
    "pid",
    "constant",
)
MEASURES = (
    ("tracking RMS (mm)", lambda fs: np.mean([f.tracking_rms_mm for f in fs])),
    ("robot work (J)", lambda fs: sum(f.robot_work_j for f in fs)),
    ("participation", lambda fs: np.mean([f.participation for f in fs])),
    ("mean assist (N)", lambda fs: np.mean([f.mean_assist_n for f in fs])),
    ("peak force (N)", lambda fs: max(f.peak_force_n for f in fs)),
)


def measures(spec: str, patient: str, seeds: int, seconds: float, seed: int) -> np.ndarray:
    """(seeds, measures): one batch of ``seeds`` sessions of ``patient``."""
    config = Variant.parse(spec).apply(ControllerConfig())
    params = [load(patient)] * seeds
    result = run_many(params, config, seconds, seed)
    rows = []
    for i in range(seeds):
        fingers = result.summary(i, SessionInfo(patient, seed, spec, "sim")).fingers
        rows.append([fn(fingers) for _, fn in MEASURES])
    return np.array(rows)


def cell(values: np.ndarray) -> str:
    iv = mean_interval(values)
    return f"{iv.mean:.3f} [{iv.low:.3f}, {iv.high:.3f}]"


def diff_cell(values: np.ndarray, baseline: np.ndarray) -> str:
    iv = paired(values, baseline)
    mark = " *" if iv.excludes_zero else ""
    return f"{iv.mean:+.3f} [{iv.low:+.3f}, {iv.high:+.3f}]{mark}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patients", default="mild,moderate,severe")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--baseline", default="rlnn")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    patients = [p.strip() for p in args.patients.split(",") if p.strip()]
    variants = [Variant.parse(v).name for v in args.variants.split(",") if v.strip()]
    baseline = Variant.parse(args.baseline).name
    if baseline not in variants:
        variants.insert(0, baseline)
    started = time.perf_counter()
    for line in machine():
        print(f"- {line}")
    print(
        f"- {args.seeds} seeds (batch seed {args.seed}) x {args.duration:g} s per patient and "
        f"variant; baseline {baseline}; * : the paired 95 % interval excludes zero"
    )
    names = [name for name, _ in MEASURES]
    for patient in patients:
        data = {}
        for v in variants:
            data[v] = measures(v, patient, args.seeds, args.duration, args.seed)
            print(f"  {patient}: {v} done", file=sys.stderr)
        print(f"\n### {patient}: mean [95 % interval]\n")
        print("| variant | " + " | ".join(names) + " |")
        print("|---|" + "---|" * len(names))
        for v in variants:
            print(f"| {v} | " + " | ".join(cell(data[v][:, m]) for m in range(len(names))) + " |")
        print(f"\n### {patient}: paired difference against {baseline}\n")
        print("| variant | " + " | ".join(names) + " |")
        print("|---|" + "---|" * len(names))
        for v in variants:
            if v == baseline:
                continue
            row = [diff_cell(data[v][:, m], data[baseline][:, m]) for m in range(len(names))]
            print(f"| {v} | " + " | ".join(row) + " |")
    print(f"\nwall: {time.perf_counter() - started:.1f} s")


if __name__ == "__main__":
    main()
