"""Tyromotion's tyroS data interface: its samples, its ROM answer and its commands.

What is public of it (the ``pyreiz/ctrl-tyromotion`` client and its mock) is the
contract here; where that is vague, the parsing is tolerant and says so:

* TCP, tyroS the server (port ``DEFAULT_PORT``), one client at a time; its data server
  starts only after the device's calibration.
* A sample, about 20 a second, one per line:
  ``<Amadeo>HH:MM:SS\\tp1\\t...\\tp5\\tf1\\t...\\tf5</Amadeo>\\r\\n``. Positions in
  -1 (the mechanical limit of flexion) ... 0 (that of extension), "au"; forces in N,
  negative toward flexion; fingers thumb ... little; decimal **commas**. The time field
  is not reliable and is not read (a sample without it, 10 values, is taken too). A
  record ends at its closing tag or at a line end, whichever comes first; a point is
  taken for a comma.
* Commands, ASCII, each ``<AmadeoCmd>...</AmadeoCmd>``: ``<targetPos>p1\\t...\\tp5
  </targetPos>`` (-1 ... 0, three decimals, decimal point), ``<velocity>v1\\t...\\tv5
  </velocity>`` (0 ... 0.2), ``<requestROM/>``, which tyroS answers with
  ``<AmadeoROM>`` and 10 values (the five fingers' extension limits, then their flexion
  limits), decimal commas. Position control only: no force command. The velocity's
  unit is not public: it is taken as au/s. Each command is sent with ``\\r\\n`` after
  it (a peer reading by tags skips it; one reading lines needs it).

Nothing here raises on bad input: a record that breaks a rule parses to a ``Reject``.
The host's mapping of au onto the slide's mm uses the ROM: the extension limit is 0 mm,
the flexion limit 100 mm, per finger (``Rom``).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

N_FINGERS = 5
DEFAULT_PORT = 61585
SAMPLE_RATE_HZ = 20.0
"""tyroS's rate, about."""
POSITION_RANGE_AU = (-1.0, 0.0)
POSITION_SLACK_AU = 0.01
"""A position this far beyond a mechanical limit is still taken (the sensor's noise at
the limit); farther is out of range."""
FORCE_RANGE_N = 100.0
"""A force beyond +-this is out of range (no finger pushes so; a sensor fault)."""
VELOCITY_MAX_AU_S = 0.2


def slowest_speed_mm_s() -> float:
    """``VELOCITY_MAX_AU_S`` in mm/s on a ROM spanning the whole mechanical range (1 au
    over 100 mm): the slowest any ROM gives, what an exercise must keep to."""
    return 100.0 * VELOCITY_MAX_AU_S


MAX_RECORD_CHARS = 4096
"""Text this long without a record's end is junk: it is dropped and counted."""
SAMPLE_OPEN, SAMPLE_CLOSE = "<Amadeo>", "</Amadeo>"
ROM_OPEN, ROM_CLOSE = "<AmadeoROM>", "</AmadeoROM>"
COMMAND_OPEN, COMMAND_CLOSE = "<AmadeoCmd>", "</AmadeoCmd>"
REQUEST_ROM = f"{COMMAND_OPEN}<requestROM/>{COMMAND_CLOSE}\r\n".encode("ascii")
_RECORD_END = re.compile(r"</Amadeo>|</AmadeoROM>|</AmadeoCmd>|\n")


class Reject(StrEnum):
    """Why a record was not taken."""

    MALFORMED = "malformed"
    """Not a sample, a ROM answer or a command: no such element, or not ASCII."""
    FIELDS = "fields"
    """The wrong number of values."""
    NUMBER = "number"
    """A value that is not a finite number."""
    POSITION_RANGE = "position_range"
    FORCE_RANGE = "force_range"
    ROM_RANGE = "rom_range"
    """ROM limits outside -1 ... 0, or a finger's flexion limit not below its extension
    limit by 0.05 au at least."""
    VELOCITY_RANGE = "velocity_range"
    TOO_LONG = "too_long"
    """``MAX_RECORD_CHARS`` without a record's end."""


@dataclass(frozen=True)
class Sample:
    """One tyroS sample: positions (au, -1 ... 0) and forces (N, - toward flexion)."""

    position_au: np.ndarray
    force_n: np.ndarray


@dataclass(frozen=True)
class Rom:
    """The ROM tyroS reports, au: per finger its extension limit (the larger, nearer 0)
    and its flexion limit. It maps au onto the slide's mm: extension limit 0 mm,
    flexion limit 100 mm."""

    extension_au: np.ndarray
    flexion_au: np.ndarray

    @property
    def span_au(self) -> np.ndarray:
        return self.extension_au - self.flexion_au

    def to_mm(self, position_au: np.ndarray) -> np.ndarray:
        return 100.0 * (self.extension_au - position_au) / self.span_au

    def to_au(self, position_mm: np.ndarray) -> np.ndarray:
        """mm to au, within -1 ... 0."""
        au = self.extension_au - np.asarray(position_mm) / 100.0 * self.span_au
        return np.clip(au, *POSITION_RANGE_AU)

    def velocity_au_s(self, velocity_cm_s: np.ndarray) -> np.ndarray:
        """cm/s to au/s, within 0 ... ``VELOCITY_MAX_AU_S``."""
        au_s = np.asarray(velocity_cm_s) * 10.0 / 100.0 * self.span_au
        return np.clip(au_s, 0.0, VELOCITY_MAX_AU_S)

    def to_json(self) -> dict[str, list[float]]:
        return {
            "extension_au": [round(float(x), 4) for x in self.extension_au],
            "flexion_au": [round(float(x), 4) for x in self.flexion_au],
        }


FULL_ROM = Rom(np.zeros(N_FINGERS), np.full(N_FINGERS, -1.0))
"""The whole mechanical range: 0 au is 0 mm, -1 au 100 mm."""


@dataclass(frozen=True)
class Target:
    """``<targetPos>``: where the slides go, au."""

    position_au: np.ndarray


@dataclass(frozen=True)
class Velocity:
    """``<velocity>``: how fast they go there, au/s."""

    velocity_au_s: np.ndarray


@dataclass(frozen=True)
class RequestRom:
    """``<requestROM/>``."""


Record = Sample | Rom | Target | Velocity | RequestRom


# -- framing ------------------------------------------------------------------------------


class Framer:
    """Splits a TCP stream into records: each ends at a closing tag or a line end. A
    partial record waits for its rest (``partial`` says one is waiting); text too long
    to be a record is dropped (``Reject.TOO_LONG``)."""

    def __init__(self) -> None:
        self._buffer = ""

    @property
    def partial(self) -> bool:
        return bool(self._buffer.strip())

    def feed(self, data: bytes) -> list[str | Reject]:
        """The whole records ``data`` completes (stripped, empty ones left out)."""
        self._buffer += data.decode("latin-1")  # one char per byte: checked as ASCII later
        out: list[str | Reject] = []
        start = 0
        for m in _RECORD_END.finditer(self._buffer):
            text = self._buffer[start : m.end()].strip()
            start = m.end()
            if text:
                out.append(text if len(text) <= MAX_RECORD_CHARS else Reject.TOO_LONG)
        self._buffer = self._buffer[start:]
        if len(self._buffer) > MAX_RECORD_CHARS:
            self._buffer = ""
            out.append(Reject.TOO_LONG)
        return out


# -- parsing ------------------------------------------------------------------------------


def _numbers(text: str, count: int) -> np.ndarray | Reject:
    """``count`` tab-separated numbers (decimal comma or point), or why not."""
    parts = [p.strip() for p in text.strip().split("\t")]
    if len(parts) != count:
        parts = text.split()  # tolerant: other white space between the values
    if len(parts) != count:
        return Reject.FIELDS
    values = []
    for part in parts:
        try:
            value = float(part.replace(",", "."))
        except ValueError:
            return Reject.NUMBER
        if not math.isfinite(value):
            return Reject.NUMBER
        values.append(value)
    return np.array(values)


def _inner(text: str, open_tag: str, close_tag: str) -> str | None:
    if text.startswith(open_tag) and text.endswith(close_tag):
        return text[len(open_tag) : len(text) - len(close_tag)]
    return None


def _positions_ok(values: np.ndarray) -> bool:
    lo, hi = POSITION_RANGE_AU
    return bool(np.all((values >= lo - POSITION_SLACK_AU) & (values <= hi + POSITION_SLACK_AU)))


def parse_record(text: str) -> Record | Reject:
    """One record (as ``Framer`` gives it): a sample, a ROM answer, a command, or why
    it is none of them."""
    if not text.isascii():
        return Reject.MALFORMED
    inner = _inner(text, SAMPLE_OPEN, SAMPLE_CLOSE)
    if inner is not None:
        fields = inner.split("\t")
        if len(fields) == 2 * N_FINGERS + 1:
            inner = "\t".join(fields[1:])  # the time field: not reliable, not read
        values = _numbers(inner, 2 * N_FINGERS)
        if isinstance(values, Reject):
            return values
        position, force = values[:N_FINGERS], values[N_FINGERS:]
        if not _positions_ok(position):
            return Reject.POSITION_RANGE
        if np.any(np.abs(force) > FORCE_RANGE_N):
            return Reject.FORCE_RANGE
        return Sample(np.clip(position, *POSITION_RANGE_AU), force)
    inner = _inner(text, ROM_OPEN, ROM_CLOSE)
    if inner is not None:
        values = _numbers(inner, 2 * N_FINGERS)
        if isinstance(values, Reject):
            return values
        rom = Rom(values[:N_FINGERS], values[N_FINGERS:])
        lo, hi = POSITION_RANGE_AU
        if np.any(values < lo) or np.any(values > hi) or np.any(rom.span_au < 0.05):
            return Reject.ROM_RANGE
        return rom
    inner = _inner(text, COMMAND_OPEN, COMMAND_CLOSE)
    if inner is not None:
        return _parse_command(inner.strip())
    return Reject.MALFORMED


def _parse_command(inner: str) -> Record | Reject:
    if inner.replace(" ", "") == "<requestROM/>":
        return RequestRom()
    body = _inner(inner, "<targetPos>", "</targetPos>")
    if body is not None:
        values = _numbers(body, N_FINGERS)
        if isinstance(values, Reject):
            return values
        if not _positions_ok(values):
            return Reject.POSITION_RANGE
        return Target(np.clip(values, *POSITION_RANGE_AU))
    body = _inner(inner, "<velocity>", "</velocity>")
    if body is not None:
        values = _numbers(body, N_FINGERS)
        if isinstance(values, Reject):
            return values
        if np.any(values < 0.0) or np.any(values > VELOCITY_MAX_AU_S + 1e-9):
            return Reject.VELOCITY_RANGE
        return Velocity(values)
    return Reject.MALFORMED


# -- writing ------------------------------------------------------------------------------


def _comma(values: np.ndarray, decimals: int) -> str:
    return "\t".join(f"{v:.{decimals}f}".replace(".", ",") for v in values)


def format_target(position_au: np.ndarray) -> bytes:
    values = "\t".join(f"{v:.3f}" for v in np.clip(position_au, *POSITION_RANGE_AU))
    return f"{COMMAND_OPEN}<targetPos>{values}</targetPos>{COMMAND_CLOSE}\r\n".encode("ascii")


def format_velocity(velocity_au_s: np.ndarray) -> bytes:
    values = "\t".join(f"{v:.3f}" for v in np.clip(velocity_au_s, 0.0, VELOCITY_MAX_AU_S))
    return f"{COMMAND_OPEN}<velocity>{values}</velocity>{COMMAND_CLOSE}\r\n".encode("ascii")


def format_sample(clock: str, position_au: np.ndarray, force_n: np.ndarray) -> bytes:
    """A sample line as tyroS writes it: ``clock`` (HH:MM:SS), decimal commas."""
    values = f"{_comma(position_au, 4)}\t{_comma(force_n, 2)}"
    return f"{SAMPLE_OPEN}{clock}\t{values}{SAMPLE_CLOSE}\r\n".encode("ascii")


def format_rom(rom: Rom) -> bytes:
    values = f"{_comma(rom.extension_au, 4)}\t{_comma(rom.flexion_au, 4)}"
    return f"{ROM_OPEN}{values}{ROM_CLOSE}\r\n".encode("ascii")
