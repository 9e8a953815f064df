"""Recordings without processes: what each kind of sample becomes, torn files, recovery, tlog export."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from helpers import mavlogdump_types

from bridge import diagnostics
from bridge import mavlink_profile as mp
from bridge.vessel_state import VesselState, encode_state
from recordings.mcap_file import RecordingWriter, has_summary, iter_messages, read_metadata, recover
from recordings.recorder import SampleWriter
from recordings.tlog import export_tlog

RERUN = Path(sys.executable).parent / "rerun"
LIMITS = mp.ThrustLimits(-350.0, 500.0)


def _tick(sink: SampleWriter, mav, vid: int, k: int) -> None:
    t = k * 0.1
    now = time.time_ns()
    sink.write(now, f"fleet/t/vessel/{vid}/state", encode_state(VesselState(vid, k, t, k * 1.0, 2.0, 0.5, 0.0)))
    diag = diagnostics.encode_tick(t, [k * 1.0, 2.0, 0.0, 0.5, 0.0, 0.0], [10.0, 20.0, 0.1, 0.2])
    sink.write(now, f"fleet/t/vessel/{vid}/diag", diag)
    cmd = mp.encode_command(
        mav, mp.ThrusterCommand(t, np.array([10.0, 20.0]), np.array([0.1, 0.2]), True, True), LIMITS
    )
    sink.write(now, f"fleet/t/vessel/{vid}/mavlink/to_hull", cmd.pack(mav))
    state = mp.HullState(t, k * 1.0, 2.0, 0.0, 0.5, 0.0, 0.0)
    status = mp.encode_actuator_status(mav, t, np.array([10.0, 20.0]), np.array([0.1, 0.2]), LIMITS)
    # the hull's report is one datagram of two frames, and the agent taps it as one sample
    report = mp.encode_odometry(mav, state).pack(mav) + status.pack(mav)
    sink.write(now, f"fleet/t/vessel/{vid}/mavlink/from_hull", report)


def _write(path: Path, ticks: int, flush_interval_s: float = 0.0) -> SampleWriter:
    writer = RecordingWriter(path, flush_interval_s=flush_interval_s)
    writer.metadata("run", {"scenario": "unit"})
    sink = SampleWriter(writer, "t")
    mav = mp.mavlink.MAVLink(None, srcSystem=1)
    for k in range(ticks):
        _tick(sink, mav, 1, k)
        writer.maybe_flush()
    return sink


def test_each_kind_of_sample_gets_its_channel_schema_and_times(tmp_path):
    path = tmp_path / "r.mcap"
    sink = _write(path, 20)
    sink.write(time.time_ns(), "fleet/t/clock", b"start 1.5")
    sink.writer.close()
    topics: Counter[str] = Counter()
    for channel, schema, message in iter_messages(path):
        topics[channel.topic] += 1
        assert schema is not None and channel.schema_id != 0, channel.topic
        if channel.message_encoding == "json":
            record = json.loads(message.data)  # every JSON channel holds strict JSON
            assert schema.encoding == "jsonschema"
            assert set(json.loads(schema.data)["required"]) <= set(record)
        if channel.topic.endswith("/state"):
            assert message.publish_time == round(json.loads(message.data)["stamp_s"] * 1e9)  # sim time
            assert abs(message.log_time - time.time_ns()) < 60e9  # wall time
    base = "fleet/t/vessel/1"
    assert topics == {
        f"{base}/state": 20,
        f"{base}/diag": 20,
        f"{base}/mavlink/to_hull": 20,
        f"{base}/mavlink/to_hull/HIL_ACTUATOR_CONTROLS": 20,
        f"{base}/mavlink/from_hull": 20,
        f"{base}/mavlink/from_hull/ODOMETRY": 20,
        f"{base}/mavlink/from_hull/ACTUATOR_OUTPUT_STATUS": 20,
        "fleet/t/clock": 1,
    }
    assert sink.stats.written == 141 and sink.stats.undecodable == 0
    assert read_metadata(path)["run"] == {"scenario": "unit"}


@pytest.mark.process
def test_bad_payloads_are_kept_counted_and_never_break_the_file(tmp_path):
    path = tmp_path / "bad.mcap"
    sink = _write(path, 3)
    now = time.time_ns()
    sink.write(now, "fleet/t/vessel/1/state", b"\x00garbage")
    sink.write(now, "fleet/t/vessel/1/diag", b"{not json")
    sink.write(now, "fleet/t/vessel/1/diag", json.dumps({"t": 0.3, "x": [math.nan], "u": [], "done": False}).encode())
    huge = {"t": 0.4, "x": [math.inf], "u": [], "done": False, "n": 2**70}  # beyond what orjson writes
    sink.write(now, "fleet/t/vessel/1/diag", json.dumps(huge).encode())
    sink.write(now, "fleet/t/vessel/1/mavlink/to_hull", b"\xfe\x01\x02random bytes")
    sink.write(now, "fleet/t/vessel/99999/state", bytes(range(256)) * 10)
    sink.writer.close()
    assert sink.stats.undecodable == 4  # garbage state, bad JSON, MAVLink noise, the oversized state
    by_topic = {}
    for channel, _schema, message in iter_messages(path):
        by_topic.setdefault(channel.topic, []).append(message.data)
    kept = json.loads(by_topic["fleet/t/vessel/1/state/_undecodable"][0])
    assert kept["payload_b64"] and "error" in kept
    nan_diag, huge_diag = (json.loads(d) for d in by_topic["fleet/t/vessel/1/diag"][-2:])  # NaN as null: strict JSON
    assert nan_diag["x"] == [None] and huge_diag["x"] == [None] and huge_diag["n"] == 2**70
    assert len(by_topic["fleet/t/vessel/1/mavlink/to_hull"]) == 4  # the raw bytes are kept as they came
    assert subprocess.run([RERUN, "mcap", "check", str(path)], capture_output=True).returncode == 0


@pytest.mark.process
def test_a_torn_file_is_readable_to_its_last_chunk_and_recovers(tmp_path):
    """What SIGKILL leaves: no summary and half a chunk at the end. Every flushed chunk reads back,
    and `recover` writes a complete file that rerun's own checker accepts."""
    path = tmp_path / "live.mcap"
    sink = _write(path, 50)  # flush_interval 0: a chunk per tick
    sink.writer.flush()
    flushed = path.stat().st_size
    mav = mp.mavlink.MAVLink(None, srcSystem=1)
    for k in range(50, 60):
        _tick(sink, mav, 1, k)  # written into the open chunk, never flushed
    torn = tmp_path / "torn.mcap"
    shutil.copy(path, torn)
    with torn.open("r+b") as f:  # and a torn write of the next chunk
        f.seek(0, 2)
        f.write(b"\x06" + b"\x00" * 40)
    assert torn.stat().st_size > flushed and not has_summary(torn)
    counts = Counter(c.topic for c, _s, _m in iter_messages(torn))
    assert counts["fleet/t/vessel/1/state"] == 50 and counts["fleet/t/vessel/1/diag"] == 50
    out = recover(torn)
    assert out["messages"] == sum(counts.values()) == 350  # 50 ticks of seven channels
    recovered = Path(out["out"])
    assert has_summary(recovered) and read_metadata(recovered)["run"] == {"scenario": "unit"}
    assert subprocess.run([RERUN, "mcap", "check", str(recovered)], capture_output=True).returncode == 0
    sink.writer.close()


@pytest.mark.process
def test_tlog_export_is_read_by_mavlogdump(tmp_path):
    path = tmp_path / "r.mcap"
    _write(path, 25).writer.close()
    tlog = tmp_path / "v1.tlog"
    assert export_tlog(path, 1, tlog) == {"to_hull": 25, "from_hull": 50}  # frames: a report sample holds two
    assert mavlogdump_types(tlog) == {"HIL_ACTUATOR_CONTROLS": 25, "ODOMETRY": 25, "ACTUATOR_OUTPUT_STATUS": 25}
    with pytest.raises(LookupError):
        export_tlog(path, 7, tmp_path / "none.tlog")


def test_missed_counts_gaps_in_running_streams_not_what_others_say_under_the_key():
    """The recorder's ``missed``: a gap in a stream that runs in order is lost messages; replays,
    a second sender's numbers and random sequence numbers under the same key are not."""
    from recordings.recorder import SampleWriter

    rec = SampleWriter(None, "f")
    states = {}
    for seq in [0, 1, 2, 3, 5, 6, 7]:  # 4 lost
        rec._sequence(states, 2, seq, None)
    assert rec.stats.missed == 1
    rng = np.random.default_rng(3)
    for seq in rng.integers(0, 2**32, 500):  # forged states with random seq
        rec._sequence(states, 2, int(seq), None)
    for seq in [3, 4, 5]:  # replays
        rec._sequence(states, 2, seq, None)
    rec._sequence(states, 2, 8, None)  # the genuine stream goes on
    assert rec.stats.missed == 1
    links = {}
    for seq in [250, 251, 252, 253, 254, 255, 0, 2]:  # wraps at 256; 1 lost
        rec._sequence(links, ("k", 1, 1), seq, 256)
    for seq in rng.integers(0, 256, 500):  # random frames of some other sender
        rec._sequence(links, ("k", 251, 1), int(seq), 256)
    assert rec.stats.missed == 2  # the stranger's numbers never ran in order for long (seeded draw)


def test_the_replay_map_is_fitted_to_every_track_and_goal():
    from recordings.replay import Recording, Track, VesselGeometry, blueprint, map_extent

    def track(ne):
        ne = np.array(ne, dtype=float)
        empty = np.zeros(0)
        return Track(np.arange(len(ne)) * 0.1, ne, empty, np.zeros((0, 6)), np.zeros((0, 4)), np.zeros((0, 3)),
                     empty, empty, {}, {})  # fmt: skip

    geometry = {1: VesselGeometry(length_m=5.0, goal=[80.0, 0.0, 0.0]), 2: VesselGeometry(length_m=5.0)}
    tracks = {1: track([[0.0, 0.0], [40.0, 10.0]]), 2: track([[50.0, -30.0], [20.0, 20.0]])}
    rec = Recording(Path("r.mcap"), {}, geometry, tracks, 0, 10.0)
    # the map draws x = east, y = -north; margin d_min / 2 + a hull's length = 10 m
    assert map_extent(rec) == ([-40.0, 30.0], [-90.0, 10.0])
    assert map_extent(Recording(Path("r.mcap"), {}, {}, {}, 0, 10.0)) is None
    blueprint(map_extent(rec))  # the Rerun blueprint takes the bounds
