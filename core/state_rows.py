"""Per-finger state kept as the rows of one block, read and written by name.

The controller, its PID and its RLNN keep their per-finger vectors as rows of the
controller's state block (``core.command_kernels.ST_*``), which the compiled period
updates in place. ``row`` makes one row a named attribute: reading it gives the row
itself (a live view: it changes as the state does, each period), assigning to it
copies the values in.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def row(index: int, doc: str, block: str = "_rows") -> Any:
    """A property for row ``index`` of the instance's ``block`` attribute."""

    def get(self: object) -> np.ndarray:
        return getattr(self, block)[index]  # type: ignore[no-any-return]

    def put(self: object, value: object) -> None:
        getattr(self, block)[index] = value

    return property(get, put, doc=doc)


def own_or_given(given: np.ndarray | None, rows: int, n: int, dtype: type = float) -> np.ndarray:
    """The block a state lives in: ``given`` (a caller's rows, e.g. the controller's
    state block) if there is one, checked, or a new one."""
    if given is None:
        return np.zeros((rows, n), dtype=dtype)
    if given.shape != (rows, n) or given.dtype != np.dtype(dtype):
        raise ValueError(f"a state block of {rows} rows of {n} {np.dtype(dtype)} values is needed")
    return given
