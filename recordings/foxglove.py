"""The same run as Foxglove draws it: well-known schemas derived from the decoded records.

The recorder hands every decoded VesselState and diagnostics record to :class:`FoxgloveChannels`,
which returns the Foxglove messages it implies; the recorder writes them into the MCAP beside
the project's own channels (nothing there changes) and, with ``fleet up --foxglove``, serves the
same messages live over the Foxglove WebSocket protocol (:class:`LiveServer`). Pure of I/O:
tests feed it records.

| topic                                | schema                  | from                         |
|--------------------------------------|-------------------------|------------------------------|
| ``foxglove/vessel/<id>/location``     | ``foxglove.LocationFix``    | each VesselState             |
| ``foxglove/tf``                       | ``foxglove.FrameTransform`` | each diagnostics record (pose) |
| ``foxglove/scene``                    | ``foxglove.SceneUpdate``    | each diagnostics record      |
| ``foxglove/separation``               | JSON ``cbf_fleet.Separation`` | the states of one instant, every vessel's |
| ``foxglove/vessel/<id>/barriers``     | JSON ``cbf_fleet.Barriers`` | each diagnostics record (h^ij per peer) |

Frames: ``world`` is east-north-up with its origin at the scenario's NED origin (Foxglove's 3D
panel looks down on z up); ``vessel_<id>`` is the hull's body frame, x forward, y to port, z up.
Positions become WGS84 latitude and longitude at the scenario's geodetic origin
(:mod:`recordings.geodesy`).

Message timestamps are the recorder's wall clock (the log time), the clock Foxglove plays by;
the simulation time is in the JSON messages (``t_s``) and in each MCAP message's publish time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from foxglove.messages import (
    ArrowPrimitive,
    Color,
    FrameTransform,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    LocationFix,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)

from bridge import jsonio

from .geodesy import DEFAULT_ORIGIN, ned_to_geodetic
from .mcap_file import Schema
from .replay import VesselGeometry, colour, state_instant

WORLD = "world"
MAX_PENDING_INSTANTS = 64  # instants held while waiting for every vessel's state of that instant


def _proto(cls) -> Schema:
    s = cls.get_schema()
    return Schema(s.name, s.encoding, bytes(s.data), "protobuf")


LOCATION_SCHEMA = _proto(LocationFix)
TRANSFORM_SCHEMA = _proto(FrameTransform)
SCENE_SCHEMA = _proto(SceneUpdate)
SEPARATION_SCHEMA = Schema.json(
    "cbf_fleet.Separation",
    {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "Separation",
        "description": "The smallest distance between any two vessels at one instant of the run",
        "type": "object",
        "properties": {
            "t_s": {"type": "number", "description": "simulation time"},
            "min_distance_m": {"type": "number"},
            "min_over_d_min": {"type": "number", "description": "min_distance_m / d_min (safe: >= 0.98)"},
            "pair": {"type": "array", "items": {"type": "integer"}, "description": "the closest two vessels"},
        },
        "required": ["t_s", "min_distance_m", "pair"],
    },
)
BARRIERS_SCHEMA = Schema.json(
    "cbf_fleet.Barriers",
    {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "Barriers",
        "description": "One vessel's barrier values h^ij, one per peer it avoided in that control period",
        "type": "object",
        "properties": {
            "t_s": {"type": "number"},
            "h": {"type": "object", "additionalProperties": {"type": "number"}, "description": "peer id -> h"},
            "min_h": {"type": ["number", "null"]},
        },
        "required": ["t_s", "h"],
    },
)


def _stamp(ns: int) -> Timestamp:
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _colour(vid: int, a: float = 1.0) -> Color:
    """The vessel's colour in the Rerun replay too (recordings.replay.colour)."""
    r, g, b = (c / 255 for c in colour(vid))
    return Color(r=r, g=g, b=b, a=a)


def _yaw_quaternion(theta: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def _finite(*values) -> bool:
    """Every value a finite number (JSON gives int or float; anything else is not one)."""
    try:
        return all(map(math.isfinite, values)) and not any(isinstance(v, (bool, str)) for v in values)
    except TypeError:  # None, a list, a string: not a number
        return False


@dataclass(frozen=True)
class Message:
    topic: str
    schema: Schema
    data: bytes


class FoxgloveChannels:
    """The Foxglove messages implied by each decoded record (``geometry``: the recording's
    ``vessels`` metadata, ``origin``: latitude and longitude of the scenario's NED origin)."""

    def __init__(
        self,
        geometry: dict[int, VesselGeometry],
        d_min_m: float,
        origin=DEFAULT_ORIGIN,
        period_s: float | None = None,
    ) -> None:
        self.geometry = geometry
        # with the control period, an instant is a step k: states stamped k T + phase (a realtime
        # fleet's hulls tick at phases of their own) are carried to k T by their velocity
        self.period_s = period_s if period_s is not None and period_s > 0 and math.isfinite(period_s) else None
        self.d_min_m = d_min_m
        self.origin = tuple(origin)
        self.ids = sorted(geometry)
        self._pending: dict[int, dict[int, tuple[float, float]]] = {}  # instant (us, or step) -> {vid: (north, east)}
        self._last_instant = -1  # the newest instant a separation was given for
        self._outlines: dict[int, list[Point3]] = {}
        self._lines: dict[int, list[LinePrimitive]] = {}
        self._circle = self._ring(d_min_m / 2) if d_min_m > 0 else None

    def topics(self) -> list[tuple[str, Schema]]:
        """Every channel this fleet's records can give (a live server declares them up front, so
        that a client sees them all when it connects, before the first message)."""
        out = [(f"foxglove/vessel/{v}/location", LOCATION_SCHEMA) for v in self.ids]
        out += [("foxglove/tf", TRANSFORM_SCHEMA), ("foxglove/scene", SCENE_SCHEMA)]
        out += [("foxglove/separation", SEPARATION_SCHEMA)] if len(self.ids) > 1 else []
        return out + [(f"foxglove/vessel/{v}/barriers", BARRIERS_SCHEMA) for v in self.ids]

    # --- states: where each vessel is on the map, and how far apart they are -------------

    def on_state(self, vid: int, record: dict, log_ns: int) -> list[Message]:
        north, east, t = record.get("north_m"), record.get("east_m"), record.get("stamp_s")
        if not _finite(north, east, t):
            return []
        lat, lon = ned_to_geodetic(north, east, self.origin)
        v_north, v_east = record.get("v_north_m_s"), record.get("v_east_m_s")
        vel = Vector3(x=v_east, y=v_north, z=0.0) if _finite(v_north, v_east) else None  # east-north-up
        fix = LocationFix(
            timestamp=_stamp(log_ns),
            frame_id=f"vessel_{vid}",
            latitude=lat,
            longitude=lon,
            velocity=vel,
            color=_colour(vid),
            metadata=[KeyValuePair(key="t_s", value=repr(float(t)))],  # the instant, in simulation time
        )
        out = [Message(f"foxglove/vessel/{vid}/location", LOCATION_SCHEMA, fix.encode())]
        out.extend(self._separation(vid, t, north, east, v_north, v_east))
        return out

    def _separation(self, vid: int, t: float, north: float, east: float, v_north=None, v_east=None) -> list[Message]:
        if len(self.ids) < 2 or vid not in self.geometry:
            return []
        key, t, (north, east) = state_instant(self.period_s, t, north, east, v_north, v_east)
        if key <= self._last_instant:
            return []  # that instant is said already (a state published twice, t_0 at a start)
        held = self._pending.setdefault(key, {})
        held[vid] = (north, east)
        if len(held) < len(self.ids):
            while len(self._pending) > MAX_PENDING_INSTANTS:  # an instant some vessel never reported
                del self._pending[min(self._pending)]
            return []
        del self._pending[key]
        self._last_instant = key
        for old in [k for k in self._pending if k < key]:
            del self._pending[old]  # an older instant can no longer be complete in order
        best = (math.inf, (0, 0))
        ids = sorted(held)
        for i, a in enumerate(ids):
            for b in ids[i + 1 :]:
                d = math.hypot(held[a][0] - held[b][0], held[a][1] - held[b][1])
                if d < best[0]:
                    best = (d, (a, b))
        record = {"t_s": t, "min_distance_m": best[0], "pair": list(best[1])}
        if self.d_min_m > 0:
            record["min_over_d_min"] = best[0] / self.d_min_m
        return [Message("foxglove/separation", SEPARATION_SCHEMA, jsonio.dumps(record))]

    # --- diagnostics: pose, scene, barrier values ----------------------------------------

    def on_diag(self, vid: int, record: dict, log_ns: int) -> list[Message]:
        x = record.get("x")
        if not (isinstance(x, list) and len(x) >= 3 and _finite(*x[:3])):
            return []
        north, east, psi = x[0], x[1], x[2]
        stamp = _stamp(log_ns)
        theta = math.pi / 2 - psi  # heading from north, clockwise -> yaw from east, counter-clockwise
        tf = FrameTransform(
            timestamp=stamp,
            parent_frame_id=WORLD,
            child_frame_id=f"vessel_{vid}",
            translation=Vector3(x=east, y=north, z=0.0),
            rotation=_yaw_quaternion(theta),
        )
        out = [
            Message("foxglove/tf", TRANSFORM_SCHEMA, tf.encode()),
            Message("foxglove/scene", SCENE_SCHEMA, self._scene(vid, record, stamp).encode()),
        ]
        peers, h = record.get("peers"), record.get("h")
        if isinstance(peers, list) and isinstance(h, list):
            values = {str(p): v for p, v in zip(peers, h, strict=False) if type(v) in (float, int) and math.isfinite(v)}
            t = record.get("t")
            barriers = {"t_s": t, "h": values, "min_h": min(values.values()) if values else None}
            out.append(Message(f"foxglove/vessel/{vid}/barriers", BARRIERS_SCHEMA, jsonio.dumps(barriers)))
        return out

    def _scene(self, vid: int, record: dict, stamp: Timestamp) -> SceneUpdate:
        geo = self.geometry.get(vid) or VesselGeometry(d_min_m=self.d_min_m)
        lines = self._lines.get(vid)
        if lines is None:  # the outline and the d_min circle are the same every tick: made once
            lines = [
                LinePrimitive(
                    type=LinePrimitiveLineType.LineLoop,
                    points=self._outline(vid, geo),
                    thickness=0.08,
                    color=_colour(vid),
                )
            ]
            if self._circle is not None:
                lines.append(
                    LinePrimitive(
                        type=LinePrimitiveLineType.LineLoop,
                        points=self._circle,
                        thickness=0.04,
                        color=_colour(vid, 0.5),
                    )
                )
            self._lines[vid] = lines
        body = SceneEntity(
            timestamp=stamp,
            frame_id=f"vessel_{vid}",
            id=f"vessel-{vid}",
            frame_locked=True,
            lines=lines,
            arrows=self._thrust_arrows(record.get("u"), geo),
        )
        entities = [body]
        markers = []
        ref = record.get("eta_ref")
        if isinstance(ref, list) and len(ref) >= 2 and _finite(*ref[:2]):
            markers.append(self._sphere(ref[0], ref[1], 0.6, _colour(vid, 0.6)))
        if geo.goal is not None and len(geo.goal) >= 2 and _finite(*geo.goal[:2]):
            markers.append(self._sphere(geo.goal[0], geo.goal[1], 1.2, _colour(vid, 0.25)))
        if markers:
            entities.append(SceneEntity(timestamp=stamp, frame_id=WORLD, id=f"targets-{vid}", spheres=markers))
        return SceneUpdate(entities=entities)

    def _outline(self, vid: int, geo: VesselGeometry) -> list[Point3]:
        pts = self._outlines.get(vid)
        if pts is None:
            half_l, half_b = geo.length_m / 2, geo.beam_m / 2
            shape = [
                (half_l, 0.0),
                (0.6 * half_l, half_b),
                (-half_l, half_b),
                (-half_l, -half_b),
                (0.6 * half_l, -half_b),
            ]
            pts = self._outlines[vid] = [Point3(x=px, y=py, z=0.0) for px, py in shape]
        return pts

    @staticmethod
    def _ring(radius: float, n: int = 48) -> list[Point3]:
        return [
            Point3(x=radius * math.cos(2 * math.pi * i / n), y=radius * math.sin(2 * math.pi * i / n), z=0.0)
            for i in range(n)
        ]

    @staticmethod
    def _sphere(north: float, east: float, size: float, colour: Color) -> SpherePrimitive:
        return SpherePrimitive(
            pose=Pose(position=Vector3(x=east, y=north, z=0.0)), size=Vector3(x=size, y=size, z=size), color=colour
        )

    @staticmethod
    def _thrust_arrows(u, geo: VesselGeometry) -> list[ArrowPrimitive]:
        k = len(geo.thrusters_xy_m)
        if not (isinstance(u, list) and len(u) >= 2 * k) or k == 0 or geo.f_max_n <= 0:
            return []
        arrows = []
        for (tx, ty), f, alpha in zip(geo.thrusters_xy_m, u[:k], u[k : 2 * k], strict=True):
            if not _finite(f, alpha) or abs(f) < 1e-9:
                continue
            # body x forward, y starboard, azimuth from x towards starboard -> x forward, y port
            angle = -alpha + (math.pi if f < 0 else 0.0)
            length = 0.5 * geo.length_m * min(1.0, abs(f) / geo.f_max_n)
            arrows.append(
                ArrowPrimitive(
                    pose=Pose(position=Vector3(x=tx, y=-ty, z=0.1), orientation=_yaw_quaternion(angle)),
                    shaft_length=0.7 * length,
                    shaft_diameter=0.05 * geo.beam_m,
                    head_length=0.3 * length,
                    head_diameter=0.12 * geo.beam_m,
                    color=Color(r=0.9, g=0.2, b=0.2, a=1.0),
                )
            )
        return arrows


def origin_from_metadata(run: dict[str, str]) -> tuple[float, float]:
    """The scenario's geodetic origin as the recording's ``run`` metadata says (default: Trondheim)."""
    try:
        return float(run["origin_latitude_deg"]), float(run["origin_longitude_deg"])
    except (KeyError, ValueError):
        return DEFAULT_ORIGIN


class LiveServer:
    """The Foxglove channels served live over the Foxglove WebSocket protocol (the SDK's server,
    in its own Rust threads: logging a message only queues it for each connected client, and a
    slow client loses its oldest messages, never the recorder's time)."""

    def __init__(self, host: str, port: int, name: str = "cbf-fleet") -> None:
        import foxglove

        self._foxglove = foxglove
        self.context = foxglove.Context()
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context)
        self._channels: dict[str, object] = {}
        self.sent = 0

    @property
    def port(self) -> int:
        return self.server.port

    def declare(self, topic: str, s: Schema):
        channel = self._channels.get(topic)
        if channel is None:
            schema = self._foxglove.Schema(name=s.name, encoding=s.encoding, data=s.data)
            channel = self._foxglove.Channel(
                topic, schema=schema, message_encoding=s.message_encoding, context=self.context
            )
            self._channels[topic] = channel
        return channel

    def send(self, message: Message, log_ns: int) -> None:
        self.declare(message.topic, message.schema).log(message.data, log_time=log_ns)
        self.sent += 1

    def close(self) -> None:
        self.server.stop()


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT`` or ``PORT`` (host 127.0.0.1); a ValueError says what was wrong."""
    host, _, port = text.rpartition(":")
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"--foxglove {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8765") from None
    if not 0 <= number <= 65535:
        raise ValueError(f"--foxglove {text!r}: port {number} is not in 0-65535")
    return host or "127.0.0.1", number
