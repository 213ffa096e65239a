"""A fast MAVLink 2 codec for the two messages of the 500 Hz loop: ATT_POS_MOCAP (#138) and
HIL_ACTUATOR_CONTROLS (#93).

pymavlink's generic ``msg.pack(mav)`` and ``parse_buffer`` cost tens of microseconds a frame on a slow machine.
This module packs and parses exactly these two messages with precomputed :class:`struct.Struct` objects and a
preallocated buffer, and is byte for byte what pymavlink does (tests/test_wire_fastpath.py compares the two on
thousands of random frames, signed and unsigned). Everything else stays with pymavlink: :class:`FramePacker`
returns None for any other message (the caller packs it with pymavlink on the same ``MAVLink`` object), and
:func:`decode_frame` returns None for anything it does not accept itself (the caller parses it with pymavlink,
which then accepts or refuses it), so refusals and their counters are pymavlink's own.

Frame layout (https://mavlink.io/en/guide/serialization.html): a 10-byte header -- magic 0xFD, payload length,
incompat_flags (bit 0: signed), compat_flags, sequence, system id, component id, 24-bit message id (little
endian) -- then the payload, its fields ordered by type size (largest first; extension fields last, in their
order) with trailing zero bytes cut off (at least one byte stays), then the CRC-16/MCRF4XX (X.25: reflected
polynomial 0x1021, initial 0xFFFF, no final xor) of everything after the magic plus the message's CRC_EXTRA
byte, little endian. A signed frame (https://mavlink.io/en/guide/message_signing.html) appends 13 bytes: link
id, a 48-bit timestamp (10 us units since 2015-01-01 UTC, little endian), and the first 6 bytes of
SHA-256(secret key + header + payload + CRC + link id + timestamp).

The packer keeps the pymavlink ``MAVLink`` object it packs for in step exactly as ``msg.pack(mav)`` would: it
reads ``seq``, ``srcSystem``, ``srcComponent`` and ``signing`` at every call, leaves ``seq`` as it is (pymavlink
advances it only in ``MAVLink.send``; qfc's Endpoint.send advances it after each frame it sent) and adds 1 to
``signing.timestamp`` per signed frame, so frames packed here and by pymavlink interleave on one object. It
does not write pymavlink's per-message cache (``_msgbuf``, ``_header``, ``_crc``, ``_payload``) into the
message object it packs; nothing in qfc reads that cache on a message it sent. The parser builds the real
pymavlink message class with the attributes pymavlink's ``decode`` sets, so the rest of qfc cannot tell the two
apart.
"""

from __future__ import annotations

import hashlib
import os
import struct
from collections.abc import Callable
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

MAGIC_V2 = 0xFD
HEADER_LEN = 10
CRC_LEN = 2
SIGNATURE_LEN = 13  # link id (1), timestamp (6), signature (6)
SIGNED_FLAG = 0x01  # incompat_flags bit 0
CRC_INIT = 0xFFFF

ATT_POS_MOCAP_ID = 138
HIL_ACTUATOR_CONTROLS_ID = 93
# CRC_EXTRA of each message: a checksum of its name and field definitions (serialization.html#crc_extra),
# fixed by the dialect; tests/test_wire_fastpath.py checks them against pymavlink's.
ATT_POS_MOCAP_CRC_EXTRA = 109
HIL_ACTUATOR_CONTROLS_CRC_EXTRA = 47

# Header and full payload of each message, as one struct: wire (size) order of the fields.
#   ATT_POS_MOCAP: time_usec uint64, q float[4], x, y, z float; extension: covariance float[21]
#   HIL_ACTUATOR_CONTROLS: time_usec uint64, flags uint64, controls float[16], mode uint8
_HEADER_FORMAT = "<BBBBBBBHB"  # magic, len, incompat, compat, seq, sysid, compid, msgid (24-bit LE: 16 + 8)
_POSE_FIELDS = "Q4ffff"  # without the covariance
_POSE_PAYLOAD = struct.Struct("<" + _POSE_FIELDS + "21f")
_POSE_FRAME = struct.Struct(_HEADER_FORMAT + _POSE_FIELDS + "21f")
_POSE_FRAME_NO_COVARIANCE = struct.Struct(_HEADER_FORMAT + _POSE_FIELDS)
_ACTUATOR_PAYLOAD = struct.Struct("<QQ16fB")
_ACTUATOR_FRAME = struct.Struct(_HEADER_FORMAT + "QQ16fB")
_CRC = struct.Struct("<H")
_LINK_AND_TIMESTAMP = struct.Struct("<BQ")  # 9 bytes; the first 7 are the signature block's link id + timestamp

MAX_PAYLOAD = max(_POSE_PAYLOAD.size, _ACTUATOR_PAYLOAD.size)
_BUFFER_LEN = HEADER_LEN + MAX_PAYLOAD + CRC_LEN + SIGNATURE_LEN

_PoseMessage = mavlink2.MAVLink_att_pos_mocap_message
_ActuatorMessage = mavlink2.MAVLink_hil_actuator_controls_message
_Header = mavlink2.MAVLink_header

# ATT_POS_MOCAP's constructor default covariance: zeros, which MAVLink 2 truncation always cuts off, so a pose
# with the default covariance is packed without it (checked below: the default must pack to zero bytes).
_DEFAULT_COVARIANCE: Any = (_PoseMessage.__init__.__defaults__ or (None,))[-1]
try:
    _COVARIANCE_IS_ZERO = not any(struct.pack("<21f", *_DEFAULT_COVARIANCE))
except (TypeError, struct.error):
    _COVARIANCE_IS_ZERO = False


# ------------------------------------------------------------------ CRC-16/MCRF4XX
def _crc_table() -> tuple[int, ...]:
    """The 256 CRC values of one byte, reflected polynomial 0x8408 (0x1021 bit-reversed)."""
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0x8408 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


CRC_TABLE = _crc_table()


def crc16_table(data: bytes | bytearray | memoryview, crc: int = CRC_INIT) -> int:
    """CRC-16/MCRF4XX of ``data`` continuing from ``crc``, table-driven in Python (the fallback without fastcrc)."""
    table = CRC_TABLE
    for byte in data:
        crc = (crc >> 8) ^ table[(crc ^ byte) & 0xFF]
    return crc


crc16: Callable[..., int]
"""CRC-16/MCRF4XX of ``data`` continuing from ``crc`` (default 0xFFFF): fastcrc's compiled one (pymavlink's
own dependency) when it is installed, else :func:`crc16_table`."""
try:
    from fastcrc import crc16 as _fastcrc16

    crc16 = _fastcrc16.mcrf4xx
except Exception:  # pragma: no cover - depends on the installation
    crc16 = crc16_table


# ------------------------------------------------------------------ packing
class FramePacker:
    """Packs ATT_POS_MOCAP and HIL_ACTUATOR_CONTROLS for one pymavlink ``MAVLink`` object, byte for byte as
    ``msg.pack(mav)`` does, and keeps ``mav`` in step as that call would (module docstring).

    :meth:`pack` returns None for any other message, for a subclass of these two, and for a ``mav`` that
    pymavlink would not pack as a signed MAVLink 2 frame the usual way (signing on without a key): the caller
    then packs it with ``msg.pack(mav)``. Values a field cannot hold raise what pymavlink raises
    (``struct.error``, ``OverflowError``) and change nothing. One packer, like its ``mav``'s signing state, is
    for one thread (it packs into one preallocated buffer; what it returns is a copy).
    """

    def __init__(self, mav: mavlink2.MAVLink):
        self.mav = mav
        self._buffer = bytearray(_BUFFER_LEN)
        self._view = memoryview(self._buffer)
        self._secret: bytes | None = None  # the key _keyed has hashed (bytes only: immutable)
        self._keyed: Any = None  # SHA-256 state after the key: copied for each frame

    def pack(self, msg: mavlink2.MAVLink_message) -> bytes | None:
        """The frame of ``msg`` as ``msg.pack(self.mav)`` would give it, or None if this is not for the fast path."""
        kind = type(msg)
        if kind is _ActuatorMessage:
            return self.pack_actuators(msg.time_usec, msg.controls, msg.mode, msg.flags)
        if kind is _PoseMessage:
            return self.pack_pose(msg.time_usec, msg.q, msg.x, msg.y, msg.z, msg.covariance)
        return None

    def pack_pose(self, time_usec: int, q: Any, x: float, y: float, z: float,
                  covariance: Any = _DEFAULT_COVARIANCE) -> bytes | None:
        """ATT_POS_MOCAP from its fields (``q``: w, x, y, z; ``covariance``: 21 values or the default)."""
        mav = self.mav
        signing = mav.signing
        signed = signing.sign_outgoing
        if signed and signing.secret_key is None:
            return None
        buf = self._buffer
        header = (MAGIC_V2, 0, SIGNED_FLAG if signed else 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                  ATT_POS_MOCAP_ID, 0)
        if covariance is _DEFAULT_COVARIANCE and _COVARIANCE_IS_ZERO:
            _POSE_FRAME_NO_COVARIANCE.pack_into(buf, 0, *header, time_usec, q[0], q[1], q[2], q[3], x, y, z)
            end = _POSE_FRAME_NO_COVARIANCE.size
        else:
            _POSE_FRAME.pack_into(buf, 0, *header, time_usec, q[0], q[1], q[2], q[3], x, y, z,
                                  *[covariance[i] for i in range(21)])
            end = _POSE_FRAME.size
        return self._finish(end, ATT_POS_MOCAP_CRC_EXTRA, signed)

    def pack_actuators(self, time_usec: int, controls: Any, mode: int, flags: int) -> bytes | None:
        """HIL_ACTUATOR_CONTROLS from its fields (``controls``: 16 values)."""
        mav = self.mav
        signing = mav.signing
        signed = signing.sign_outgoing
        if signed and signing.secret_key is None:
            return None
        c = controls
        _ACTUATOR_FRAME.pack_into(
            self._buffer, 0, MAGIC_V2, 0, SIGNED_FLAG if signed else 0, 0, mav.seq, mav.srcSystem,
            mav.srcComponent, HIL_ACTUATOR_CONTROLS_ID, 0, time_usec, flags, c[0], c[1], c[2], c[3], c[4], c[5],
            c[6], c[7], c[8], c[9], c[10], c[11], c[12], c[13], c[14], c[15], mode)
        return self._finish(_ACTUATOR_FRAME.size, HIL_ACTUATOR_CONTROLS_CRC_EXTRA, signed)

    def _finish(self, end: int, crc_extra: int, signed: bool) -> bytes:
        """Truncate the payload packed in bytes HEADER_LEN..end-1, set its length, append CRC and signature."""
        buf = self._buffer
        view = self._view
        length = len(view[HEADER_LEN:end].tobytes().rstrip(b"\x00")) or 1  # MAVLink 2 truncation, >= 1 byte
        buf[1] = length
        end = HEADER_LEN + length
        crc = crc16(view[1:end], CRC_INIT)
        _CRC.pack_into(buf, end, (crc >> 8) ^ CRC_TABLE[(crc ^ crc_extra) & 0xFF])  # then the CRC_EXTRA byte
        end += CRC_LEN
        if signed:
            signing = self.mav.signing
            _LINK_AND_TIMESTAMP.pack_into(buf, end, signing.link_id, signing.timestamp)
            end += 7  # link id and the low 6 bytes of the timestamp
            buf[end:end + 6] = self._digest(signing.secret_key, view[:end])
            end += 6
            signing.timestamp += 1
        return view[:end].tobytes()

    def _digest(self, secret: bytes, frame: memoryview) -> bytes:
        """The first 6 bytes of SHA-256(secret + frame)."""
        if secret is not self._secret or type(secret) is not bytes:
            self._keyed = hashlib.sha256(secret)
            self._secret = secret if type(secret) is bytes else None
        digest = self._keyed.copy()
        digest.update(frame)
        return digest.digest()[:6]


# ------------------------------------------------------------------ parsing
def _pose_message(fields: tuple) -> mavlink2.MAVLink_message:
    return _PoseMessage(fields[0], list(fields[1:5]), fields[5], fields[6], fields[7], list(fields[8:29]))


def _actuator_message(fields: tuple) -> mavlink2.MAVLink_message:
    return _ActuatorMessage(fields[0], list(fields[2:18]), fields[18], fields[1])


# message id -> (payload struct, CRC_EXTRA, message from the unpacked fields)
_DECODERS: dict[int, tuple[struct.Struct, int, Callable[[tuple], mavlink2.MAVLink_message]]] = {
    ATT_POS_MOCAP_ID: (_POSE_PAYLOAD, ATT_POS_MOCAP_CRC_EXTRA, _pose_message),
    HIL_ACTUATOR_CONTROLS_ID: (_ACTUATOR_PAYLOAD, HIL_ACTUATOR_CONTROLS_CRC_EXTRA, _actuator_message),
}
_ZEROS = bytes(MAX_PAYLOAD)


def decode_frame(data: bytes | bytearray, parser: mavlink2.MAVLink | None = None) -> mavlink2.MAVLink_message | None:
    """The message of a datagram that is exactly one well-formed MAVLink 2 frame of ATT_POS_MOCAP or
    HIL_ACTUATOR_CONTROLS (magic, incompat_flags 0 or signed, length, message id, CRC), built as pymavlink's
    parser builds it; None for anything else (the caller parses it with pymavlink, which accepts or refuses).

    The signature is not checked here: pymavlink's parser does not check it either (qfc.wire.signing does,
    after parsing). ``parser``: the pymavlink ``MAVLink`` object the caller would otherwise parse with; its
    receive counters are kept in step, and one with a signing key (pymavlink would check signatures itself)
    gets None.
    """
    size = len(data)
    if size < HEADER_LEN + CRC_LEN or data[0] != MAGIC_V2 or data[8] or data[9]:
        return None
    decoder = _DECODERS.get(data[7])
    if decoder is None:
        return None
    length = data[1]
    flags = data[2]
    if flags == 0:
        signature = 0
    elif flags == SIGNED_FLAG:
        signature = SIGNATURE_LEN
    else:
        return None
    end = HEADER_LEN + length
    if size != end + CRC_LEN + signature:
        return None
    if parser is not None and parser.signing.secret_key is not None:
        return None
    payload_struct, crc_extra, build = decoder
    crc = crc16(data[1:end], CRC_INIT)
    crc = (crc >> 8) ^ CRC_TABLE[(crc ^ crc_extra) & 0xFF]  # then the CRC_EXTRA byte
    if crc != data[end] | data[end + 1] << 8:
        return None
    full = payload_struct.size
    if length < full:
        fields = payload_struct.unpack(data[HEADER_LEN:end] + _ZEROS[:full - length])
    else:
        fields = payload_struct.unpack_from(data, HEADER_LEN)
    msg = build(fields)
    msgbuf = bytearray(data)
    msg._msgbuf = msgbuf
    msg._payload = msgbuf[6:end]  # what pymavlink's decode stores (from byte 6, as it does for MAVLink 1)
    msg._crc = crc
    msg._header = _Header(data[7], flags, data[3], length, data[4], data[5], data[6])
    if parser is not None:
        parser.total_bytes_received += size
        parser.total_packets_received += 1
        if signature:
            parser.signing.sig_count += 1
    return msg
