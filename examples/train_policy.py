"""Train ``examples/linear_policy.py`` on the Gymnasium environment with numpy alone.

    python examples/train_policy.py                      # about half a minute on 2 cores
    amadeo run --controller python:examples/linear_policy.py:policy

The cross-entropy method: each generation draws ``--population`` weight vectors around
the present mean (the mean itself among them), runs each on ``--sessions`` sessions of
one ``AmadeoVectorEnv`` batch (every candidate meets the same patients' noise), and
moves the mean and spread to the best quarter's. The return is the assist-as-needed
objective's (``amadeo_console.core.metrics.objective``), negated. Then the trained
weights, zero weights (no assistance) and ``pid``'s own assistance
(``amadeo_console.core.policy:pid_assistance``) run ``--eval-seeds`` paired held-out
sessions, and a table gives each one's objective with the paired difference against
the trained policy (95 % interval). The weights go to ``--out`` (JSON).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from linear_policy import N_WEIGHTS, WEIGHTS, LinearPolicy  # noqa: E402

from amadeo_console.core.policy import pid_assistance  # noqa: E402
from amadeo_console.core.stats import mean_interval, paired  # noqa: E402
from amadeo_console.emulator.gym_env import AmadeoVectorEnv  # noqa: E402

INITIAL_SPREAD = np.array([2.0, 2.0, 2.0, 0.5])
"""The first generation's standard deviation per weight: N per mm of lag, N per cm/s,
N, and N per N of the finger's force."""
MIN_SPREAD = 0.02


def episode_returns(env: AmadeoVectorEnv, act, seed: int) -> np.ndarray:  # noqa: ANN001
    """Every session's return of one episode with ``act`` (obs batch to actions)."""
    obs, _ = env.reset(seed=seed)
    total = np.zeros(env.num_envs)
    while True:
        obs, reward, _, truncated, _ = env.step(act(obs))
        total += reward
        if truncated.all():
            return total


def train(args: argparse.Namespace) -> np.ndarray:
    rng = np.random.default_rng(args.seed)
    pop, per = args.population, args.sessions
    env = AmadeoVectorEnv(pop * per, args.patient, duration_s=args.duration)
    mean, spread = np.zeros(N_WEIGHTS), INITIAL_SPREAD.copy()
    for g in range(args.generations):
        start = time.perf_counter()
        thetas = mean + spread * rng.normal(size=(pop, N_WEIGHTS))
        thetas[0] = mean
        # Session i runs candidate i // per.
        act = LinearPolicy(np.repeat(thetas, per, axis=0))
        scores = episode_returns(env, act, seed=1000 + g).reshape(pop, per).mean(axis=1)
        elite = thetas[np.argsort(-scores)[: max(2, pop // 4)]]
        mean, spread = elite.mean(axis=0), np.maximum(elite.std(axis=0), MIN_SPREAD)
        took = time.perf_counter() - start
        print(
            f"generation {g + 1}/{args.generations}: mean's return {scores[0]:.1f}, "
            f"best {scores.max():.1f} ({took:.1f} s)",
            file=sys.stderr,
        )
    return mean


def evaluate(args: argparse.Namespace, trained: np.ndarray) -> dict[str, np.ndarray]:
    """Each policy's objective (lower is better) on the same held-out sessions."""
    env = AmadeoVectorEnv(args.eval_seeds, args.patient, duration_s=args.duration)
    policies = {
        "trained": LinearPolicy(trained),
        "zero (no assistance)": LinearPolicy(np.zeros(N_WEIGHTS)),
        "pid's assistance": pid_assistance(),
    }
    return {name: -episode_returns(env, p, seed=args.seed + 7) for name, p in policies.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--generations", type=int, default=20)
    parser.add_argument("--population", type=int, default=16)
    parser.add_argument("--sessions", type=int, default=16, help="sessions per candidate")
    parser.add_argument("--duration", type=float, default=10.0, help="episode length, s")
    parser.add_argument("--patient", default="moderate", help="preset, .toml, cohort")
    parser.add_argument("--eval-seeds", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", type=Path, default=WEIGHTS)
    args = parser.parse_args()
    trained = train(args)
    results = evaluate(args, trained)
    mine = results["trained"]
    print(f"{args.patient}, {args.eval_seeds} paired sessions of {args.duration:g} s:\n")
    print("| policy | objective (mm²·s) [95 %] | minus trained [95 %] |")
    print("|---|---|---|")
    for name, values in results.items():
        iv = mean_interval(values)
        diff = ""
        if name != "trained":
            d = paired(values, mine)
            diff = f"{d.mean:+.1f} [{d.low:+.1f}, {d.high:+.1f}]"
        print(f"| {name} | {iv.mean:.1f} [{iv.low:.1f}, {iv.high:.1f}] | {diff} |")
    args.out.write_text(
        json.dumps(
            {
                "weights": [float(w) for w in trained],
                "patient": args.patient,
                "generations": args.generations,
                "objective_mm2_s": float(np.mean(mine)),
            },
            indent=2,
        )
        + "\n",
        encoding="utf-8",
    )
    print(f"weights: {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
