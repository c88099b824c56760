"""The step response's overshoot over paired seeds: PID alone, RLNN+PID and the
ablations (``amadeo_tui.experiments.STEP_ABLATIONS``), as a markdown table.

    .venv/bin/python benchmarks/step_ablation.py            # 10 seeds, about 3 s

The RLNN is trained once (150 epochs, seed 1); each seed is one step response of every
controller on the same emulated isometric finger (the same sensor noise), so the
differences pair.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.tree import use_tree  # noqa: E402

use_tree()

from amadeo_console.core.controllers import ControllerConfig  # noqa: E402
from amadeo_console.core.stats import mean_interval, paired  # noqa: E402
from amadeo_console.tui.experiments import STEP_ABLATIONS, TrainConfig, step_response, train  # noqa: E402
from benchmarks.machine import machine  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args()
    config = ControllerConfig()
    rl = train(config, TrainConfig(max_epochs=150, seed=1)).rig.controller.rlnn
    assert rl is not None
    weights = rl.weights()
    names = ("pid", "rlnn", *STEP_ABLATIONS)
    overshoot = {name: [] for name in names}
    for seed in range(1, args.seeds + 1):
        res = step_response(weights, config, seed=seed)
        metrics = {"pid": res.pid, "rlnn": res.rlnn, **res.ablations}
        for name in names:
            overshoot[name].append(metrics[name].overshoot_pct)
    for line in machine():
        print(f"- {line}")
    print(f"- 10 N step, {args.seeds} seeds; RLNN trained 150 epochs (seed 1)\n")
    print("| controller | overshoot (%), mean [95 %] | against rlnn [95 %], p |")
    print("|---|---:|---:|")
    for name in names:
        iv = mean_interval(np.array(overshoot[name]))
        diff = ""
        if name != "rlnn":
            d = paired(np.array(overshoot[name]), np.array(overshoot["rlnn"]))
            diff = f"{d.mean:+.3f} [{d.low:+.3f}, {d.high:+.3f}], p = {d.p:.2g}"
        print(f"| {name} | {iv.mean:.3f} [{iv.low:.3f}, {iv.high:.3f}] | {diff} |")


if __name__ == "__main__":
    main()
