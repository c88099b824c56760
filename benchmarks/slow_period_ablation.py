"""At 50 ms (tyroS's period), what each stability mechanism does, removed alone and
paired by seed: the PID's loop-gain cap (``PIDConfig.max_loop_gain``) and the lead's
cap (``ControllerConfig.max_lead_s``), for the AAN controllers; then constant's
damping and fade and emken's learning lag (``ControllerConfig.constant_damping_n_s_per_mm``,
``constant_fade_mm``, ``emken_lag_periods``), at 10 and 50 ms, on the usual exercise
and on the one a ``tyros://`` session runs (``at_tyros_speed``).

    .venv/bin/python benchmarks/slow_period_ablation.py          # 10 seeds, ~6 min

``sim`` sessions of the moderate patient, 60 s, seeds 1-10. Per controller and
ablation: the mean force clamps (commands the safety stage cut at 20 N), tracking RMS
and robot work, each as the paired difference from the shipped setting with its 95 %
interval. Removing the gain cap is a measurement only (the setting refuses a gain of 1
or more): it is set past validation here.
"""

from __future__ import annotations

import math
import statistics
import sys
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.tree import use_tree  # noqa: E402

use_tree()

from amadeo_console.core.controllers import ControllerConfig  # noqa: E402
from amadeo_console.core.pid import PIDConfig  # noqa: E402
from amadeo_console.core.stats import paired  # noqa: E402
from amadeo_console.core.variants import Variant  # noqa: E402
from amadeo_console.tui.sessions import (  # noqa: E402
    SessionRequest,
    at_tyros_speed,
    build_session,
)
from benchmarks.machine import machine  # noqa: E402

CONTROLLERS = ("rlnn", "rlnn+assist", "pid", "wolbrecht")
SEEDS = range(1, 11)


def uncapped_pid() -> PIDConfig:
    pid = PIDConfig()
    object.__setattr__(pid, "max_loop_gain", math.inf)  # past validation: an ablation
    return pid


ABLATIONS = {
    "shipped": ControllerConfig(),
    "no gain cap": ControllerConfig(pid=uncapped_pid()),
    "no lead cap": ControllerConfig(max_lead_s=math.inf),
    "neither": ControllerConfig(pid=uncapped_pid(), max_lead_s=math.inf),
}
OWN_ABLATIONS = {
    "constant": {
        "shipped": ControllerConfig(),
        "no damping": ControllerConfig(constant_damping_n_s_per_mm=0.0),
        "damping 0.08": ControllerConfig(constant_damping_n_s_per_mm=0.08),
        "damping 0.12": ControllerConfig(constant_damping_n_s_per_mm=0.12),
        "no fade": ControllerConfig(constant_fade_mm=0.0),
    },
    "emken": {
        "shipped": ControllerConfig(),
        "no lag": ControllerConfig(emken_lag_periods=0),
        "lag 3": ControllerConfig(emken_lag_periods=3),
        "lag 6": ControllerConfig(emken_lag_periods=6),
    },
}
"""The mechanisms of one controller each, at both periods and on both exercises."""
RUNS = (("10 ms", 0.010, "usual"), ("50 ms", 0.050, "usual"), ("10 ms", 0.010, "tyroS"),
        ("50 ms", 0.050, "tyroS"))  # fmt: skip


def measures(
    controller: str, base: ControllerConfig, seed: int, period_s: float = 0.05,
    exercise: str = "usual",
) -> tuple[float, float, float]:  # fmt: skip
    req = SessionRequest(
        patient="moderate", controller=Variant.parse(controller), duration_s=60.0,
        period_s=period_s, seed=seed,
    )  # fmt: skip
    config = at_tyros_speed(base) if exercise == "tyroS" else replace(base)
    session, _ = build_session(req, config)
    s = session.run()
    tracking = statistics.mean(f.tracking_rms_mm for f in s.fingers)
    work = sum(f.robot_work_j for f in s.fingers)
    return float(s.safety["force_clamps"]), tracking, work


HEADER = (
    "| force clamps | difference | tracking RMS (mm) | difference | robot work (J) | difference |"
)


def rows(label: str, runs: dict[str, list[tuple[float, float, float]]]) -> None:
    """A table row per setting: its means, and its paired difference from shipped."""
    shipped = runs["shipped"]
    for name, values in runs.items():
        cells = []
        for m in range(3):
            mine = [v[m] for v in values]
            cells.append(f"{statistics.mean(mine):.2f}")
            if name == "shipped":
                cells.append("-")
            else:
                d = paired(mine, [v[m] for v in shipped])
                cells.append(f"{d.mean:+.2f} [{d.low:+.2f}, {d.high:+.2f}]")
        print(f"| {label} | {name} | " + " | ".join(cells) + " |", flush=True)


def main() -> None:
    for line in machine():
        print(f"- {line}")
    print("- sim, moderate, 60 s, seeds 1-10; differences from shipped, 95 % CI\n")
    print("At 50 ms on the usual exercise:\n")
    print("| controller | setting " + HEADER)
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for controller in CONTROLLERS:
        runs = {
            name: [measures(controller, base, seed) for seed in SEEDS]
            for name, base in ABLATIONS.items()
        }
        rows(controller, runs)
    print(
        "\nconstant's and emken's own mechanisms (tyroS: the exercise a tyros:// session runs):\n"
    )
    print("| controller, period, exercise | setting " + HEADER)
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for controller, ablations in OWN_ABLATIONS.items():
        for period, period_s, exercise in RUNS:
            runs = {
                name: [measures(controller, base, seed, period_s, exercise) for seed in SEEDS]
                for name, base in ablations.items()
            }
            rows(f"{controller}, {period}, {exercise}", runs)


if __name__ == "__main__":
    main()
