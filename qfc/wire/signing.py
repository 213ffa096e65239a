"""MAVLink 2 message signing (https://mavlink.io/en/guide/message_signing.html) for every qfc link.

The key file (``qfc keygen``) holds 32 random bytes written as 64 hex characters, mode 0600. The 32-byte
secret on the wire is SHA-256 of those 64 characters, which is how MAVProxy's ``signing key PASSPHRASE`` (and
QGroundControl) turn a passphrase into a key: ``signing key $(cat KEYFILE)`` gives a ground station the same
secret.

Outgoing frames are signed by pymavlink (``MAVLink.signing``): link id, a timestamp in 10 us units since
2015-01-01 00:00 UTC that never goes backwards and never falls behind the wall clock (:func:`sign_outgoing`,
:func:`refresh_timestamp`). Incoming frames are checked here, not by pymavlink: pymavlink 2.4 stores a
stream's timestamp before it checks the signature, so one forged frame with a huge timestamp would lock the
real sender out. :class:`SignatureVerifier` checks the signature first and only then the stream's timestamp,
and stores nothing for a frame it refuses.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import time
from collections.abc import Callable
from pathlib import Path

KEY_BYTES = 32
KEY_HEX_CHARS = 2 * KEY_BYTES
SIGNING_EPOCH = 1420070400  # 2015-01-01 00:00:00 UTC, in Unix seconds
UNITS_PER_SECOND = 100_000  # signing timestamps count 10 us
NEW_STREAM_WINDOW = 60 * UNITS_PER_SECOND  # a stream not seen before may start at most a minute in the past
SIGNATURE_BLOCK = 13  # link id (1), timestamp (6), signature (6)
SIGNED_FLAG = 0x01  # MAVLINK_IFLAG_SIGNED in a MAVLink 2 header's incompat_flags
MAVLINK2_MAGIC = 0xFD

Clock = Callable[[], float]


class KeyFileError(Exception):
    """A key file that cannot be written or read; the message is one line that names the file."""


def secret_from_text(text: str) -> bytes:
    """The 32-byte signing secret of a key file's 64 hex characters (SHA-256, as MAVProxy's ``signing key``)."""
    return hashlib.sha256(text.encode("ascii")).digest()


def write_key(path: str | Path, force: bool = False) -> bytes:
    """Write a new key file (64 hex characters of 32 random bytes, mode 0600); returns its secret.

    Refuses to overwrite an existing file unless ``force``.
    """
    path = Path(path).expanduser()
    text = secrets.token_hex(KEY_BYTES)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    try:
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise KeyFileError(f"{path} exists; pass --force to replace it (whoever uses the old key is locked out)"
                           ) from None
    except OSError as exc:
        raise KeyFileError(f"cannot write {path}: {exc.strerror}") from None
    with os.fdopen(fd, "w") as f:
        os.fchmod(f.fileno(), 0o600)  # an existing file keeps its mode through O_TRUNC
        f.write(text + "\n")
    return secret_from_text(text)


def read_key(path: str | Path) -> bytes:
    """The signing secret of a key file; refuses a file that is not 64 hex characters or that others can read."""
    path = Path(path).expanduser()
    try:
        mode = path.stat().st_mode
        text = path.read_text(encoding="ascii", errors="replace").strip()
    except OSError as exc:
        raise KeyFileError(f"cannot read {path}: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise KeyFileError(f"{path} can be read by others (mode {stat.S_IMODE(mode):04o}); chmod 600 {path}")
    if len(text) != KEY_HEX_CHARS or any(c not in "0123456789abcdefABCDEF" for c in text):
        raise KeyFileError(f"{path} is not a qfc key ({KEY_HEX_CHARS} hex characters); write one with qfc keygen")
    return secret_from_text(text.lower())


def signing_timestamp(clock: Clock = time.time) -> int:
    """Now, as a MAVLink signing timestamp (10 us units since 2015-01-01 UTC)."""
    return int((max(clock(), SIGNING_EPOCH) - SIGNING_EPOCH) * UNITS_PER_SECOND)


def sign_outgoing(packer, secret: bytes, link_id: int, clock: Clock = time.time) -> None:
    """Make a pymavlink ``MAVLink`` object sign every frame it packs with ``secret`` on ``link_id``."""
    packer.signing.secret_key = secret
    packer.signing.link_id = link_id
    packer.signing.sign_outgoing = True
    packer.signing.timestamp = signing_timestamp(clock)


def refresh_timestamp(packer, clock: Clock = time.time) -> None:
    """Before packing: the outgoing timestamp is the newer of the wall clock and the last one sent + 1
    (pymavlink adds 1 per frame), so a receiver that sees this stream for the first time takes it as new."""
    packer.signing.timestamp = max(packer.signing.timestamp, signing_timestamp(clock))


class SignatureVerifier:
    """Accepts a received MAVLink frame only if it is signed with our secret and newer than the last frame
    accepted on its stream (link id, system id, component id).

    ``streams`` holds the newest accepted timestamp of each stream; it changes only after a signature checked
    out, so a frame that is refused changes nothing.
    """

    def __init__(self, secret: bytes, clock: Clock = time.time):
        self.secret = secret
        self.clock = clock
        self.streams: dict[tuple[int, int, int], int] = {}

    def refusal(self, frame: bytes | bytearray) -> str | None:
        """None if ``frame`` (one whole MAVLink frame) is accepted, else the reason: "unsigned",
        "bad_signature" or "replayed" (a timestamp not newer than its stream's, or a new stream more than a
        minute in the past)."""
        if len(frame) < 10 + SIGNATURE_BLOCK or frame[0] != MAVLINK2_MAGIC or not frame[2] & SIGNED_FLAG:
            return "unsigned"
        expected = hashlib.sha256(self.secret + bytes(frame[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(frame[-6:])):
            return "bad_signature"
        stream = (frame[-SIGNATURE_BLOCK], frame[5], frame[6])
        timestamp = int.from_bytes(frame[-12:-6], "little")
        last = self.streams.get(stream)
        if last is not None and timestamp <= last:
            return "replayed"
        if last is None and timestamp + NEW_STREAM_WINDOW < signing_timestamp(self.clock):
            return "replayed"
        self.streams[stream] = timestamp
        return None
