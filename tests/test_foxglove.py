"""Foxglove's channels, derived from decoded records (recordings.foxglove), without a process."""

from __future__ import annotations

import json
import math

import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from bridge.vessel_state import VesselState, encode_state
from recordings.foxglove import BARRIERS_SCHEMA, SEPARATION_SCHEMA, FoxgloveChannels, parse_address
from recordings.geodesy import DEFAULT_ORIGIN, geodetic_to_ned, ned_to_geodetic
from recordings.mcap_file import RecordingWriter, iter_messages
from recordings.recorder import SampleWriter
from recordings.replay import VesselGeometry


def decoder(schema_name: str, data: bytes):
    """A protobuf class for ``schema_name`` from the schema's own FileDescriptorSet (as Foxglove reads it)."""
    files = descriptor_pb2.FileDescriptorSet.FromString(data)
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def _channels(n: int = 2) -> FoxgloveChannels:
    geo = VesselGeometry(length_m=5.0, beam_m=2.8, thrusters_xy_m=[[-1.8, 0.0], [1.8, 0.0]], f_max_n=500.0,
                         d_min_m=10.0, goal=[50.0, 0.0, 0.0])  # fmt: skip
    return FoxgloveChannels({vid: geo for vid in range(1, n + 1)}, 10.0)


def _state(vid, t, north, east):
    return {"id": vid, "seq": 0, "stamp_s": t, "north_m": north, "east_m": east, "v_north_m_s": 1.0, "v_east_m_s": 0.0}


@pytest.mark.parametrize("north, east", [(0.0, 0.0), (123.4, -56.7), (-300.0, 450.0)])
def test_geodetic_positions_convert_back_exactly(north, east):
    lat, lon = ned_to_geodetic(north, east)
    assert geodetic_to_ned(lat, lon) == pytest.approx((north, east), abs=1e-6)
    # at 63.4 N a degree of latitude is 111.47 km and a degree of longitude 49.92 km (WGS84)
    assert (lat - DEFAULT_ORIGIN[0]) * 111_470 == pytest.approx(north, rel=1e-4, abs=1e-9)
    assert (lon - DEFAULT_ORIGIN[1]) * 49_920 == pytest.approx(east, rel=1e-4, abs=1e-9)


def test_a_state_is_a_location_fix_and_the_instant_every_vessel_reported_is_a_separation():
    ch = _channels(2)
    first = ch.on_state(1, _state(1, 1.0, 10.0, 20.0), 5_000_000_000)
    assert [m.topic for m in first] == ["foxglove/vessel/1/location"]  # vessel 2 has not said where it is at 1.0
    cls = decoder(first[0].schema.name, first[0].schema.data)
    fix = cls.FromString(first[0].data)
    assert geodetic_to_ned(fix.latitude, fix.longitude) == pytest.approx((10.0, 20.0), abs=1e-8)
    assert fix.timestamp.seconds == 5 and fix.frame_id == "vessel_1"
    second = ch.on_state(2, _state(2, 1.0, 13.0, 24.0), 5_000_000_000)
    assert [m.topic for m in second] == ["foxglove/vessel/2/location", "foxglove/separation"]
    sep = json.loads(second[1].data)
    assert sep == {"t_s": 1.0, "min_distance_m": 5.0, "pair": [1, 2], "min_over_d_min": 0.5}
    assert second[1].schema is SEPARATION_SCHEMA
    again = ch.on_state(2, _state(2, 1.0, 13.0, 24.0), 5_000_000_000)  # the same instant said twice
    assert [m.topic for m in again] == ["foxglove/vessel/2/location"]


def test_a_diagnostics_record_is_a_pose_a_scene_and_the_barrier_values():
    ch = _channels(2)
    record = {"t": 2.0, "x": [10.0, 20.0, math.pi / 2, 1.0, 0.0, 0.0], "u": [100.0, -250.0, 0.0, 0.5],
              "eta_ref": [11.0, 21.0, 0.0], "peers": [2], "h": [3.5]}  # fmt: skip
    out = {m.topic: m for m in ch.on_diag(1, record, 7_000_000_000)}
    assert set(out) == {"foxglove/tf", "foxglove/scene", "foxglove/vessel/1/barriers"}
    tf = decoder(out["foxglove/tf"].schema.name, out["foxglove/tf"].schema.data).FromString(out["foxglove/tf"].data)
    # heading east (psi = 90 deg) in the east-north-up world is yaw 0: no rotation
    assert (tf.translation.x, tf.translation.y) == (20.0, 10.0) and tf.rotation.w == pytest.approx(1.0)
    assert tf.parent_frame_id == "world" and tf.child_frame_id == "vessel_1"
    scene_msg = out["foxglove/scene"]
    scene = decoder(scene_msg.schema.name, scene_msg.schema.data).FromString(scene_msg.data)
    body, targets = scene.entities
    assert body.id == "vessel-1" and body.frame_id == "vessel_1" and body.frame_locked
    assert len(body.lines) == 2 and len(body.lines[1].points) == 48  # the hull, the d_min/2 circle
    assert max(p.x for p in body.lines[1].points) == pytest.approx(5.0)
    # the aft thruster pushes ahead, the forward one (negative thrust, azimuth 0.5 rad to starboard) back
    aft, fwd = body.arrows
    assert aft.pose.position.x == pytest.approx(-1.8) and aft.pose.orientation.w == pytest.approx(1.0)
    yaw = 2 * math.atan2(fwd.pose.orientation.z, fwd.pose.orientation.w)
    assert math.cos(yaw) == pytest.approx(math.cos(-0.5 + math.pi)) and math.sin(yaw) == pytest.approx(
        math.sin(-0.5 + math.pi)
    )
    assert targets.frame_id == "world" and [(s.pose.position.x, s.pose.position.y) for s in targets.spheres] == [
        (21.0, 11.0),
        (0.0, 50.0),
    ]
    barriers = out["foxglove/vessel/1/barriers"]
    assert (
        json.loads(barriers.data) == {"t_s": 2.0, "h": {"2": 3.5}, "min_h": 3.5} and barriers.schema is BARRIERS_SCHEMA
    )


@pytest.mark.parametrize(
    "kind, record",
    [
        ("state", {"stamp_s": 1.0, "north_m": float("nan"), "east_m": 0.0}),
        ("state", {"stamp_s": "soon", "north_m": 0.0, "east_m": 0.0}),
        ("diag", {"t": 1.0, "x": [1.0]}),
        ("diag", {"t": 1.0, "x": None}),
        ("diag", {"t": 1.0, "x": [float("inf"), 0.0, 0.0]}),
    ],
)
def test_a_record_without_a_usable_position_gives_no_foxglove_message(kind, record):
    ch = _channels(2)
    assert (ch.on_state(1, record, 0) if kind == "state" else ch.on_diag(1, record, 0)) == []


def test_a_record_the_derivation_fails_on_is_counted_and_the_recording_goes_on(tmp_path):
    class Broken(FoxgloveChannels):
        def on_diag(self, vid, record, log_ns):
            raise RuntimeError("boom")

    path = tmp_path / "r.mcap"
    writer = RecordingWriter(path, fsync=False)
    geo = {1: VesselGeometry(d_min_m=10.0)}
    sink = SampleWriter(writer, "t", foxglove=Broken(geo, 10.0))
    sink.write(1, "fleet/t/vessel/1/diag", json.dumps({"t": 0.1, "x": [0.0] * 6, "u": []}).encode())
    sink.write(2, "fleet/t/vessel/1/state", encode_state(VesselState(1, 0, 0.1, 1.0, 2.0, 1.0, 0.0)))
    writer.close()
    assert sink.stats.foxglove_errors == 1 and "boom" in sink.foxglove_error
    topics = [c.topic for c, _s, _m in iter_messages(path, allow_torn=False)]
    assert topics == ["fleet/t/vessel/1/diag", "fleet/t/vessel/1/state", "foxglove/vessel/1/location"]


@pytest.mark.parametrize("text, expected", [("127.0.0.1:8765", ("127.0.0.1", 8765)), (":9000", ("127.0.0.1", 9000)),
                                            ("0.0.0.0:0", ("0.0.0.0", 0))])  # fmt: skip
def test_a_live_address_is_host_and_port(text, expected):
    assert parse_address(text) == expected


@pytest.mark.parametrize("text", ["localhost", "h:port", "h:70000"])
def test_a_wrong_live_address_says_what_is_expected(text):
    with pytest.raises(ValueError, match="--foxglove"):
        parse_address(text)


def test_the_shipped_foxglove_layout_is_what_the_code_builds_and_names_our_topics():
    from recordings.foxglove_layout import SHIPPED, layout

    assert SHIPPED.read_text() == layout() + "\n"  # make it again: fleet recordings foxglove-layout --out FILE
    panels = {}

    def walk(node):
        if node.get("type") == "panel":
            panels.setdefault(node["panelType"], []).append(node["config"])
        for item in node.get("items", []):
            walk(item["content"])

    walk(json.loads(SHIPPED.read_text())["content"])
    assert sorted(panels) == ["Map", "Plot", "ThreeDee"] and len(panels["Plot"]) == 2
    assert panels["Map"][0]["followTopic"] == "foxglove/vessel/1/location"
    assert panels["ThreeDee"][0]["fixedFrame"] == "world"
    paths = [p["value"] for plot in panels["Plot"] for p in plot["paths"]]
    assert paths == ["foxglove/separation.min_over_d_min"] + [
        f"foxglove/vessel/{v}/barriers.min_h" for v in (1, 2, 3, 4)
    ]
