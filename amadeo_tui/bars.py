"""The finger panel's bars, in eighths of a cell: a slide's position with the
exercise's target marked on it, and a force bar centred on zero (extension to the left,
grasp to the right) with the desired assistance marked."""

from __future__ import annotations

import math

from rich.text import Text

from amadeo_console.tui.palette import Palette


class Cells:
    """A line of cells built left to right, each with a style; runs of one style
    become one span (a frame draws ten bars twenty times a second)."""

    def __init__(self) -> None:
        self.runs: list[tuple[list[str], str]] = []

    def add(self, glyph: str, style: str) -> None:
        if self.runs and self.runs[-1][1] == style:
            self.runs[-1][0].append(glyph)
        else:
            self.runs.append(([glyph], style))

    def text(self) -> Text:
        out = Text(no_wrap=True, overflow="crop")
        for glyphs, style in self.runs:
            out.append("".join(glyphs), style=style)
        return out


def _marked_cell(out: Cells, filled: bool, colour: str, p: Palette) -> None:
    """A mark on a bar: the marker glyph in its colour on the track, or on the fill a
    cell of its colour with the marker cut into it (always told apart, also in grey)."""
    if filled and not p.mono:
        out.add(p.glyphs.marker, f"{p.background} on {colour}")
    else:
        out.add(p.glyphs.marker, f"bold {colour}")


def eighths(fraction: float, width: int) -> int:
    """How many eighths of ``width`` cells ``fraction`` (0-1, clipped) fills."""
    if not math.isfinite(fraction):
        return 0
    return round(min(1.0, max(0.0, fraction)) * width * 8)


def position_bar(position_mm: float, target_mm: float, width: int, p: Palette) -> Text:
    """``width`` cells for 0-100 mm: the position filled from the left in eighths of a
    cell, the target's cell marked; a position out of range ends in a red arrow."""
    g = p.glyphs
    n = eighths(position_mm / 100.0, width)
    full, part = divmod(n, 8)
    partial = g.eighths[part] if part else ""
    cells = [g.eighths[8]] * full + ([partial if partial.strip() else g.track] if part else [])
    cells += [g.track] * (width - len(cells))
    mark = -1
    if math.isfinite(target_mm):
        mark = min(width - 1, max(0, int(target_mm / 100.0 * width)))
    beyond = math.isfinite(position_mm) and not 0.0 <= position_mm <= 100.0
    low = beyond and position_mm < 0.0
    high = beyond and position_mm > 100.0
    out = Cells()
    for i, glyph in enumerate(cells):
        filled = glyph != g.track and glyph != " "
        if low and i == 0:
            out.add(g.beyond_low, p.beyond)
        elif high and i == width - 1:
            out.add(g.beyond_high, p.beyond)
        elif i == mark:
            _marked_cell(out, filled, p.target, p)
        else:
            out.add(glyph, p.position if filled else p.muted)
    return out.text()


def force_bar(force_n: float, desired_n: float, half: int, range_n: float, p: Palette) -> Text:
    """``2 half + 1`` cells: ``-range_n`` ... 0 ... ``+range_n``; the force fills from the
    centre in eighths of a cell (extension left, grasp right), the desired assistance's
    cell is marked, a force beyond the range ends in a red arrow."""
    g = p.glyphs
    n = eighths(abs(force_n) / range_n, half) if math.isfinite(force_n) and range_n > 0 else 0
    full, part = divmod(n, 8)
    # Per side, from the centre outward: (glyph, filled, grows toward the centre?)
    grow = [(g.eighths[8], True)] * full + ([(g.eighths[part], True)] if part else [])
    grow += [(" ", False)] * (half - len(grow))
    empty = [(" ", False)] * half
    right = grow if force_n > 0 else empty
    left = grow if force_n < 0 else empty
    mark = None
    if math.isfinite(desired_n) and range_n > 0:
        k = min(half - 1, int(abs(desired_n) / range_n * half))
        mark = ("right", k) if desired_n > 0 else ("left", k) if desired_n < 0 else None
    out = Cells()
    beyond = math.isfinite(force_n) and abs(force_n) > range_n
    for k in range(half - 1, -1, -1):  # the left side, outermost first
        glyph, filled = left[k]
        if beyond and force_n < 0 and k == half - 1:  # before a mark: never hidden
            out.add(g.beyond_low, p.beyond)
        elif mark == ("left", k):
            _marked_cell(out, filled, p.assist, p)
        elif filled and glyph != g.eighths[8] and not p.ascii:
            # A partial cell grows from its right edge: the left block of what is not
            # filled, in the background's colour, on the force's.
            out.add(g.eighths[8 - g.eighths.index(glyph)], f"{p.background} on {p.force}")
        else:
            out.add(glyph, p.force)
    out.add(g.centre, p.muted)
    for k in range(half):
        glyph, filled = right[k]
        if beyond and force_n > 0 and k == half - 1:
            out.add(g.beyond_high, p.beyond)
        elif mark == ("right", k):
            _marked_cell(out, filled, p.assist, p)
        else:
            out.add(glyph, p.force)
    return out.text()
