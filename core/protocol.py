"""Amadeo host link, protocol version 1: modes, flags, status bits, the two messages and
their byte codec.

``../shared/protocol.md`` is the contract (the device's LabVIEW VI is built to it): the
messages carry exactly its fields and units, the codec its layout (big-endian, fixed
size, CRC-32) and every validation rule. A datagram that breaks a rule decodes to a
``Reject`` reason instead of a message; nothing here raises on bad input.
"""

from __future__ import annotations

import math
import socket
import struct
import zlib
from dataclasses import dataclass
from enum import IntEnum, StrEnum
from typing import Any

import numpy as np

N_FINGERS = 5
FINGERS = ("thumb", "index", "middle", "ring", "little")

POSITION_MIN_MM = 0.0
POSITION_MAX_MM = 100.0
VELOCITY_MAX_CM_S = 10.0
FORCE_LIMIT_N = 40.0
MEASURED_POSITION_RANGE_MM = (-5.0, 105.0)
DEFAULT_PERIOD_S = 0.010
PERIOD_RANGE_S = (0.001, 0.050)
OWNERSHIP_LAPSE_S = 1.0
"""A device's ownership lapses this long after its owner's last valid command, s."""


class Mode(IntEnum):
    IDLE = 0
    PASSIVE = 1
    ACTIVE = 2


class Flag(IntEnum):
    STOP = 1 << 0
    RESET = 1 << 1


class Status(IntEnum):
    SAFE = 1 << 0
    STOPPED = 1 << 1
    FAULT = 1 << 2


END_STOP_SHIFT = 3  # bits 3..7: finger 1..5 at an end stop


def _within(values: list[float], lo: float, hi: float) -> bool:
    """Every value within [lo, hi] (a NaN compares false, so it is not)."""
    return all(lo <= x <= hi for x in values)


def end_stop_bits(at_stop: np.ndarray) -> int:
    """Status bits 3-7 from a boolean array of five fingers."""
    weights = 1 << (END_STOP_SHIFT + np.arange(N_FINGERS))
    return int(np.sum(weights[np.asarray(at_stop, dtype=bool)]))


@dataclass(frozen=True)
class Command:
    """COMMAND, host -> device. Arrays have shape (5,): thumb .. little.

    Only ``core.safety.SafetyStage`` builds the commands a session sends; building
    one by hand with values outside the protocol's ranges raises ValueError.
    """

    seq: int
    ack: int
    mode: Mode
    flags: int
    position_setpoint: np.ndarray  # mm, 0..100
    velocity_setpoint: np.ndarray  # cm/s, 0..10

    def __post_init__(self) -> None:
        p, v = self.position_setpoint, self.velocity_setpoint
        if p.shape != (N_FINGERS,) or v.shape != (N_FINGERS,):
            raise ValueError("setpoints need five values")
        if not _within(p.tolist(), POSITION_MIN_MM, POSITION_MAX_MM):
            raise ValueError("position setpoint not finite or outside 0..100 mm")
        if not _within(v.tolist(), 0.0, VELOCITY_MAX_CM_S):
            raise ValueError("velocity setpoint not finite or outside 0..10 cm/s")
        if self.flags & ~(Flag.STOP | Flag.RESET):
            raise ValueError("undefined flag bits set")
        if not Mode.IDLE <= self.mode <= Mode.ACTIVE:
            raise ValueError("mode must be 0 IDLE, 1 PASSIVE or 2 ACTIVE")

    @property
    def stop(self) -> bool:
        return bool(self.flags & Flag.STOP)

    @property
    def reset(self) -> bool:
        return bool(self.flags & Flag.RESET)


@dataclass(frozen=True)
class State:
    """STATE, device -> host. Arrays have shape (5,): thumb .. little."""

    seq: int
    ack: int
    device_time_us: int
    status: int
    mode: Mode
    position: np.ndarray  # mm
    force: np.ndarray  # N, + = grasping

    @property
    def safe(self) -> bool:
        return bool(self.status & Status.SAFE)

    @property
    def stopped(self) -> bool:
        return bool(self.status & Status.STOPPED)

    @property
    def at_end_stop(self) -> np.ndarray:
        return (self.status >> (END_STOP_SHIFT + np.arange(N_FINGERS))) & 1 == 1


# -- the codec -------------------------------------------------------------------------

COMMAND_MAGIC = b"AMC1"
STATE_MAGIC = b"AMS1"
COMMAND_STRUCT = struct.Struct(">4sIIBBH5d5dI")
STATE_STRUCT = struct.Struct(">4sIIQHBB5d5dI")
COMMAND_SIZE = COMMAND_STRUCT.size  # 100
STATE_SIZE = STATE_STRUCT.size  # 108
_COMMAND_BODY = struct.Struct(">4sIIBBH5d5d")
_STATE_BODY = struct.Struct(">4sIIQHBB5d5d")
_CRC = struct.Struct(">I")
SEQ_MODULUS = 1 << 32
_FLAG_BITS = int(Flag.STOP) | int(Flag.RESET)
_STATUS_BITS = 0xFF  # bits 0-7 are defined, 8-15 reserved
assert COMMAND_SIZE == 100 and STATE_SIZE == 108


class Reject(StrEnum):
    """Why a datagram was not applied; every reason is counted."""

    LENGTH = "length"
    MAGIC = "magic"
    CRC = "crc"
    RESERVED = "reserved"
    MODE = "mode"
    NOT_FINITE = "not_finite"
    RANGE = "range"
    DUPLICATE = "duplicate"
    LATE = "late"
    FOREIGN = "foreign"
    """From an address that is not the device (host side) or not the owner (device side)."""


def local_address_for(host: str, port: int) -> str:
    """The local IPv4 address the kernel sends from to reach ``host:port`` (no packet is
    sent). Sockets bind to it, never to every interface: a host talking to a loopback
    device listens on loopback only. Raises OSError when there is no route."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.connect((host, port))
        return probe.getsockname()[0]
    finally:
        probe.close()


def next_seq(seq: int) -> int:
    """The sequence number after ``seq``: +1, wrapping mod 2**32."""
    return (seq + 1) % SEQ_MODULUS


def seq_newer(a: int, b: int) -> bool:
    """Is ``a`` newer than ``b`` as 32-bit serial numbers (RFC 1982)?"""
    d = (a - b) % SEQ_MODULUS
    return 0 < d < (1 << 31)


def seq_diff(a: int, b: int) -> int:
    """How many steps ``a`` is after ``b`` (negative if before), as serial numbers."""
    d = (a - b) % SEQ_MODULUS
    return d - SEQ_MODULUS if d >= (1 << 31) else d


class SeqFilter:
    """Accepts only sequence numbers newer than the newest accepted one."""

    def __init__(self) -> None:
        self.newest: int | None = None

    def check(self, seq: int) -> Reject | None:
        """None (accepted, and now the newest) or why not: a duplicate or a late one."""
        newest = self.newest
        if newest is not None and not seq_newer(seq, newest):
            return Reject.DUPLICATE if seq == newest else Reject.LATE
        self.newest = seq
        return None


def _with_crc(body: bytes) -> bytes:
    return body + _CRC.pack(zlib.crc32(body))


def _crc_ok(data: bytes, size: int) -> bool:
    return zlib.crc32(data[: size - 4]) == _CRC.unpack_from(data, size - 4)[0]


def encode_command(command: Command) -> bytes:
    p, v = command.position_setpoint, command.velocity_setpoint
    body = _COMMAND_BODY.pack(
        COMMAND_MAGIC,
        command.seq % SEQ_MODULUS,
        command.ack % SEQ_MODULUS,
        int(command.mode),
        command.flags,
        0,
        *p.tolist(),
        *v.tolist(),
    )
    return _with_crc(body)


def _framed(data: bytes, magic: bytes, body: struct.Struct) -> tuple[Any, ...] | Reject:
    """The first three rules, the same for both messages (length, magic, CRC), then the
    body's fields."""
    size = body.size + _CRC.size
    if len(data) != size:
        return Reject.LENGTH
    if data[:4] != magic:
        return Reject.MAGIC
    if not _crc_ok(data, size):
        return Reject.CRC
    return body.unpack_from(data)


def decode_command(data: bytes) -> Command | Reject:
    """A COMMAND, or the first rule it breaks (in the order of ``protocol.md``)."""
    fields = _framed(data, COMMAND_MAGIC, _COMMAND_BODY)
    if isinstance(fields, Reject):
        return fields
    _, seq, ack, mode, flags, reserved = fields[:6]
    if reserved or flags & ~_FLAG_BITS:
        return Reject.RESERVED
    if mode > Mode.ACTIVE:
        return Reject.MODE
    p, v = fields[6:11], fields[11:16]
    if not all(map(math.isfinite, fields[6:16])):
        return Reject.NOT_FINITE
    if not (_within(p, POSITION_MIN_MM, POSITION_MAX_MM) and _within(v, 0.0, VELOCITY_MAX_CM_S)):
        return Reject.RANGE
    return Command(
        seq=seq,
        ack=ack,
        mode=Mode(mode),
        flags=flags,
        position_setpoint=np.array(p),
        velocity_setpoint=np.array(v),
    )


def encode_state(state: State) -> bytes:
    body = _STATE_BODY.pack(
        STATE_MAGIC,
        state.seq % SEQ_MODULUS,
        state.ack % SEQ_MODULUS,
        state.device_time_us,
        state.status,
        int(state.mode),
        0,
        *state.position.tolist(),
        *state.force.tolist(),
    )
    return _with_crc(body)


def decode_state(data: bytes) -> State | Reject:
    """A STATE, or the first rule it breaks (in the order of ``protocol.md``)."""
    fields = _framed(data, STATE_MAGIC, _STATE_BODY)
    if isinstance(fields, Reject):
        return fields
    _, seq, ack, time_us, status, mode, reserved = fields[:7]
    if reserved or status & ~_STATUS_BITS:
        return Reject.RESERVED
    if mode > Mode.ACTIVE:
        return Reject.MODE
    x, f = fields[7:12], fields[12:17]
    if not all(map(math.isfinite, fields[7:17])):
        return Reject.NOT_FINITE
    lo, hi = MEASURED_POSITION_RANGE_MM
    if not (_within(x, lo, hi) and _within(f, -FORCE_LIMIT_N, FORCE_LIMIT_N)):
        return Reject.RANGE
    return State(
        seq=seq,
        ack=ack,
        device_time_us=time_us,
        status=status,
        mode=Mode(mode),
        position=np.array(x),
        force=np.array(f),
    )
