"""Export one vessel's MAVLink link from a recording as a ``.tlog``.

A tlog is what MAVProxy and QGroundControl write: each frame preceded by its receive time,
a big-endian unsigned 64-bit count of microseconds since the Unix epoch. pymavlink's
``mavutil.mavlink_connection("x.tlog")`` and ``mavlogdump.py`` read it. The frames are the
raw bytes the agent's tap published (both directions interleaved by receive time); the
times are the recorder's ``log_time``. A tap sample may hold several frames (the hull's report
is one datagram of two); each gets the sample's time, as a tlog reader wants one per frame.
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

from .mcap_file import iter_messages

_TAP = re.compile(r"^fleet/[^/]+/vessel/(\d+)/mavlink/(to_hull|from_hull)$")


def export_tlog(path: str | Path, vessel_id: int, out: str | Path, direction: str = "both") -> dict[str, int]:
    frames = []
    for channel, _schema, message in iter_messages(path):
        m = _TAP.match(channel.topic)
        if m is None or int(m.group(1)) != vessel_id:
            continue
        if direction != "both" and m.group(2) != direction:
            continue
        frames.append((message.log_time, m.group(2), message.data))
    if not frames:
        raise LookupError(f"{path}: no MAVLink link recorded for vessel {vessel_id}")
    frames.sort(key=lambda f: f[0])  # stable: equal times keep file order
    counts = {"to_hull": 0, "from_hull": 0}
    with open(out, "wb") as f:
        for log_ns, side, data in frames:
            stamp = struct.pack(">Q", log_ns // 1000)
            for frame in split_frames(bytes(data)):
                f.write(stamp)
                f.write(frame)
                counts[side] += 1
    return counts


_V1, _V2 = 0xFE, 0xFD


def split_frames(data: bytes) -> list[bytes]:
    """The MAVLink frames one after another in ``data``, by their headers' lengths. Bytes that do
    not start a whole frame end the split: they stay together as the last piece, as recorded."""
    pieces, at = [], 0
    while at < len(data):
        magic = data[at]
        if magic == _V2 and at + 3 <= len(data):
            size = 10 + data[at + 1] + 2 + (13 if data[at + 2] & 1 else 0)
        elif magic == _V1 and at + 2 <= len(data):
            size = 6 + data[at + 1] + 2
        else:
            size = 0
        if size == 0 or at + size > len(data):
            pieces.append(data[at:])
            break
        pieces.append(data[at : at + size])
        at += size
    return pieces
