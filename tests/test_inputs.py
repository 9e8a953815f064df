"""Every decoder and parser, fed by hypothesis: it returns something usable or refuses with its own
error; nothing else escapes (docs/entry-points.md). The running-fleet version is test_fuzz.py."""

from __future__ import annotations

import argparse
import copy
import json
import math
import socket
import time
import tomllib

import numpy as np
import pytest
from fuzzing import (
    FRAME_KINDS,
    diag_inputs,
    draw_recipe,
    pack_recipe,
    random_payloads,
    state_inputs,
)
from helpers import SHIPPED, write_plant_config
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge import arguments, signing
from bridge.config import ConfigError, from_mapping
from bridge.diagnostics import decode as decode_diagnostics
from bridge.impairment import ImpairmentError, parse_spec
from bridge.mavlink_input import REJECTIONS, MavlinkInput
from bridge.process import RateLimitedLog
from bridge.vessel_state import StateDecodeError, VesselState, decode_state, encode_state
from fleet.options import resolve
from fleet.scenario import scenario_from_mapping
from plant.sitl import check_command
from vehicle_agent.agent import _start_instant
from vehicle_agent.agent_config import AgentConfig, agent_config_toml

FAST = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
REASONS = {"size", "version", "non_finite", "out_of_range"}


@FAST
@given(st.binary(max_size=100))
def test_any_bytes_decode_to_a_state_or_a_reason(payload):
    try:
        state = decode_state(payload)
    except StateDecodeError as exc:
        assert exc.reason in REASONS
    else:
        assert decode_state(encode_state(state)) == state


@FAST
@given(state_inputs(2, 400.0))
def test_the_fuzzers_states_are_refused_by_decoding_or_by_what_they_claim(item):
    kind, payload = item
    if kind == "replay":
        return  # needs the running vessel's own states: test_fuzz.py
    try:
        state = decode_state(payload)
    except StateDecodeError as exc:
        assert exc.reason == kind
    else:
        assert kind in ("id_mismatch", "future")
        assert state.id != 2 if kind == "id_mismatch" else state.stamp_s > 400.0


def test_encoding_refuses_what_decoding_refuses():
    with pytest.raises(ValueError, match="out of range"):
        encode_state(VesselState(1, 0, -1.0, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="out of range"):
        encode_state(VesselState(1, 0, 1.0, 0.0, 0.0, 60.0, 0.0))


@FAST
@given(diag_inputs(4, 400.0))
def test_malformed_diagnostics_are_refused(item):
    assert decode_diagnostics(item[1], 4, 460.0) is None


@FAST
@given(st.one_of(st.binary(max_size=200), st.recursive(st.none() | st.floats() | st.text(), st.lists).map(
    lambda v: json.dumps(v).encode())))  # fmt: skip
def test_any_bytes_are_a_record_or_refused(payload):
    record = decode_diagnostics(payload, 4, 460.0)
    assert record is None or isinstance(record, dict)


def test_a_genuine_record_passes_and_one_beyond_the_run_does_not():
    good = {"t": 1.0, "x": [0.0] * 6, "u": [0.0] * 4, "done": False}
    assert decode_diagnostics(json.dumps(good).encode(), 4, 460.0) == good
    assert decode_diagnostics(json.dumps({**good, "t": 500.0}).encode(), 4, 460.0) is None
    assert decode_diagnostics(json.dumps({**good, "x": [True] * 6}).encode(), 4) is None
    assert decode_diagnostics(b"[" * 100_000, 4) is None


@FAST
@given(st.binary(max_size=100))
def test_a_start_grant_is_a_finite_instant_or_nothing(payload):
    at = _start_instant(payload)
    assert at is None or math.isfinite(at)


def test_start_grants():
    assert _start_instant(b"start 1700000000.5") == 1700000000.5
    assert abs(_start_instant(b"start") - time.time()) < 1.0
    for bad in (b"start nan", b"start inf", b"start 1 2", b"stop", b"", b"start " + b"9" * 100):
        assert _start_instant(bad) is None, bad


@FAST
@given(st.text(max_size=60))
def test_impairment_specs_parse_or_say_why(text):
    try:
        parse_spec(text)
    except ImpairmentError:
        pass


@FAST
@given(st.text(max_size=20))
def test_numeric_options_are_a_value_or_an_argparse_error(text):
    for parse in (arguments.positive_float, arguments.non_negative_float, arguments.vessel_id, arguments.port):
        try:
            value = parse(text)
        except argparse.ArgumentTypeError:
            continue
        assert math.isfinite(value)


@pytest.mark.parametrize("bad", ["nan", "inf", "-1", "0", "x"])
def test_the_hull_refuses_a_bad_command_timeout(bad, capsys, tmp_path):
    from plant import sitl

    with pytest.raises(SystemExit) as exc:
        sitl.main(
            [
                "--config",
                str(write_plant_config("crossing-milliampere", 1, tmp_path)),
                "--mavlink",
                "udpin:127.0.0.1:1",
                "--command-timeout",
                bad,
            ]
        )
    assert exc.value.code == 2
    assert "--command-timeout" in capsys.readouterr().err


_SCENARIO = tomllib.loads((SHIPPED / "crossing-milliampere.toml").read_text())
_LEAF = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(), st.text(max_size=10),
    st.lists(st.floats(), max_size=4), st.dictionaries(st.text(max_size=5), st.integers(), max_size=2),
)  # fmt: skip


def _paths(value, prefix=()):
    yield prefix
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _paths(v, (*prefix, i))


_PATHS = [p for p in _paths(_SCENARIO) if p]


def _mutate(original: dict, path: tuple, how: str, value) -> dict:
    data = copy.deepcopy(original)
    parent = data
    for key in path[:-1]:
        parent = parent[key]
    last = path[-1]
    if how == "replace":
        parent[last] = value
    elif how == "delete":
        del parent[last]
    elif isinstance(parent, dict):
        parent["no_such_key_" + str(last)] = value
    else:
        parent.append(value)
    return data


_HOW = st.sampled_from(["replace", "delete", "add"])


@settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.sampled_from(_PATHS), _HOW, _LEAF)
def test_a_mutated_scenario_loads_or_says_why(path, how, value):
    try:
        scenario = scenario_from_mapping(_mutate(_SCENARIO, path, how, value), "fuzzed.toml")
    except ConfigError:
        return
    scenario.spec()  # what it says can be built
    for entry in scenario.vessels:  # and every vessel of it can be configured
        resolve(scenario).agent_config(entry.id, "fuzzed")


_AGENT = tomllib.loads(agent_config_toml(resolve(scenario_from_mapping(_SCENARIO, "x")).agent_config(1, "f")))
_AGENT_PATHS = [p for p in _paths(_AGENT) if p]


@settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.sampled_from(_AGENT_PATHS), _HOW, _LEAF)
def test_a_mutated_agent_config_loads_or_says_why(path, how, value):
    try:
        cfg = from_mapping(AgentConfig, _mutate(_AGENT, path, how, value), "fuzzed.toml")
        cfg.controller_config()
    except ConfigError:
        return
    cfg.goal_eta()


def _udp_pair(key: bytes):
    from pymavlink import mavutil

    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, dialect="common")
    signing.enable(rx, key)
    return rx, port


def test_every_datagram_gets_exactly_one_verdict():
    """The reader of hull and agent on a real socket: a genuine signed frame is accepted and
    answered; each of the fuzzer's frames and random byte strings is refused exactly once."""
    from pymavlink import mavutil

    from bridge import mavlink_profile as mp

    key = bytes(range(32))
    rx, port = _udp_pair(key)
    lines: list[str] = []
    reader = MavlinkInput(rx, {"HEARTBEAT", "HIL_ACTUATOR_CONTROLS"}, RateLimitedLog(lines.append, "test"))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    genuine = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=201, dialect="common")
    signing.enable(genuine, key)
    sent = [0]
    packers: dict = {}

    def drain():
        got = []
        deadline = time.monotonic() + 5.0
        while reader.counts["datagrams"] < sent[0]:
            assert time.monotonic() < deadline, "a datagram never arrived"
            got += reader.poll(0.05)
        return got

    @settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
    @given(st.sampled_from(FRAME_KINDS), st.data())
    def fuzz(kind, data):
        for frame in pack_recipe(draw_recipe(kind, data, "hull", 2), key, packers):
            tx.sendto(frame, ("127.0.0.1", port))
            sent[0] += 1
            for msg in drain():  # signed with the key but with bad content: the hull refuses it after decoding
                assert msg.get_type() == "HIL_ACTUATOR_CONTROLS"
                try:
                    cmd = mp.decode_command(msg, 2, mp.ThrustLimits(-350.0, 500.0))
                except mp.WireError:
                    continue
                assert check_command(cmd, hull_time_s=1000.0) is not None

    try:
        genuine.mav.send(mp.heartbeat(genuine.mav, hull=False, armed=True))
        sent[0] += 1
        assert [m.get_type() for m in drain()] == ["HEARTBEAT"]
        fuzz()
        for payload in random_payloads(np.random.default_rng(1), 200, 2048):
            tx.sendto(payload, ("127.0.0.1", port))
            sent[0] += 1
            assert drain() == []
        counts = reader.counts
        assert counts["datagrams"] == sent[0]
        assert counts["accepted"] + sum(counts[k] for k in REJECTIONS) == sent[0]
        assert counts["oversized"] > 0 and counts["unsigned"] > 0 and counts["replayed"] > 0
        # answered: the genuine sender, and the fuzzer only once it sent a frame signed with the key
        answered = {port for _, port in rx.clients}
        expected = {genuine.port.getsockname()[1]} | ({tx.getsockname()[1]} if counts["accepted"] > 1 else set())
        assert answered == expected
        assert len(lines) <= len(REJECTIONS)  # one line per kind of refusal in 10 s
    finally:
        for conn in (rx, genuine):
            conn.close()
        tx.close()


def test_a_poll_reads_a_bounded_burst_and_says_when_more_may_wait():
    """What lets a hull that reads at its ticks notice a flood and wake for each datagram again."""
    from bridge.mavlink_input import BURST

    rx, port = _udp_pair(bytes(range(32)))
    reader = MavlinkInput(rx, {"HIL_ACTUATOR_CONTROLS"}, RateLimitedLog(lambda line: None, "test"))
    rx.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)  # room for all of them at once
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for _ in range(BURST + 40):  # on loopback each is in the receiver's buffer when sendto returns
            tx.sendto(b"not a frame", ("127.0.0.1", port))
        reader.poll(1.0)
        assert reader.burst == BURST and reader.counts["garbage"] == BURST
        reader.poll(1.0)
        assert reader.burst == 40 and reader.counts["garbage"] == BURST + 40
        reader.poll(0.0)
        assert reader.burst == 0  # nothing waiting
    finally:
        tx.close()
        rx.close()


def test_the_tap_gets_each_datagrams_accepted_frames_as_one_sample():
    """The agent's MAVLink tap: the hull's report (two frames in one datagram) is one sample,
    a frame of a type nobody takes is left out of it, and a refused datagram is not tapped."""
    from pymavlink import mavutil

    from bridge import mavlink_pack
    from bridge import mavlink_profile as mp
    from recordings.tlog import split_frames

    key = bytes(range(32))
    rx, port = _udp_pair(key)
    tapped: list[bytes] = []
    reader = MavlinkInput(
        rx, {"ODOMETRY", "ACTUATOR_OUTPUT_STATUS"}, RateLimitedLog(lambda line: None, "test"), tap=tapped.append
    )
    hull = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, dialect="common")
    signing.enable(hull, key)
    limits = mp.ThrustLimits(-350.0, 500.0)
    try:
        state = mp.HullState(0.5, 1.0, 2.0, 0.3, 0.4, 0.0, 0.01)
        beat = mp.heartbeat(hull.mav, hull=True, armed=True).pack(hull.mav)  # a type this reader does not take
        odometry, status = mavlink_pack.report_frames(hull.mav, state, [10.0, 20.0], [0.1, -0.2], limits)
        hull.port.sendto(beat + odometry + status, ("127.0.0.1", port))
        hull.port.sendto(b"\xfd garbage", ("127.0.0.1", port))
        deadline = time.monotonic() + 5.0
        frames = []
        while reader.counts["datagrams"] < 2:
            assert time.monotonic() < deadline, "a datagram never arrived"
            frames += reader.poll(0.05)
        assert [m.get_type() for m in frames] == ["ODOMETRY", "ACTUATOR_OUTPUT_STATUS"]
        assert tapped == [odometry + status]
        assert split_frames(tapped[0]) == [odometry, status]
        assert reader.counts["accepted"] == 1 and reader.counts["garbage"] == 1
    finally:
        hull.close()
        rx.close()


def test_split_frames_cuts_at_the_headers_and_keeps_a_torn_rest():
    from bridge import mavlink_profile as mp
    from recordings.tlog import split_frames

    mav = mp.mavlink.MAVLink(None, srcSystem=1)
    a = mp.heartbeat(mav, hull=True, armed=True).pack(mav)
    b = mp.encode_odometry(mav, mp.HullState(0.1, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0)).pack(mav)
    assert split_frames(a + b) == [a, b]
    assert split_frames(a + b[:-3]) == [a, b[:-3]]  # a torn frame stays as it was recorded
    assert split_frames(a + b"xyz") == [a, b"xyz"]
    assert split_frames(b"") == []


def test_a_stream_endpoint_taps_and_judges_each_frame():
    """TCP has no datagrams: each frame pymavlink parses gets its own verdict and tap sample."""
    from pymavlink import mavutil

    from bridge import mavlink_pack
    from bridge import mavlink_profile as mp

    probe = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    server = mavutil.mavlink_connection(f"tcpin:127.0.0.1:{port}", source_system=1, dialect="common")
    client = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=201, dialect="common")
    tapped: list[bytes] = []
    reader = MavlinkInput(client, {"ODOMETRY"}, RateLimitedLog(lambda line: None, "test"), tap=tapped.append)
    limits = mp.ThrustLimits(-350.0, 500.0)
    try:
        deadline = time.monotonic() + 5.0
        while server.port is None:  # pymavlink's TCP server accepts in recv
            assert time.monotonic() < deadline, "the TCP connection was never accepted"
            server.recv()
        state = mp.HullState(0.5, 1.0, 2.0, 0.3, 0.4, 0.0, 0.01)
        odometry, status = mavlink_pack.report_frames(server.mav, state, [10.0, 20.0], [0.1, -0.2], limits)
        frames = []
        server.write(odometry + status)
        while reader.counts["frames"] < 2:
            assert time.monotonic() < deadline, "the two frames never came over TCP"
            frames += reader.poll(0.2)
        assert [m.get_type() for m in frames] == ["ODOMETRY"]
        assert tapped == [odometry]  # the status frame is of a type this reader does not take
        assert reader.counts["accepted"] == 1 and reader.counts["unwanted"] == 1
    finally:
        client.close()
        server.close()
