"""How fast each side learns that the other is gone: the real commands in a pty,
killed with SIGKILL (``tests/kills.py``; ``tests/test_liveness.py`` asserts the
bounds: 200 ms, and 1 s for every child to go).

    .venv/bin/python benchmarks/liveness.py            # 5 rounds, about 2 minutes
    .venv/bin/python benchmarks/liveness.py --rounds 1

1. ``amadeo console --device udp://...`` (a watched emulator in this process) killed
   during an ACTIVE session: from the kill to the device's first IDLE command (it
   carries STOP), and to the session process gone.
2. The session process of ``amadeo console --device emulator`` killed: from the kill
   to SESSION GONE on the console's screen, and to the bundled emulator gone.
3. ``amadeo run --device emulator`` and ``amadeo console --device emulator`` killed:
   from the kill to every child gone.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.machine import machine  # noqa: E402
from tests.kills import (  # noqa: E402
    WatchedDevice,
    kill_the_command,
    kill_the_console,
    kill_the_session,
)


def ms(values: list[float | None]) -> str:
    """min / median / max in ms (or 'stayed' if a process did)."""
    if any(v is None for v in values):
        return "stayed"
    got = [v * 1e3 for v in values if v is not None]
    return f"{min(got):.0f} / {statistics.median(got):.0f} / {max(got):.0f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    rounds = parser.parse_args().rounds
    rows: dict[str, list[float | None]] = {}

    def add(name: str, value: float | None) -> None:
        rows.setdefault(name, []).append(value)

    for k in range(rounds):
        print(f"round {k + 1} of {rounds}", file=sys.stderr)
        with tempfile.TemporaryDirectory() as out:
            device = WatchedDevice()
            try:
                seen = kill_the_console(device, Path(out))
            finally:
                device.stop()
            add("console killed: the device's first IDLE+STOP", seen.stop_s)
            add("console killed: its session process gone", seen.left_s)
        with tempfile.TemporaryDirectory() as out:
            lost = kill_the_session(Path(out))
            add("session process killed: SESSION GONE on screen", lost.shown_s)
            add("session process killed: its emulator gone", lost.emulator_left_s)
        add(
            "`run --device emulator` killed: its emulator gone",
            kill_the_command(
                ["run", "--device", "emulator", "--duration", "60", "--no-record"], "session"
            ),
        )
        add(
            "`console --device emulator` killed: session and emulator gone",
            kill_the_command(
                ["console", "--device", "emulator", "--duration", "60", "--no-record"], "ready"
            ),
        )
    print("# Liveness: SIGKILL and what the other side saw\n")
    for line in machine():
        print(f"- {line}")
    print(f"- rounds: {rounds}\n")
    print("| after the kill | min / median / max (ms) | bound (ms) |")
    print("|---|---:|---:|")
    for name, values in rows.items():
        bound = 200 if "IDLE" in name or "on screen" in name else 1000
        print(f"| {name} | {ms(values)} | {bound} |")


if __name__ == "__main__":
    main()
