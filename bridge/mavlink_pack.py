"""The hull link's per-tick frames packed straight from their values: the bytes ``mav.send`` writes.

pymavlink sends a frame by building a message object, packing it, building a header object,
and signing it, each through a few layers of Python. The hull link sends three frames every
control period (HIL_ACTUATOR_CONTROLS from the agent, ODOMETRY and ACTUATOR_OUTPUT_STATUS from
the hull), and in a fleet of processes that Python ran at about a third of a millisecond a
vessel-tick (docs/results.md). :func:`pack` writes the same frame from the message's values in
wire order with the message class's own struct, id and CRC extra, the dialect's CRC and
SHA-256 signing, and moves the MAVLink object's state on exactly as ``send`` does: sequence
number, signing timestamp, counters and the send callback (the agents' MAVLink tap). The frame
is byte for byte pymavlink's (tests/test_wire.py packs each kind both ways, signed and not).

Only MAVLink 2 is packed here (the profile's wire, bridge.mavlink_profile); the rarer frames
(HEARTBEAT, the ground station's) still go through pymavlink.
"""

from __future__ import annotations

import hashlib
import struct

from . import mavlink_profile as mp
from .mavlink_profile import mavlink

if float(mavlink.WIRE_PROTOCOL_VERSION) != 2.0:  # bridge.mavlink_profile sets MAVLINK20 before the import
    raise ImportError("bridge.mavlink_pack packs MAVLink 2 frames; pymavlink was loaded for MAVLink 1")

_HEADER = struct.Struct("<BBBBBBBHB")  # magic, length, incompat, compat, seq, system, component, id (24 bits)
_CRC = struct.Struct("<H")
_SIGNATURE_HEAD = struct.Struct("<BQ")  # link id and a 48-bit timestamp: the first 7 bytes of this
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED


class _Sent:
    """What the send callback gets for a packed frame: the one thing the taps read of a message."""

    __slots__ = ("_msgbuf",)

    def __init__(self, buf: bytes) -> None:
        self._msgbuf = buf

    def get_msgbuf(self) -> bytes:
        return self._msgbuf


def pack(mav: mavlink.MAVLink, cls, values) -> bytes:
    """One frame of message class ``cls`` (e.g. ``mavlink.MAVLink_odometry_message``) from its
    field values in wire order, arrays flattened (``cls.unpacker``'s order); ``mav`` counts it as sent."""
    payload = cls.unpacker.pack(*values)
    length = len(payload)
    while length > 1 and payload[length - 1] == 0:  # MAVLink 2 drops trailing zero bytes
        length -= 1
    signing = mav.signing
    signed = signing.sign_outgoing
    msg_id = cls.id
    head = _HEADER.pack(
        253,
        length,
        _SIGNED if signed else 0,
        0,
        mav.seq,
        mav.srcSystem,
        mav.srcComponent,
        msg_id & 0xFFFF,
        msg_id >> 16,
    )
    buf = head + payload[:length]
    buf += _CRC.pack(mavlink.x25crc(buf[1:] + bytes((cls.crc_extra,))).crc)
    if signed:
        buf += _SIGNATURE_HEAD.pack(signing.link_id, signing.timestamp)[:7]
        buf += hashlib.sha256(signing.secret_key + buf).digest()[:6]
        signing.timestamp += 1
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    mav.total_bytes_sent += len(buf)
    if mav.send_callback is not None and mav.send_callback_args is not None and mav.send_callback_kwargs is not None:
        mav.send_callback(_Sent(buf), *mav.send_callback_args, **mav.send_callback_kwargs)
    return buf


def write(mav: mavlink.MAVLink, *frames: bytes) -> None:
    """Frames from :func:`pack` in one write: over UDP, one datagram holding every frame.

    MAVLink over UDP allows several frames in a datagram, and every reader here takes them
    (bridge.mavlink_input). One datagram instead of two is one wake-up fewer for the reader,
    which on a virtual machine costs more CPU than the frames' parsing."""
    mav.file.write(frames[0] if len(frames) == 1 else b"".join(frames))


# --- the profile's frames (bridge.mavlink_profile has the scaling and the encoders' pymavlink twins)


def command_frame(mav: mavlink.MAVLink, cmd: mp.ThrusterCommand, limits: mp.ThrustLimits) -> bytes:
    """HIL_ACTUATOR_CONTROLS of ``cmd``: the frame of ``mav.send(mp.encode_command(mav, cmd, limits))``."""
    controls = mp.command_controls(cmd.thrust_n, cmd.azimuth_rad, limits)
    mode = mp.ARMED_FLAG if cmd.armed else 0
    flags = mp.LOCKSTEP_FLAG if cmd.lockstep else 0
    return pack(
        mav, mavlink.MAVLink_hil_actuator_controls_message, (mp.time_usec(cmd.sim_time_s), flags, *controls, mode)
    )


def report_frames(
    mav: mavlink.MAVLink, state: mp.HullState, thrust_n, azimuth_rad, limits: mp.ThrustLimits
) -> tuple[bytes, bytes]:
    """A hull's report: ODOMETRY of ``state`` and ACTUATOR_OUTPUT_STATUS of the applied inputs, the
    frames of ``mp.encode_odometry`` and ``mp.encode_actuator_status`` sent in that order."""
    f = mp._odometry_fields(state)
    t_us = mp.time_usec(state.sim_time_s)
    odometry = pack(
        mav,
        mavlink.MAVLink_odometry_message,
        (t_us, f["x"], f["y"], 0.0, *f["q"], f["vx"], f["vy"], 0.0, 0.0, 0.0, f["yawspeed"], *mp.UNKNOWN_COVARIANCE,
         *mp.UNKNOWN_COVARIANCE, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, 0, 0, 0),
    )  # fmt: skip
    controls = mp.command_controls(thrust_n, azimuth_rad, limits)
    active = mp.active_outputs(len(thrust_n))
    status = pack(mav, mavlink.MAVLink_actuator_output_status_message, (t_us, active, *controls, *(0.0,) * 16))
    return odometry, status
