"""What tyroS's 20 Hz position-only control costs, per controller: a session over
``tyros://`` against the emulator as tyroS (50 ms), beside the same patient, seed and
exercise over UDP at 10 ms (the bundled emulator) and in ``sim`` at 50 ms and 10 ms.
The exercise is the one a tyros:// session runs, slowed to tyroS's velocity limit
(``core.exercise.within_speed``); ``--fast-exercise`` runs the usual one (5 s cycles)
everywhere instead, faster than tyroS can move the slides.

    .venv/bin/python benchmarks/tyros_results.py                   # 30 s each, ~8 min
    .venv/bin/python benchmarks/tyros_results.py --duration 10 --controllers pid
    .venv/bin/python benchmarks/tyros_results.py --fast-exercise   # 5 s cycles everywhere
    .venv/bin/python benchmarks/tyros_results.py --velocity-max 2 --fast-exercise
                                          # tyroS rows only, its velocity limit raised

Real time for the two links (tyroS and UDP); ``sim`` is not. Prints a markdown table:
per controller and path, tracking RMS (mean of the fingers), robot work (their sum),
mean assistance, the safety stage's force clamps, the link's rejects and loss.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.tree import use_tree  # noqa: E402

use_tree()

from amadeo_console.core import tyros  # noqa: E402
from amadeo_console.core.controllers import ControllerConfig  # noqa: E402
from amadeo_console.core.engine import Summary  # noqa: E402
from amadeo_console.core.tyros_link import TyrosDevice  # noqa: E402
from amadeo_console.core.variants import Variant  # noqa: E402
from amadeo_console.emulator.tyros_server import TyrosServer  # noqa: E402
from amadeo_console.tui.sessions import (  # noqa: E402
    SessionRequest,
    at_tyros_speed,
    build_session,
    emulator_for,
    session_on,
)
from benchmarks.machine import machine  # noqa: E402

CONTROLLERS = ("rlnn", "rlnn+assist", "pid", "emken", "wolbrecht", "constant")


def over_tyros(req: SessionRequest, base: ControllerConfig) -> Summary:
    server = TyrosServer(emulator_for(req, base), ("127.0.0.1", 0)).start()
    try:
        host, port = server.address
        device = TyrosDevice(host, port, req.period_s)
        return session_on(device, req, base, patient_name=req.patient).run()
    finally:
        server.stop()


def row(controller: str, path: str, s: Summary) -> str:
    fingers = s.fingers
    tracking = statistics.mean(f.tracking_rms_mm for f in fingers)
    work = sum(f.robot_work_j for f in fingers)
    assist = statistics.mean(f.mean_assist_n for f in fingers)
    link = s.link or {}
    rejects = sum(link.get("rejects", {}).values()) if link else "-"
    loss = f"{link['loss_pct']:.1f}" if link else "-"
    return (
        f"| {controller} | {path} | {tracking:.2f} | {work:.2f} | {assist:.2f} | "
        f"{s.safety.get('force_clamps', 0)} | {rejects} | {loss} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--patient", default="moderate")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    ap.add_argument("--fast-exercise", action="store_true")
    ap.add_argument(
        "--velocity-max",
        type=float,
        help="au/s: tyroS's velocity limit (0.2) replaced, on both sides, to measure what "
        "it costs; only the tyroS rows are run",
    )
    args = ap.parse_args()
    tyros_path = "tyros:// 50 ms"
    if args.velocity_max is not None:
        tyros.VELOCITY_MAX_AU_S = args.velocity_max  # read at each use, host and emulator
        tyros_path += f", velocity <= {args.velocity_max:g} au/s"
    if args.fast_exercise:
        tyros.slowest_speed_mm_s = lambda: math.inf  # nothing slows the exercise
    base = at_tyros_speed(ControllerConfig())  # the exercise of a tyros:// session
    exercise = base.exercise
    for line in machine():
        print(f"- {line}")
    print(
        f"- patient {args.patient}, seed {args.seed}, {args.duration:g} s per session, "
        f"grasp cycle {exercise.cycle_s:.1f} s\n"
    )
    print(
        "| controller | path | tracking RMS (mm) | robot work (J) | mean assist (N) | "
        "force clamps | rejects | loss % |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for name in args.controllers.split(","):
        variant = Variant.parse(name)

        def req(device: str, period_s: float, variant: Variant = variant) -> SessionRequest:
            return SessionRequest(
                device=device, patient=args.patient, controller=variant,
                duration_s=args.duration, seed=args.seed, period_s=period_s,
            )  # fmt: skip

        print(row(name, tyros_path, over_tyros(req("tyros://127.0.0.1", 0.05), base)), flush=True)
        if args.velocity_max is not None:
            continue
        udp, _ = build_session(req("emulator", 0.01), base)
        print(row(name, "udp (emulator) 10 ms", udp.run()), flush=True)
        for period in (0.05, 0.01):
            sim, _ = build_session(req("sim", period), base)
            print(row(name, f"sim {period * 1e3:g} ms", sim.run()), flush=True)


if __name__ == "__main__":
    main()
