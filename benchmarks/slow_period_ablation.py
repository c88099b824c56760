"""At 50 ms (tyroS's period), what each of the two stability mechanisms does: the PID's
loop-gain cap (``PIDConfig.max_loop_gain``) and the lead's cap
(``ControllerConfig.max_lead_s``), each removed alone and both, paired by seed.

    .venv/bin/python benchmarks/slow_period_ablation.py          # 10 seeds, ~1 min

``sim`` sessions of the moderate patient, 60 s on the usual exercise (5 s cycles), seeds
1-10. Per controller and ablation: the mean force clamps (commands the safety stage cut
at 20 N), tracking RMS and robot work, each as the paired difference from the shipped
setting with its 95 % interval. Removing the gain cap is a measurement only (the
setting refuses a gain of 1 or more): it is set past validation here.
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
from amadeo_console.tui.sessions import SessionRequest, build_session  # noqa: E402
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


def measures(controller: str, base: ControllerConfig, seed: int) -> tuple[float, float, float]:
    req = SessionRequest(
        patient="moderate", controller=Variant.parse(controller), duration_s=60.0,
        period_s=0.05, seed=seed,
    )  # fmt: skip
    session, _ = build_session(req, replace(base))
    s = session.run()
    tracking = statistics.mean(f.tracking_rms_mm for f in s.fingers)
    work = sum(f.robot_work_j for f in s.fingers)
    return float(s.safety["force_clamps"]), tracking, work


def main() -> None:
    for line in machine():
        print(f"- {line}")
    print("- sim, moderate, 60 s at 50 ms, seeds 1-10; differences from shipped, 95 % CI\n")
    print(
        "| controller | setting | force clamps | difference | tracking RMS (mm) | "
        "difference | robot work (J) | difference |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for controller in CONTROLLERS:
        runs = {
            name: [measures(controller, base, seed) for seed in SEEDS]
            for name, base in ABLATIONS.items()
        }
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
            print(f"| {controller} | {name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
