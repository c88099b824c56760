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

The measures are ``amadeo_tui.compare.MEASURES`` (``amadeo compare`` runs the same
comparison, with a progress bar, ``--json`` and ``--csv``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.tree import use_tree  # noqa: E402

use_tree()

from amadeo_console.core.stats import Interval  # noqa: E402
from amadeo_console.core.variants import Variant  # noqa: E402
from amadeo_console.tui.compare import MEASURES, Comparison, compare  # noqa: E402
from benchmarks.machine import machine  # noqa: E402

VARIANTS = (
    "rlnn",
    "rlnn+frozen",
    "rlnn+zero",
    "rlnn+persistence",
    "pid+shared",
    "pid",
    "emken",
    "constant",
)


def cell(iv: Interval) -> str:
    return f"{iv.mean:.3f} [{iv.low:.3f}, {iv.high:.3f}]"


def diff_cell(iv: Interval) -> str:
    mark = " *" if iv.excludes_zero else ""
    return f"{iv.mean:+.3f} [{iv.low:+.3f}, {iv.high:+.3f}]{mark}"


def print_patient(result: Comparison, patient: str, label: str) -> None:
    names = [f"{m.name} ({m.unit})" if m.unit else m.name for m in MEASURES]
    ms = range(len(MEASURES))
    print(f"\n### {label}: mean [95 % interval]\n")
    print("| variant | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for v in result.variants:
        print(f"| {v} | " + " | ".join(cell(result.interval(patient, v, m)) for m in ms) + " |")
    print(f"\n### {label}: paired difference against {result.baseline}\n")
    print("| variant | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for v in result.variants:
        if v != result.baseline:
            row = [diff_cell(result.difference(patient, v, m)) for m in ms]
            print(f"| {v} | " + " | ".join(row) + " |")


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
    variants = [Variant.parse(v) for v in args.variants.split(",") if v.strip()]
    baseline = Variant.parse(args.baseline)  # compare() runs it first if not named
    started = time.perf_counter()
    for line in machine():
        print(f"- {line}")
    print(
        f"- {args.seeds} seeds (batch seed {args.seed}) x {args.duration:g} s per patient and "
        f"variant; baseline {baseline}; * : the paired 95 % interval excludes zero"
    )
    result = compare(
        patients,
        variants,
        baseline,
        args.seeds,
        args.duration,
        args.seed,
        progress=lambda f: print(f"  {100 * f:.0f} %", file=sys.stderr),
    )
    for spec, patient in zip(patients, result.patients, strict=True):
        print_patient(result, patient, spec)
    print(f"\nwall: {time.perf_counter() - started:.1f} s")


if __name__ == "__main__":
    main()
