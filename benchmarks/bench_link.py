"""Benchmarks of the UDP link in real time: host and device in two processes; prints markdown.

Run from the repository root::

    .venv/bin/python benchmarks/bench_link.py              # 30 s per rate (about a minute)
    .venv/bin/python benchmarks/bench_link.py --quick      # 5 s per rate
    .venv/bin/python benchmarks/bench_link.py --duration 60

For each device period (10 ms = 100 Hz and 1 ms = 1 kHz) the bundled emulator
(``EmulatorServer``, a moderate patient, seed 1) runs in a *separate process* (spawned,
bound to 127.0.0.1 on a free port), so host and device each get a core as with a real
robot. The main process runs the full session against it: ``UdpDevice`` from
``core.link`` and ``session_on`` with ``SessionRequest(period_s=..., duration_s=...)``
(controller rlnn, ACTIVE mode, learning online). Measured:

* **reaction p50 / p99**: host time from a STATE received (the socket read) to its
  COMMAND sent, i.e. controller + safety stage + encode (the measures come after the
  send), from the link's ``stats()["reaction_ms"]``;
* **cycle success**: ``answered_in_time / states_sent`` from the server's
  ``ServerStats``: the share of STATEs whose COMMAND the device had read by its next
  deadline (read, not arrived: a late-waking device counts against itself). The last
  STATEs of a session are answered by the host's closing IDLE commands and count too.
  Targets: >= 99.9 % at 100 Hz, >= 99 % at 1 kHz (on a 2-core machine);
* **jitter p50 / p99**: the emulator's tick lateness after its absolute deadline
  (``start + k * period``) when the STATE has left, from
  ``ServerStats.jitter_percentiles_us`` (the server applies the command, sends, and only
  then integrates the next period; it polls, not sleeps, the last ``--spin-us`` before
  each deadline, as ``amadeo emulator`` does by default). **missed ticks**: whole periods the server was too late for (their
  STATEs are never sent: the host counts them as lost);
* host's view (second table): ``loss_pct`` (STATE seqs never received), ``unanswered``
  (STATEs that piled up while the host was busy, so only the newest was answered),
  round trip (COMMAND sent -> the STATE that acks it arrives), link losses, SAFE latches
  of the device watchdog.

Benchmarks are never run by the tests.
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing as mp
import os
import sys
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from benchmarks.tree import use_tree  # noqa: E402

use_tree()

from amadeo_console.core.link import UdpDevice  # noqa: E402
from amadeo_console.emulator.server import STANDALONE_SPIN_S, EmulatorServer  # noqa: E402
from amadeo_console.tui.sessions import SessionRequest, emulator_for, session_on  # noqa: E402
from benchmarks.machine import machine  # noqa: E402

RATES = ((100, 0.010, 99.9), (1000, 0.001, 99.0))
"""(rate Hz, period s, target cycle success %)."""
PIPE_TIMEOUT_S = 30.0


def serve_emulator(req: SessionRequest, spin_s: float, conn: Connection) -> None:
    """The device process: serve one emulator on a free loopback port until told to stop,
    then send back its statistics as plain numbers."""
    server = EmulatorServer(emulator_for(req), ("127.0.0.1", 0), spin_s=spin_s)
    conn.send(server.address)
    server.start()
    with contextlib.suppress(EOFError):
        conn.recv()  # "stop"
    # The counts at the moment the host said it is done (the thread still ticks).
    stats = server.stats
    states, answered, seq = stats.states_sent, stats.answered_in_time, server.seq
    server.stop()
    p50, p99 = stats.jitter_percentiles_us()
    conn.send(
        {
            "states_sent": states,
            "answered_in_time": answered,
            "seq": seq,
            "commands_accepted": stats.commands_accepted,
            "rejects": sum(stats.rejects.values()),
            "missed_ticks": stats.missed_ticks,
            "safe_latches": len(stats.safe_latches),
            "ticks": stats.ticks,
            "jitter_p50_us": p50,
            "jitter_p99_us": p99,
        }
    )
    conn.close()


class StoppingDevice(UdpDevice):
    """A ``UdpDevice`` that tells the device process to stop as soon as it has closed
    (so the server sends as few STATEs as possible to a host that is gone)."""

    def __init__(self, host: str, port: int, period_s: float, conn: Connection) -> None:
        super().__init__(host, port, period_s)
        self.conn = conn

    def close(self) -> None:
        if self._closed:
            return
        try:
            super().close()
        finally:
            self.conn.send("stop")


@dataclass(frozen=True)
class Result:
    rate_hz: int
    period_s: float
    target_pct: float
    wall_s: float
    link: dict[str, object]
    server: dict[str, float]

    @property
    def states(self) -> int:
        return int(self.server["states_sent"])

    @property
    def success_pct(self) -> float:
        return 100.0 * self.server["answered_in_time"] / max(1, self.states)

    @property
    def met(self) -> bool:
        return self.success_pct >= self.target_pct


def run_rate(
    rate_hz: int, period_s: float, target_pct: float, duration_s: float, spin_s: float
) -> Result:
    req = SessionRequest(period_s=period_s, duration_s=duration_s)
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(
        target=serve_emulator, args=(req, spin_s, child), name=f"emulator-{rate_hz}hz"
    )
    proc.start()
    child.close()
    try:
        if not parent.poll(PIPE_TIMEOUT_S):
            raise RuntimeError("the emulator process sent no address")
        host, port = parent.recv()
        device = StoppingDevice(host, port, period_s, parent)
        session = session_on(device, req)
        start = time.perf_counter()
        summary = session.run()
        wall = time.perf_counter() - start
        if not parent.poll(PIPE_TIMEOUT_S):
            raise RuntimeError("the emulator process sent no statistics")
        server = parent.recv()
    finally:
        proc.join(timeout=5.0)
        if proc.is_alive():
            proc.terminate()
            proc.join()
    assert summary.link is not None
    if summary.ended:
        print(f"- {rate_hz} Hz session ended early: {summary.ended}", file=sys.stderr)
    return Result(rate_hz, period_s, target_pct, wall, summary.link, server)


def ms(link: dict[str, object], key: str, p: str) -> str:
    value = link[key][p]  # type: ignore[index]
    return "n/a" if value is None else f"{value:.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="5 s per rate instead of 30 s")
    parser.add_argument("--duration", type=float, default=None, help="seconds per rate")
    parser.add_argument(
        "--spin-us",
        type=float,
        default=STANDALONE_SPIN_S * 1e6,
        help="the device polls this long before each deadline (as amadeo emulator does)",
    )
    args = parser.parse_args()
    duration = args.duration if args.duration is not None else (5.0 if args.quick else 30.0)
    if not duration > 0:
        parser.error("--duration must be > 0")

    for line in machine():
        print(f"- {line}")
    print(f"- mode: {'quick' if args.quick else 'full'}, {duration:g} s per rate")
    print("- host: rlnn session in the main process; device: EmulatorServer in a spawned process")
    if hasattr(os, "getloadavg"):
        load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
        print(f"- load average before the run (1, 5, 15 min): {load} (other work skews timings)")
    print(f"- device polls {args.spin_us:g} us before each deadline (amadeo emulator's default)")
    print(flush=True)

    results = [
        run_rate(hz, period, target, duration, args.spin_us * 1e-6) for hz, period, target in RATES
    ]

    print(
        "| rate | period | states | reaction p50 (ms) | reaction p99 (ms) | cycle success (%) "
        "| target | jitter p50 (us) | jitter p99 (us) | missed ticks |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        s = r.server
        print(
            f"| {r.rate_hz} Hz | {r.period_s * 1e3:g} ms | {r.states} "
            f"| {ms(r.link, 'reaction_ms', 'p50')} | {ms(r.link, 'reaction_ms', 'p99')} "
            f"| {r.success_pct:.3f} | >= {r.target_pct:g} % "
            f"| {s['jitter_p50_us']:.0f} | {s['jitter_p99_us']:.0f} | {s['missed_ticks']} |"
        )
    print()
    print(
        "| rate | states received | commands sent | loss (%) | unanswered | round trip p50 (ms) "
        "| round trip p99 (ms) | link losses | device SAFE latches | session wall (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        link, s = r.link, r.server
        print(
            f"| {r.rate_hz} Hz | {link['states_received']} | {link['commands_sent']} "
            f"| {link['loss_pct']} | {link['unanswered']} "
            f"| {ms(link, 'round_trip_ms', 'p50')} | {ms(link, 'round_trip_ms', 'p99')} "
            f"| {link['losses']} | {s['safe_latches']} | {r.wall_s:.1f} |"
        )
    print()
    for r in results:
        verdict = "met" if r.met else "NOT met"
        print(
            f"- {r.rate_hz} Hz target >= {r.target_pct:g} % cycle success: {verdict} "
            f"({r.success_pct:.3f} %, {int(r.server['answered_in_time'])} of {r.states})"
        )


if __name__ == "__main__":
    main()
