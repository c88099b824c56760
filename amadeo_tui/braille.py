"""Line charts in braille: 2 x 4 dots a terminal cell, so a 30-cell chart has 60 points
across and a 5-row one 20 levels. A series is solid (each point joined to the next by
the dots between) or dotted (every other column, unjoined): a target is told from
the measurement by its dots, not only by its colour. Without braille (``--ascii``),
one mark a cell."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from rich.text import Text

BITS = np.array([[0x01, 0x08], [0x02, 0x10], [0x04, 0x20], [0x40, 0x80]], dtype=np.uint8)
"""The braille dot of pixel row (0-3) and column (0-1) within a cell (U+2800 + bits)."""


@dataclass(frozen=True)
class Series:
    t: np.ndarray
    values: np.ndarray
    colour: str
    dotted: bool = False


def _pixels(
    s: Series, cols: int, rows: int, t_range: tuple[float, float], y_range: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """The series' points as pixel (column, row), one a column (its last), joined
    vertically to the previous column's unless dotted."""
    t_lo, t_hi = t_range
    y_lo, y_hi = y_range
    ok = np.isfinite(s.values) & np.isfinite(s.t) & (s.t >= t_lo) & (s.t <= t_hi)
    if not ok.any():
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    t, v = s.t[ok], s.values[ok]
    px = np.clip(((t - t_lo) / (t_hi - t_lo) * (cols - 1)).round().astype(int), 0, cols - 1)
    py = np.clip(((y_hi - v) / (y_hi - y_lo) * (rows - 1)).round().astype(int), 0, rows - 1)
    # One point a column: the last sample in it.
    last = np.r_[px[1:] != px[:-1], True]
    px, py = px[last], py[last]
    if s.dotted:
        keep = px % 2 == 0
        return px[keep], py[keep]
    if len(px) < 2:
        return px, py
    # Join each point to the previous one: the rows between, in the point's column.
    lo = np.minimum(py[1:], py[:-1] + np.sign(py[1:] - py[:-1]))
    hi = np.maximum(py[1:], py[:-1] + np.sign(py[1:] - py[:-1]))
    counts = hi - lo + 1
    cols_out = np.repeat(px[1:], counts)
    starts = np.repeat(lo - np.r_[0, np.cumsum(counts)[:-1]], counts)
    rows_out = starts + np.arange(counts.sum())
    return np.r_[px[:1], cols_out], np.r_[py[:1], rows_out]


def chart(
    series: list[Series],
    width: int,
    height: int,
    t_range: tuple[float, float],
    y_range: tuple[float, float],
    *,
    braille: bool = True,
    marks: str = "*.",
) -> list[Text]:
    """``height`` lines of ``width`` cells; later series are drawn over earlier ones
    (a cell takes the colour of the last series with a dot in it)."""
    if width < 1 or height < 1 or not t_range[1] > t_range[0] or not y_range[1] > y_range[0]:
        return [Text(" " * max(0, width)) for _ in range(max(0, height))]
    cols, rows = (2 * width, 4 * height) if braille else (width, height)
    mask = np.zeros((height, width), dtype=np.uint8)
    owner = np.full((height, width), -1, dtype=int)
    for k, s in enumerate(series):
        px, py = _pixels(s, cols, rows, t_range, y_range)
        if braille:
            cx, cy = px // 2, py // 4
            np.bitwise_or.at(mask, (cy, cx), BITS[py % 4, px % 2])
        else:
            cx, cy = px, py
            mask[cy, cx] = 1
        owner[cy, cx] = k
    if braille:
        codes = np.where(mask > 0, 0x2800 + mask.astype(np.int32), 0x20)
    else:
        dotted = np.array([s.dotted for s in series] + [False])
        codes = np.where(owner < 0, 0x20, np.where(dotted[owner], ord(marks[1]), ord(marks[0])))
    colours = [s.colour for s in series] + [""]  # owner -1: no colour
    lines = []
    for r in range(height):
        row = "".join(map(chr, codes[r].tolist()))
        who = owner[r]
        cuts = [0, *(np.flatnonzero(who[1:] != who[:-1]) + 1).tolist(), width]
        line = Text(no_wrap=True, overflow="crop")
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            line.append(row[a:b], style=colours[int(who[a])])
        lines.append(line)
    return lines
