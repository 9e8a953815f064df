"""The MAVLink 2 profile between a vessel's agent and its hull: pure encode and decode.

| direction     | message                     | content                                               |
|---------------|-----------------------------|-------------------------------------------------------|
| both          | HEARTBEAT (0)               | presence; the hull is MAV_TYPE_SURFACE_BOAT            |
| agent -> hull | HIL_ACTUATOR_CONTROLS (93)  | controls[0..k-1] thrust, controls[k..2k-1] azimuth     |
| hull -> agent | ODOMETRY (331)              | pose (NED, quaternion) and body velocities at t_k      |
| hull -> agent | ACTUATOR_OUTPUT_STATUS (375)| the thrust and azimuths the hull actually applies      |

Scaling (docs/wire.md has the full table):

- thrust i: f_i / f_max when f_i >= 0, f_i / |f_min| when f_i < 0, so +-1 is the limit on
  that side (milliAmpere: +1 = 500 N, -1 = -350 N);
- azimuth i: alpha_i / pi with alpha wrapped to [-pi, pi);
- ``time_usec``: simulation time in microseconds;
- HIL_ACTUATOR_CONTROLS ``mode``: MAV_MODE_FLAG_SAFETY_ARMED when armed; ``flags`` bit 0:
  this command belongs to a lockstep step.

MAVLink floats are float32. :func:`quantise_state` and :func:`quantise_command` give exactly
what the far end decodes, without packing a frame, so the in-process simulator can apply
the same rounding as the wire. Decoders reject non-finite fields with :class:`WireError`
and clip out-of-range controls (reporting that they did). The ``encode_*`` functions build
pymavlink messages; the agent and the hull send the same frames, byte for byte, through
``bridge.mavlink_pack``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # pymavlink picks MAVLink 1 otherwise; ODOMETRY needs 2

from pymavlink.dialects.v20 import common as mavlink

from . import jsonio
from .vessel_state import MAX_POSITION_M, MAX_SPEED_M_S

LOCKSTEP_FLAG = 1
ARMED_FLAG = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
MAX_THRUSTERS = 8  # 2 * 8 = 16 controls in HIL_ACTUATOR_CONTROLS
COMMAND_TIMEOUT_S = 1.0  # the hull's --command-timeout default: simulation seconds without a command before zero thrust
_F32 = np.float32


class WireError(ValueError):
    """A message that cannot be used (non-finite field, wrong frame, too many thrusters); ``reason``
    is one word for counters."""

    def __init__(self, message: str, reason: str = "invalid") -> None:
        super().__init__(message)
        self.reason = reason


# What a hull may report about itself (the agent refuses ODOMETRY beyond these as out of range):
# the position and speed a VesselState may carry, and a yaw rate
MAX_YAW_RATE_RAD_S = 10.0


@dataclass(frozen=True)
class ThrustLimits:
    f_min_n: float
    f_max_n: float


@dataclass(frozen=True, eq=False)
class ThrusterCommand:
    sim_time_s: float
    thrust_n: np.ndarray  # (k,)
    azimuth_rad: np.ndarray  # (k,)
    armed: bool
    lockstep: bool
    clipped: bool = False  # decoding clipped some control into [-1, 1]


@dataclass(frozen=True)
class HullState:
    sim_time_s: float
    north_m: float
    east_m: float
    yaw_rad: float
    u_m_s: float
    v_m_s: float
    r_rad_s: float

    def as_array(self) -> np.ndarray:
        return np.array([self.north_m, self.east_m, self.yaw_rad, self.u_m_s, self.v_m_s, self.r_rad_s])


def time_usec(sim_time_s: float) -> int:
    return round(sim_time_s * 1e6)


# --- commands -----------------------------------------------------------------------------


def command_controls(thrust_n, azimuth_rad, limits: ThrustLimits) -> list[float]:
    """The 16 normalised controls of HIL_ACTUATOR_CONTROLS (unused ones are 0).

    Plain floats, not numpy: for at most 16 values numpy's per-call overhead was most of the
    time (14 us against 3 us), and every operation is the same IEEE double one, so the values
    are numpy's to the bit (tests/test_wire.py compares them)."""
    k = len(thrust_n)
    if k > MAX_THRUSTERS or len(azimuth_rad) != k:
        raise WireError(f"need 1..{MAX_THRUSTERS} thrusters with one azimuth each, got {k} and {len(azimuth_rad)}")
    f = [float(v) for v in thrust_n]
    a = [(float(v) + math.pi) % (2.0 * math.pi) - math.pi for v in azimuth_rad]
    if not (all(map(math.isfinite, f)) and all(map(math.isfinite, a))):
        raise WireError("thrust and azimuth must be finite")
    f_max, f_neg = limits.f_max_n, -limits.f_min_n
    controls = [0.0] * 16
    controls[:k] = [min(max(v / f_max if v >= 0.0 else v / f_neg, -1.0), 1.0) for v in f]
    controls[k : 2 * k] = [v / math.pi for v in a]
    return controls


def encode_command(mav: mavlink.MAVLink, cmd: ThrusterCommand, limits: ThrustLimits):
    controls = command_controls(cmd.thrust_n, cmd.azimuth_rad, limits)
    return mav.hil_actuator_controls_encode(
        time_usec(cmd.sim_time_s), controls, ARMED_FLAG if cmd.armed else 0, LOCKSTEP_FLAG if cmd.lockstep else 0
    )


def _controls_to_command(controls, k: int, limits: ThrustLimits) -> tuple[np.ndarray, np.ndarray, bool]:
    c = [float(v) for v in controls[: 2 * k]]  # plain floats, as in command_controls
    if not all(map(math.isfinite, c)):
        raise WireError("non-finite control value", "non_finite")
    clipped = any(abs(v) > 1.0 for v in c)
    c = [min(max(v, -1.0), 1.0) for v in c]
    f_max, f_neg = limits.f_max_n, -limits.f_min_n
    f = np.array([v * f_max if v >= 0.0 else v * f_neg for v in c[:k]], dtype=float)
    a = [v * math.pi for v in c[k:]]
    a = np.array([-math.pi if v >= math.pi else v for v in a], dtype=float)  # +1 and -1 are the same direction
    return f, a, clipped


def decode_command(msg, k: int, limits: ThrustLimits) -> ThrusterCommand:
    """ThrusterCommand from HIL_ACTUATOR_CONTROLS for a hull with ``k`` thrusters."""
    if k > MAX_THRUSTERS:
        raise WireError(f"at most {MAX_THRUSTERS} thrusters fit one message")
    f, a, clipped = _controls_to_command(msg.controls, k, limits)
    return ThrusterCommand(
        sim_time_s=msg.time_usec / 1e6,
        thrust_n=f,
        azimuth_rad=a,
        armed=bool(msg.mode & ARMED_FLAG),
        lockstep=bool(msg.flags & LOCKSTEP_FLAG),
        clipped=clipped,
    )


def quantise_command(thrust_n: np.ndarray, azimuth_rad: np.ndarray, limits: ThrustLimits) -> np.ndarray:
    """u = [f, alpha] exactly as the hull decodes it (float32 controls), without a frame."""
    controls = command_controls(thrust_n, azimuth_rad, limits)
    k = len(thrust_n)
    wire = [float(_F32(v)) for v in controls[: 2 * k]]
    f, a, _ = _controls_to_command(wire, k, limits)
    return np.concatenate([f, a])


# --- state --------------------------------------------------------------------------------


def _odometry_fields(state: HullState) -> dict:
    half = 0.5 * state.yaw_rad
    return {
        "x": state.north_m,
        "y": state.east_m,
        "q": [math.cos(half), 0.0, 0.0, math.sin(half)],  # w, x, y, z: a rotation about down
        "vx": state.u_m_s,
        "vy": state.v_m_s,
        "yawspeed": state.r_rad_s,
    }


UNKNOWN_COVARIANCE = (math.nan,) + (0.0,) * 20  # ODOMETRY's covariances: unknown (first element NaN, per the spec)


def encode_odometry(mav: mavlink.MAVLink, state: HullState):
    f = _odometry_fields(state)
    return mav.odometry_encode(
        time_usec(state.sim_time_s),
        mavlink.MAV_FRAME_LOCAL_NED,
        mavlink.MAV_FRAME_BODY_FRD,
        f["x"],
        f["y"],
        0.0,
        f["q"],
        f["vx"],
        f["vy"],
        0.0,
        0.0,
        0.0,
        f["yawspeed"],
        list(UNKNOWN_COVARIANCE),  # lists, as the message's fields are when parsed
        list(UNKNOWN_COVARIANCE),
    )


def _state_from_fields(t_us: int, x, y, q, vx, vy, yawspeed) -> HullState:
    values = (x, y, q[0], q[3], vx, vy, yawspeed)
    if not all(math.isfinite(v) for v in values):
        raise WireError("non-finite odometry field", "non_finite")
    return HullState(
        sim_time_s=t_us / 1e6,
        north_m=float(x),
        east_m=float(y),
        yaw_rad=2.0 * math.atan2(q[3], q[0]),
        u_m_s=float(vx),
        v_m_s=float(vy),
        r_rad_s=float(yawspeed),
    )


def decode_odometry(msg) -> HullState:
    """The hull's state; refuses other frames, non-finite fields, a quaternion that is not a unit
    one and values no hull of this harness reports (:data:`MAX_POSITION_M` and so on)."""
    if msg.frame_id != mavlink.MAV_FRAME_LOCAL_NED or msg.child_frame_id != mavlink.MAV_FRAME_BODY_FRD:
        raise WireError(f"odometry frames {msg.frame_id}/{msg.child_frame_id}, expected LOCAL_NED/BODY_FRD", "frame")
    state = _state_from_fields(msg.time_usec, msg.x, msg.y, msg.q, msg.vx, msg.vy, msg.yawspeed)
    norm = math.sqrt(sum(float(v) * float(v) for v in msg.q)) if all(math.isfinite(v) for v in msg.q) else math.nan
    if not abs(norm - 1.0) <= 1e-3:
        raise WireError(f"odometry quaternion of norm {norm:.6g}", "out_of_range")
    if math.hypot(state.north_m, state.east_m) > MAX_POSITION_M or math.hypot(state.u_m_s, state.v_m_s) > MAX_SPEED_M_S:
        raise WireError("odometry position or speed beyond what a vessel here can have", "out_of_range")
    if abs(state.r_rad_s) > MAX_YAW_RATE_RAD_S:
        raise WireError(f"odometry yaw rate {state.r_rad_s:.6g} rad/s", "out_of_range")
    return state


def quantise_state(state: HullState) -> HullState:
    """The state exactly as the agent decodes it from ODOMETRY (float32 fields), without a frame."""
    f = _odometry_fields(state)
    q = [float(_F32(v)) for v in f["q"]]
    return _state_from_fields(
        time_usec(state.sim_time_s),
        float(_F32(f["x"])),
        float(_F32(f["y"])),
        q,
        float(_F32(f["vx"])),
        float(_F32(f["vy"])),
        float(_F32(f["yawspeed"])),
    )


# --- applied actuators --------------------------------------------------------------------


def encode_actuator_status(mav: mavlink.MAVLink, sim_time_s: float, thrust_n, azimuth_rad, limits: ThrustLimits):
    """ACTUATOR_OUTPUT_STATUS: the applied controls, same scaling as the command."""
    controls = command_controls(thrust_n, azimuth_rad, limits)
    return mav.actuator_output_status_encode(
        time_usec(sim_time_s), active_outputs(len(thrust_n)), controls + [0.0] * 16
    )


def active_outputs(k: int) -> int:
    """ACTUATOR_OUTPUT_STATUS ``active``: a bit for each of the 2k controls in use (thrust, azimuth)."""
    return (1 << (2 * k)) - 1


def decode_actuator_status(msg, k: int, limits: ThrustLimits) -> tuple[float, np.ndarray, np.ndarray]:
    f, a, _ = _controls_to_command(msg.actuator, k, limits)
    return msg.time_usec / 1e6, f, a


def heartbeat(mav: mavlink.MAVLink, *, hull: bool, armed: bool):
    return mav.heartbeat_encode(
        mavlink.MAV_TYPE_SURFACE_BOAT if hull else mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
        mavlink.MAV_AUTOPILOT_GENERIC,
        ARMED_FLAG if armed else 0,
        0,
        mavlink.MAV_STATE_ACTIVE,
    )


# --- ground-station telemetry -------------------------------------------------------------

# The local NED origin on the globe, for ground stations (MAVProxy, QGroundControl): the
# harbour basin at Ravnkloa, Trondheim, where milliAmpere runs. Flat-earth conversion with
# the WGS84 radii of curvature at the origin: fine for the few hundred metres of a scenario.
ORIGIN_LAT_DEG = 63.4340
ORIGIN_LON_DEG = 10.3930
_A = 6378137.0
_E2 = 6.69437999014e-3
_SIN = math.sin(math.radians(ORIGIN_LAT_DEG))
_R_MERIDIAN = _A * (1 - _E2) / (1 - _E2 * _SIN**2) ** 1.5
_R_NORMAL = _A / math.sqrt(1 - _E2 * _SIN**2)


def ned_to_geodetic(north_m: float, east_m: float) -> tuple[float, float]:
    lat = ORIGIN_LAT_DEG + math.degrees(north_m / _R_MERIDIAN)
    lon = ORIGIN_LON_DEG + math.degrees(east_m / (_R_NORMAL * math.cos(math.radians(ORIGIN_LAT_DEG))))
    return lat, lon


def geodetic_to_ned(lat_deg: float, lon_deg: float) -> tuple[float, float]:
    north = math.radians(lat_deg - ORIGIN_LAT_DEG) * _R_MERIDIAN
    east = math.radians(lon_deg - ORIGIN_LON_DEG) * _R_NORMAL * math.cos(math.radians(ORIGIN_LAT_DEG))
    return north, east


def gcs_messages(mav: mavlink.MAVLink, state: HullState) -> list:
    """GLOBAL_POSITION_INT and ATTITUDE for a ground station; ``time_boot_ms`` is simulation time."""
    lat, lon = ned_to_geodetic(state.north_m, state.east_m)
    c, s = math.cos(state.yaw_rad), math.sin(state.yaw_rad)
    v_north = c * state.u_m_s - s * state.v_m_s
    v_east = s * state.u_m_s + c * state.v_m_s
    t_ms = round(state.sim_time_s * 1000) & 0xFFFFFFFF
    heading_cdeg = round(math.degrees(state.yaw_rad) % 360.0 * 100) % 36000
    return [
        mav.global_position_int_encode(
            t_ms, round(lat * 1e7), round(lon * 1e7), 0, 0, round(v_north * 100), round(v_east * 100), 0, heading_cdeg
        ),
        mav.attitude_encode(t_ms, 0.0, 0.0, state.yaw_rad, 0.0, 0.0, state.r_rad_s),
    ]


# --- JSON views of frames, for recorders ------------------------------------------------


def _field_schema(ctype: str, length: int) -> dict:
    if ctype == "char":
        return {"type": "string"}
    if ctype in ("float", "double"):
        item = {"type": ["number", "null"], "description": "null where the frame held NaN or inf"}
    else:
        item = {"type": "integer"}
    return {"type": "array", "items": item, "minItems": length, "maxItems": length} if length else item


def message_json_schema(msg_type: str) -> dict:
    """A JSON Schema for :func:`message_to_json` of one MAVLink message type (common dialect)."""
    cls = next((c for c in mavlink.mavlink_map.values() if c.msgname == msg_type), None)
    if cls is None:
        raise KeyError(f"no MAVLink message {msg_type!r} in the common dialect")
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    fields = zip(cls.fieldnames, cls.fieldtypes, strict=True)
    props = {name: _field_schema(ctype, lengths[name]) for name, ctype in fields}
    props["_header"] = {
        "type": "object",
        "description": "frame header: system id, component id, sequence number, signed",
        "properties": {
            "sysid": {"type": "integer"},
            "compid": {"type": "integer"},
            "seq": {"type": "integer"},
            "signed": {"type": "boolean"},
        },
    }
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"mavlink.common.{msg_type}",
        "description": f"MAVLink 2 message {msg_type} (id {cls.id}), decoded by pymavlink",
        "type": "object",
        "properties": props,
        "required": list(cls.fieldnames),
    }


def json_safe(value):
    """``value`` with non-finite floats as None and bytes as text: what strict JSON can hold."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, list):
        return [json_safe(v) for v in value]
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, bytes):
        return value.decode("ascii", errors="replace")
    return value


def _fields(msg) -> dict:
    record = {name: getattr(msg, name) for name in msg.fieldnames}
    header = msg.get_header()
    record["_header"] = {
        "sysid": header.srcSystem,
        "compid": header.srcComponent,
        "seq": header.seq,
        "signed": bool(getattr(msg, "_signed", False)),
    }
    return record


def message_to_json(msg) -> dict:
    """The decoded fields of a frame, and its header, as JSON-safe values (non-finite floats become null)."""
    return json_safe(_fields(msg))


def message_to_json_bytes(msg) -> bytes:
    """:func:`message_to_json` serialised (:func:`strict_json_bytes`). Every ODOMETRY holds NaNs
    (its covariances say "unknown" so), which orjson writes as null as it goes."""
    return strict_json_bytes(_fields(msg))


def strict_json_bytes(value) -> bytes:
    """``value`` as strict JSON (non-finite floats as null, bytes as text): compact by orjson
    (bridge.jsonio), or, for what orjson cannot write (bytes, integers beyond 64 bits), the
    standard library on :func:`json_safe` of it."""
    try:
        return jsonio.dumps(value)
    except TypeError:
        return json.dumps(json_safe(value)).encode()


def frame_parser() -> mavlink.MAVLink:
    """A parser for :func:`parse_frames`; keep one per link, they are costly to create."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    return parser


def parse_frames(data: bytes, parser: mavlink.MAVLink | None = None) -> list:
    """Every whole MAVLink message in ``data`` (a frame or a concatenation); bad bytes are skipped.

    A parser keeps partial frames between calls: a tap sample always holds whole frames, so
    anything left over is garbage and is discarded before the next call.
    """
    parser = parser or frame_parser()
    out = []
    for msg in parser.parse_buffer(data) or []:
        if msg.get_type() != "BAD_DATA":
            out.append(msg)
    reset_parser(parser)
    return out


def reset_parser(parser: mavlink.MAVLink) -> None:
    """Forget a partial frame left at the end of a sample or datagram: the next one starts afresh."""
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mavlink.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False
