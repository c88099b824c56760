"""The console's colours and glyphs, by meaning: one theme for a dark terminal, read
in truecolor, in 256 colours over SSH and in monochrome (``NO_COLOR``: Textual turns it
grey, so every mark is also told apart by its glyph or its dots), and a glyph set for
terminals without UTF-8 (``--ascii``).

Every colour keeps a contrast of at least 4.5:1 (WCAG AA) against the background it
is drawn on; ``tests/test_contrast.py`` checks the snapshots' SVGs for it."""

from __future__ import annotations

from dataclasses import dataclass

BACKGROUND = "#121212"
"""Textual's dark theme's background: what the panels are drawn on."""


@dataclass(frozen=True)
class Glyphs:
    """The characters the panels draw with."""

    eighths: tuple[str, ...]
    """A cell filled from the left by 0/8 ... 8/8 (``eighths[8]`` is a full cell)."""
    track: str
    """An empty cell of a bar."""
    centre: str
    """The force bar's zero."""
    marker: str
    """A target or a desired force on a bar, where it cannot be a colour alone."""
    knob_fill: str
    knob_track: str
    knob_handle: str
    beyond_low: str
    beyond_high: str
    """A value beyond the bar's range, at its end."""
    braille: bool
    """The charts in braille (2 x 4 dots a cell); else one mark a cell."""
    border: str
    """The panels' border type (Textual's)."""


UNICODE = Glyphs(
    eighths=(" ", "▏", "▎", "▍", "▌", "▋", "▊", "▉", "█"),
    track="·",
    centre="│",
    marker="┃",
    knob_fill="━",
    knob_track="─",
    knob_handle="●",
    beyond_low="◀",
    beyond_high="▶",
    braille=True,
    border="round",
)
ASCII = Glyphs(
    eighths=(" ", " ", " ", " ", "#", "#", "#", "#", "#"),
    track=".",
    centre="|",
    marker="|",
    knob_fill="=",
    knob_track="-",
    knob_handle="O",
    beyond_low="<",
    beyond_high=">",
    braille=False,
    border="ascii",
)


@dataclass(frozen=True)
class Palette:
    """Colours by meaning, and the glyphs."""

    glyphs: Glyphs = UNICODE
    mono: bool = False
    """Monochrome (``NO_COLOR``): marks are glyphs, never a background colour alone."""
    position: str = "#4fc3f7"
    target: str = "#ffd54f"
    force: str = "#81c784"
    assist: str = "#f48fb1"
    beyond: str = "#ff6e6e"
    """A value out of its bar's or chart's range."""
    knob: str = "#ce93d8"
    text: str = "#e0e0e0"
    muted: str = "#9e9e9e"
    """Labels and axes: 6.9:1 on the background."""
    on_bar: str = "#bdbdbd"
    """Dim text on the header and status bars (7.4:1 on their #2b2b3a; 7.0:1 as 256
    colours show them)."""
    background: str = BACKGROUND

    @property
    def ascii(self) -> bool:
        return self.glyphs is ASCII


def palette_for(*, ascii_only: bool = False, mono: bool = False) -> Palette:
    return Palette(glyphs=ASCII if ascii_only else UNICODE, mono=mono)
