"""The Gymnasium environment's speed: environment steps a second; prints a markdown table.

    .venv/bin/python benchmarks/bench_gym.py            # about half a minute
    .venv/bin/python benchmarks/bench_gym.py --quick

Rows: the single environment made by ``gymnasium.make("Amadeo-v0")`` (with the
wrappers ``make`` adds), ``AmadeoEnv`` itself, and ``AmadeoVectorEnv`` with 16 and 256
sessions (``gymnasium.make_vec``). One environment step is one session's control
period. Each row steps the moderate patient with the ``pid_assistance`` policy (its
time included: a compiled call a step), after a warm-up, median of ``--rounds``
rounds. Benchmarks are never run by the tests.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks.tree import use_tree  # noqa: E402

use_tree()

import gymnasium as gym  # noqa: E402

from amadeo_console.core.policy import pid_assistance  # noqa: E402
from amadeo_console.emulator.gym_env import AmadeoEnv  # noqa: E402
from benchmarks.machine import machine  # noqa: E402


def rate(make: Callable[[], object], n_envs: int, steps: int, rounds: int) -> float:
    """Environment steps a second: ``steps`` steps of ``n_envs`` sessions, median."""
    env = make()
    policy = pid_assistance()
    obs, _ = env.reset(seed=1)  # type: ignore[attr-defined]
    for _ in range(50):
        obs, *_ = env.step(policy(obs))  # type: ignore[attr-defined]
    rates = []
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(steps):
            obs, *_ = env.step(policy(obs))  # type: ignore[attr-defined]
        rates.append(steps * n_envs / (time.perf_counter() - start))
    return statistics.median(rates)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    steps = 200 if args.quick else 1000
    long = {"duration_s": 3600.0}  # no episode ends while timed
    rows = [
        ("gymnasium.make('Amadeo-v0')", 1, lambda: gym.make("Amadeo-v0", **long)),
        ("AmadeoEnv", 1, lambda: AmadeoEnv(**long)),
    ]
    for n in (16, 256):
        rows.append(
            (
                f"make_vec, {n} sessions",
                n,
                lambda n=n: gym.make_vec(
                    "Amadeo-v0", num_envs=n, vectorization_mode="vector_entry_point", **long
                ),
            )
        )
    for line in machine():
        print(line)
    print(f"gymnasium {gym.__version__}; {steps} steps x {args.rounds} rounds, median\n")
    print("| environment | sessions | env steps/s | against real time (100 Hz) |")
    print("|---|---:|---:|---:|")
    for name, n, make in rows:
        r = rate(make, n, steps, args.rounds)
        print(f"| {name} | {n} | {r:,.0f} | {r / 100:,.0f}x |")


if __name__ == "__main__":
    main()
