"""Where a benchmark ran: the lines every benchmark prints before its table."""

from __future__ import annotations

import datetime
import os
import platform

import numba
import numpy as np


def machine() -> list[str]:
    """Date, CPU and core count, OS, Python, numpy and numba."""
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as fh:
            names = [ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return [
        f"date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}",
        f"machine: {cpu or platform.machine()}, {cores} cores (nproc), {platform.system()} "
        f"{platform.release()}",
        f"python {platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}",
    ]
