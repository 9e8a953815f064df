"""What a process reads from its MAVLink endpoint, one input at a time, each one accounted for.

pymavlink's ``recv_match`` hands out frames, drops the types nobody asked for and reports
garbage as any number of BAD_DATA pseudo-messages, so nobody can say what became of a given
datagram. :class:`MavlinkInput` reads a UDP endpoint itself, one datagram at a time (MAVLink
over UDP puts whole frames in a datagram; a frame is never split across two), and gives every
datagram exactly one verdict in :attr:`MavlinkInput.counts`:

- ``accepted``: it held at least one frame of a wanted type that passed the link's checks
  (CRC, and with a signing key the signature and the stream's timestamp);
- ``oversized``: longer than :data:`MAX_DATAGRAM_BYTES` (a MAVLink 2 frame is at most 280), not parsed;
- ``unsigned``, ``bad_signature``, ``replayed``: a key is set and its frame failed signing
  (bridge.signing); ``malformed``: a frame with a bad CRC, length or flags; ``garbage``: no
  frame in it at all; ``unknown_message``: a message id outside the common dialect;
  ``unwanted``: a good frame of a type this process does not take.

The verdict of a datagram without an accepted frame is that of its first bad frame. For a
``udpin`` endpoint (the hull) the sender's address becomes one the process answers only once a
datagram from it is accepted: garbage does not make the hull talk to strangers.

Stream endpoints (TCP, serial) have no datagrams; there every frame pymavlink parses gets the
verdict instead. A ``tap`` (the agent's MAVLink tap, docs/recordings.md) is handed the bytes of
the accepted frames of each datagram, joined, once per datagram (per frame on a stream). What
the caller then finds wrong with an accepted frame's content (NaN, out of range, a stamp from
the future) it counts itself (``invalid``).

At most one line per verdict every 10 s goes to the log (bridge.process.RateLimitedLog).
"""

from __future__ import annotations

import select
import time
from collections import Counter
from collections.abc import Callable

from . import mavlink_profile as mp
from .process import RateLimitedLog

MAX_DATAGRAM_BYTES = 2048
BURST = 256  # datagrams one poll reads at most, so that the caller gets its turn
REJECTIONS = (
    "oversized",
    "garbage",
    "malformed",
    "unsigned",
    "bad_signature",
    "replayed",
    "unknown_message",
    "unwanted",
)


class MavlinkInput:
    """Accepted frames of the ``wanted`` types from ``conn`` (a pymavlink connection), counting every input."""

    def __init__(self, conn, wanted: set[str], log: RateLimitedLog, tap: Callable[[bytes], None] | None = None) -> None:
        from pymavlink import mavutil

        self.conn = conn
        self.wanted = set(wanted)
        self.log = log
        self.tap = tap
        self.counts: Counter[str] = Counter()
        self.invalid: Counter[str] = Counter()  # accepted frames whose content the caller refused
        self.burst = 0  # datagrams the last poll of a UDP endpoint read: BURST means more may be waiting
        self._udp = isinstance(conn, mavutil.mavudp)
        self._server = self._udp and conn.udp_server
        if self._server:  # pymavlink answers every address in clients: only those we accepted a frame from
            conn.clients.clear()

    def refuse(self, kind: str, line: str) -> None:
        """The caller found an accepted frame's content unusable: count it under ``invalid``."""
        self.invalid[kind] += 1
        self.log(kind, line)

    def summary(self) -> dict:
        return {"inputs": dict(self.counts), "invalid": dict(self.invalid)}

    def rejected(self) -> int:
        """Inputs refused so far: datagrams (or stream frames) and accepted frames refused for their content."""
        return sum(self.counts[kind] for kind in REJECTIONS) + sum(self.invalid.values())

    def poll(self, timeout: float) -> list:
        """Wait up to ``timeout`` s for input; return the accepted frames of everything that came."""
        if not self._udp:
            return self._poll_stream(timeout)
        sock = self.conn.port
        self.burst = 0
        ready, _, _ = select.select([sock], [], [], max(0.0, timeout))
        if not ready:
            return []
        out = []
        for _ in range(BURST):
            try:
                data, addr = sock.recvfrom(65535)
            except OSError:  # nothing more (EAGAIN), or ECONNREFUSED from an earlier send to a closed port
                break
            self.burst += 1
            frames = self._datagram(data)
            if frames and self._server and addr not in self.conn.clients:
                self.conn.clients.add(addr)
                self.conn.clients_last_alive[addr] = time.time()
            out.extend(frames)
        return out

    def _datagram(self, data: bytes) -> list:
        self.counts["datagrams"] += 1
        if len(data) > MAX_DATAGRAM_BYTES:
            return self._reject("oversized", f"datagram of {len(data)} bytes (at most {MAX_DATAGRAM_BYTES})")
        mav = self.conn.mav
        frames, first = [], None
        before = _signing_state(mav)
        try:  # one frame at a time, as parse_buffer does, so each frame's signing verdict is its own
            msg = mav.parse_char(data)
            while msg is not None:
                verdict = self._frame_verdict(msg, before)
                before = _signing_state(mav)
                if verdict is None:
                    frames.append(msg)
                elif first is None:
                    first = (verdict, _describe(msg))
                msg = mav.parse_char(b"")
        except Exception as exc:  # robust parsing should not raise; if pymavlink does, the input is bad
            first = first or ("malformed", f"frame pymavlink could not parse ({exc})")
        mp.reset_parser(mav)
        if frames:
            self.counts["accepted"] += 1
            for msg in frames:
                self.conn.post_message(msg)  # pymavlink's bookkeeping and message hooks
            if self.tap is not None:  # one sample for the datagram, not one per frame
                self.tap(b"".join([bytes(msg.get_msgbuf()) for msg in frames]))
            return frames
        kind, line = first or ("garbage", f"datagram of {len(data)} bytes with no MAVLink frame in it")
        return self._reject(kind, line)

    def _frame_verdict(self, msg, before: tuple[int, int]) -> str | None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            reason = getattr(msg, "reason", "")
            if reason == "Invalid signature":
                bad, replayed = (a - b for a, b in zip(_signing_state(self.conn.mav), before, strict=True))
                if replayed:
                    return "replayed"
                return "bad_signature" if bad else "unsigned"
            return "garbage" if reason == "Bad prefix" else "malformed"
        if kind.startswith("UNKNOWN"):
            return "unknown_message"
        if kind not in self.wanted:
            return "unwanted"
        return None

    def _reject(self, kind: str, line: str) -> list:
        self.counts[kind] += 1
        self.log(kind, line)
        return []

    def _poll_stream(self, timeout: float) -> list:
        deadline = time.monotonic() + timeout
        out = []
        while True:
            before = _signing_state(self.conn.mav)
            msg = self.conn.recv_msg()
            if msg is None:
                if out or time.monotonic() >= deadline:
                    return out
                self.conn.select(min(0.005, max(0.0, deadline - time.monotonic())))
                continue
            self.counts["frames"] += 1
            verdict = self._frame_verdict(msg, before)
            if verdict is None:
                self.counts["accepted"] += 1
                out.append(msg)
                if self.tap is not None:
                    self.tap(bytes(msg.get_msgbuf()))
            else:
                self._reject(verdict, _describe(msg))


def _signing_state(mav) -> tuple[int, int]:
    return mav.signing.badsig_count, getattr(mav, "replayed_count", 0)


def _describe(msg) -> str:
    kind = msg.get_type()
    if kind == "BAD_DATA":
        return f"bad frame ({getattr(msg, 'reason', '?')})"
    return f"{kind} frame"
