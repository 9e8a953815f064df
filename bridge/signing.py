"""MAVLink 2 message signing on an agent-hull link: key files and the pymavlink hook-up.

A key is 32 random bytes, written as 64 hex digits to a file only its owner may read
(mode 0600): ``fleet up`` writes one per vessel per run and hands both processes the *path*
(``--signing-key-file``), never the key, so it shows up on no command line and in no log.

With a key, a process signs what it sends and accepts only frames signed with the same key
and a timestamp newer than the last one of that stream: unsigned frames, frames signed with
another key and replayed frames are dropped and counted (:func:`counts`). pymavlink records a
stream's timestamp before it checks the signature, so a forged frame with a far-future
timestamp would lock the genuine sender out; :func:`enable` installs a check that verifies
the signature first.
"""

from __future__ import annotations

import hashlib
import secrets
import struct
import sys
import types
from pathlib import Path

from .private_file import read_private, write_private

KEY_BYTES = 32
_NEW_STREAM_SLACK = 6000 * 1000  # 60 s in signing units (10 us), as pymavlink allows


class SigningError(ValueError):
    """A key file that cannot be used, with why."""


def write_key_file(path: str | Path) -> Path:
    """A fresh random key, in a new file created with mode 0600 (fails if the file exists)."""
    return write_private(path, secrets.token_hex(KEY_BYTES) + "\n", exclusive=True)


def read_key_file(path: str | Path) -> bytes:
    text = read_private(path, "signing key file", SigningError).strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        raise SigningError(f"signing key file {path}: expected {2 * KEY_BYTES} hex digits")
    return key


def enable(conn, key: bytes) -> None:
    """Sign outgoing frames on ``conn`` (a pymavlink connection) and accept only signed ones."""
    mav = conn.mav
    conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=_reject)
    mav.replayed_count = 0
    mav.check_signature = types.MethodType(_check_signature, mav)


def counts(conn) -> dict[str, int]:
    """Frames accepted with a good signature, and rejected: bad signature (wrong key), replayed, unsigned."""
    sig = conn.mav.signing
    replayed = getattr(conn.mav, "replayed_count", 0)
    return {
        "good": sig.goodsig_count,
        "bad_signature": sig.badsig_count - replayed,
        "replayed": replayed,
        "unsigned": sig.reject_count - sig.badsig_count,
    }


def warn_unsigned(name: str, endpoint: str) -> None:
    print(
        f"{name}: WARNING: MAVLink link {endpoint} is NOT SIGNED: anyone who can reach it can command this "
        "vessel or feed it a false state. Give --signing-key-file (fleet up does) unless the other end cannot sign.",
        file=sys.stderr,
        flush=True,
    )


def _reject(mav, msg_id: int) -> bool:
    return False  # unsigned frames are never accepted once a key is set (pymavlink then counts them)


def _check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """pymavlink's check, reordered: the signature first, then the stream's timestamp."""
    key = self.signing.secret_key
    digest = hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6]
    if digest != bytes(msgbuf[-6:]):
        return False
    low, high = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
    timestamp = low + (high << 32)
    stream = (msgbuf[-13], src_system, src_component)
    last = self.signing.stream_timestamps.get(stream)
    stale_new = last is None and timestamp + _NEW_STREAM_SLACK < self.signing.timestamp
    if (last is not None and timestamp <= last) or stale_new:
        self.replayed_count += 1
        return False
    self.signing.stream_timestamps[stream] = timestamp
    self.signing.timestamp = max(self.signing.timestamp, timestamp)
    return True
