"""Wire formats: every message round-trips through real framing; bad input is rejected cleanly."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from bridge import mavlink_profile as mp
from bridge.vessel_state import SIZE, StateDecodeError, VesselState, decode_state, encode_state
from bridge.zenoh_bus import all_states_key, loopback_config, state_key, vessel_id_from_key, vessel_key
from fleet.launch.launcher import free_port
from vehicle_agent.vessel_spec import load_vessel

RNG = np.random.default_rng(7)
LIMITS = {
    name: mp.ThrustLimits(load_vessel(name).model.limits.f_min_n, load_vessel(name).model.limits.f_max_n)
    for name in ("milliampere", "csad")
}


def _round_trip(msg):
    """Pack with one MAVLink instance, parse with another: what the far end sees."""
    sender = mp.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = msg.pack(sender)
    assert frame[0] == 0xFD  # MAVLink 2 magic: ODOMETRY and ACTUATOR_OUTPUT_STATUS need v2
    receiver = mp.mavlink.MAVLink(None)
    out = receiver.parse_char(frame)
    assert out is not None and out.get_msgId() == msg.get_msgId()
    return out


@pytest.mark.parametrize("vessel", ["milliampere", "csad"])
def test_command_round_trip_equals_quantise_command(vessel):
    limits = LIMITS[vessel]
    k = 2 if vessel == "milliampere" else 6
    mav = mp.mavlink.MAVLink(None)
    for _ in range(200):
        f = RNG.uniform(limits.f_min_n, limits.f_max_n, k)
        a = RNG.uniform(-4.0, 4.0, k)  # also outside [-pi, pi): wrapped on the way
        t = RNG.uniform(0, 1000)
        cmd = mp.ThrusterCommand(sim_time_s=t, thrust_n=f, azimuth_rad=a, armed=True, lockstep=bool(RNG.integers(2)))
        got = mp.decode_command(_round_trip(mp.encode_command(mav, cmd, limits)), k, limits)
        expected = mp.quantise_command(f, a, limits)
        np.testing.assert_array_equal(np.concatenate([got.thrust_n, got.azimuth_rad]), expected)  # bit for bit
        np.testing.assert_allclose(got.thrust_n, f, rtol=1e-6, atol=1e-7 * limits.f_max_n)
        wrapped = (a + math.pi) % (2 * math.pi) - math.pi
        assert np.all(np.abs(np.angle(np.exp(1j * (got.azimuth_rad - wrapped)))) < 1e-6)
        assert got.armed and got.lockstep == cmd.lockstep and got.sim_time_s == pytest.approx(t, abs=1e-6)
        assert not got.clipped


def test_command_scaling_is_one_at_the_limit_on_each_side():
    limits = LIMITS["milliampere"]
    controls = mp.command_controls(np.array([500.0, -350.0]), np.array([math.pi / 2, -math.pi]), limits)
    assert controls[:4] == [1.0, -1.0, 0.5, -1.0] and controls[4:] == [0.0] * 12


def test_decoder_rejects_nan_and_clips_out_of_range():
    limits = LIMITS["milliampere"]
    mav = mp.mavlink.MAVLink(None)
    nan = mav.hil_actuator_controls_encode(0, [math.nan] + [0.0] * 15, mp.ARMED_FLAG, 0)
    with pytest.raises(mp.WireError, match="non-finite"):
        mp.decode_command(_round_trip(nan), 2, limits)
    inf = mav.hil_actuator_controls_encode(0, [0.0, 0.0, math.inf] + [0.0] * 13, 0, 0)
    with pytest.raises(mp.WireError):
        mp.decode_command(_round_trip(inf), 2, limits)
    big = mav.hil_actuator_controls_encode(0, [3.0, -7.0, 0.5, 2.0] + [0.0] * 12, 0, 0)
    cmd = mp.decode_command(_round_trip(big), 2, limits)
    assert cmd.clipped and not cmd.armed
    np.testing.assert_allclose(cmd.thrust_n, [500.0, -350.0])
    np.testing.assert_allclose(cmd.azimuth_rad, [math.pi / 2, -math.pi])
    with pytest.raises(mp.WireError):
        mp.command_controls(np.array([math.nan, 0.0]), np.zeros(2), limits)
    with pytest.raises(mp.WireError, match="thrusters"):
        mp.command_controls(np.zeros(9), np.zeros(9), limits)


def test_odometry_round_trip_equals_quantise_state():
    mav = mp.mavlink.MAVLink(None)
    for _ in range(300):
        s = mp.HullState(
            sim_time_s=round(RNG.uniform(0, 1e4), 1),
            north_m=RNG.normal(0, 200),
            east_m=RNG.normal(0, 200),
            yaw_rad=RNG.uniform(-math.pi, math.pi),
            u_m_s=RNG.normal(0, 2),
            v_m_s=RNG.normal(0, 0.5),
            r_rad_s=RNG.normal(0, 0.1),
        )
        got = mp.decode_odometry(_round_trip(mp.encode_odometry(mav, s)))
        assert got == mp.quantise_state(s)  # the simulator can apply exactly the wire's rounding
        assert got.sim_time_s == s.sim_time_s
        assert abs(got.north_m - s.north_m) <= 1e-6 * max(1.0, abs(s.north_m))  # float32
        assert abs(math.remainder(got.yaw_rad - s.yaw_rad, 2 * math.pi)) < 1e-6


def test_odometry_with_nan_or_wrong_frame_is_rejected():
    mav = mp.mavlink.MAVLink(None)
    ok = mp.HullState(1.0, 1.0, 2.0, 0.3, 0.5, 0.0, 0.0)
    msg = _round_trip(mp.encode_odometry(mav, ok))
    msg.x = math.nan
    with pytest.raises(mp.WireError, match="non-finite"):
        mp.decode_odometry(msg)
    other = mav.odometry_encode(
        0,
        mp.mavlink.MAV_FRAME_GLOBAL,
        mp.mavlink.MAV_FRAME_BODY_FRD,
        0,
        0,
        0,
        [1, 0, 0, 0],
        0,
        0,
        0,
        0,
        0,
        0,
        [0.0] * 21,
        [0.0] * 21,
    )
    with pytest.raises(mp.WireError, match="frames"):
        mp.decode_odometry(_round_trip(other))


def test_actuator_status_and_heartbeat():
    limits = LIMITS["csad"]
    mav = mp.mavlink.MAVLink(None)
    f = np.array([1.5, -0.8, 0.0, 0.7, -0.2, 1.0])
    a = np.linspace(-3, 3, 6)
    t, f2, a2 = mp.decode_actuator_status(_round_trip(mp.encode_actuator_status(mav, 12.3, f, a, limits)), 6, limits)
    assert t == pytest.approx(12.3)
    np.testing.assert_allclose(f2, f, atol=1e-6)
    np.testing.assert_allclose(a2, a, atol=1e-6)
    hb = _round_trip(mp.heartbeat(mav, hull=True, armed=True))
    assert hb.type == mp.mavlink.MAV_TYPE_SURFACE_BOAT and hb.base_mode & mp.ARMED_FLAG


def test_vessel_state_round_trip_is_exact():
    for _ in range(200):
        s = VesselState(
            id=int(RNG.integers(0, 65536)),
            seq=int(RNG.integers(0, 2**32)),
            stamp_s=RNG.uniform(0, 1e5),
            north_m=RNG.normal(0, 1e3),
            east_m=RNG.normal(0, 1e3),
            v_north_m_s=RNG.normal(),
            v_east_m_s=RNG.normal(),
        )
        payload = encode_state(s)
        assert len(payload) == SIZE == 48
        assert decode_state(payload) == s


def test_vessel_state_rejects_bad_payloads():
    good = encode_state(VesselState(3, 1, 2.0, 1.0, 2.0, 0.1, 0.2))
    with pytest.raises(StateDecodeError, match="48"):
        decode_state(good[:-1])
    with pytest.raises(StateDecodeError, match="version 2"):
        decode_state(bytes([2]) + good[1:])
    nan = bytearray(good)
    nan[16:24] = np.array([math.nan]).tobytes()
    with pytest.raises(StateDecodeError, match="non-finite"):
        decode_state(bytes(nan))
    with pytest.raises(ValueError):
        encode_state(VesselState(3, 1, math.inf, 1.0, 2.0, 0.1, 0.2))
    with pytest.raises(ValueError):
        encode_state(VesselState(70000, 1, 0.0, 1.0, 2.0, 0.1, 0.2))
    # garbage of every length: a VesselState or a StateDecodeError, never anything else
    decoded = rejected = 0
    for _ in range(5000):
        n = int(RNG.choice([0, 1, 47, 48, 48, 48, 49, 200]))
        raw = RNG.integers(0, 256, n, dtype=np.uint8).tobytes()
        if n == 48 and RNG.random() < 0.5:
            raw = b"\x01" + raw[1:]
        try:
            decode_state(raw)
            decoded += 1
        except StateDecodeError:
            rejected += 1
    assert decoded + rejected == 5000 and rejected > 0


def test_key_space():
    assert state_key("demo", 4) == "fleet/demo/vessel/4/state"
    assert all_states_key("demo") == "fleet/demo/vessel/*/state"
    assert vessel_key("demo", 2, "diag") == "fleet/demo/vessel/2/diag"
    assert vessel_id_from_key("fleet/demo/vessel/12/state") == 12
    assert vessel_id_from_key("fleet/demo/clock") is None
    with pytest.raises(ValueError):
        state_key("bad/name", 1)
    with pytest.raises(ValueError):
        vessel_key("demo", 1, "a/b")


def test_vessel_state_over_zenoh_loopback():
    """Two sessions pinned to loopback with an explicit port: what one publishes, the other decodes."""
    import zenoh

    port = free_port()  # below the ephemeral range (fleet.launch.launcher.free_port says why)
    sent = [
        VesselState(id=7, seq=i, stamp_s=0.1 * i, north_m=float(i), east_m=-1.0, v_north_m_s=0.5, v_east_m_s=0.0)
        for i in range(20)
    ]
    with zenoh.open(loopback_config(port, listen=True)) as rx, zenoh.open(loopback_config(port, listen=False)) as tx:
        sub = rx.declare_subscriber(all_states_key("test"), zenoh.handlers.RingChannel(64))
        pub = tx.declare_publisher(state_key("test", 7))
        received: list[VesselState] = []
        deadline = time.monotonic() + 10.0
        # the first puts may go out before the sessions have met: resend until something arrives
        while not received and time.monotonic() < deadline:
            pub.put(encode_state(sent[0]))
            sample = sub.try_recv()
            if sample is not None:
                received.append(decode_state(sample.payload.to_bytes()))
            time.sleep(0.02)
        for state in sent[1:]:
            pub.put(encode_state(state))
        while len(received) < 20 and time.monotonic() < deadline:
            sample = sub.try_recv()
            if sample is None:
                time.sleep(0.005)
                continue
            assert vessel_id_from_key(sample.key_expr) == 7
            state = decode_state(sample.payload.to_bytes())
            if state.seq > received[-1].seq:
                received.append(state)
        sub.undeclare()
        pub.undeclare()
    assert received == sent  # all 20, in order, each decoded to exactly what was sent


def test_two_frames_sent_together_are_one_write_and_parse_as_sent():
    from bridge import mavlink_pack

    out = _Written()
    sender = mp.mavlink.MAVLink(out, srcSystem=3, srcComponent=1)
    tapped = []
    sender.set_send_callback(lambda msg: tapped.append(bytes(msg.get_msgbuf())))
    state = mp.HullState(12.3, 4.0, -5.0, 0.25, 0.5, -0.1, 0.02)
    limits = mp.ThrustLimits(-300.0, 500.0)
    odometry, status = mavlink_pack.report_frames(
        sender, state, np.array([100.0, -50.0]), np.array([0.1, -0.2]), limits
    )
    mavlink_pack.write(sender, odometry, status)
    assert out.writes == [odometry + status] and tapped == [odometry, status]
    frames = mp.parse_frames(out.writes[0])
    assert [f.get_type() for f in frames] == ["ODOMETRY", "ACTUATOR_OUTPUT_STATUS"]
    assert [f.get_seq() for f in frames] == [0, 1] and sender.seq == 2  # each frame numbered as mav.send does
    assert mp.decode_odometry(frames[0]) == mp.quantise_state(state)


def test_json_of_a_frame_is_the_general_clean_up_of_its_fields():
    """message_to_json_bytes writes by orjson, or the standard library on json_safe of the fields;
    either must read back as what json_safe writes (non-finite floats as null, text as str, every float the
    same double), for the messages the fleet sends and for odd ones."""
    import json

    def strict(data: bytes):
        return json.loads(data, parse_constant=lambda token: pytest.fail(f"{token} is not JSON"))

    mav = mp.mavlink.MAVLink(None)
    limits = mp.ThrustLimits(-300.0, 500.0)
    state = mp.HullState(12.3, 4.0, -5.0, 0.25, 0.5, -0.1, 0.02)
    messages = [
        mp.encode_odometry(mav, state),  # its covariances start with NaN
        mp.encode_actuator_status(mav, 12.3, np.array([100.0, -50.0]), np.array([0.1, -0.2]), limits),
        mp.heartbeat(mav, hull=True, armed=True),
        mp.mavlink.MAVLink_statustext_message(6, b"status \xff text", 0, 0),  # bytes in a char field
        mp.mavlink.MAVLink_named_value_float_message(1, b"x", math.inf),  # a non-finite scalar
        *mp.gcs_messages(mav, state),
    ]
    for msg in messages:
        frame = _round_trip(msg)
        want = json.dumps(mp.json_safe(mp._fields(frame))).encode()
        assert strict(mp.message_to_json_bytes(frame)) == strict(want), frame.get_type()
    assert b"null" in mp.message_to_json_bytes(_round_trip(messages[0]))
    # the fleet's own frames take orjson's path: compact
    assert b", " not in mp.message_to_json_bytes(_round_trip(messages[0]))


def _numpy_command_controls(thrust_n, azimuth_rad, limits):
    """command_controls as it was written with numpy: the reference its plain-float form must equal."""
    k = len(thrust_n)
    f = np.asarray(thrust_n, dtype=float)
    a = (np.asarray(azimuth_rad, dtype=float) + math.pi) % (2.0 * math.pi) - math.pi
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(a))):
        raise mp.WireError("thrust and azimuth must be finite")
    scaled_f = np.where(f >= 0.0, f / limits.f_max_n, f / -limits.f_min_n)
    controls = [0.0] * 16
    controls[:k] = [float(v) for v in np.clip(scaled_f, -1.0, 1.0)]
    controls[k : 2 * k] = [float(v) for v in a / math.pi]
    return controls


def _numpy_controls_to_command(controls, k, limits):
    c = np.asarray(controls[: 2 * k], dtype=float)
    if not np.all(np.isfinite(c)):
        raise mp.WireError("non-finite control value", "non_finite")
    clipped = bool(np.any(np.abs(c) > 1.0))
    c = np.clip(c, -1.0, 1.0)
    f = np.where(c[:k] >= 0.0, c[:k] * limits.f_max_n, c[:k] * -limits.f_min_n)
    a = c[k:] * math.pi
    return f, np.where(a >= math.pi, -math.pi, a), clipped


def _bits(values) -> list[int]:
    return [int(v) for v in np.asarray(values, dtype=float).view(np.int64)]


def test_the_controls_in_plain_floats_are_numpys_to_the_bit():
    rng = np.random.default_rng(11)
    edges = [0.0, -0.0, 1.0, -1.0, math.pi, -math.pi, 2 * math.pi, 3 * math.pi, 1e-300, 500.0, -350.0, 1e6]
    for vessel, limits in LIMITS.items():
        for trial in range(600):
            k = int(rng.integers(1, mp.MAX_THRUSTERS + 1))
            scale = [1.0, 400.0, 1e4][trial % 3]
            f = rng.normal(0.0, scale, k)
            a = rng.normal(0.0, [1.0, 10.0, 1e3][trial % 3], k)
            f[rng.random(k) < 0.2] = rng.choice(edges)
            a[rng.random(k) < 0.2] = rng.choice(edges)
            mine, ref = mp.command_controls(f, a, limits), _numpy_command_controls(f, a, limits)
            assert _bits(mine) == _bits(ref), (vessel, f, a)
            wire = [float(np.float32(v)) for v in mine]  # and back, as a hull decodes them
            wire[int(rng.integers(0, 2 * k))] *= [1.0, 1.5, -2.0][trial % 3]  # some beyond +-1
            got, want = mp._controls_to_command(wire, k, limits), _numpy_controls_to_command(wire, k, limits)
            assert _bits(got[0]) == _bits(want[0]) and _bits(got[1]) == _bits(want[1]) and got[2] == want[2]
        for bad in (math.nan, math.inf, -math.inf):
            with pytest.raises(mp.WireError, match="finite"):
                mp.command_controls(np.array([1.0, bad]), np.zeros(2), limits)
            with pytest.raises(mp.WireError, match="finite"):
                mp.command_controls(np.zeros(2), np.array([bad, 0.0]), limits)
            with pytest.raises(mp.WireError, match="non-finite"):
                mp._controls_to_command([0.0, bad, 0.0, 0.0], 2, limits)


class _Written:
    def __init__(self) -> None:
        self.writes: list[bytes] = []

    def write(self, buf) -> None:
        self.writes.append(bytes(buf))


def _twin_links(signed: bool):
    """Two MAVLink objects in the same state, each writing to a list and tapping what it sends."""
    pair = []
    system = int(RNG.integers(1, 255))
    for _ in range(2):
        mav = mp.mavlink.MAVLink(_Written(), srcSystem=system, srcComponent=1)
        if signed:
            mav.signing.secret_key, mav.signing.sign_outgoing = b"k" * 32, True
            mav.signing.link_id, mav.signing.timestamp = 5, 1 << 40
        tapped: list[bytes] = []
        mav.set_send_callback(lambda msg, tapped=tapped: tapped.append(bytes(msg.get_msgbuf())))
        pair.append((mav, tapped))
    return pair


def _link_state(mav) -> tuple:
    return mav.seq, mav.signing.timestamp, mav.total_packets_sent, mav.total_bytes_sent


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_packed_frames_are_pymavlinks_byte_for_byte(signed):
    from bridge import mavlink_pack

    (ours, our_taps), (theirs, their_taps) = _twin_links(signed)
    for vessel, limits in LIMITS.items():
        k = 2 if vessel == "milliampere" else 6
        for i in range(300):  # 300 sends each: the sequence number wraps
            cmd = mp.ThrusterCommand(i * 0.1, RNG.normal(0, 300, k), RNG.normal(0, 3, k), bool(i % 2), bool(i % 3 == 0))
            state = mp.HullState(i * 0.1, *RNG.normal(0, 100, 3), *RNG.normal(0, 1, 3))
            mavlink_pack.write(ours, mavlink_pack.command_frame(ours, cmd, limits))
            theirs.send(mp.encode_command(theirs, cmd, limits))
            mavlink_pack.write(ours, *mavlink_pack.report_frames(ours, state, cmd.thrust_n, cmd.azimuth_rad, limits))
            theirs.send(mp.encode_odometry(theirs, state))
            theirs.send(mp.encode_actuator_status(theirs, state.sim_time_s, cmd.thrust_n, cmd.azimuth_rad, limits))
            command, odometry, status = theirs.file.writes[-3:]  # pymavlink writes each frame on its own
            assert ours.file.writes[-2:] == [command, odometry + status] and _link_state(ours) == _link_state(theirs)
    assert our_taps == their_taps and len(our_taps) == 2 * 3 * 300
    # and a reader with the key takes them as it takes pymavlink's
    reader = mp.mavlink.MAVLink(None)
    if signed:
        reader.signing.secret_key = b"k" * 32
    frames = mp.parse_frames(b"".join(ours.file.writes[-2:]), reader)
    assert [m.get_type() for m in frames] == ["HIL_ACTUATOR_CONTROLS", "ODOMETRY", "ACTUATOR_OUTPUT_STATUS"]
    assert all(getattr(m, "_signed", False) == signed for m in frames)


def test_the_diagnostics_lists_are_what_a_float_per_value_made():
    """encode_tick turns arrays into JSON lists with numpy's tolist and writes them by orjson; the
    values read back are those of the float()/bool() per value and json.dumps it used to make, to
    the bit, for float64, float32, integer, non-finite and empty arrays, lists and tuples, and a
    record with a NaN, an infinity or a None in it is those very bytes (NaN stays NaN)."""
    import json
    from types import SimpleNamespace

    from bridge import diagnostics

    def reference(t, x, u, out, peers, ref):
        a = out.allocation
        record = {"t": t, "x": [float(v) for v in x], "u": [float(v) for v in u], "done": False, "late": False}
        record["eta_ref"] = [float(v) for v in ref]
        record["peers"] = list(peers[0])
        record["peer_age_s"] = [float(v) for v in peers[1]]
        record.update(
            {
                "tau_d": [float(v) for v in out.tau_d],
                "status": a.status.value,
                "active": bool(a.any_active),
                "min_h": float(np.min(a.h)) if a.h.size else None,
                "max_slack": float(np.max(a.slack)) if a.slack.size else 0.0,
                "solver_time_us": a.solver_time_s * 1e6,
                "iterations": a.iterations,
                "h": [float(v) for v in a.h],
                "slack": [float(v) for v in a.slack],
                "row_active": [bool(v) for v in a.active],
                "holding": bool(out.holding),
                "lost": [bool(v) for v in out.lost],
            }
        )
        return json.dumps(record).encode()

    from vehicle_agent.core.allocation import AllocationStatus

    rng = np.random.default_rng(5)
    kinds = [
        lambda n: rng.normal(size=n) * 10.0 ** rng.integers(-12, 12),
        lambda n: rng.normal(size=n).astype(np.float32),
        lambda n: rng.integers(-5, 5, size=n),
        lambda n: np.array([np.nan, np.inf, -np.inf, -0.0, 5e-324, 1e308][:n]),
        lambda n: list(rng.normal(size=n)),
        lambda n: tuple(rng.normal(size=n)),
    ]
    for case in range(600):
        n = int(rng.integers(0, 7))
        kind = kinds[case % len(kinds)]
        alloc = SimpleNamespace(
            status=list(AllocationStatus)[case % len(AllocationStatus)],
            any_active=bool(case % 2),
            h=np.asarray(kind(n), dtype=float),
            slack=np.abs(np.asarray(kind(n), dtype=float)),
            solver_time_s=float(rng.random()) * 1e-3,
            iterations=int(rng.integers(0, 200)),
            active=rng.random(n) < 0.5,
        )
        out = SimpleNamespace(allocation=alloc, tau_d=kind(3), lost=list(rng.random(n) < 0.5), holding=bool(case % 3))
        x, u, ref = kind(6), kind(4), kind(3)
        peers = (list(range(n)), kind(n))
        t = float(rng.random()) * 100.0
        got = diagnostics.encode_tick(t, x, u, out, peers=peers, reference=ref)
        want = reference(t, x, u, out, peers, ref)
        if any(token in want for token in (b"NaN", b"Infinity", b"null")):
            assert got == want, case
            continue
        assert b", " not in got, case  # orjson's compact JSON
        read, wanted = json.loads(got), json.loads(want)
        assert read == wanted, case
        lists = [k for k in wanted if isinstance(wanted[k], list)]
        floats = [(a, b) for k in lists for a, b in zip(read[k], wanted[k], strict=True)]
        assert all(np.signbit(a) == np.signbit(b) for a, b in floats if isinstance(b, float)), case  # -0.0 too
