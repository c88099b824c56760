"""The wire codec against ``shared/protocol.md``: layout, round trip, every reject reason,
serial-number arithmetic and the sequence filter.

Reference datagrams are built here with ``struct`` and ``zlib`` from the contract's table,
independently of ``core.protocol``, so a layout mistake in the codec cannot hide behind a
shared helper. Where a rule is checked after the CRC, the CRC is recomputed over the bad
fields so that the datagram reaches that rule.
"""

from __future__ import annotations

import math
import struct
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from amadeo_console.core.protocol import (
    COMMAND_SIZE,
    COMMAND_STRUCT,
    STATE_SIZE,
    STATE_STRUCT,
    Command,
    Mode,
    Reject,
    SeqFilter,
    State,
    decode_command,
    decode_state,
    encode_command,
    encode_state,
    next_seq,
    seq_diff,
    seq_newer,
)

M = 2**32
HALF = 2**31

# The contract's layouts, written out here rather than imported.
CMD_FMT = ">4sIIBBH5d5dI"
STATE_FMT = ">4sIIQHBB5d5dI"
CMD_CRC_AT = 96
STATE_CRC_AT = 104
CMD_FLOAT_AT = 16  # 10 doubles: 5 position setpoints, then 5 velocity setpoints
STATE_FLOAT_AT = 24  # 10 doubles: 5 positions, then 5 forces

SETTINGS = settings(
    max_examples=200,
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)

# Distinct values per field and finger, so a swapped or shifted field shows.
CMD_POS = (10.0, 30.0, 50.0, 70.0, 90.0)
CMD_VEL = (1.0, 2.5, 4.0, 6.5, 9.0)
ST_POS = (-2.0, 25.0, 50.0, 75.0, 102.0)
ST_FORCE = (-30.0, -5.5, 0.0, 5.5, 30.0)


# -- independent reference builders -------------------------------------------------------


def refresh_crc(data: bytes | bytearray) -> bytes:
    """``data`` with its trailing CRC-32 recomputed over everything before it."""
    body = bytes(data[:-4])
    return body + zlib.crc32(body).to_bytes(4, "big")


def raw_command(
    *,
    magic: bytes = b"AMC1",
    seq: int = 0x01020304,
    ack: int = 0xA0B0C0D0,
    mode: int = 1,
    flags: int = 0,
    reserved: int = 0,
    pos: tuple[float, ...] = CMD_POS,
    vel: tuple[float, ...] = CMD_VEL,
) -> bytes:
    unsigned = struct.pack(CMD_FMT, magic, seq, ack, mode, flags, reserved, *pos, *vel, 0)
    crc = zlib.crc32(unsigned[:CMD_CRC_AT])
    return struct.pack(CMD_FMT, magic, seq, ack, mode, flags, reserved, *pos, *vel, crc)


def raw_state(
    *,
    magic: bytes = b"AMS1",
    seq: int = 0x11223344,
    ack: int = 0x55667788,
    time_us: int = 0x0102030405060708,
    status: int = 0,
    mode: int = 2,
    reserved: int = 0,
    pos: tuple[float, ...] = ST_POS,
    force: tuple[float, ...] = ST_FORCE,
) -> bytes:
    fields = (magic, seq, ack, time_us, status, mode, reserved, *pos, *force)
    unsigned = struct.pack(STATE_FMT, *fields, 0)
    crc = zlib.crc32(unsigned[:STATE_CRC_AT])
    return struct.pack(STATE_FMT, *fields, crc)


def with_slot(data: bytes, float_at: int, slot: int, raw8: bytes) -> bytes:
    """Replace float ``slot`` (0..9) by 8 raw bytes and recompute the CRC."""
    assert len(raw8) == 8 and 0 <= slot < 10
    buf = bytearray(data)
    off = float_at + 8 * slot
    buf[off : off + 8] = raw8
    return refresh_crc(buf)


def f64(x: float) -> bytes:
    return struct.pack(">d", x)


def bits(x: float) -> bytes:
    return x.to_bytes(8, "big") if isinstance(x, int) else f64(x)


def assert_command_equal(a: Command, b: Command) -> None:
    assert (a.seq, a.ack, a.flags) == (b.seq, b.ack, b.flags)
    assert a.mode == b.mode and isinstance(a.mode, Mode) and isinstance(b.mode, Mode)
    for x, y in (
        (a.position_setpoint, b.position_setpoint),
        (a.velocity_setpoint, b.velocity_setpoint),
    ):
        assert x.shape == y.shape == (5,)
        assert np.array_equal(x, y)
        # bit for bit, so -0.0 and the last ulp survive too
        assert np.asarray(x, dtype=">f8").tobytes() == np.asarray(y, dtype=">f8").tobytes()


def assert_state_equal(a: State, b: State) -> None:
    assert (a.seq, a.ack, a.device_time_us, a.status) == (b.seq, b.ack, b.device_time_us, b.status)
    assert a.mode == b.mode and isinstance(a.mode, Mode) and isinstance(b.mode, Mode)
    for x, y in ((a.position, b.position), (a.force, b.force)):
        assert x.shape == y.shape == (5,)
        assert np.array_equal(x, y)
        assert np.asarray(x, dtype=">f8").tobytes() == np.asarray(y, dtype=">f8").tobytes()


# -- strategies ---------------------------------------------------------------------------

EDGE_SEQS = [0, 1, 2, HALF - 1, HALF, HALF + 1, M - 2, M - 1]
seqs = st.one_of(st.sampled_from(EDGE_SEQS), st.integers(0, M - 1))


def five(lo: float, hi: float) -> st.SearchStrategy[np.ndarray]:
    values = st.one_of(st.sampled_from([lo, hi]), st.floats(lo, hi, allow_nan=False))
    return st.lists(values, min_size=5, max_size=5).map(lambda xs: np.array(xs, dtype=float))


commands = st.builds(
    Command,
    seq=seqs,
    ack=seqs,
    mode=st.sampled_from(list(Mode)),
    flags=st.integers(0, 3),
    position_setpoint=five(0.0, 100.0),
    velocity_setpoint=five(0.0, 10.0),
)

states = st.builds(
    State,
    seq=seqs,
    ack=seqs,
    device_time_us=st.one_of(st.sampled_from([0, 2**64 - 1]), st.integers(0, 2**64 - 1)),
    status=st.integers(0, 0xFF),
    mode=st.sampled_from(list(Mode)),
    position=five(-5.0, 105.0),
    force=five(-40.0, 40.0),
)


# -- 1. round trip ------------------------------------------------------------------------


@SETTINGS
@given(commands)
def test_command_round_trip(command: Command) -> None:
    data = encode_command(command)
    assert isinstance(data, bytes)
    assert len(data) == COMMAND_SIZE == 100
    decoded = decode_command(data)
    assert isinstance(decoded, Command), decoded
    assert_command_equal(decoded, command)


@SETTINGS
@given(states)
def test_state_round_trip(state: State) -> None:
    data = encode_state(state)
    assert isinstance(data, bytes)
    assert len(data) == STATE_SIZE == 108
    decoded = decode_state(data)
    assert isinstance(decoded, State), decoded
    assert_state_equal(decoded, state)


@pytest.mark.parametrize("seq", EDGE_SEQS)
def test_seq_and_ack_edges_round_trip_on_both_messages(seq: int) -> None:
    command = Command(seq, M - 1 - seq, Mode.IDLE, 0, np.zeros(5), np.zeros(5))
    c = decode_command(encode_command(command))
    assert isinstance(c, Command)
    assert (c.seq, c.ack) == (seq, M - 1 - seq)
    state = State(seq, M - 1 - seq, 0, 0, Mode.IDLE, np.zeros(5), np.zeros(5))
    s = decode_state(encode_state(state))
    assert isinstance(s, State)
    assert (s.seq, s.ack) == (seq, M - 1 - seq)


# -- 2. layout ----------------------------------------------------------------------------


def test_struct_formats_and_sizes_are_the_contracts() -> None:
    assert COMMAND_STRUCT.format == CMD_FMT
    assert STATE_STRUCT.format == STATE_FMT
    assert COMMAND_STRUCT.size == COMMAND_SIZE == struct.calcsize(CMD_FMT) == 100
    assert STATE_STRUCT.size == STATE_SIZE == struct.calcsize(STATE_FMT) == 108


def test_command_bytes_match_the_contract_field_by_field() -> None:
    command = Command(
        seq=0x01020304,
        ack=0xA0B0C0D0,
        mode=Mode.ACTIVE,
        flags=0b11,
        position_setpoint=np.array(CMD_POS),
        velocity_setpoint=np.array(CMD_VEL),
    )
    data = encode_command(command)
    assert data == raw_command(mode=2, flags=3)
    assert data[0:4] == b"AMC1"
    assert data[4:8] == bytes([0x01, 0x02, 0x03, 0x04])  # big-endian seq
    assert data[8:12] == bytes([0xA0, 0xB0, 0xC0, 0xD0])  # big-endian ack
    assert data[12] == 2 and data[13] == 3
    assert data[14:16] == b"\0\0"
    for i in range(5):
        assert data[16 + 8 * i : 24 + 8 * i] == f64(CMD_POS[i])
        assert data[56 + 8 * i : 64 + 8 * i] == f64(CMD_VEL[i])
    assert data[16:24] == bytes.fromhex("4024000000000000")  # 10.0, big-endian binary64
    assert data[96:100] == zlib.crc32(data[:96]).to_bytes(4, "big")
    decoded = decode_command(data)
    assert isinstance(decoded, Command)
    assert_command_equal(decoded, command)


def test_state_bytes_match_the_contract_field_by_field() -> None:
    state = State(
        seq=0x11223344,
        ack=0x55667788,
        device_time_us=0x0102030405060708,
        status=0b1010_0101,
        mode=Mode.PASSIVE,
        position=np.array(ST_POS),
        force=np.array(ST_FORCE),
    )
    data = encode_state(state)
    assert data == raw_state(status=0b1010_0101, mode=1)
    assert data[0:4] == b"AMS1"
    assert data[4:8] == bytes.fromhex("11223344")
    assert data[8:12] == bytes.fromhex("55667788")
    assert data[12:20] == bytes.fromhex("0102030405060708")
    assert data[20:22] == bytes([0x00, 0b1010_0101])  # u16 big-endian
    assert data[22] == 1 and data[23] == 0
    for i in range(5):
        assert data[24 + 8 * i : 32 + 8 * i] == f64(ST_POS[i])
        assert data[64 + 8 * i : 72 + 8 * i] == f64(ST_FORCE[i])
    assert data[104:108] == zlib.crc32(data[:104]).to_bytes(4, "big")
    decoded = decode_state(data)
    assert isinstance(decoded, State)
    assert_state_equal(decoded, state)


@SETTINGS
@given(commands)
def test_encode_command_equals_an_independent_pack(command: Command) -> None:
    fields = (
        b"AMC1",
        command.seq,
        command.ack,
        int(command.mode),
        command.flags,
        0,
        *command.position_setpoint.tolist(),
        *command.velocity_setpoint.tolist(),
    )
    crc = zlib.crc32(struct.pack(CMD_FMT, *fields, 0)[:96])
    expected = struct.pack(CMD_FMT, *fields, crc)
    assert encode_command(command) == expected
    assert isinstance(decode_command(expected), Command)


@SETTINGS
@given(states)
def test_encode_state_equals_an_independent_pack(state: State) -> None:
    fields = (
        b"AMS1",
        state.seq,
        state.ack,
        state.device_time_us,
        state.status,
        int(state.mode),
        0,
        *state.position.tolist(),
        *state.force.tolist(),
    )
    crc = zlib.crc32(struct.pack(STATE_FMT, *fields, 0)[:104])
    expected = struct.pack(STATE_FMT, *fields, crc)
    assert encode_state(state) == expected
    assert isinstance(decode_state(expected), State)


def test_reference_datagrams_are_accepted() -> None:
    """The baselines every reject test below mutates: valid as built."""
    c = decode_command(raw_command())
    assert isinstance(c, Command)
    assert (c.seq, c.ack, c.mode, c.flags) == (0x01020304, 0xA0B0C0D0, Mode.PASSIVE, 0)
    assert c.position_setpoint.tolist() == list(CMD_POS)
    assert c.velocity_setpoint.tolist() == list(CMD_VEL)
    s = decode_state(raw_state())
    assert isinstance(s, State)
    assert (s.seq, s.ack, s.device_time_us, s.status, s.mode) == (
        0x11223344,
        0x55667788,
        0x0102030405060708,
        0,
        Mode.ACTIVE,
    )
    assert s.position.tolist() == list(ST_POS)
    assert s.force.tolist() == list(ST_FORCE)


# -- 3. rejects ---------------------------------------------------------------------------

DECODERS = [
    pytest.param(decode_command, raw_command, COMMAND_SIZE, id="command"),
    pytest.param(decode_state, raw_state, STATE_SIZE, id="state"),
]


@pytest.mark.parametrize(("decode", "raw", "size"), DECODERS)
def test_every_truncation_and_an_extra_byte_is_length(decode, raw, size: int) -> None:
    good = raw()
    assert len(good) == size
    wrong = [n for n in range(size) if decode(good[:n]) != Reject.LENGTH]
    assert wrong == []
    assert decode(good + b"\0") == Reject.LENGTH
    assert decode(good + good) == Reject.LENGTH
    assert decode(b"") == Reject.LENGTH


def test_each_message_has_the_others_length_rejected() -> None:
    assert decode_command(raw_state()) == Reject.LENGTH
    assert decode_state(raw_command()) == Reject.LENGTH


@pytest.mark.parametrize("magic", [b"AMS1", b"AMC2", b"AMC0", b"amc1", b"\0\0\0\0", b"1CMA"])
def test_command_wrong_magic(magic: bytes) -> None:
    data = raw_command(magic=magic)  # CRC valid over the wrong magic
    assert zlib.crc32(data[:96]) == int.from_bytes(data[96:], "big")
    assert decode_command(data) == Reject.MAGIC


@pytest.mark.parametrize("magic", [b"AMC1", b"AMS2", b"AMS0", b"ams1", b"\0\0\0\0", b"1SMA"])
def test_state_wrong_magic(magic: bytes) -> None:
    data = raw_state(magic=magic)
    assert zlib.crc32(data[:104]) == int.from_bytes(data[104:], "big")
    assert decode_state(data) == Reject.MAGIC


@pytest.mark.parametrize(("decode", "raw", "size"), DECODERS)
def test_every_single_bit_flip_is_caught(decode, raw, size: int) -> None:
    good = raw()
    not_crc: list[tuple[int, int, object]] = []
    not_magic: list[tuple[int, int, object]] = []
    for byte in range(size):
        for bit in range(8):
            buf = bytearray(good)
            buf[byte] ^= 1 << bit
            got = decode(bytes(buf))
            if byte < 4 and got != Reject.MAGIC:
                not_magic.append((byte, bit, got))
            if byte >= 4 and got != Reject.CRC:
                not_crc.append((byte, bit, got))
    assert not_magic == []
    assert not_crc == []


@pytest.mark.parametrize("reserved", [1, 0x0100, 0x8000, 0xFFFF])
def test_command_reserved_u16_nonzero(reserved: int) -> None:
    assert decode_command(raw_command(reserved=reserved)) == Reject.RESERVED


@pytest.mark.parametrize("bit", range(2, 8))
def test_command_undefined_flag_bits(bit: int) -> None:
    assert decode_command(raw_command(flags=1 << bit)) == Reject.RESERVED
    assert decode_command(raw_command(flags=(1 << bit) | 0b11)) == Reject.RESERVED


@pytest.mark.parametrize("flags", [0, 1, 2, 3])
def test_command_defined_flags_accepted(flags: int) -> None:
    c = decode_command(raw_command(flags=flags))
    assert isinstance(c, Command)
    assert c.flags == flags
    assert c.stop == bool(flags & 1) and c.reset == bool(flags & 2)


@pytest.mark.parametrize("reserved", [1, 0x80, 0xFF])
def test_state_reserved_u8_nonzero(reserved: int) -> None:
    assert decode_state(raw_state(reserved=reserved)) == Reject.RESERVED


@pytest.mark.parametrize("bit", range(8, 16))
def test_state_status_bits_8_to_15_are_reserved(bit: int) -> None:
    assert decode_state(raw_state(status=1 << bit)) == Reject.RESERVED
    assert decode_state(raw_state(status=(1 << bit) | 0xFF)) == Reject.RESERVED


@pytest.mark.parametrize("bit", range(8))
def test_state_status_bits_0_to_7_accepted(bit: int) -> None:
    s = decode_state(raw_state(status=1 << bit))
    assert isinstance(s, State)
    assert s.status == 1 << bit
    assert s.safe == (bit == 0) and s.stopped == (bit == 1)
    expected_stops = [bit == 3 + i for i in range(5)]
    assert s.at_end_stop.tolist() == expected_stops


@pytest.mark.parametrize("mode", [3, 4, 0x80, 255])
def test_mode_above_2_rejected(mode: int) -> None:
    assert decode_command(raw_command(mode=mode)) == Reject.MODE
    assert decode_state(raw_state(mode=mode)) == Reject.MODE


@pytest.mark.parametrize("mode", [0, 1, 2])
def test_defined_modes_accepted(mode: int) -> None:
    c = decode_command(raw_command(mode=mode))
    s = decode_state(raw_state(mode=mode))
    assert isinstance(c, Command) and c.mode is Mode(mode)
    assert isinstance(s, State) and s.mode is Mode(mode)


NOT_FINITE = [
    pytest.param(bits(math.nan), id="nan"),
    pytest.param(bits(math.inf), id="+inf"),
    pytest.param(bits(-math.inf), id="-inf"),
    pytest.param(bits(0xFFF8000000000000), id="-nan"),
    pytest.param(bits(0x7FF0000000000001), id="snan"),
    pytest.param(bits(0x7FFFFFFFFFFFFFFF), id="nan-all-payload"),
]


@pytest.mark.parametrize("raw8", NOT_FINITE)
@pytest.mark.parametrize("slot", range(10))
def test_command_non_finite_float_in_each_slot(slot: int, raw8: bytes) -> None:
    data = with_slot(raw_command(), CMD_FLOAT_AT, slot, raw8)
    assert decode_command(data) == Reject.NOT_FINITE


@pytest.mark.parametrize("raw8", NOT_FINITE)
@pytest.mark.parametrize("slot", range(10))
def test_state_non_finite_float_in_each_slot(slot: int, raw8: bytes) -> None:
    data = with_slot(raw_state(), STATE_FLOAT_AT, slot, raw8)
    assert decode_state(data) == Reject.NOT_FINITE


# (first slot, value) per message: slots 0-4 and 5-9 are the two arrays. Besides the
# contract's +-0.001 cases, the values one ulp outside each limit pin the limits exactly.
UP, DOWN = math.inf, -math.inf
CMD_OUT = [
    (0, -0.001),
    (0, 100.001),
    (0, math.nextafter(0.0, DOWN)),
    (0, math.nextafter(100.0, UP)),
    (0, 1e308),
    (5, -0.001),
    (5, 10.001),
    (5, math.nextafter(0.0, DOWN)),
    (5, math.nextafter(10.0, UP)),
]
CMD_EDGE = [(0, 0.0), (0, 100.0), (5, 0.0), (5, 10.0)]
STATE_OUT = [
    (0, -5.001),
    (0, 105.001),
    (0, math.nextafter(-5.0, DOWN)),
    (0, math.nextafter(105.0, UP)),
    (0, -1e308),
    (5, -40.001),
    (5, 40.001),
    (5, math.nextafter(-40.0, DOWN)),
    (5, math.nextafter(40.0, UP)),
]
STATE_EDGE = [(0, -5.0), (0, 105.0), (0, 0.0), (0, 100.0), (5, -40.0), (5, 40.0)]


@pytest.mark.parametrize("finger", range(5))
@pytest.mark.parametrize(("first", "value"), CMD_OUT)
def test_command_setpoint_out_of_range(first: int, value: float, finger: int) -> None:
    data = with_slot(raw_command(), CMD_FLOAT_AT, first + finger, f64(value))
    assert decode_command(data) == Reject.RANGE


@pytest.mark.parametrize("finger", range(5))
@pytest.mark.parametrize(("first", "value"), CMD_EDGE)
def test_command_setpoint_boundaries_accepted(first: int, value: float, finger: int) -> None:
    data = with_slot(raw_command(), CMD_FLOAT_AT, first + finger, f64(value))
    c = decode_command(data)
    assert isinstance(c, Command), c
    arr = c.position_setpoint if first == 0 else c.velocity_setpoint
    assert arr[finger] == value


@pytest.mark.parametrize("finger", range(5))
@pytest.mark.parametrize(("first", "value"), STATE_OUT)
def test_state_measurement_out_of_range(first: int, value: float, finger: int) -> None:
    data = with_slot(raw_state(), STATE_FLOAT_AT, first + finger, f64(value))
    assert decode_state(data) == Reject.RANGE


@pytest.mark.parametrize("finger", range(5))
@pytest.mark.parametrize(("first", "value"), STATE_EDGE)
def test_state_measurement_boundaries_accepted(first: int, value: float, finger: int) -> None:
    data = with_slot(raw_state(), STATE_FLOAT_AT, first + finger, f64(value))
    s = decode_state(data)
    assert isinstance(s, State), s
    arr = s.position if first == 0 else s.force
    assert arr[finger] == value


def test_all_boundaries_at_once_accepted() -> None:
    c = decode_command(
        raw_command(pos=(0.0, 100.0, 0.0, 100.0, 0.0), vel=(0.0, 10.0) * 2 + (10.0,))
    )
    assert isinstance(c, Command)
    s = decode_state(raw_state(pos=(-5.0, 105.0) * 2 + (-5.0,), force=(-40.0, 40.0) * 2 + (40.0,)))
    assert isinstance(s, State)


def _stale_crc(data: bytes) -> bytes:
    buf = bytearray(data)
    buf[-1] ^= 0xFF
    return bytes(buf)


NAN8 = bits(math.nan)

COMMAND_ORDER = [
    pytest.param(raw_command(magic=b"AMS1")[:99], Reject.LENGTH, id="length-before-magic"),
    pytest.param(_stale_crc(raw_command(magic=b"AMC2")), Reject.MAGIC, id="magic-before-crc"),
    pytest.param(_stale_crc(raw_command(reserved=1)), Reject.CRC, id="crc-before-reserved"),
    pytest.param(_stale_crc(raw_command(mode=3)), Reject.CRC, id="crc-before-mode"),
    pytest.param(raw_command(reserved=1, mode=3), Reject.RESERVED, id="reserved-before-mode"),
    pytest.param(raw_command(flags=4, mode=255), Reject.RESERVED, id="flags-before-mode"),
    pytest.param(
        with_slot(raw_command(mode=3), CMD_FLOAT_AT, 9, NAN8), Reject.MODE, id="mode-before-nan"
    ),
    pytest.param(
        with_slot(raw_command(pos=(-1.0,) * 5), CMD_FLOAT_AT, 9, NAN8),
        Reject.NOT_FINITE,
        id="nan-before-range",
    ),
]

STATE_ORDER = [
    pytest.param(raw_state(magic=b"AMC1")[:107], Reject.LENGTH, id="length-before-magic"),
    pytest.param(_stale_crc(raw_state(magic=b"AMS2")), Reject.MAGIC, id="magic-before-crc"),
    pytest.param(_stale_crc(raw_state(status=0x100)), Reject.CRC, id="crc-before-reserved"),
    pytest.param(raw_state(reserved=1, mode=3), Reject.RESERVED, id="reserved-before-mode"),
    pytest.param(raw_state(status=0x8000, mode=3), Reject.RESERVED, id="status-before-mode"),
    pytest.param(
        with_slot(raw_state(mode=3), STATE_FLOAT_AT, 9, NAN8), Reject.MODE, id="mode-before-nan"
    ),
    pytest.param(
        with_slot(raw_state(force=(99.0,) * 5), STATE_FLOAT_AT, 0, NAN8),
        Reject.NOT_FINITE,
        id="nan-before-range",
    ),
]


@pytest.mark.parametrize(("data", "reason"), COMMAND_ORDER)
def test_command_first_broken_rule_wins(data: bytes, reason: Reject) -> None:
    assert decode_command(data) == reason


@pytest.mark.parametrize(("data", "reason"), STATE_ORDER)
def test_state_first_broken_rule_wins(data: bytes, reason: Reject) -> None:
    assert decode_state(data) == reason


# Random bytes: pure noise (almost always LENGTH/MAGIC) and, to reach the later rules,
# noise with the right length, the right magic and a valid CRC.


def _framed(magic: bytes, size: int) -> st.SearchStrategy[bytes]:
    return st.binary(min_size=size - 8, max_size=size - 8).map(
        lambda body: refresh_crc(magic + body + b"\0\0\0\0")
    )


noise = st.one_of(
    st.binary(max_size=220),
    st.binary(min_size=COMMAND_SIZE, max_size=COMMAND_SIZE),
    st.binary(min_size=STATE_SIZE, max_size=STATE_SIZE),
    _framed(b"AMC1", COMMAND_SIZE),
    _framed(b"AMS1", STATE_SIZE),
)


@SETTINGS
@given(noise)
def test_decoding_random_bytes_never_raises(data: bytes) -> None:
    c = decode_command(data)
    assert isinstance(c, Reject | Command)
    if isinstance(c, Command):
        assert encode_command(c) == data  # an accepted datagram re-encodes to itself
    s = decode_state(data)
    assert isinstance(s, Reject | State)
    if isinstance(s, State):
        assert encode_state(s) == data
    assert not (isinstance(c, Command) and isinstance(s, State))


@SETTINGS
@given(_framed(b"AMC1", COMMAND_SIZE))
def test_framed_noise_is_rejected_only_for_rules_past_the_crc(data: bytes) -> None:
    got = decode_command(data)
    assert got not in (Reject.LENGTH, Reject.MAGIC, Reject.CRC)


# -- 4. serial numbers --------------------------------------------------------------------


def test_seq_newer_basics_and_wrap() -> None:
    assert seq_newer(1, 0)
    assert not seq_newer(0, 1)
    assert seq_newer(0, M - 1)  # across the wrap
    assert not seq_newer(M - 1, 0)
    assert seq_newer(5, M - 5)
    assert seq_newer(HALF - 1, 0)
    assert not seq_newer(0, HALF - 1)
    assert seq_newer(HALF + 10, 11)
    assert not seq_newer(11, HALF + 10)


def test_next_seq() -> None:
    assert next_seq(0) == 1
    assert next_seq(1) == 2
    assert next_seq(HALF - 1) == HALF
    assert next_seq(M - 2) == M - 1
    assert next_seq(M - 1) == 0
    assert seq_newer(next_seq(M - 1), M - 1)


def test_seq_diff_edges() -> None:
    assert seq_diff(0, M - 1) == 1
    assert seq_diff(M - 1, 0) == -1
    assert seq_diff(7, 7) == 0
    assert seq_diff(HALF - 1, 0) == HALF - 1
    assert seq_diff(0, HALF - 1) == -(HALF - 1)


@SETTINGS
@given(seqs)
def test_a_seq_is_not_newer_than_itself(x: int) -> None:
    assert not seq_newer(x, x)
    assert seq_diff(x, x) == 0
    assert seq_newer(next_seq(x), x)
    assert not seq_newer(x, next_seq(x))


@SETTINGS
@given(seqs, st.one_of(st.sampled_from([1, 2, HALF - 2, HALF - 1]), st.integers(1, HALF - 1)))
def test_seq_newer_is_antisymmetric_below_half_the_space(a: int, d: int) -> None:
    b = (a + d) % M
    assert seq_newer(b, a)
    assert not seq_newer(a, b)
    assert seq_diff(b, a) == d
    assert seq_diff(a, b) == -d


@SETTINGS
@given(seqs, seqs)
def test_never_newer_both_ways(a: int, b: int) -> None:
    assert not (seq_newer(a, b) and seq_newer(b, a))
    assert seq_newer(a, b) == (seq_diff(a, b) > 0)


@SETTINGS
@given(seqs, st.integers(1, HALF - 1))
def test_seq_filter(first: int, back: int) -> None:
    f = SeqFilter()
    assert f.check(first) is None  # the first one, whatever it is
    assert f.check(first) == Reject.DUPLICATE
    older = (first - back) % M
    assert f.check(older) == Reject.LATE
    # rejects do not move the newest
    assert f.check(first) == Reject.DUPLICATE
    newer = next_seq(first)
    assert f.check(newer) is None
    assert f.check(first) == Reject.LATE
    assert f.check(newer) == Reject.DUPLICATE


def test_seq_filter_across_the_wrap() -> None:
    f = SeqFilter()
    for seq in (M - 3, M - 2, M - 1, 0, 1, 2):
        assert f.check(seq) is None, seq
    assert f.check(2) == Reject.DUPLICATE
    assert f.check(M - 1) == Reject.LATE
    assert f.check(0) == Reject.LATE
    assert f.check(10) is None  # a gap forward is fine
    assert f.check(5) == Reject.LATE


@pytest.mark.parametrize("first", [0, 1, HALF, M - 1])
def test_seq_filter_accepts_any_first_seq(first: int) -> None:
    f = SeqFilter()
    assert f.check(first) is None
    assert f.check(first) == Reject.DUPLICATE


# -- 5. building a Command by hand --------------------------------------------------------

BAD_POSITION = [-0.001, 100.001, math.nextafter(100.0, math.inf), -math.inf, math.inf, math.nan]
BAD_VELOCITY = [-0.001, 10.001, math.nextafter(10.0, math.inf), -1e-300, math.inf, math.nan]


def _setpoints(slot_array: str, finger: int, value: float) -> dict[str, np.ndarray]:
    p, v = np.full(5, 50.0), np.full(5, 5.0)
    (p if slot_array == "p" else v)[finger] = value
    return {"position_setpoint": p, "velocity_setpoint": v}


@pytest.mark.parametrize("finger", range(5))
@pytest.mark.parametrize("value", BAD_POSITION)
def test_command_rejects_bad_position_setpoint(value: float, finger: int) -> None:
    with pytest.raises(ValueError):
        Command(seq=1, ack=0, mode=Mode.PASSIVE, flags=0, **_setpoints("p", finger, value))


@pytest.mark.parametrize("finger", range(5))
@pytest.mark.parametrize("value", BAD_VELOCITY)
def test_command_rejects_bad_velocity_setpoint(value: float, finger: int) -> None:
    with pytest.raises(ValueError):
        Command(seq=1, ack=0, mode=Mode.PASSIVE, flags=0, **_setpoints("v", finger, value))


@pytest.mark.parametrize("flags", [4, 0x80, 0xFF])
def test_command_rejects_undefined_flags(flags: int) -> None:
    with pytest.raises(ValueError):
        Command(seq=1, ack=0, mode=Mode.IDLE, flags=flags, **_setpoints("p", 0, 50.0))


def test_command_accepts_its_boundaries() -> None:
    c = Command(
        seq=1,
        ack=0,
        mode=Mode.PASSIVE,
        flags=3,
        position_setpoint=np.array([0.0, 100.0, 0.0, 100.0, 50.0]),
        velocity_setpoint=np.array([0.0, 10.0, 0.0, 10.0, 5.0]),
    )
    assert c.stop and c.reset
