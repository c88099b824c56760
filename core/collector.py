"""Python's garbage collector before a real-time loop starts.

A full collection scans every object the process holds. After numba has compiled
(or loaded) its kernels a process holds some 340,000 of them, and a full collection
took 254 ms here (measured after a cold compile): in the middle of a session, long
past the device's 50 ms watchdog and the link's 100 ms. A loop about to start its
clock collects once and freezes what is left (``gc.freeze``): later collections
leave those objects alone and stay short.
"""

from __future__ import annotations

import gc


def quiet_collector() -> None:
    """Collect the garbage now, then freeze the objects left (before a real-time clock
    starts; each call freezes what came since)."""
    gc.collect()
    gc.freeze()
