"""Every text in every snapshot is readable: its colour against the background it is
drawn on has a contrast of at least 4.5:1, WCAG 2's level AA for normal text. Read
from the SVGs the snapshot tests write (Textual's: a ``<rect fill>`` behind each run of
cells, a ``<text class>`` over it, the classes' fills in the ``<style>``)."""

from __future__ import annotations

import html
import re
from pathlib import Path

import pytest

from tests.conftest import ROOT

SNAPSHOTS = sorted((ROOT / "tests" / "__snapshots__").rglob("*.svg"))
AA = 4.5

CLASS_FILL = re.compile(r"\.(terminal-r\d+) \{ fill: (#[0-9a-fA-F]{6})")
RECT = re.compile(
    r'<rect fill="(#[0-9a-fA-F]{6})" x="([\d.]+)" y="([\d.]+)" width="([\d.]+)" '
    r'height="([\d.]+)" shape-rendering="crispEdges"/>'
)
TEXT = re.compile(
    r'<text class="(terminal-r\d+)" x="([\d.]+)" y="([\d.]+)" textLength="([\d.]+)"[^>]*>'
    r"([^<]*)</text>"
)


def luminance(colour: str) -> float:
    """WCAG 2's relative luminance of an sRGB colour ``#rrggbb``."""

    def linear(c: float) -> float:
        return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4

    r, g, b = (int(colour[i : i + 2], 16) / 255 for i in (1, 3, 5))
    return 0.2126 * linear(r) + 0.7152 * linear(g) + 0.0722 * linear(b)


def contrast(a: str, b: str) -> float:
    hi, lo = sorted((luminance(a), luminance(b)), reverse=True)
    return (hi + 0.05) / (lo + 0.05)


def runs(svg: str) -> list[tuple[str, str, str]]:
    """Each text run with something to read: (its text, its colour, the background's)."""
    fills = dict(CLASS_FILL.findall(svg))
    rects = [
        (fill, float(x), float(y), float(w), float(h)) for fill, x, y, w, h in RECT.findall(svg)
    ]
    out = []
    for cls, x, y, _, body in TEXT.findall(svg):
        text = html.unescape(body).replace("\xa0", " ")
        if not text.strip() or cls not in fills:
            continue
        tx, ty = float(x), float(y)
        under = [
            fill
            for fill, rx, ry, rw, rh in rects
            if rx - 0.5 <= tx < rx + rw - 0.5 and ry <= ty <= ry + rh
        ]
        assert under, f"no background under {text!r} at {tx}, {ty}"
        out.append((text, fills[cls], under[-1]))
    return out


def test_the_formula_gives_wcag_s_known_ratios() -> None:
    assert contrast("#ffffff", "#000000") == pytest.approx(21.0)
    assert contrast("#777777", "#ffffff") == pytest.approx(4.48, abs=0.01)
    assert contrast("#000000", "#000000") == pytest.approx(1.0)


def test_the_check_finds_a_low_contrast_run() -> None:
    svg = (
        "<style>.terminal-r1 { fill: #444444 }</style>"
        '<rect fill="#121212" x="0" y="0" width="20" height="24" shape-rendering="crispEdges"/>'
        '<text class="terminal-r1" x="0" y="20" textLength="20">hi</text>'
    )
    [(text, fg, bg)] = runs(svg)
    assert (text, fg, bg) == ("hi", "#444444", "#121212") and contrast(fg, bg) < AA


def in_256(colour: str) -> str:
    """The colour a 256-colour terminal shows for ``colour`` (Rich's nearest, as
    Textual's driver sends it there): over SSH a terminal may take no more."""
    from rich.color import Color, ColorSystem

    return Color.parse(colour).downgrade(ColorSystem.EIGHT_BIT).get_truecolor().hex


@pytest.mark.parametrize("colours", ["truecolor", "256"])
@pytest.mark.parametrize("svg", SNAPSHOTS, ids=[p.stem for p in SNAPSHOTS])
def test_every_text_in_a_snapshot_has_aa_contrast(svg: Path, colours: str) -> None:
    found = runs(svg.read_text())
    assert found, "no text read: the SVG's layout changed"
    if colours == "256":
        found = [(text, in_256(fg), in_256(bg)) for text, fg, bg in found]
    low = sorted(
        {(round(contrast(fg, bg), 2), fg, bg, text.strip()[:30]) for text, fg, bg in found}
    )
    low = [x for x in low if x[0] < AA]
    assert not low, f"{len(low)} runs below {AA}:1, e.g. {low[:8]}"


def test_the_meanings_stay_apart_in_256_colours() -> None:
    from amadeo_console.tui.palette import palette_for

    p = palette_for()
    meanings = ("position", "target", "force", "assist", "beyond", "knob", "text", "muted")
    shown = {name: in_256(getattr(p, name)) for name in meanings}
    assert len(set(shown.values())) == len(meanings), shown
