"""The assist-as-needed objective: does a controller beat the others on tracking and
robot work together? Paired over seeds, as a markdown table.

    .venv/bin/python benchmarks/aan_objective.py                 # 10 seeds x 60 s, ~8 s
    .venv/bin/python benchmarks/aan_objective.py --candidate emken --seeds 20

Every variant runs every patient with the same seeds (``amadeo_tui.compare``). Per
patient and variant the table gives the candidate's paired difference against it, in
per cent of the variant's mean, with its 95 % interval: tracking RMS (the mean of the
fingers') and robot work (their sum). The candidate **wins** against a variant where either

- it needs at least 20 % less robot work (the interval's upper end at or below -20 %)
  with tracking no worse than +5 % (upper end at or below +5 %), or
- it tracks at least 20 % better (upper end at or below -20 %) at equal work (the
  work interval within -5 % ... +5 %).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.tree import use_tree  # noqa: E402

use_tree()

from amadeo_console.core.stats import Interval, paired_percent  # noqa: E402
from amadeo_console.core.variants import Variant  # noqa: E402
from amadeo_console.tui.compare import MEASURES, Comparison, compare  # noqa: E402
from benchmarks.machine import machine  # noqa: E402

PATIENTS = (
    "examples/patients/end_range_weak.toml",
    "examples/patients/late_reaction.toml",
    "examples/patients/tremor.toml",
    "examples/patients/slacking.toml",
    "severe",
)
VARIANTS = (
    "rlnn+assist+frozen",
    "rlnn+assist+zero",
    "rlnn+assist+binary",
    "rlnn",
    "pid+shared",
    "pid",
    "emken",
    "wolbrecht",
    "constant",
)
TRACKING = [m.name for m in MEASURES].index("tracking RMS")
WORK = [m.name for m in MEASURES].index("robot work")


def relative(result: Comparison, patient: str, a: str, b: str, measure: int) -> Interval:
    """``a`` minus ``b``, paired by seed, in per cent of ``b``'s mean."""
    return paired_percent(
        result.values[patient, a][:, measure], result.values[patient, b][:, measure]
    )


def wins(track: Interval, work: Interval) -> bool:
    less_work = work.high <= -20.0 and track.high <= 5.0
    better_tracking = track.high <= -20.0 and work.low >= -5.0 and work.high <= 5.0
    return less_work or better_tracking


def pct(iv: Interval) -> str:
    return f"{iv.mean:+.1f} [{iv.low:+.1f}, {iv.high:+.1f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--candidate", default="rlnn+assist")
    ap.add_argument("--patients", default=",".join(PATIENTS))
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    patients = [p.strip() for p in args.patients.split(",") if p.strip()]
    candidate = Variant.parse(args.candidate)
    others = [Variant.parse(v) for v in args.variants.split(",") if v.strip()]
    others = [v for v in others if v.name != candidate.name]
    started = time.perf_counter()
    for line in machine():
        print(f"- {line}")
    print(
        f"- {args.seeds} seeds (batch seed {args.seed}) x {args.duration:g} s per patient and "
        f"variant; candidate {candidate}"
    )
    result = compare(
        patients,
        others,
        candidate,
        args.seeds,
        args.duration,
        args.seed,
        progress=lambda f: print(f"  {100 * f:.0f} %", file=sys.stderr),
    )
    print(f"\n| patient | {candidate} against | its tracking RMS (mm) | their tracking RMS "
          "(mm) | tracking difference (%) | robot work difference (%) | wins |")  # fmt: skip
    print("|---|---|---:|---:|---:|---:|---|")
    for patient in result.patients:
        mine = result.interval(patient, candidate.name, TRACKING).mean
        for other in others:
            theirs = result.interval(patient, other.name, TRACKING).mean
            track = relative(result, patient, candidate.name, other.name, TRACKING)
            work = relative(result, patient, candidate.name, other.name, WORK)
            print(
                f"| {patient} | {other} | {mine:.2f} | {theirs:.2f} | {pct(track)} | "
                f"{pct(work)} | {'yes' if wins(track, work) else 'no'} |"
            )
    print(f"\nwall: {time.perf_counter() - started:.1f} s")


if __name__ == "__main__":
    main()
