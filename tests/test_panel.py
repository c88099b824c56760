"""The finger panel's bars and the braille charts, from their definitions: a bar of
``w`` cells shows a value in eighths of a cell; a braille cell is U+2800 plus one bit a
dot (dots 1-3 and 7 down the left column, 4-6 and 8 down the right)."""

from __future__ import annotations

import numpy as np
import pytest

from amadeo_console.tui import bars, braille
from amadeo_console.tui.palette import ASCII, Palette, palette_for

P = palette_for()
EIGHTHS = " ▏▎▍▌▋▊▉█"


def styles(text) -> list[tuple[str, str]]:  # noqa: ANN001 - a rich Text
    """(character, its style) for every cell of ``text``."""
    out = [(ch, "") for ch in text.plain]
    for span in text.spans:
        for k in range(span.start, span.end):
            out[k] = (out[k][0], str(span.style))
    return out


@pytest.mark.parametrize(
    ("mm", "full", "part"),
    [(0.0, 0, 0), (50.0, 10, 0), (51.25, 10, 2), (100.0, 20, 0), (3.1, 0, 5)],
)
def test_a_position_fills_eighths_of_cells(mm: float, full: int, part: int) -> None:
    # 20 cells for 100 mm: 5 mm a cell, 0.625 mm an eighth; no target.
    text = bars.position_bar(mm, np.nan, 20, P).plain
    assert len(text) == 20
    assert text[:full] == "█" * full
    if part:
        assert text[full] == EIGHTHS[part]
    rest = text[full + (1 if part else 0) :]
    assert set(rest) <= {"·"}


def test_the_target_is_marked_in_its_cell_on_the_track_and_on_the_fill() -> None:
    on_track = styles(bars.position_bar(10.0, 62.0, 20, P))
    assert on_track[12][0] == "┃" and P.target in on_track[12][1]  # 62 mm: cell 12
    on_fill = styles(bars.position_bar(80.0, 30.0, 20, P))
    # Within the fill: a cell of the target's colour with the marker cut in.
    assert on_fill[6][0] == "┃" and on_fill[6][1] == f"{P.background} on {P.target}"
    assert [c for c, _ in on_fill].count("┃") == 1


def test_a_position_out_of_range_ends_in_an_arrow() -> None:
    assert bars.position_bar(104.0, 50.0, 20, P).plain.endswith("▶")
    assert bars.position_bar(-3.0, 50.0, 20, P).plain.startswith("◀")
    assert len(bars.position_bar(104.0, 50.0, 20, P).plain) == 20


def test_the_force_bar_is_centred_extension_left_grasp_right() -> None:
    half, rng = 8, 20.0  # 2.5 N a cell
    grasp = bars.force_bar(7.5, np.nan, half, rng, P).plain
    assert len(grasp) == 2 * half + 1 and grasp[half] == "│"
    assert grasp[half + 1 : half + 4] == "███" and grasp[:half].strip() == ""
    ext = styles(bars.force_bar(-8.75, np.nan, half, rng, P))
    # 3.5 cells to the left: three full cells next to the centre, half a cell beyond,
    # grown from its right edge (the left half in the background's colour).
    assert "".join(c for c, _ in ext[5:8]) == "███"
    assert ext[4] == ("▌", f"{P.background} on {P.force}")
    assert "".join(c for c, _ in ext[half + 1 :]).strip() == ""


def test_the_desired_assistance_is_marked_and_a_force_beyond_the_range_warned() -> None:
    text = styles(bars.force_bar(0.0, -6.0, 8, 20.0, P))
    assert text[8 - 1 - 2] == ("┃", f"bold {P.assist}")  # -6 N: the third cell left
    assert bars.force_bar(25.0, np.nan, 8, 20.0, P).plain.endswith("▶")
    assert bars.force_bar(-25.0, np.nan, 8, 20.0, P).plain.startswith("◀")


def test_monochrome_and_ascii_marks_are_glyphs() -> None:
    mono = Palette(mono=True)
    on_fill = styles(bars.position_bar(80.0, 30.0, 20, mono))
    assert on_fill[6] == ("┃", f"bold {mono.target}")
    plain = bars.position_bar(47.0, 80.0, 20, Palette(glyphs=ASCII)).plain
    assert plain.isascii() and plain.startswith("#########") and "|" in plain


def test_a_braille_line_sets_the_dots_it_passes_through() -> None:
    # 2 cells x 1 row: 4 pixel columns, 4 rows; a line from the top-left pixel to the
    # bottom-right one passes one row per column.
    t = np.array([0.0, 1.0, 2.0, 3.0])
    v = np.array([3.0, 2.0, 1.0, 0.0])  # y 0..3: row 0 is the top (3)
    [line] = braille.chart([braille.Series(t, v, "red")], 2, 1, (0.0, 3.0), (0.0, 3.0))
    # Cell 0: (row 0, col 0) dot 1 = 0x01, (row 1, col 1) dot 5 = 0x10.
    # Cell 1: (row 2, col 0) dot 3 = 0x04, (row 3, col 1) dot 8 = 0x80.
    assert line.plain == chr(0x2800 + 0x01 + 0x10) + chr(0x2800 + 0x04 + 0x80)


def test_a_jump_is_joined_by_the_dots_between() -> None:
    t = np.array([0.0, 1.0])
    v = np.array([3.0, 0.0])
    [line] = braille.chart([braille.Series(t, v, "red")], 1, 1, (0.0, 1.0), (0.0, 3.0))
    # Column 0 row 0; column 1 rows 1, 2, 3: dots 1, 5, 6, 8.
    assert line.plain == chr(0x2800 + 0x01 + 0x10 + 0x20 + 0x80)


def test_a_dotted_series_skips_every_other_column_and_the_later_series_wins() -> None:
    t = np.arange(8.0)
    flat = np.full(8, 0.0)
    [line] = braille.chart(
        [braille.Series(t, flat, "yellow", dotted=True), braille.Series(t[:2], flat[:2], "blue")],
        4, 1, (0.0, 7.0), (0.0, 3.0),
    )  # fmt: skip
    # Bottom row dots: 7 (left) = 0x40, 8 (right) = 0x80. Dotted: even columns only.
    assert line.plain == chr(0x2800 + 0x40 + 0x80) + chr(0x2800 + 0x40) * 3
    assert [str(s.style) for s in line.spans] == ["blue", "yellow"]


def test_values_outside_the_window_or_not_finite_draw_nothing() -> None:
    t = np.array([-5.0, 0.5, 9.0])
    v = np.array([1.0, np.nan, 1.0])
    lines = braille.chart([braille.Series(t, v, "red")], 3, 2, (0.0, 1.0), (0.0, 3.0))
    assert all(line.plain.strip() == "" for line in lines)


def test_an_ascii_bar_has_no_hole_where_a_cell_is_less_than_half_filled() -> None:
    # 47 mm on 20 cells: 9 cells and 3 eighths; in ASCII the partial cell is track.
    plain = bars.position_bar(47.0, np.nan, 20, Palette(glyphs=ASCII)).plain
    assert plain == "#" * 9 + "." * 11


def test_a_force_beyond_the_range_shows_its_arrow_over_the_assistance_mark() -> None:
    # The desired force at the limit (20 N) falls in the outermost cell, where a force
    # beyond the range has its arrow: the arrow, the warning, is what shows.
    assert bars.force_bar(25.0, 20.0, 8, 20.0, P).plain.endswith("▶")
    assert bars.force_bar(-25.0, -20.0, 8, 20.0, P).plain.startswith("◀")


def test_a_chart_with_no_room_or_no_span_is_blank() -> None:
    s = braille.Series(np.arange(3.0), np.arange(3.0), "red")
    assert [x.plain for x in braille.chart([s], 0, 2, (0.0, 2.0), (0.0, 2.0))] == ["", ""]
    assert [x.plain for x in braille.chart([s], 3, 1, (1.0, 1.0), (0.0, 2.0))] == ["   "]
    assert bars.force_bar(5.0, 1.0, 4, 0.0, P).plain == "    │   ▶"  # all of it beyond
