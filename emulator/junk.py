"""Bad datagrams of known reasons, for firing at either side of the link.

Each generator returns the datagrams and how many of each ``Reject`` reason the
receiver must count. The reason is known by construction (how each datagram was
broken), never by asking the decoder; where the fault lies past the CRC, the CRC is
recomputed so that the fault itself is what the receiver has to find. The "late" ones
are valid datagrams 2**30 behind any sequence number a session reaches, asking for a
protective stop (COMMAND) or claiming STOPPED (STATE): applying one would show.
"""

from __future__ import annotations

import random
import struct
import zlib
from collections import Counter
from collections.abc import Callable

from amadeo_console.core.protocol import COMMAND_STRUCT, STATE_STRUCT, Reject

Maker = Callable[[], bytes]


def junk_commands(n: int, rng: random.Random) -> tuple[list[bytes], Counter[str]]:
    """n bad COMMAND datagrams of known reasons (valid CRC where the fault is past it)."""
    p = [50.0] * 5
    v = [5.0] * 5

    def body(
        mode: int = 2,
        flags: int = 0,
        reserved: int = 0,
        pos: list[float] = p,
        vel: list[float] = v,
        seq: int | None = None,
    ) -> bytes:
        seq = rng.randrange(1 << 32) if seq is None else seq
        packed = COMMAND_STRUCT.pack(b"AMC1", seq, 0, mode, flags, reserved, *pos, *vel, 0)
        return packed[:96] + struct.pack(">I", zlib.crc32(packed[:96]))

    def with_value(kind: str) -> bytes:
        slot = rng.randrange(10)
        values = p + v
        values[slot] = {
            "nan": float("nan"),
            "inf": rng.choice([float("inf"), -float("inf")]),
            "range": rng.choice([-0.5, 100.5]) if slot < 5 else rng.choice([-0.5, 10.5]),
        }[kind]
        return body(pos=values[:5], vel=values[5:])

    makers = {
        Reject.LENGTH: lambda: truncate_or_extend(body(), rng),
        Reject.MAGIC: lambda: rng.choice([b"AMS1", b"AMC2", b"XXXX"]) + body()[4:],
        Reject.CRC: lambda: flip(body(), rng, first=4),
        Reject.RESERVED: lambda: rng.choice(
            [body(reserved=rng.randrange(1, 1 << 16)), body(flags=rng.randrange(4, 256))]
        ),
        Reject.MODE: lambda: body(mode=rng.randrange(3, 256)),
        Reject.NOT_FINITE: lambda: with_value(rng.choice(["nan", "inf"])),
        Reject.RANGE: lambda: with_value("range"),
        # Valid but 2**30 behind any seq this session uses: older, never applied.
        Reject.LATE: lambda: body(seq=(1 << 32) - (1 << 30) + rng.randrange(1000), flags=1),
    }
    return build_junk(n, rng, makers)


def junk_states(n: int, rng: random.Random) -> tuple[list[bytes], Counter[str]]:
    """n bad STATE datagrams of known reasons (valid CRC where the fault is past it)."""
    x = [20.0] * 5
    f = [1.0] * 5

    def body(
        mode: int = 2,
        status: int = 0,
        reserved: int = 0,
        pos: list[float] = x,
        frc: list[float] = f,
        seq: int | None = None,
    ) -> bytes:
        seq = rng.randrange(1 << 32) if seq is None else seq
        packed = STATE_STRUCT.pack(b"AMS1", seq, 0, 0, status, mode, reserved, *pos, *frc, 0)
        return packed[:104] + struct.pack(">I", zlib.crc32(packed[:104]))

    def with_value(kind: str) -> bytes:
        slot = rng.randrange(10)
        values = x + f
        values[slot] = {
            "nan": float("nan"),
            "inf": rng.choice([float("inf"), -float("inf")]),
            "range": rng.choice([-5.5, 105.5]) if slot < 5 else rng.choice([-40.5, 40.5]),
        }[kind]
        return body(pos=values[:5], frc=values[5:])

    makers = {
        Reject.LENGTH: lambda: truncate_or_extend(body(), rng),
        Reject.MAGIC: lambda: rng.choice([b"AMC1", b"AMS2", b"\0\0\0\0"]) + body()[4:],
        Reject.CRC: lambda: flip(body(), rng, first=4),
        Reject.RESERVED: lambda: rng.choice(
            [body(reserved=rng.randrange(1, 256)), body(status=rng.randrange(1, 256) << 8)]
        ),
        Reject.MODE: lambda: body(mode=rng.randrange(3, 256)),
        Reject.NOT_FINITE: lambda: with_value(rng.choice(["nan", "inf"])),
        Reject.RANGE: lambda: with_value("range"),
        Reject.LATE: lambda: body(seq=(1 << 32) - (1 << 30) + rng.randrange(1000), status=2),
    }
    return build_junk(n, rng, makers)


def truncate_or_extend(data: bytes, rng: random.Random) -> bytes:
    """Any shorter length (empty included) or one byte too many."""
    return data[: rng.randrange(len(data))] if rng.random() < 0.9 else data + b"\0"


def flip(data: bytes, rng: random.Random, first: int) -> bytes:
    """One bit flipped at or after byte ``first`` (past the magic: a CRC mismatch)."""
    i = rng.randrange(first * 8, len(data) * 8)
    out = bytearray(data)
    out[i // 8] ^= 1 << (i % 8)
    return bytes(out)


def build_junk(
    n: int, rng: random.Random, makers: dict[Reject, Maker]
) -> tuple[list[bytes], Counter[str]]:
    reasons = list(makers)
    out, expected = [], Counter[str]()
    for _ in range(n):
        reason = rng.choice(reasons)
        out.append(makers[reason]())
        expected[reason] += 1
    return out, expected
