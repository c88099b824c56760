"""Benchmarks of the per-period hot path; prints a markdown table.

Run from the repository root::

    .venv/bin/python benchmarks/bench_core.py          # full run (about a minute)
    .venv/bin/python benchmarks/bench_core.py --quick  # a few seconds

Rows:

* one controller step for one session of five fingers, as the engine makes it in real
  time: ``core.engine.Loop.command`` (the controller's step, the safety stage and the
  PID's anti-windup, one kernel call and the Python around it), timed call by call in
  a closed loop against the emulator (a moderate patient, the RLNN learning online),
  median and p99 over many calls after a warm-up; the same for the PID controller; and
  the whole ``Loop.period`` (with the measures) for the RLNN. A ``sim`` session runs
  the same work in compiled code (``emulator.closed_loop``): its figure is the next
  row's;
* ``--device sim`` throughput: one 100 Hz session (``build_session`` + ``Session.run``)
  and its speed against real time;
* a vectorised batch (``run_many``, presets cycled): finger-steps per second, on one
  thread and on all the CPUs numba may use.

Benchmarks are never run by the tests.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks.tree import use_tree  # noqa: E402

use_tree()

from amadeo_console.core import kernels  # noqa: E402
from amadeo_console.core.controllers import ControllerConfig, ControllerKind  # noqa: E402
from amadeo_console.core.engine import Session  # noqa: E402
from amadeo_console.emulator.patient import PRESETS, preset  # noqa: E402
from amadeo_console.tui.sessions import SessionRequest, build_session, run_many  # noqa: E402
from benchmarks.machine import machine  # noqa: E402


def closed_loop_session(kind: ControllerKind, duration_s: float) -> Session:
    """A moderate patient on the emulator, long enough for the timed calls."""
    req = SessionRequest(patient="moderate", controller=kind, duration_s=duration_s, seed=1)
    session, _ = build_session(req)
    return session


def time_closed_loop(part: str, kind: ControllerKind, calls: int, warmup: int) -> np.ndarray:
    """Run a closed-loop sim session and time one part of each period, ns:

    * ``controller``: ``Loop.command``, the command's half of a period (the controller's
      step, the safety stage, the PID's anti-windup: one kernel call);
    * ``period``: the engine's whole Loop.period (controller, safety, metrics);
    * ``device``: one SimulatedDevice send + receive (Emulator.receive + advance + STATE).
    """
    session = closed_loop_session(kind, (calls + warmup + 10) * 0.01)
    loop, device = session.loop, session.device
    safety = loop.safety
    clock = time.perf_counter_ns
    out = np.empty(calls)
    state = device.start()
    t0 = state.device_time_us
    for k in range(warmup + calls):
        t = (state.device_time_us - t0) * 1e-6
        start = clock()
        if part == "controller":
            safe, _ = loop.command(t, state.position, state.force)
        else:
            safe, _ = loop.period(t, state.position, state.force)
        stop = clock()
        command = safety.command(state.seq, *safe)
        if part == "device":
            start = clock()
            device.send(command)
            state = device.receive()
            stop = clock()
        else:
            device.send(command)
            state = device.receive()
        if k >= warmup:
            out[k - warmup] = stop - start
    return out


def sim_session_wall(kind: ControllerKind, duration_s: float) -> float:
    req = SessionRequest(patient="moderate", controller=kind, duration_s=duration_s, seed=1)
    start = time.perf_counter()
    session, _ = build_session(req)
    session.run()
    return time.perf_counter() - start


def batch_wall(
    sessions: int, duration_s: float, kind: ControllerKind, threads: int | None = None
) -> float:
    patients = [preset(PRESETS[i % len(PRESETS)]) for i in range(sessions)]
    start = time.perf_counter()
    run_many(patients, ControllerConfig(kind=kind), duration_s, seed=1, threads=threads)
    return time.perf_counter() - start


def us_row(name: str, ns: np.ndarray) -> str:
    us = ns * 1e-3
    return (
        f"| {name} | {np.median(us):.1f} µs median, {np.percentile(us, 99):.1f} µs p99 "
        f"| {len(us)} calls |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a smaller, faster run")
    args = parser.parse_args()
    quick = args.quick
    calls, warmup = (1000, 200) if quick else (6000, 500)
    sim_s = 10.0 if quick else 60.0
    batch_n, batch_s = (100, 2.0) if quick else (100, 10.0)

    for line in machine():
        print(f"- {line}")
    print(f"- mode: {'quick' if quick else 'full'}")
    print()
    print("| benchmark | result | size |")
    print("|---|---|---|")
    rows = [
        ("controller step rlnn (Loop.command, 5 fingers)", "controller", ControllerKind.RLNN),
        ("controller step pid (Loop.command, 5 fingers)", "controller", ControllerKind.PID),
        ("Loop.period rlnn (incl. metrics, 5 fingers)", "period", ControllerKind.RLNN),
        ("emulator exchange (sim device, 2 substeps)", "device", ControllerKind.RLNN),
    ]
    for name, part, kind in rows:
        print(us_row(name, time_closed_loop(part, kind, calls, warmup)), flush=True)
    for kind in (ControllerKind.RLNN, ControllerKind.PID):
        wall = sim_session_wall(kind, sim_s)
        print(
            f"| sim session {kind.value}, 100 Hz, {sim_s:g} s | {wall:.2f} s wall, "
            f"{sim_s / wall:.0f}x real time | {round(sim_s / 0.01)} periods |",
            flush=True,
        )
    batch_wall(batch_n, 0.1, ControllerKind.RLNN)  # the thread pool starts
    for kind in (ControllerKind.RLNN, ControllerKind.PID):
        for threads in (1, None):
            with kernels.threads(threads) as used:
                pass
            wall = batch_wall(batch_n, batch_s, kind, threads)
            steps = round(batch_s / 0.01) * batch_n * 5
            print(
                f"| batch {kind.value}, {batch_n} sessions x {batch_s:g} s, {used} thread"
                f"{'s' if used > 1 else ''} | {steps / wall:.3g} finger-steps/s "
                f"({wall:.2f} s wall) | {steps} finger-steps |",
                flush=True,
            )


if __name__ == "__main__":
    main()
