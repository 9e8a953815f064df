"""Recordings of real fleets: exact message counts, a recorder killed mid-run, replay, tlog, live view.

One 4-vessel lockstep run (30 s of the milliAmpere crossing) is recorded once and read back by
several tests. Every process started here is accounted for at the end.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from helpers import BIN, leftovers, mavlogdump_types, short_scenario

from bridge import diagnostics
from bridge.clock import parse_clock
from fleet.launch.launcher import free_port, run_fleet, wait_for_tcp
from fleet.options import RunOptions
from fleet.results.metrics import summarize
from fleet.scenario import load_scenario
from fleet.studies.bench import foxglove_client
from recordings.mcap_file import has_summary, iter_messages, read_metadata, recover

pytestmark = pytest.mark.process  # every test here starts processes

RERUN = BIN / "rerun"
FLEET = (sys.executable, "-m", "fleet.cli")
DURATION_S = 30.0
STEPS = round(DURATION_S / 0.1)


def _short(directory: Path, duration_s: float = DURATION_S) -> Path:
    return short_scenario(directory, "crossing-milliampere", duration_s)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """``fleet up --json`` of a 30 s lockstep crossing, as a user runs it; returns (out dir, summary)."""
    base = tmp_path_factory.mktemp("recorded")
    scenario = _short(base)
    out = base / "up"
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "up", str(scenario), "--out", str(out), "--json", "--fleet", "rec"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    # exit 1 is expected: 30 s is too short to arrive; what matters is that every process ran
    assert proc.returncode == 1 and proc.stdout, proc.stderr[-2000:]
    summary = json.loads(proc.stdout)
    assert not summary["arrived"] and summary["safe"]
    assert summary["died"] == [] and summary["carried_ticks"] == 0 and summary["lockstep_timeouts"] == 0
    assert leftovers(str(base)) == []
    return out, summary


@pytest.mark.serial
def test_recording_holds_exactly_what_the_run_sent(recorded):
    out, _summary = recorded
    path = out / "run.mcap"
    assert has_summary(path)
    counts: Counter[str] = Counter()
    published = {}
    validator = jsonschema.Draft202012Validator(diagnostics.JSON_SCHEMA)
    for channel, schema, message in iter_messages(path, allow_torn=False):
        counts[channel.topic] += 1
        assert channel.schema_id != 0 and schema is not None and schema.data, channel.topic
        if channel.topic.endswith("/diag"):
            record = json.loads(message.data)
            validator.validate(record)  # every record of the run, the final ones included
            if record["done"]:
                published[int(channel.topic.split("/")[3])] = record["published"]
    assert sorted(published) == [1, 2, 3, 4]
    for vid, sent in published.items():
        base = f"fleet/rec/vessel/{vid}"
        # what each agent counted as published, one for one, on every topic it publishes
        assert {topic: counts[f"{base}/{topic}"] for topic in sent} == sent
        # and what the lockstep schedule says independently: one diagnostics record and one
        # command per step plus the final ones
        assert counts[f"{base}/diag"] == STEPS + 1
        assert counts[f"{base}/mavlink/to_hull/HIL_ACTUATOR_CONTROLS"] == STEPS + 1
        assert counts[f"{base}/mavlink/from_hull/ODOMETRY"] >= STEPS + 1
    meta = read_metadata(path)
    run = meta["run"]
    for key in ("scenario", "scenario_file", "options", "versions", "git_commit", "host", "clock", "d_min_m"):
        assert run.get(key), key
    assert json.loads(run["versions"])["pymavlink"] == "2.4.50"
    assert sorted(meta["vessels"]) == ["1", "2", "3", "4"]
    stats = meta["recorder"]
    assert stats["dropped"] == "0" and stats["undecodable"] == "0"
    assert int(stats["written"]) == sum(counts.values())
    check = subprocess.run([RERUN, "mcap", "check", str(path)], capture_output=True, text=True)
    assert check.returncode == 0, check.stdout + check.stderr


@pytest.mark.serial
def test_foxglove_channels_put_every_vessel_on_the_map_at_every_tick(recorded):
    """Foxglove's channels beside ours, read back with the mcap reader and protobuf: well-known
    schemas by name, one LocationFix per vessel per state that converts back to the state's NED
    position within 1 cm, one SceneUpdate and FrameTransform per vessel per control period."""
    from test_foxglove import decoder

    from recordings.geodesy import geodetic_to_ned

    out, summary = recorded
    path = out / "run.mcap"
    known = {"foxglove.LocationFix", "foxglove.FrameTransform", "foxglove.SceneUpdate"}
    classes = {}
    states: dict[tuple[int, int], tuple[float, float]] = {}  # (vessel, publish time) -> north, east
    fixes: dict[int, list] = {}
    scenes: Counter[str] = Counter()
    transforms: Counter[str] = Counter()
    diags: Counter[int] = Counter()
    published: Counter[int] = Counter()  # states (t_0 may be said twice)
    separation = []
    for channel, schema, message in iter_messages(path, allow_torn=False):
        topic = channel.topic
        if topic.endswith("/state"):
            rec = json.loads(message.data)
            states[(rec["id"], message.publish_time)] = (rec["north_m"], rec["east_m"])
            published[rec["id"]] += 1
        elif topic.endswith("/diag"):
            diags[int(topic.split("/")[3])] += 1
        if not topic.startswith("foxglove/"):
            continue
        if channel.message_encoding == "protobuf":
            assert schema.name in known and schema.encoding == "protobuf", topic
            cls = classes.setdefault(schema.name, decoder(schema.name, schema.data))
            msg = cls.FromString(message.data)
            if schema.name == "foxglove.LocationFix":
                fixes.setdefault(int(msg.frame_id.split("_")[1]), []).append((message.publish_time, msg))
            elif schema.name == "foxglove.SceneUpdate":
                scenes[msg.entities[0].id] += 1
            else:
                transforms[msg.child_frame_id] += 1
        else:
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema", topic
            if topic == "foxglove/separation":
                separation.append(json.loads(message.data)["min_distance_m"])
    assert set(classes) == known and sorted(fixes) == [1, 2, 3, 4]
    for vid, got in fixes.items():
        assert len(got) == published[vid]  # one per state published
        assert len({t for t, _ in got}) == STEPS + 1  # every tick of the run, t_0 to the end
        worst = max(
            abs(complex(*geodetic_to_ned(m.latitude, m.longitude)) - complex(*states[(vid, t)])) for t, m in got
        )
        assert worst < 0.01, (vid, worst)
        assert scenes[f"vessel-{vid}"] == diags[vid] and transforms[f"vessel_{vid}"] == diags[vid]
    # the smallest distance, from the recording's states alone (float32 positions), is the run's
    assert len(separation) == STEPS + 1 and min(separation) == pytest.approx(summary["min_distance_m"], abs=1e-4)


@pytest.mark.serial
def test_replay_verifies_and_reads_back_as_dataframes(recorded, tmp_path):
    import rerun as rr

    out, summary = recorded
    rrd = tmp_path / "run.rrd"
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "replay", str(out / "run.mcap"), "--save", str(rrd)],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "DISPLAY": ""},  # headless
    )
    assert proc.returncode == 0, proc.stderr
    verify = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stdout + verify.stderr

    store = rr.chunk.RrdReader(rrd).stream().collect()  # a ChunkStore: DataFusion dataframes over it
    frame = store.reader(index="sim_time").to_pandas()
    columns = list(frame.columns)

    def rows(entity: str, component: str) -> int:
        name = next(c for c in columns if c.startswith(f"/{entity}:") and c.endswith(component))
        return int(frame[name].notna().sum())

    for vid in (1, 2, 3, 4):
        assert rows(f"map/vessels/{vid}", "translation") == STEPS + 1
        assert rows(f"map/vessels/{vid}/thrusters", "vectors") == STEPS + 1
        assert rows(f"plots/thrust/{vid}/1", "scalars") == STEPS + 1
        assert rows(f"plots/qp/solve_time_us/{vid}", "scalars") == STEPS
        assert rows(f"map/references/{vid}", "positions") == STEPS
        for peer in {1, 2, 3, 4} - {vid}:
            assert rows(f"plots/barrier/{vid}/{peer}", "scalars") == STEPS
            assert rows(f"plots/age/{vid}/{peer}", "scalars") == STEPS
    assert rows("plots/distance/min", "scalars") == STEPS + 1
    static = store.reader(index=None).to_pandas()
    assert any(c.startswith("/map/vessels/1/hull:") for c in static.columns)
    # the replay's smallest-distance series is the run's own metric
    name = next(c for c in columns if c.startswith("/plots/distance/min:") and c.endswith("scalars"))
    series = np.concatenate([np.atleast_1d(v) for v in frame[name].dropna()])
    assert series.min() == pytest.approx(summary["min_distance_m"], rel=1e-12, abs=1e-9)


@pytest.mark.serial
def test_export_tlog_is_read_by_mavlogdump(recorded, tmp_path):
    out, _summary = recorded
    tlog = tmp_path / "v2.tlog"
    proc = subprocess.run(
        [*FLEET, "recordings", "export-tlog", str(out / "run.mcap"), "--vessel", "2", "--out", str(tlog)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    types = mavlogdump_types(tlog)
    recorded_counts = Counter()
    for channel, _schema, _message in iter_messages(out / "run.mcap"):
        parts = channel.topic.split("/")
        if len(parts) == 7 and parts[3] == "2" and parts[4] == "mavlink":
            recorded_counts[parts[6]] += 1
    assert types == recorded_counts
    assert types["HIL_ACTUATOR_CONTROLS"] == STEPS + 1 and types["ODOMETRY"] >= STEPS + 1


@pytest.mark.serial
def test_a_recorder_killed_outright_loses_at_most_the_last_second(tmp_path):
    """SIGKILL the run's recorder half-way; a second recorder on the same router is the witness.
    Every message the witness logged more than 1 s before the kill is in the killed file
    (readable as it is, and after `fleet recordings recover`)."""
    scenario = load_scenario(_short(tmp_path, duration_s=60.0))
    witness_path = tmp_path / "witness.mcap"
    killed_at = []
    witness = []

    def on_start(procs):
        recorder = next(c for c in procs.children if c.name == "recorder")
        router = recorder.proc.args[recorder.proc.args.index("--zenoh-connect") + 1]
        credentials = recorder.proc.args[recorder.proc.args.index("--zenoh-credentials-file") + 1]
        ready = tmp_path / "witness.ready"
        quiet = ["--ready-file", str(ready), "--quiet", "--exit-with-parent", "--zenoh-credentials-file", credentials]
        quiet.append("--no-foxglove-channels")  # what crossed Zenoh; derived messages carry each recorder's clock
        proc = subprocess.Popen(
            [*FLEET, "record", "--fleet", "kill", "--zenoh-connect", router, "--out", str(witness_path), *quiet],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        witness.append(proc)
        deadline = time.monotonic() + 30
        while not ready.exists() and time.monotonic() < deadline:
            time.sleep(0.02)

        def kill_later():
            mcap = tmp_path / "up" / "run.mcap"
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and (not mcap.exists() or mcap.stat().st_size < 300_000):
                time.sleep(0.01)
            killed_at.append(time.time_ns())
            recorder.proc.send_signal(signal.SIGKILL)

        threading.Thread(target=kill_later, daemon=True).start()

    run = run_fleet(scenario, RunOptions(), parse_clock("realtime:4"), tmp_path / "up", fleet="kill", on_start=on_start)
    witness[0].send_signal(signal.SIGTERM)
    assert witness[0].wait(timeout=20) == 0
    assert killed_at and run.recorder_exit == 0
    # fleet up started it again (fleet.launch.faults): a second file, and the death on record
    assert [f.name for f in run.recordings] == ["run.mcap", "run-2.mcap"] and run.died == []
    (event,) = run.faults
    assert event["process"] == "recorder" and not event["planned"] and "code -9" in event["note"]
    assert summarize(run.result)["min_distance_m"] >= 0.98 * scenario.barrier_params(scenario.spec()).d_min_m

    torn = tmp_path / "up" / "run.mcap"
    assert not has_summary(torn)
    kept = {(c.topic, m.data) for c, _s, m in iter_messages(torn)}
    recovered = Path(recover(torn)["out"])
    assert {(c.topic, m.data) for c, _s, m in iter_messages(recovered, allow_torn=False)} == kept
    cutoff = killed_at[0] - 1_000_000_000
    older = [(c.topic, m.data) for c, _s, m in iter_messages(witness_path) if m.log_time < cutoff]
    assert len(older) > 1000
    missing = [t for t, d in older if (t, d) not in kept]
    newer = sum(1 for c, _s, m in iter_messages(witness_path) if m.log_time >= cutoff)
    print(
        f"killed file: {len(kept)} messages; witness: {len(older)} older than 1 s, {newer} newer; lost {len(missing)}"
    )
    assert missing == [], f"{len(missing)} of {len(older)} messages older than 1 s lost, e.g. {missing[:3]}"
    # and the two files together hold every vessel message the witness has: the second began with
    # what the vessels' caches held
    raw = ("/state", "/diag", "/mavlink/to_hull", "/mavlink/from_hull")
    both = kept | {(c.topic, m.data) for c, _s, m in iter_messages(tmp_path / "up" / "run-2.mcap")}
    seen = [(c.topic, m.data) for c, _s, m in iter_messages(witness_path) if c.topic.endswith(raw)]
    gone = [t for t, d in seen if (t, d) not in both]
    assert gone == [], f"{len(gone)} of {len(seen)} vessel messages in neither file, e.g. {gone[:3]}"
    assert leftovers(str(tmp_path)) == []


def _live_frame(saved: Path):
    """What the server has written so far, as a dataframe (None while it cannot be read whole)."""
    import rerun as rr

    try:
        return rr.chunk.RrdReader(saved).stream().collect().reader(index="sim_time").to_pandas()
    except Exception:  # the server is still writing: a torn last message
        return None


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # a streamed .rrd has none; reading it whole is fine
@pytest.mark.parametrize("clock", ["lockstep", pytest.param("realtime:4", marks=pytest.mark.serial)])
def test_live_view_streams_to_a_rerun_server(tmp_path, clock):
    """fleet up --rerun-url: a headless Rerun server that saves what it receives gets the same
    entities the replay makes, every step of the distance series included (in realtime, whose
    hulls tick at phases of their own, every step that all vessels published a state for).

    The server streams to its file as data arrives; the test reads the file until it holds the
    whole run (deadline 60 s) and does not depend on how the server shuts down (it has been
    seen to ignore SIGINT for more than 20 s)."""
    port = free_port()
    saved = tmp_path / "live.rrd"
    # bin/rerun is a Python wrapper that runs the real binary as its child: signal the group
    server = subprocess.Popen(
        [RERUN, "--bind", "127.0.0.1", "--port", str(port), "--save", str(saved)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    frame = None
    try:
        wait_for_tcp(port, time.monotonic() + 30)
        scenario = _short(tmp_path, duration_s=20.0)
        live = ["--rerun-url", f"rerun+http://127.0.0.1:{port}/proxy"]
        command = [*FLEET, "up", str(scenario), "--out", str(tmp_path / "up"), "--quiet", "--fleet", "live"]
        proc = subprocess.run(
            [*command, "--clock", clock, *live],
            capture_output=True,
            text=True,
            timeout=300,
        )
        # exit 1: the run is cut short of arrival, a failed run; a recording problem would be an error line
        assert proc.returncode == 1 and "recording" not in proc.stderr, proc.stderr[-2000:]
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            frame = _live_frame(saved)
            names = [] if frame is None else [c for c in frame.columns if c.startswith("/plots/distance/min:")]
            if names and frame[names[0]].notna().sum() >= (201 if clock == "lockstep" else 190):
                break
            time.sleep(0.5)
    finally:
        os.killpg(server.pid, signal.SIGKILL)
        server.wait()
    assert frame is not None
    entities = {c.split(":")[0] for c in frame.columns if c.startswith("/")}
    for vid in (1, 2, 3, 4):
        assert {f"/map/vessels/{vid}", f"/map/vessels/{vid}/thrusters", f"/map/trails/{vid}"} <= entities
    name = next(c for c in frame.columns if c.startswith("/plots/distance/min:") and c.endswith("scalars"))
    steps = frame[name].notna().sum()
    assert steps == 201 if clock == "lockstep" else 190 <= steps <= 201  # (nearly) every step of the 20 s run
    assert leftovers(str(tmp_path)) == []


@pytest.mark.serial
def test_fleet_up_serves_the_run_live_to_a_foxglove_client(tmp_path):
    """fleet up --foxglove: a client subscribed to vessel 2's LocationFix gets every tick from its
    subscription to the end of the run, in order, the same bytes the recording holds. The server
    declares every channel as it starts, so a client that connects before the vessels start
    (here: while the agents start up) sees every tick."""
    from test_foxglove import decoder

    port = free_port()
    received: list = []
    errors: list = []
    topic = "foxglove/vessel/2/location"
    client = threading.Thread(
        target=foxglove_client,
        args=(
            port,
            time.monotonic() + 240,
            {topic},
            lambda _t, log, data, schema: received.append((log, data, schema)),
        ),
        kwargs={"errors": errors},
        daemon=True,
    )
    client.start()
    scenario = _short(tmp_path, duration_s=20.0)
    out = tmp_path / "up"
    proc = subprocess.run(
        [
            *FLEET,
            "up",
            str(scenario),
            "--out",
            str(out),
            "--quiet",
            "--fleet",
            "fox",
            "--foxglove",
            f"127.0.0.1:{port}",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 1, proc.stderr[-2000:]  # cut short of arrival
    client.join(timeout=30)
    assert not client.is_alive() and errors == []
    assert received, "the client got no message"
    name, data = received[0][2]
    cls = decoder(name, data)
    fixes = [cls.FromString(payload) for _log, payload, _s in received]
    stamps = [float(next(kv.value for kv in f.metadata if kv.key == "t_s")) for f in fixes]
    steps = np.round(np.array(stamps) / 0.1).astype(int)
    # the t_0 state may be said twice; after it, one message per tick, in order, to the last one
    steps = steps[np.r_[True, np.diff(steps) != 0]]
    assert (np.diff(steps) == 1).all() and steps[0] == 0 and steps[-1] == 200, steps
    recorded = [
        (message.log_time, message.data)
        for channel, _schema, message in iter_messages(out / "run.mcap", allow_torn=False)
        if channel.topic == "foxglove/vessel/2/location"
    ]
    assert [(log, data) for log, data, _s in received] == recorded[-len(received) :]  # the same bytes as on record
    assert leftovers(str(tmp_path)) == []
