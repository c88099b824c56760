"""The one interface every device implements: the engine cannot tell them apart."""

from __future__ import annotations

from typing import Protocol

from core.protocol import Command, State


class Device(Protocol):
    """A device the engine drives: it is the clock (one STATE per period)."""

    @property
    def period_s(self) -> float: ...

    @property
    def url(self) -> str: ...

    def start(self) -> State:
        """Claim the device and return its first STATE."""
        ...

    def exchange(self, command: Command) -> State:
        """Send the answer to the last STATE; return the next STATE (one period later)."""
        ...

    def close(self) -> None:
        """Leave the device in IDLE and release it."""
        ...
