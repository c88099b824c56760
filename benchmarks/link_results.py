"""Reproduce the UDP link figures the README quotes (issue 3's "must show").

    .venv/bin/python benchmarks/link_results.py     # about 4 minutes, in real time

Everything runs over real UDP on loopback: the emulator as a UDP device, the host
link, and the seeded impairment proxy between them where a row says so.

1. ``--device emulator`` against ``--device sim``, same seed and patient (60 s).
2. 60 s through the proxy at 10 % loss, 5 % duplicates, 5 % reordering, 2 +/- 2 ms.
3. A 200 ms cut at 3 s into a 6 s session (the operator resets at 5 s).
4. 100,000 bad datagrams at each side during a 25 s session.
5. A second host sending 100 valid STOP commands to an owned emulator.
"""

from __future__ import annotations

import datetime as dt
import platform
import random
import socket
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.tree import use_tree  # noqa: E402

use_tree()

from amadeo_console.core.engine import SafePolicy, Summary  # noqa: E402
from amadeo_console.core.protocol import Command, Mode, Reject, encode_command, seq_newer  # noqa: E402
from amadeo_console.emulator.junk import junk_commands, junk_states  # noqa: E402
from amadeo_console.emulator.proxy import Impairment  # noqa: E402
from amadeo_console.tui.linkrig import open_rig  # noqa: E402
from amadeo_console.tui.sessions import SessionRequest, build_session  # noqa: E402

FIELDS = ("tracking_rms_mm", "mean_assist_n", "participation", "peak_force_n")


def sim(req: SessionRequest) -> Summary:
    session, _ = build_session(replace(req, device="sim"))
    return session.run()


def worst_relative_difference(a: Summary, b: Summary) -> tuple[float, str]:
    worst, where = 0.0, ""
    for fa, fb in zip(a.fingers, b.fingers, strict=True):
        for name in FIELDS:
            x, y = getattr(fa, name), getattr(fb, name)
            d = abs(x - y) / max(abs(y), 1e-12)
            if d >= worst:
                worst, where = d, f"{fa.name} {name}"
    return worst, where


def emulator_vs_sim() -> None:
    req = SessionRequest(device="emulator", patient="moderate", duration_s=60.0, seed=1)
    session, _ = build_session(req)
    udp = session.run()
    d, where = worst_relative_difference(udp, sim(req))
    print("## 1. `--device emulator` against `--device sim` (moderate, rlnn, 60 s, seed 1)\n")
    print("| steps | worst per-finger difference | where | unanswered STATEs |")
    print("|---:|---:|---|---:|")
    late = udp.link["unanswered"] if udp.link else "?"
    print(f"| {udp.steps} | {d * 100:.3f} % | {where} | {late} |\n")


def impaired() -> None:
    req = SessionRequest(patient="moderate", duration_s=60.0, seed=1)
    imp = Impairment(loss=0.10, duplicate=0.05, reorder=0.05, delay_ms=2.0, jitter_ms=2.0)
    rig = open_rig(req, imp)
    try:
        records = list(rig.session.steps())
        s = rig.session.summary()
    finally:
        rig.close()
    seqs = [r.state.seq for r in records]
    older = sum(not seq_newer(b, a) for a, b in zip(seqs, seqs[1:], strict=False))
    clean = sim(req)
    rms = np.mean([f.tracking_rms_mm for f in s.fingers])
    rms_clean = np.mean([f.tracking_rms_mm for f in clean.fingers])
    link = s.link or {}
    down = rig.proxy.stats["to_host"] if rig.proxy else {}
    safe = sum(e["event"] == "device_safe" for e in s.events)
    print("## 2. 60 s through the proxy: 10 % loss, 5 % duplicates, 5 % reordering, 2 ± 2 ms\n")
    print(
        "| completed (s) | older or repeated STATEs applied | tracking RMS (mm) | clean run (mm) | change |"
    )
    print("|---:|---:|---:|---:|---:|")
    print(
        f"| {s.duration_s:.2f} | {older} | {rms:.3f} | {rms_clean:.3f} | "
        f"{(rms / rms_clean - 1) * 100:+.1f} % |\n"
    )
    print("| host statistic | reported | proxy did (to host) |")
    print("|---|---:|---:|")
    sent = max(1, down["received"])
    print(f"| loss % | {link['loss_pct']:.2f} | {100 * down['dropped'] / sent:.2f} |")
    survived = max(1, down["received"] - down["dropped"])
    print(
        f"| duplicates % | {link['duplicate_pct']:.2f} | {100 * down['duplicated'] / survived:.2f} |"
    )
    print(f"| late % | {link['late_pct']:.2f} | {100 * down['reordered'] / survived:.2f} |")
    rtt, react = link["round_trip_ms"], link["reaction_ms"]
    print(
        f"\nround trip p50/p99 {rtt['p50']}/{rtt['p99']} ms, reaction p50/p99 "
        f"{react['p50']}/{react['p99']} ms; the device's watchdog latched SAFE {safe} times "
        "(reset by the batch policy each time)\n"
    )


def cut() -> None:
    req = SessionRequest(patient="moderate", duration_s=6.0, seed=2, safe_policy=SafePolicy.WAIT)
    rig = open_rig(req, proxied=True)
    did_cut = did_reset = False
    safe_after_recovery, first_active_after_reset = 0, None
    try:
        for rec in rig.session.steps():
            if rec.t >= 3.0 and not did_cut:
                rig.proxy.cut(0.2)  # type: ignore[union-attr]
                did_cut = True
            if rec.t >= 5.0 and not did_reset:
                rig.session.reset()
                did_reset = True
            if did_cut and rec.state.safe:
                safe_after_recovery += 1
            if did_reset and first_active_after_reset is None and rec.command.mode == Mode.ACTIVE:
                first_active_after_reset = rec.t
        s = rig.session.summary()
    finally:
        rig.close()
    link = s.link or {}
    print("## 3. A 200 ms cut at 3 s (policy: wait for the operator; reset at 5 s)\n")
    print(
        "| device SAFE after its last command (ms) | host declared lost after its last STATE (ms) "
        "| SAFE STATEs until the reset | assistance again at (s) | session completed (s) |"
    )
    print("|---:|---:|---:|---:|---:|")
    latch = rig.server.stats.safe_latches
    print(
        f"| {', '.join(f'{x * 1e3:.1f}' for x in latch)} | "
        f"{', '.join(str(x) for x in link['lost_detected_ms'])} | {safe_after_recovery} | "
        f"{first_active_after_reset:.2f} | {s.duration_s:.2f} |\n"
    )
    print("events: " + "; ".join(f"{e['t_s']} s {e['event']}" for e in s.events) + "\n")


def flood() -> None:
    req = SessionRequest(patient="moderate", duration_s=25.0, seed=4)
    rig = open_rig(req, proxied=True)
    rng = random.Random(4)
    n = 100_000
    to_device, expect_device = junk_commands(n, rng)
    to_host, expect_host = junk_states(n, rng)

    def fire() -> None:
        for i in range(0, n, 50):
            for a, b in zip(to_device[i : i + 50], to_host[i : i + 50], strict=True):
                rig.proxy.inject_to_device(a)  # type: ignore[union-attr]
                rig.proxy.inject_to_host(b)  # type: ignore[union-attr]
            time.sleep(0.009)

    firing = threading.Thread(target=fire)
    try:
        for rec in rig.session.steps():
            if rec.t == 0.5:
                firing.start()
        firing.join()
        s = rig.session.summary()
    finally:
        rig.close()
    link = s.link or {}
    got_device = rig.server.stats.rejects
    d, where = worst_relative_difference(s, sim(req))
    print("## 4. 100,000 bad datagrams at each side during a 25 s session\n")
    print("| reason | sent to device | device counted | sent to host | host counted |")
    print("|---|---:|---:|---:|---:|")
    for reason in Reject:
        if reason not in expect_device and reason not in expect_host:
            continue
        host = link["late"] if reason == Reject.LATE else link["rejects"].get(str(reason), 0)
        print(
            f"| {reason} | {expect_device[reason]} | {got_device[reason]} | "
            f"{expect_host[reason]} | {host} |"
        )
    print(
        f"\nsession against the clean sim run: worst per-finger difference {d * 100:.3f} % "
        f"({where}); link events {sum(e['event'].startswith('link_') for e in s.events)}\n"
    )


def second_host() -> None:
    req = SessionRequest(patient="mild", duration_s=3.0, seed=5)
    rig = open_rig(req)
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    intruder.bind(("127.0.0.1", 0))
    sent, stopped = 0, 0
    try:
        for rec in rig.session.steps():
            stopped += rec.state.stopped
            if rec.t >= 0.5 and sent < 100:
                stop = Command(10_000 + sent, rec.state.seq, Mode.IDLE, 1, np.zeros(5), np.zeros(5))
                intruder.sendto(encode_command(stop), rig.server.address)
                sent += 1
    finally:
        intruder.close()
        rig.close()
    print("## 5. A second host's valid STOP commands to an owned emulator\n")
    print("| sent | counted foreign | STATEs showing STOPPED |")
    print("|---:|---:|---:|")
    print(f"| {sent} | {rig.server.stats.rejects[Reject.FOREIGN]} | {stopped} |\n")


def main() -> None:
    print(
        f"# Link results, {dt.date.today().isoformat()}, {platform.machine()}, "
        f"Python {platform.python_version()}, numpy {np.__version__}\n"
    )
    for part in (emulator_vs_sim, impaired, cut, flood, second_host):
        t0 = time.monotonic()
        part()
        print(f"_({time.monotonic() - t0:.0f} s)_\n", flush=True)


if __name__ == "__main__":
    main()
