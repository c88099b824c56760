"""The layout of a block of rows (or of a vector of settings), declared once by name.

``rows("ControllerState", "last_good_position", ...)`` is a named tuple of row
indices: ``ST.velocity`` is the velocity's row, ``len(ST)`` the block's height, and
``names(ST)`` the names in order. Compiled kernels read it as a constant (numba
folds a global named tuple's fields), Python code and tests by name; a block made of
others (``rows(..., *names(ST), ...)``) takes their names, so no list of rows is
typed twice.
"""

from __future__ import annotations

import collections
from typing import Any


def rows(title: str, *names: str) -> Any:
    """A named tuple ``title`` whose field ``names[i]`` is ``i``."""
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"{title}: a row is named twice: {', '.join(twice)}")
    return collections.namedtuple(title, names)(*range(len(names)))


def names(layout: Any) -> tuple[str, ...]:
    """A layout's row names, in order."""
    return tuple(layout._fields)
