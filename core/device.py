"""The one interface every device implements: the engine cannot tell them apart."""

from __future__ import annotations

from typing import Protocol

from amadeo_console.core.protocol import Command, State

LinkEvent = tuple[float, str, str]
"""(time since the session's first STATE in s, kind, detail): link_lost, link_recovered,
clock_drift, clock_recovered."""


class Device(Protocol):
    """A device the engine drives: it is the clock (one STATE per period)."""

    @property
    def period_s(self) -> float: ...

    @property
    def url(self) -> str: ...

    def start(self) -> State:
        """Claim the device and return its first STATE."""
        ...

    def send(self, command: Command) -> None:
        """Send the answer to the last STATE (at once: the engine does its bookkeeping
        after this, while the device's period runs)."""
        ...

    def receive(self) -> State:
        """The next STATE (a period after the last, or more if STATEs were lost; never an
        older or repeated one)."""
        ...

    def close(self) -> None:
        """Leave the device in IDLE and release it."""
        ...

    def interrupt(self) -> None:
        """From another thread: a ``receive`` waiting for a STATE that does not come (a
        lost link) gives up within 100 ms with ``core.link.LinkLost``, so a session
        can end while its link is down (nothing to do for an in-process device)."""
        ...

    def link_events(self) -> list[LinkEvent]:
        """Everything the link has reported so far (empty for an in-process device)."""
        ...

    def link_stats(self) -> dict[str, object] | None:
        """The link's statistics, or None for an in-process device."""
        ...

    def link_glance(self) -> tuple[float, float | None] | None:
        """Loss % and the recent round trip's median (ms): cheap enough for a UI frame
        (None for an in-process device)."""
        ...
