"""``bench_core.py`` of this tree against another commit's, on this machine in one run.

Run from the repository root::

    .venv/bin/python benchmarks/side_by_side.py --base f45ba2b           # full runs
    .venv/bin/python benchmarks/side_by_side.py --base f45ba2b --quick --rounds 3

The base commit is checked out in a temporary git worktree (removed afterwards) and
both trees' ``bench_core.py`` run alternately (base, this tree, base, ...) with this
tree's interpreter, each in its own process (each tree's packages first on
``sys.path``). Per benchmark row it prints the best result of each tree over the
rounds and the ratio this/base, oriented so that above 1 is better (a time's ratio is
base/this, a throughput's this/base). The compiled kernels of the base are built in
its worktree on the first round (that round's figures count like any other: run
``--rounds`` 2 or more).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.machine import machine  # noqa: E402

# The figure each row is compared on, and whether lower is better.
FIGURES = (
    (re.compile(r"([\d.]+) µs median"), True),
    (re.compile(r"([\d.]+)x real time"), False),
    (re.compile(r"([\d.e+]+) finger-steps/s"), False),
)


def run_bench(tree: Path, quick: bool) -> dict[str, tuple[float, bool]]:
    """One run of ``tree``'s ``bench_core.py``: per row name, (figure, lower is better)."""
    cmd = [sys.executable, str(tree / "benchmarks" / "bench_core.py")]
    if quick:
        cmd.append("--quick")
    out = subprocess.run(cmd, cwd=tree, capture_output=True, text=True, check=True).stdout
    rows: dict[str, tuple[float, bool]] = {}
    for line in out.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 3 or cells[0] in ("benchmark", "---"):
            continue
        for pattern, lower in FIGURES:
            m = pattern.search(cells[1])
            if m:
                rows[cells[0]] = (float(m.group(1)), lower)
                break
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", required=True, help="the commit to compare against")
    parser.add_argument("--quick", action="store_true", help="bench_core.py --quick")
    parser.add_argument("--rounds", type=int, default=2, help="runs of each tree (default 2)")
    args = parser.parse_args()
    if args.rounds < 1:
        parser.error("--rounds must be 1 or more")
    base_rev = subprocess.run(
        ["git", "rev-parse", "--short", args.base], cwd=ROOT, capture_output=True, text=True
    )
    if base_rev.returncode != 0:
        parser.error(f"no such commit: {args.base}")
    this_rev = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=no"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    ).stdout.strip()
    with tempfile.TemporaryDirectory(prefix="amadeo-base-") as tmp:
        base = Path(tmp) / "tree"
        subprocess.run(
            ["git", "worktree", "add", "--detach", "-q", str(base), args.base], cwd=ROOT, check=True
        )
        try:
            best: dict[str, dict[str, tuple[float, bool]]] = {"base": {}, "this": {}}
            for r in range(args.rounds):
                for label, tree in (("base", base), ("this", ROOT)):
                    print(f"round {r + 1}/{args.rounds}: {label}", file=sys.stderr, flush=True)
                    for name, (value, lower) in run_bench(tree, args.quick).items():
                        old = best[label].get(name)
                        if old is None or (value < old[0] if lower else value > old[0]):
                            best[label][name] = (value, lower)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=ROOT)
    for line in machine():
        print(f"- {line}")
    print(
        f"- base {base_rev.stdout.strip()}, this {this_rev}{' (uncommitted changes)' if dirty else ''}"
    )
    print(f"- bench_core.py{' --quick' if args.quick else ''}, best of {args.rounds} rounds each")
    print()
    print("| benchmark | base | this | this vs base (above 1: better) |")
    print("|---|---|---|---|")
    for name, (value, lower) in best["this"].items():
        old = best["base"].get(name)
        if old is None:
            print(f"| {name} | - | {value:.4g} | - |")
            continue
        ratio = old[0] / value if lower else value / old[0]
        print(f"| {name} | {old[0]:.4g} | {value:.4g} | {ratio:.2f}x |")


if __name__ == "__main__":
    main()
