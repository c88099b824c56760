"""How long ``amadeo --help`` takes (what shell completion costs too): the wall time of
``python -m amadeo_tui.cli --help`` in a fresh process, as a markdown table.

    .venv/bin/python benchmarks/bench_help.py                   # this tree
    .venv/bin/python benchmarks/bench_help.py --tree /tmp/old   # another checkout

Each run is a new interpreter (imports included, as a user's shell pays them); the
table gives the median and the range of ``--runs`` runs.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.machine import machine  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", type=Path, default=Path(__file__).resolve().parents[1])
    ap.add_argument("--runs", type=int, default=15)
    args = ap.parse_args()
    command = [sys.executable, "-m", "amadeo_console.tui.cli", "--help"]
    subprocess.run(command, cwd=args.tree, capture_output=True, check=True)  # warm the caches
    times = []
    for _ in range(args.runs):
        start = time.perf_counter()
        subprocess.run(command, cwd=args.tree, capture_output=True, check=True)
        times.append(time.perf_counter() - start)
    for line in machine():
        print(f"- {line}")
    print(f"- tree: {args.tree}\n")
    print("| command | median (s) | min (s) | max (s) | runs |")
    print("|---|---:|---:|---:|---:|")
    print(
        f"| amadeo --help | {statistics.median(times):.3f} | {min(times):.3f} | "
        f"{max(times):.3f} | {len(times)} |"
    )


if __name__ == "__main__":
    main()
