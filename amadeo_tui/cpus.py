"""Which CPUs the control loop gets: on a machine with two or more, the last one is
left to the rest (the bundled emulator, the console's drawing) and the session that
runs the control loop keeps to the others.

The bundled emulator stands for a robot, which has processors of its own: sharing a
CPU with it (it polls the last 200 µs before each of its deadlines) put the host's
reaction p99 at 1 kHz at 1.9 ms; kept apart, 0.65 ms (``benchmarks/bench_console.py``).
Best effort: where affinity cannot be set (not Linux, a single CPU), nothing changes.
"""

from __future__ import annotations

import contextlib
import os

CPUS_VARIABLE = "AMADEO_CPUS"
"""The CPUs the first process of a session had, for its children: a process already
kept to the control loop's CPUs forks the emulator, which must still find the rest."""


def split() -> tuple[set[int], set[int]] | None:
    """(the control loop's CPUs, the others' CPU) of the CPUs this process tree started
    with, or None."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    known = os.environ.get(CPUS_VARIABLE)
    try:
        cpus = {int(c) for c in known.split(",")} if known else os.sched_getaffinity(0)
    except ValueError:
        cpus = os.sched_getaffinity(0)
    os.environ[CPUS_VARIABLE] = ",".join(str(c) for c in sorted(cpus))
    if len(cpus) < 2:
        return None
    rest = {max(cpus)}
    return cpus - rest, rest


def _pin(index: int) -> None:
    parts = split()
    if parts is not None:
        with contextlib.suppress(OSError, ValueError):  # a bad AMADEO_CPUS: unpinned
            os.sched_setaffinity(0, parts[index])


def keep_to_control() -> None:
    """This process runs a session's control loop: off the last CPU."""
    _pin(0)


def keep_to_rest() -> None:
    """This process is the bundled emulator or the console's drawing: the last CPU."""
    _pin(1)
