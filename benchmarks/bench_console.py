"""Benchmarks of the session console, run for real inside tmux (a pty, as over SSH).

    .venv/bin/python benchmarks/bench_console.py            # 3 rounds of 20 s per rate
    .venv/bin/python benchmarks/bench_console.py --quick --rounds 1
    .venv/bin/python benchmarks/bench_console.py --seconds 60    # what the README quotes
    .venv/bin/python benchmarks/bench_console.py --against HEAD~1 --rates 100
                          # this tree and an older commit's, round by round, in one run

For 100 Hz and 1 kHz device rates, ``amadeo console --device emulator`` runs in an
80x24 tmux pane with a recording; the session is started with ``s`` and quit with
``q``. Measured:

* **frames per second**: what the console prints when it quits (frames drawn over
  its run; it draws 20 a second when it keeps up);
* **launch to first full frame**: from starting the command to the first capture of
  the pane that shows the status bar (``link``), polled every 20 ms;
* **console CPU share**: user + system time of the console's process (the UI; the
  session, its control loop and recorder, runs in a child process, reported apart,
  and the bundled emulator in a grandchild) over the running session, from /proc, in
  % of one core (target <= 30 %);
* **host reaction p50 / p99**: from the link line the console prints when it quits,
  against a headless ``amadeo run --device emulator`` of the same length, recorded
  as the console's session is (target: within 10 %).

Needs tmux (Debian's package). Benchmarks are never run by the tests.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shlex
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.machine import machine  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
AMADEO = ROOT / ".venv" / "bin" / "amadeo"
TICKS = os.sysconf("SC_CLK_TCK")
BOOT = (
    "import sys; sys.argv[0] = 'amadeo'; sys.path.insert(0, {tree!r}); "
    "from benchmarks.tree import use_tree; use_tree(); "
    "from amadeo_console.tui.cli import main; main()"
)
"""``amadeo`` from another tree (a worktree of an older commit), with this interpreter."""


def amadeo(tree: Path | None) -> list[str]:
    """The command that runs ``amadeo``: this tree's, or ``tree``'s code."""
    if tree is None:
        return [str(AMADEO)]
    return [str(ROOT / ".venv" / "bin" / "python"), "-c", BOOT.format(tree=str(tree))]


def tmux(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["tmux", *args], capture_output=True, text=True)


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS


def children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(p) for p in text.split()]


def console_pid(pane_pid: int) -> int:
    """The amadeo console process: the pane's shell runs it (its child, not the shell)."""
    for _ in range(100):
        for pid in [*children(pane_pid), pane_pid]:
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
            except OSError:
                continue
            if b"console" in cmd and b"amadeo" in cmd and not cmd.startswith(b"sh\0"):
                return pid
        time.sleep(0.05)
    raise RuntimeError("the console process did not appear")


def run_console(
    period_ms: float, duration_s: float, out: Path, tree: Path | None = None
) -> dict[str, float]:
    name = f"bench-{os.getpid()}-{period_ms:g}"
    command = (
        f"{shlex.join(amadeo(tree))} console --device emulator --period-ms {period_ms:g} "
        f"--duration 600 --out {out}; sleep 30"
    )
    start = time.monotonic()
    tmux("new-session", "-d", "-s", name, "-x", "80", "-y", "24", command)
    try:
        while "link" not in tmux("capture-pane", "-p", "-t", name).stdout:
            if time.monotonic() - start > 30:
                raise RuntimeError("no first frame in 30 s")
            time.sleep(0.02)
        first_frame = time.monotonic() - start
        pane = int(tmux("display-message", "-p", "-t", name, "#{pane_pid}").stdout.strip())
        pid = console_pid(pane)
        tmux("send-keys", "-t", name, "s")
        time.sleep(2.0)  # settle
        emulators = children(pid)
        c0, e0, t0 = cpu_seconds(pid), sum(cpu_seconds(e) for e in emulators), time.monotonic()
        time.sleep(duration_s)
        c1, e1, t1 = cpu_seconds(pid), sum(cpu_seconds(e) for e in emulators), time.monotonic()
        tmux("send-keys", "-t", name, "q")
        text = ""
        for _ in range(200):
            text = tmux("capture-pane", "-p", "-J", "-S", "-50", "-t", name).stdout
            if "reaction p50/p99" in text and "frames/s" in text:
                break
            time.sleep(0.1)
    finally:
        tmux("kill-session", "-t", name)
    match = re.search(r"reaction\s+p50/p99\s+([\d.]+)/([\d.]+)\s+ms", text)
    frames = re.search(r"console: (\d+) frames, ([\d.]+) frames/s", text)
    if match is None or frames is None:
        raise RuntimeError(f"no link or frames line after quitting:\n{text}")
    return {
        "first_frame_s": first_frame,
        "console_cpu_pct": 100.0 * (c1 - c0) / (t1 - t0),
        "session_cpu_pct": 100.0 * (e1 - e0) / (t1 - t0),
        "reaction_p50_ms": float(match.group(1)),
        "reaction_p99_ms": float(match.group(2)),
        "fps": float(frames.group(2)),
    }


def run_headless(
    period_ms: float, duration_s: float, out: Path, tree: Path | None = None
) -> dict[str, float]:
    """The same session without the console: recorded too, as the console records."""
    res = subprocess.run(
        [*amadeo(tree), "run", "--device", "emulator", "--period-ms", f"{period_ms:g}"]
        + ["--duration", f"{duration_s + 2:g}", "--out", str(out), "--json"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
    )
    reaction = json.loads(res.stdout)["link"]["reaction_ms"]
    return {"reaction_p50_ms": reaction["p50"], "reaction_p99_ms": reaction["p99"]}


@contextlib.contextmanager
def worktree(rev: str) -> Iterator[Path]:
    """A detached git worktree of ``rev``, removed afterwards."""
    where = Path(tempfile.mkdtemp(prefix="bench-console-"))
    made = subprocess.run(
        ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(where), rev],
        capture_output=True, text=True,
    )  # fmt: skip
    if made.returncode != 0:
        where.rmdir()
        sys.exit(f"error: no worktree of {rev}: {made.stderr.strip().splitlines()[-1]}")
    try:
        yield where
    finally:
        gone = subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(where)],
            capture_output=True, text=True,
        )  # fmt: skip
        if gone.returncode != 0:
            print(f"warning: worktree {where} left: {gone.stderr.strip()}", file=sys.stderr)


def warm(tree: Path | None) -> None:
    """One untimed session, so a tree's kernels are compiled before its rounds."""
    subprocess.run(
        [*amadeo(tree), "run", "--device", "sim", "--duration", "1", "--no-record"],
        capture_output=True, cwd=ROOT, check=True,
    )  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="8 s per run instead of 20 s")
    parser.add_argument(
        "--seconds",
        type=float,
        default=None,
        help="seconds measured per run (a p99 of a "
        "short run is noisy: 20 s at 100 Hz is 2,000 samples)",
    )
    parser.add_argument(
        "--rounds", type=int, default=3, help="console + headless runs per rate (median)"
    )
    parser.add_argument(
        "--against",
        metavar="REV",
        help="also measure this commit's console (a git worktree), round by round",
    )
    parser.add_argument(
        "--rates", default="100,1000", help="device rates, Hz, of 100 and 1000 (comma-separated)"
    )
    args = parser.parse_args()
    # Killed: the finally blocks still run (the worktree, the tmux sessions go).
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))
    rates = [(1000.0 / int(r), int(r)) for r in args.rates.split(",")]
    if any(hz not in (100, 1000) for _, hz in rates):
        sys.exit("error: --rates takes 100 and 1000")
    if shutil.which("tmux") is None:
        sys.exit("error: needs tmux (apt install tmux)")
    if args.rounds < 1:
        sys.exit("error: --rounds must be >= 1")
    duration = args.seconds or (8.0 if args.quick else 20.0)
    for line in machine():
        print(f"- {line}")
    print(
        f"- console in an 80x24 tmux pane, --device emulator, recorded; {duration:g} s "
        f"measured per run, {args.rounds} rounds (console, then headless) per rate"
    )
    print(f"- load average before the run: {os.getloadavg()[0]:.2f}\n", flush=True)
    with contextlib.ExitStack() as stack:
        trees: list[tuple[str, Path | None]] = [("this", None)]
        if args.against:
            trees.append((args.against, stack.enter_context(worktree(args.against))))
        print(
            "| tree | rate | round | first frame (s) | console CPU (% of a core) | frames/s "
            "| session process CPU (%) | reaction p50 / p99, console (ms) | headless (ms) "
            "| p99 ratio |"
        )
        print("|---|---|---:|---:|---:|---:|---:|---|---|---:|", flush=True)
        summary = []
        tmp = stack.enter_context(tempfile.TemporaryDirectory())
        for _, tree in trees:
            warm(tree)
        for period_ms, hz in rates:
            runs: dict[str, tuple[list[float], list[dict[str, float]]]] = {
                label: ([], []) for label, _ in trees
            }
            for k in range(args.rounds):
                for label, tree in trees:  # round by round: the same machine, minutes apart
                    c = run_console(period_ms, duration, Path(tmp), tree)
                    h = run_headless(period_ms, duration, Path(tmp), tree)
                    ratio = c["reaction_p99_ms"] / h["reaction_p99_ms"]
                    runs[label][0].append(ratio)
                    runs[label][1].append(c)
                    print(
                        f"| {label} | {hz} Hz | {k + 1} | {c['first_frame_s']:.2f} "
                        f"| {c['console_cpu_pct']:.1f} | {c['fps']:.1f} "
                        f"| {c['session_cpu_pct']:.1f} "
                        f"| {c['reaction_p50_ms']:.3f} / {c['reaction_p99_ms']:.3f} "
                        f"| {h['reaction_p50_ms']:.3f} / {h['reaction_p99_ms']:.3f} "
                        f"| {ratio:.2f} |",
                        flush=True,
                    )
            for label, (ratios, rows) in runs.items():
                summary.append((label, hz, rows, statistics.median(ratios)))
    print()
    for label, hz, rows, ratio in summary:
        cpu = max(r["console_cpu_pct"] for r in rows)
        first = max(r["first_frame_s"] for r in rows)
        fps = min(r["fps"] for r in rows)
        median_cpu = statistics.median(r["console_cpu_pct"] for r in rows)
        median_first = statistics.median(r["first_frame_s"] for r in rows)
        print(
            f"- {label}, {hz} Hz: median CPU {median_cpu:.1f} %, first frame "
            f"{median_first:.2f} s; CPU <= 30 % {'met' if cpu <= 30 else 'NOT met'} "
            f"(worst {cpu:.1f} %); "
            f"reaction p99 within 10 % of headless {'met' if ratio <= 1.10 else 'NOT met'} "
            f"(median ratio {ratio:.2f}x); first frame <= 1.0 s "
            f"{'met' if first <= 1.0 else 'NOT met'} (worst {first:.2f} s); "
            f"{fps:.1f} frames/s or more"
        )


if __name__ == "__main__":
    main()
