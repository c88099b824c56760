"""``amadeo compare`` on Dask: wall time on 1 and 2 local workers against the local run,
and whether the figures are the same; prints a markdown table.

    .venv/bin/python benchmarks/bench_dask.py            # about a minute on 2 cores
    .venv/bin/python benchmarks/bench_dask.py --quick

The grid: 4 patients (mild, moderate, severe and a generated one) x 4 controllers
(rlnn, pid, emken, constant) x ``--seeds`` seeds of ``--duration`` s. Each row starts
its cluster (``client_for("local", n)``) first and times ``compare`` alone, after a
first small grid has loaded every worker's compiled kernels (the cluster's start
and that warm-up are given apart). Benchmarks are never run by the tests.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks.tree import use_tree  # noqa: E402

use_tree()

import dask  # noqa: E402

from amadeo_console.core.variants import Variant  # noqa: E402
from amadeo_console.tui.compare import Comparison, compare  # noqa: E402
from amadeo_console.tui.dask_grid import client_for  # noqa: E402
from benchmarks.machine import machine  # noqa: E402

PATIENTS = ["mild", "moderate", "severe", "generate:1:3"]
VARIANTS = [Variant.parse(v) for v in ("pid", "emken", "constant")]
BASELINE = Variant.parse("rlnn")


def grid(seeds: int, duration: float, client: object | None) -> tuple[Comparison, float]:
    start = time.perf_counter()
    result = compare(PATIENTS, VARIANTS, BASELINE, seeds, duration, 1, dask=client)
    return result, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--duration", type=float, default=60.0)
    args = parser.parse_args()
    duration = 10.0 if args.quick else args.duration
    grid(2, 0.5, None)  # this process's kernels
    local, local_s = grid(args.seeds, duration, None)
    rows = [("local (this process)", "-", "-", local_s, True)]
    for n in (1, 2):
        start = time.perf_counter()
        with client_for("local", n) as client:
            up = time.perf_counter() - start
            grid(2, 0.5, client)  # every worker's kernels
            warm = time.perf_counter() - start - up
            result, took = grid(args.seeds, duration, client)
        rows.append((f"--dask local, {n} worker{'s' * (n > 1)}", f"{up:.1f}", f"{warm:.1f}", took,
                     result.to_json() == local.to_json()))  # fmt: skip
    for line in machine():
        print(line)
    print(f"dask {dask.__version__}")
    cells = len(PATIENTS) * (len(VARIANTS) + 1)
    print(f"grid: {cells} cells ({len(PATIENTS)} patients x {len(VARIANTS) + 1} controllers) x "
          f"{args.seeds} seeds x {duration:g} s\n")  # fmt: skip
    print("| run | cluster start (s) | warm-up (s) | compare (s) | vs 1 worker | same figures |")
    print("|---|---:|---:|---:|---:|---|")
    one = rows[1][3]
    for name, up, warm, took, same in rows:
        print(
            f"| {name} | {up} | {warm} | {took:.1f} | {took / one:.2f} | {'yes' if same else 'NO'} |"
        )


if __name__ == "__main__":
    main()
