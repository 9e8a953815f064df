"""VesselState: what a vessel publishes about itself over Zenoh (position and velocity only).

Payload, little-endian, 48 bytes, version 1:

| offset | type    | field        | unit |
|-------:|---------|--------------|------|
| 0      | uint8   | version (1)  |      |
| 1      | uint8   | reserved (0) |      |
| 2      | uint16  | vessel id    |      |
| 4      | uint32  | seq          | restarts at 0 when the publisher restarts |
| 8      | float64 | stamp        | simulation time, s |
| 16     | float64 | north        | m, NED |
| 24     | float64 | east         | m |
| 32     | float64 | v_north      | m/s |
| 40     | float64 | v_east       | m/s |

float64 on purpose: peers see the publisher's own (already float32-quantised) state without
a second rounding. :data:`JSON_SCHEMA` describes the decoded message for recorders.

:func:`decode_state` refuses, with the reason in :attr:`StateDecodeError.reason`: a payload
that is not 48 bytes (``size``), another version (``version``), NaN or inf (``non_finite``),
and values no vessel of this harness can have (``out_of_range``): a negative stamp (the
simulation clock starts at 0), a position more than :data:`MAX_POSITION_M` from the origin, a
speed above :data:`MAX_SPEED_M_S`. Whether the stamp is plausible *now* is the receiver's
business (vehicle_agent.peers).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

VERSION = 1
_LAYOUT = struct.Struct("<BBHIddddd")
SIZE = _LAYOUT.size  # 48
MAX_ID = 0xFFFF
MAX_POSITION_M = 1.0e6  # 1000 km from the scenario's origin: far beyond any scenario, well inside float32
MAX_SPEED_M_S = 50.0  # about 100 knots; milliAmpere does 1-2 m/s, CSAD at full scale a few m/s
MAX_STAMP_S = 1.0e9  # about 30 years of simulation time

JSON_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "VesselState",
    "description": "Position and NED velocity a vessel publishes about itself (bridge.vessel_state, version 1)",
    "type": "object",
    "properties": {
        "version": {"type": "integer", "const": VERSION},
        "id": {"type": "integer", "minimum": 0, "maximum": MAX_ID},
        "seq": {"type": "integer", "minimum": 0},
        "stamp_s": {"type": "number", "description": "simulation time, s"},
        "north_m": {"type": "number"},
        "east_m": {"type": "number"},
        "v_north_m_s": {"type": "number"},
        "v_east_m_s": {"type": "number"},
    },
    "required": ["version", "id", "seq", "stamp_s", "north_m", "east_m", "v_north_m_s", "v_east_m_s"],
}


class StateDecodeError(ValueError):
    """A payload that is not a valid VesselState; ``reason`` is one word for counters."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class VesselState:
    id: int
    seq: int
    stamp_s: float
    north_m: float
    east_m: float
    v_north_m_s: float
    v_east_m_s: float

    def as_peer_row(self) -> tuple[float, float, float, float]:
        """The (north, east, v_north, v_east) row the barrier functions take."""
        return (self.north_m, self.east_m, self.v_north_m_s, self.v_east_m_s)

    def to_json(self) -> dict:
        return {
            "version": VERSION,
            "id": self.id,
            "seq": self.seq,
            "stamp_s": self.stamp_s,
            "north_m": self.north_m,
            "east_m": self.east_m,
            "v_north_m_s": self.v_north_m_s,
            "v_east_m_s": self.v_east_m_s,
        }


def _out_of_range(stamp: float, north: float, east: float, v_north: float, v_east: float) -> str | None:
    if not 0.0 <= stamp <= MAX_STAMP_S:
        return f"stamp {stamp!r} s outside [0, {MAX_STAMP_S:g}]"
    if math.hypot(north, east) > MAX_POSITION_M:
        return f"position ({north!r}, {east!r}) m more than {MAX_POSITION_M:g} m from the origin"
    if math.hypot(v_north, v_east) > MAX_SPEED_M_S:
        return f"speed ({v_north!r}, {v_east!r}) m/s above {MAX_SPEED_M_S:g} m/s"
    return None


def encode_state(state: VesselState) -> bytes:
    values = (state.stamp_s, state.north_m, state.east_m, state.v_north_m_s, state.v_east_m_s)
    if not all(math.isfinite(v) for v in values):
        raise ValueError("a VesselState must be finite")
    if not 0 <= state.id <= MAX_ID or not 0 <= state.seq <= 0xFFFFFFFF:
        raise ValueError(f"id must be 0..{MAX_ID} and seq a uint32")
    if (why := _out_of_range(*values)) is not None:
        raise ValueError(f"a VesselState out of range: {why}")
    return _LAYOUT.pack(VERSION, 0, state.id, state.seq, *values)


def decode_state(payload: bytes | bytearray | memoryview) -> VesselState:
    if len(payload) != SIZE:
        raise StateDecodeError("size", f"VesselState payload is {len(payload)} bytes, expected {SIZE}")
    version, _, vid, seq, stamp, north, east, vn, ve = _LAYOUT.unpack(bytes(payload))
    if version != VERSION:
        raise StateDecodeError("version", f"VesselState version {version}, this build reads {VERSION}")
    finite = math.isfinite
    if not (finite(stamp) and finite(north) and finite(east) and finite(vn) and finite(ve)):
        raise StateDecodeError("non_finite", "VesselState with a non-finite field")
    if (why := _out_of_range(stamp, north, east, vn, ve)) is not None:
        raise StateDecodeError("out_of_range", f"VesselState {why}")
    return VesselState(id=vid, seq=seq, stamp_s=stamp, north_m=north, east_m=east, v_north_m_s=vn, v_east_m_s=ve)
