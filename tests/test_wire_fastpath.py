"""The fast MAVLink 2 codec of the two 500 Hz messages (qfc/wire/fastpath.py) against pymavlink, the reference:
frames byte for byte identical (random fields with every awkward float, time stamps up to 2**64-1, payload
truncation, signed and unsigned, interleaved with frames pymavlink packs on the same MAVLink object), the
MAVLink object's state kept in step, parsed messages equal attribute by attribute (NaN-aware), and an
:class:`~qfc.wire.mavlink.Endpoint` that accepts and refuses every corrupted datagram as it does without the
fast path, by the same counter."""

from __future__ import annotations

import math
import random
import socket
import struct
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest

from qfc.wire import fastpath, signing
from qfc.wire import mavlink as wire
from qfc.wire.mavlink import mavlink2
from tests.support import LOOPBACK

NAN = float("nan")
INF = float("inf")
FLT_MAX = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]
FLT_TRUE_MIN = struct.unpack("<f", b"\x01\x00\x00\x00")[0]
SPECIAL_FLOATS = [0.0, -0.0, NAN, -NAN, INF, -INF, 1.0, -1.0, 0.5, FLT_MAX, -FLT_MAX, FLT_TRUE_MIN, -FLT_TRUE_MIN,
                  1.17549435e-38, 1e-40, 1e-50, -1e-50, 1e38, math.pi, 123456.789, 2.0**-126, 16777217.0]
SPECIAL_U64 = [0, 1, 255, 256, 2**32 - 1, 2**32, 2**56, 2**63, 2**64 - 2, 2**64 - 1, wire.NO_POSE_USEC]


# ------------------------------------------------------------------ random messages
def random_float(rng: random.Random) -> float:
    r = rng.random()
    if r < 0.3:
        return rng.choice(SPECIAL_FLOATS)
    if r < 0.45:
        return 0.0
    return rng.choice((-1.0, 1.0)) * rng.random() * 10.0 ** rng.uniform(-46, 38)


def random_u64(rng: random.Random) -> int:
    r = rng.random()
    if r < 0.3:
        return rng.choice(SPECIAL_U64)
    if r < 0.5:
        return rng.getrandbits(rng.randint(1, 24))
    if r < 0.6:
        return rng.getrandbits(8) << rng.choice((8, 32, 56))  # low bytes zero
    return rng.getrandbits(64)


def random_tail_zeros(rng: random.Random, values: list[float]) -> list[float]:
    """``values`` with a random-length tail of zeros (the truncation cases)."""
    keep = rng.randint(0, len(values)) if rng.random() < 0.6 else len(values)
    return values[:keep] + [0.0] * (len(values) - keep)


def random_pose(rng: random.Random) -> mavlink2.MAVLink_message:
    fields = random_tail_zeros(rng, [random_float(rng) for _ in range(7)])
    time_usec = 0 if rng.random() < 0.1 else random_u64(rng)
    msg = mavlink2.MAVLink_att_pos_mocap_message(time_usec, fields[:4], *fields[4:7])
    r = rng.random()
    if r < 0.15:
        msg.covariance = random_tail_zeros(rng, [random_float(rng) for _ in range(21)])
    elif r < 0.2:
        msg.covariance = [0.0] * 21
    elif r < 0.25:
        msg.covariance = [NAN] + [0.0] * 20  # MAVLink's "unknown covariance"
    if rng.random() < 0.1:
        msg.q = np.array(msg.q)  # numpy values, as a caller might pass
    return msg


def random_command(rng: random.Random) -> mavlink2.MAVLink_message:
    if rng.random() < 0.04:  # all but the first byte zero: a one-byte payload
        return mavlink2.MAVLink_hil_actuator_controls_message(rng.randint(0, 255), [0.0] * 16, 0, 0)
    r = rng.random()
    if r < 0.4:
        controls = [random_float(rng) for _ in range(4)] + [0.0] * 12  # what qfc sends
    elif r < 0.5:
        controls = [0.0] * 16
    else:
        controls = random_tail_zeros(rng, [random_float(rng) for _ in range(16)])
    mode = rng.choice((0, wire.ARMED_FLAG, rng.randint(0, 255)))
    flags = rng.choice((0, wire.LOCKSTEP_FLAG, random_u64(rng)))
    msg = mavlink2.MAVLink_hil_actuator_controls_message(random_u64(rng), controls, mode, flags)
    if rng.random() < 0.1:
        msg.controls = np.array(controls)
    return msg


def random_other(rng: random.Random) -> mavlink2.MAVLink_message:
    """A message the fast path leaves to pymavlink."""
    return rng.choice((
        mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID,
                                           rng.choice((0, 128)), 0, mavlink2.MAV_STATE_ACTIVE, 3),
        mavlink2.MAVLink_statustext_message(rng.randint(0, 7), b"rotor %d" % rng.randint(0, 9)),
        mavlink2.MAVLink_command_ack_message(rng.randint(0, 600), rng.randint(0, 5), 0, 0, 255, 190),
    ))


def twin_packers(rng: random.Random, signed: bool) -> tuple[mavlink2.MAVLink, mavlink2.MAVLink]:
    """Two pymavlink MAVLink objects in the same random state: one for pymavlink alone, one for the fast path."""
    sysid, compid, seq = rng.randint(0, 255), rng.randint(0, 255), rng.randint(0, 255)
    secret = rng.randbytes(32)
    link_id = rng.randint(0, 255)
    timestamp = rng.choice((0, 1, 2**48 - 3, 2**48 + 5, 2**63, signing.signing_timestamp(),
                            rng.getrandbits(48), 2**64 - 100_000))
    twins = []
    for _ in range(2):
        mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        mav.seq = seq
        if signed:
            signing.sign_outgoing(mav, secret, link_id)
            mav.signing.timestamp = timestamp
        twins.append(mav)
    return twins[0], twins[1]


def packer_state(mav: mavlink2.MAVLink) -> tuple:
    return mav.seq, mav.srcSystem, mav.srcComponent, mav.signing.timestamp, mav.signing.link_id


def pack_fast(packer: fastpath.FramePacker, msg: mavlink2.MAVLink_message) -> bytes:
    """What Endpoint.send packs: the fast path, else pymavlink on the same MAVLink object."""
    data = packer.pack(msg)
    return msg.pack(packer.mav) if data is None else data


def random_stream(seed: int, signed: bool, n: int) -> Iterator[tuple[mavlink2.MAVLink_message, bytes, bytes]]:
    """(message, pymavlink's frame, the fast path's frame) for ``n`` messages on one pair of twin MAVLink
    objects; the twins' state is checked equal after every message."""
    rng = random.Random(seed)
    ref, mav = twin_packers(rng, signed)
    fast = fastpath.FramePacker(mav)
    for _ in range(n):
        r = rng.random()
        msg = random_pose(rng) if r < 0.45 else random_command(rng) if r < 0.9 else random_other(rng)
        got = pack_fast(fast, msg)
        want = msg.pack(ref)
        assert packer_state(mav) == packer_state(ref)
        yield msg, want, got
        if rng.random() < 0.3:  # as MAVLink.send would; qfc's Endpoint leaves seq alone
            ref.seq = mav.seq = (ref.seq + 1) % 256


# ------------------------------------------------------------------ comparing parsed messages
def same_value(a, b) -> bool:
    """Equal, floats bit for bit (NaN-aware, -0.0 != 0.0), sequences element by element."""
    if isinstance(a, float) or isinstance(b, float):
        return type(a) is type(b) and struct.pack("<d", a) == struct.pack("<d", b)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(same_value(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, mavlink2.MAVLink_header):
        return type(b) is mavlink2.MAVLink_header and vars(a) == vars(b)
    return type(a) is type(b) and a == b


def assert_same_message(fast: mavlink2.MAVLink_message, slow: mavlink2.MAVLink_message) -> None:
    assert type(fast) is type(slow)
    assert vars(fast).keys() == vars(slow).keys()
    for name, value in vars(slow).items():
        assert same_value(getattr(fast, name), value), (name, getattr(fast, name), value)
    for getter in ("get_type", "get_srcSystem", "get_srcComponent", "get_seq", "get_msgId", "get_crc",
                   "get_signed", "get_link_id", "get_payload", "get_fieldnames"):
        assert same_value(getattr(fast, getter)(), getattr(slow, getter)()), getter
    assert bytes(fast.get_msgbuf()) == bytes(slow.get_msgbuf())


def slow_parser() -> mavlink2.MAVLink:
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    return parser


def parser_counters(parser: mavlink2.MAVLink) -> tuple[int, int, int]:
    return parser.total_bytes_received, parser.total_packets_received, parser.signing.sig_count


# ------------------------------------------------------------------ CRC and constants
def test_crc_is_crc16_mcrf4xx_and_the_python_table_matches_fastcrc_and_pymavlink():
    assert fastpath.crc16(b"123456789") == fastpath.crc16_table(b"123456789") == 0x6F91  # the catalogue check
    rng = random.Random(1)
    for _ in range(300):
        data = rng.randbytes(rng.randint(0, 300))
        start = rng.choice((0xFFFF, rng.getrandbits(16)))
        reference = getattr(mavlink2, "_x25crc_slow", mavlink2.x25crc)()  # pymavlink's pure-Python one
        reference.crc = start
        reference.accumulate(data)
        assert fastpath.crc16_table(data, start) == fastpath.crc16(data, start) == reference.crc
        assert fastpath.crc16(memoryview(bytearray(data)), start) == reference.crc


def test_message_constants_are_the_dialects():
    for msg_id, cls, extra, size in (
            (fastpath.ATT_POS_MOCAP_ID, mavlink2.MAVLink_att_pos_mocap_message, fastpath.ATT_POS_MOCAP_CRC_EXTRA, 120),
            (fastpath.HIL_ACTUATOR_CONTROLS_ID, mavlink2.MAVLink_hil_actuator_controls_message,
             fastpath.HIL_ACTUATOR_CONTROLS_CRC_EXTRA, 81)):
        assert cls.id == msg_id and cls.crc_extra == extra and cls.unpacker.size == size
        assert fastpath._DECODERS[msg_id][0].size == size
    assert fastpath._COVARIANCE_IS_ZERO  # the default covariance is packed the short way


# ------------------------------------------------------------------ packing
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
@pytest.mark.parametrize("seed", range(4))
def test_fast_frames_are_pymavlinks_byte_for_byte(seed, signed):
    lengths = Counter()
    for msg, want, got in random_stream(seed, signed, 1000):
        assert got == want, (msg, want.hex(), got.hex())
        lengths[(msg.get_type(), want[1])] += 1
    # the truncation cases came up: one-byte payloads and payloads cut inside the fields
    assert lengths[("ATT_POS_MOCAP", 1)] and lengths[("HIL_ACTUATOR_CONTROLS", 1)]
    assert len({n for kind, n in lengths if kind == "ATT_POS_MOCAP"}) > 10
    assert len({n for kind, n in lengths if kind == "HIL_ACTUATOR_CONTROLS"}) > 10


def test_what_the_companion_and_the_plant_send_is_pymavlinks():
    """wire.pose_message and wire.actuator_message as qfc sends them, signed, on one object with HEARTBEATs."""
    rng = np.random.default_rng(5)
    ref = mavlink2.MAVLink(None, srcSystem=wire.COMPANION_SYSID, srcComponent=wire.COMPANION_COMPID)
    mav = mavlink2.MAVLink(None, srcSystem=wire.COMPANION_SYSID, srcComponent=wire.COMPANION_COMPID)
    for m in (ref, mav):
        signing.sign_outgoing(m, bytes(range(32)), 2)
        m.signing.timestamp = 10**12
    fast = fastpath.FramePacker(mav)
    heartbeat = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                                   mavlink2.MAV_AUTOPILOT_INVALID, 128, 0, 4, 3)
    for k in range(500):
        msgs = [wire.pose_message(k * 2000, rng.normal(size=3), rng.normal(size=3)),
                wire.actuator_message(k * 2000, rng.uniform(0, 1, 4), bool(k % 7), bool(k % 2)),
                wire.actuator_message(wire.NO_POSE_USEC, np.zeros(4), False, True)]
        if k % 50 == 0:
            msgs.append(heartbeat)
        for msg in msgs:
            assert pack_fast(fast, msg) == msg.pack(ref)
            assert packer_state(mav) == packer_state(ref)


def test_other_messages_and_subclasses_are_left_to_pymavlink():
    fast = fastpath.FramePacker(mavlink2.MAVLink(None, 1, 1))

    class Odd(mavlink2.MAVLink_att_pos_mocap_message):
        pass

    assert fast.pack(random_other(random.Random(0))) is None
    assert fast.pack(Odd(0, [1.0, 0, 0, 0], 0, 0, 0)) is None
    keyless = mavlink2.MAVLink(None, 1, 1)
    keyless.signing.sign_outgoing = True  # signing on without a key: pymavlink's own error, not ours
    assert fastpath.FramePacker(keyless).pack(wire.actuator_message(1, np.zeros(4), True, True)) is None


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_values_a_field_cannot_hold_raise_as_in_pymavlink_and_change_nothing(signed):
    rng = random.Random(7)
    cases = [
        mavlink2.MAVLink_att_pos_mocap_message(-1, [1.0, 0, 0, 0], 0, 0, 0),
        mavlink2.MAVLink_att_pos_mocap_message(2**64, [1.0, 0, 0, 0], 0, 0, 0),
        mavlink2.MAVLink_att_pos_mocap_message(1, [1e39, 0, 0, 0], 0, 0, 0),
        mavlink2.MAVLink_att_pos_mocap_message(1, [1.0, 0, 0, 0], 0, 0, -1e300),
        mavlink2.MAVLink_att_pos_mocap_message(1.5, [1.0, 0, 0, 0], 0, 0, 0),
        mavlink2.MAVLink_att_pos_mocap_message(1, [1.0, 0, 0, 0], 0, 0, "z"),
        mavlink2.MAVLink_att_pos_mocap_message(1, [1.0, 0, 0, 0], 0, 0, 0, [0.0] * 20 + [1e39]),
        mavlink2.MAVLink_hil_actuator_controls_message(1, [0.5] * 15 + [1e39], 128, 1),
        mavlink2.MAVLink_hil_actuator_controls_message(1, [0.5] * 16, 256, 1),
        mavlink2.MAVLink_hil_actuator_controls_message(1, [0.5] * 16, 128, -1),
        mavlink2.MAVLink_hil_actuator_controls_message(2**64, [0.5] * 16, 128, 1),
        mavlink2.MAVLink_hil_actuator_controls_message(1, [0.5] * 3, 128, 1),  # too few controls
    ]
    for msg in cases:
        ref, mav = twin_packers(rng, signed)
        before = packer_state(mav)
        with pytest.raises(Exception) as slow:
            msg.pack(ref)
        with pytest.raises(Exception) as fast:
            fastpath.FramePacker(mav).pack(msg)
        assert type(fast.value) is type(slow.value), (msg, fast.value, slow.value)
        assert packer_state(mav) == packer_state(ref) == before


@pytest.mark.parametrize("bad", ["seq", "link_id", "timestamp"])
def test_a_packer_state_pymavlink_cannot_pack_raises_the_same(bad):
    msg = wire.actuator_message(1, np.full(4, 0.5), True, True)
    ref, mav = twin_packers(random.Random(3), signed=True)
    for m in (ref, mav):
        if bad == "seq":
            m.seq = 256
        elif bad == "link_id":
            m.signing.link_id = 256
        else:
            m.signing.timestamp = 2**64 - 1
    if bad == "timestamp":  # the last timestamp that fits, then one past it
        assert fastpath.FramePacker(mav).pack(msg) == msg.pack(ref)
    with pytest.raises(struct.error):
        msg.pack(ref)
    with pytest.raises(struct.error):
        fastpath.FramePacker(mav).pack(msg)
    assert packer_state(mav) == packer_state(ref)


def test_the_python_crc_gives_the_same_frames(monkeypatch):
    monkeypatch.setattr(fastpath, "crc16", fastpath.crc16_table)
    for _, want, got in random_stream(11, True, 300):
        assert got == want


# ------------------------------------------------------------------ parsing
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
@pytest.mark.parametrize("seed", range(4))
def test_fast_parse_gives_pymavlinks_message(seed, signed):
    fast_parser, reference = slow_parser(), slow_parser()
    for msg, frame, _ in random_stream(100 + seed, signed, 1000):
        slow = reference.parse_buffer(frame)
        assert slow is not None and len(slow) == 1
        fast = fastpath.decode_frame(frame, fast_parser)
        if msg.get_type() not in ("ATT_POS_MOCAP", "HIL_ACTUATOR_CONTROLS"):
            assert fast is None
            fast_parser.parse_buffer(frame)
            continue
        assert fast is not None
        assert_same_message(fast, slow[0])
    assert parser_counters(fast_parser) == parser_counters(reference)


def test_parsed_messages_decode_to_the_same_pose_and_command():
    rng = random.Random(9)
    ref = mavlink2.MAVLink(None, 1, 1)
    for _ in range(300):
        frame = random_pose(rng).pack(ref)
        fast, slow = fastpath.decode_frame(frame), slow_parser().parse_buffer(frame)[0]
        a, b = wire.decode_pose(fast), wire.decode_pose(slow)
        assert (a is None) == (b is None)
        if a is not None:
            assert a.time_usec == b.time_usec
            assert a.position.tobytes() == b.position.tobytes() and a.eta1.tobytes() == b.eta1.tobytes()
        frame = random_command(rng).pack(ref)
        fast, slow = fastpath.decode_frame(frame), slow_parser().parse_buffer(frame)[0]
        assert wire.actuator_refusal(fast) == wire.actuator_refusal(slow)
        c, d = wire.decode_actuators(fast), wire.decode_actuators(slow)
        assert (c is None) == (d is None)
        if c is not None:
            assert (c.time_usec, c.armed, c.lockstep) == (d.time_usec, d.armed, d.lockstep)
            assert c.thrust_fraction.tobytes() == d.thrust_fraction.tobytes()


def crafted(msg_id: int, payload: bytes, extra: int, seq: int = 0, sysid: int = 1, compid: int = 1,
            compat: int = 0, incompat: int = 0, tail: bytes = b"") -> bytes:
    """A MAVLink 2 frame with any payload (of any length), any flags and a correct CRC, then ``tail`` (a
    signature block, or anything)."""
    header = bytes([fastpath.MAGIC_V2, len(payload), incompat, compat, seq, sysid, compid, msg_id & 0xFF,
                    msg_id >> 8 & 0xFF, msg_id >> 16])
    crc = fastpath.crc16(header[1:] + payload + bytes([extra]))
    return header + payload + struct.pack("<H", crc) + tail


def test_frames_pymavlink_also_accepts_parse_the_same():
    """Payloads longer than the message (extra bytes ignored) or empty (all zero), any compat_flags."""
    extra = fastpath.HIL_ACTUATOR_CONTROLS_CRC_EXTRA
    pose_extra = fastpath.ATT_POS_MOCAP_CRC_EXTRA
    full = struct.pack("<QQ16fB", 5, 1, *[0.5] * 16, 128)
    for frame in (crafted(93, full + b"\x07" * 40, extra), crafted(93, b"", extra), crafted(138, b"", pose_extra),
                  crafted(93, full, extra, compat=0xA5), crafted(138, b"\x01" * 255, pose_extra, seq=9, sysid=42)):
        slow = slow_parser().parse_buffer(frame)
        assert slow is not None and len(slow) == 1 and slow[0].get_type() != "BAD_DATA"
        fast = fastpath.decode_frame(frame)
        assert fast is not None
        assert_same_message(fast, slow[0])


def test_a_parser_with_a_signing_key_is_left_to_pymavlink():
    parser = slow_parser()
    parser.signing.secret_key = bytes(32)
    assert fastpath.decode_frame(wire.actuator_message(1, np.zeros(4), True, True).pack(
        mavlink2.MAVLink(None, 1, 1)), parser) is None


# ------------------------------------------------------------------ endpoints: acceptance and refusal
@contextmanager
def pymavlink_only(monkeypatch) -> Iterator[None]:
    """Within: every endpoint parses with pymavlink alone (the code before the fast path)."""
    with monkeypatch.context() as m:
        m.setattr(fastpath, "decode_frame", lambda data, parser=None: None)
        yield


class EndpointPair:
    """Two endpoints with the same settings that get the same datagrams; ``slow`` parses without the fast path."""

    EXPECTED = {"ATT_POS_MOCAP": wire.PLANT_SYSID, "HIL_ACTUATOR_CONTROLS": wire.COMPANION_SYSID}

    def __init__(self, monkeypatch, key: bytes | None):
        self.monkeypatch = monkeypatch
        self.fast = wire.Endpoint((LOOPBACK, 0), 1, 1, expected=self.EXPECTED, signing=key)
        self.slow = wire.Endpoint((LOOPBACK, 0), 1, 1, expected=self.EXPECTED, signing=key)
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.tx.bind((LOOPBACK, 0))
        self.outcomes: Counter = Counter()

    def close(self) -> None:
        self.fast.close()
        self.slow.close()
        self.tx.close()

    def feed(self, data: bytes) -> None:
        """Send ``data`` to both; both must accept the same messages and count the same."""
        self.tx.sendto(data, self.fast.address)
        self.tx.sendto(data, self.slow.address)
        before = self.fast.counters.copy()
        got = self.fast.poll(1.0)
        with pymavlink_only(self.monkeypatch):
            want = self.slow.poll(1.0)
        assert self.fast.counters == self.slow.counters, (data.hex(), self.fast.counters, self.slow.counters)
        assert len(got) == len(want) == self.fast.counters["received"] - before["received"]
        for (a, _), (b, _) in zip(got, want, strict=True):
            assert_same_message(a, b)
        delta = self.fast.counters.copy()
        delta.subtract(before)
        self.outcomes.update(k for k, v in delta.items() if v)


@pytest.fixture
def endpoint_pair(monkeypatch):
    made: list[EndpointPair] = []

    def make(key: bytes | None) -> EndpointPair:
        made.append(EndpointPair(monkeypatch, key))
        return made[-1]

    yield make
    for pair in made:
        pair.close()


def sender(sysid: int, compid: int, key: bytes | None, link_id: int = 0) -> mavlink2.MAVLink:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        signing.sign_outgoing(mav, key, link_id)
    return mav


KINDS = ("pose", "command", "hello")


def fresh_frames(key: bytes | None, kind: str = "any") -> Iterator[bytes]:
    """Good frames (new signing timestamps) of one kind, or of all in turn, each from the sender it is
    expected from: poses from the plant, commands (armed, or the disarmed hello) from the companion."""
    plant = sender(wire.PLANT_SYSID, wire.PLANT_COMPID, key, 1)
    companion = sender(wire.COMPANION_SYSID, wire.COMPANION_COMPID, key, 2)
    rng = np.random.default_rng(3)
    k = 0
    while True:
        k += 1
        if kind in ("pose", "any"):
            yield wire.pose_message(k * 2000, rng.normal(size=3), rng.normal(size=3)).pack(plant)
        if kind in ("command", "any"):
            yield wire.actuator_message(k * 2000, rng.uniform(0, 1, 4), True, True).pack(companion)
        if kind in ("hello", "any"):
            yield wire.actuator_message(wire.NO_POSE_USEC, np.zeros(4), False, True).pack(companion)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_every_corrupted_byte_is_refused_as_without_the_fast_path(endpoint_pair, signed, kind):
    """Each byte of a frame flipped (all bits, then one random bit), one at a time: accepted or refused, and
    by which counter, exactly as pymavlink alone decides; a good frame between them is still accepted."""
    key = bytes(range(32)) if signed else None
    pair = endpoint_pair(key)
    source = fresh_frames(key, kind)
    rng = random.Random(4)
    template = next(source)
    for i in range(len(template)):
        for mask in (0xFF, 1 << rng.randint(0, 7)):
            data = bytearray(next(source) if signed else template)  # signed: a new timestamp each time
            data[i % len(data)] ^= mask
            pair.feed(bytes(data))
        pair.feed(next(source))
    assert pair.outcomes["received"] >= len(template)
    assert pair.outcomes["malformed"] > 0
    if signed:
        assert pair.outcomes["bad_signature"] > 0


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_odd_datagrams_get_the_same_outcome(endpoint_pair, signed):
    """Truncated, extended, doubled, MAVLink 1, unsigned on a signed link, replayed, from the wrong sender,
    wrongly signed: the same counters with and without the fast path."""
    key = bytes(range(32)) if signed else None
    pair = endpoint_pair(key)
    source = fresh_frames(key)
    rng = random.Random(6)
    intruder = sender(7, 1, key)
    forger = sender(wire.PLANT_SYSID, wire.PLANT_COMPID, b"\x01" * 32)
    for _ in range(20):
        good = next(source)
        pair.feed(good)
        pair.feed(good)  # replayed on a signed link; accepted again on an unsigned one
        cut = rng.randint(1, len(good) - 1)
        pair.feed(next(source)[:cut])
        pair.feed(next(source) + rng.randbytes(rng.randint(1, 20)))
        pair.feed(next(source) + next(source))
        pair.feed(rng.randbytes(rng.randint(0, 60)))
        pair.feed(bytes([0xFD]) + rng.randbytes(rng.randint(0, 140)))
        msg = wire.pose_message(rng.randint(0, 10**9), np.zeros(3), np.zeros(3))
        pair.feed(msg.pack(intruder))  # unexpected sender (or bad for its key: none)
        pair.feed(msg.pack(forger))  # signed with another key
        pair.feed(msg.pack(sender(wire.PLANT_SYSID, wire.PLANT_COMPID, None)))  # unsigned
        pair.feed(msg.pack(sender(wire.PLANT_SYSID, wire.PLANT_COMPID, None), force_mavlink1=True))
        pair.feed(crafted(138, rng.randbytes(rng.randint(0, 130)), fastpath.ATT_POS_MOCAP_CRC_EXTRA))
        pair.feed(crafted(93, rng.randbytes(rng.randint(0, 90)), fastpath.HIL_ACTUATOR_CONTROLS_CRC_EXTRA, sysid=1))
        for msg_id in (93 | 1 << 8, 93 | 1 << 16, 138 | 1 << 8, 138 | 3 << 16):  # ids the dialect lacks
            pair.feed(crafted(msg_id, rng.randbytes(rng.randint(1, 90)), fastpath.HIL_ACTUATOR_CONTROLS_CRC_EXTRA))
        for incompat in (0x02, 0x03, 0x80, 0xFF):  # flags other than "signed": pymavlink refuses the frame
            payload = struct.pack("<QQ16fB", 5, 1, *[0.5] * 16, 128)
            for tail in (b"", rng.randbytes(13)):
                pair.feed(crafted(93, payload, fastpath.HIL_ACTUATOR_CONTROLS_CRC_EXTRA, incompat=incompat, tail=tail))
    expected = {"received", "malformed", "unexpected_sender"}
    if signed:
        expected |= {"replayed", "bad_signature", "unsigned"}
    assert expected <= set(pair.outcomes), pair.outcomes


# ------------------------------------------------------------------ endpoints: sending
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_an_endpoint_sends_what_pymavlink_would(signed):
    """The bytes an Endpoint sends (fast path for poses and commands, pymavlink for the rest, timestamps
    refreshed from the clock, the packet sequence advancing per frame) are what pymavlink's MAVLink.send
    packs from the same state."""
    key = bytes(range(1, 33)) if signed else None
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind((LOOPBACK, 0))
    rx.settimeout(5.0)
    ref = sender(wire.COMPANION_SYSID, wire.COMPANION_COMPID, key, 3)
    rng = random.Random(8)
    with rx, wire.Endpoint((LOOPBACK, 0), wire.COMPANION_SYSID, wire.COMPANION_COMPID, peer=rx.getsockname(),
                           signing=key, link_id=3) as ep:
        sent = 0
        for _ in range(300):
            r = rng.random()
            msg = random_pose(rng) if r < 0.4 else random_command(rng) if r < 0.8 else random_other(rng)
            if not ep.send(msg):
                assert ep.counters["send_failed"]
                continue
            frame, _ = rx.recvfrom(wire.MAX_DATAGRAM)
            if signed:  # the timestamp Endpoint.send chose from the clock
                ref.signing.timestamp = int.from_bytes(frame[-12:-6], "little")
            assert msg.pack(ref) == frame
            assert frame[4] == sent % 256  # one sequence number per frame sent, as pymavlink's MAVLink.send
            ref.seq = (ref.seq + 1) % 256
            sent += 1
        assert sent > 256  # the sequence wrapped past 255


def test_a_datagram_is_one_frame_or_it_is_refused_before_pymavlinks_parser():
    """Issue 10 (a flood of junk must not take the loop's period): pymavlink's parser retries at every magic
    byte, so 2 KiB of junk from the peer's address cost it ~1 ms; a datagram that is not exactly one MAVLink
    frame by its header is refused (malformed) before that parser runs. Frames themselves still pass, v1 and v2,
    signed or not, also when the fast path does not know them."""
    heartbeat = mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
    v2 = sender(1, 1, None, 0)
    frame = heartbeat.pack(v2)
    assert wire.one_frame(frame) and wire.one_frame(heartbeat.pack(sender(1, 1, bytes(range(32)), 0)))
    v1 = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    assert wire.one_frame(heartbeat.pack(v1))
    assert not wire.one_frame(frame + frame)  # two frames in one datagram
    assert not wire.one_frame(frame[:-1]) and not wire.one_frame(frame + b"\x00")
    assert not wire.one_frame(bytes([0xFD if i % 20 == 0 else 0x09 for i in range(2000)]))
    with wire.Endpoint((LOOPBACK, 0), 1, 1) as rx:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            junk = bytes([0xFD if i % 20 == 0 else 0x09 for i in range(2000)])
            for data in (frame, frame + frame, junk):
                tx.sendto(data, rx.address)
            time.sleep(0.2)
            got = rx.poll(0.0)
        finally:
            tx.close()
        assert [m.get_type() for m, _ in got] == ["HEARTBEAT"]
        assert rx.counters["malformed"] == 2
