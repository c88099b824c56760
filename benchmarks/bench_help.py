"""How long ``amadeo --help`` takes (what shell completion costs too): the wall time of
``python -m amadeo_console.tui.cli --help`` in a fresh process, as a markdown table.

    .venv/bin/python benchmarks/bench_help.py                   # this tree, as installed
    .venv/bin/python benchmarks/bench_help.py --tree /tmp/old   # another checkout

Each run is a new interpreter (imports included, as a user's shell pays them); the
table gives the median and the range of ``--runs`` runs. Another checkout runs from
its own folders: mapped by its ``benchmarks/tree.py``, or, a tree from before the
``amadeo_console`` namespace, as ``python -m amadeo_tui.cli`` in its folder.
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

THIS_TREE = Path(__file__).resolve().parents[1]


def help_command(tree: Path) -> list[str]:
    if tree == THIS_TREE:
        return [sys.executable, "-m", "amadeo_console.tui.cli", "--help"]
    if (tree / "benchmarks" / "tree.py").exists():
        code = (
            f"import sys; sys.path.insert(0, {str(tree)!r}); "
            "from benchmarks.tree import use_tree; use_tree(); sys.argv = ['amadeo', '--help']; "
            "from amadeo_console.tui.cli import main; main()"
        )
        return [sys.executable, "-c", code]
    return [sys.executable, "-m", "amadeo_tui.cli", "--help"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", type=Path, default=THIS_TREE)
    ap.add_argument("--runs", type=int, default=15)
    args = ap.parse_args()
    command = help_command(args.tree.resolve())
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
