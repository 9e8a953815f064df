"""The fuzzer behind tests/test_fuzz.py: malformed inputs for every entry point of a running fleet.

Run as a program: ``fuzzing.py generate CONFIG.json OUT.pickle`` draws the inputs before the fleet
starts (drawing is what costs; ``n`` of each kind); ``fuzzing.py send CONFIG.json`` then joins a
running ``fleet up`` as
vessel ``vessel`` would (its Zenoh credentials: the only way past the router's access control
onto a vessel's keys), and sends, for each entry point, ``n`` structured inputs drawn by
hypothesis and ``n_random`` datagrams or payloads of random bytes:

- the peer-state key ``fleet/F/vessel/V/state`` (every other agent, the recorder): states of the
  wrong size or version, non-finite or out-of-range fields, another vessel's id, stamps from the
  future, and replays (as they are or altered) of V's own recent states;
- the diagnostics key ``.../vessel/V/diag`` (fleet up's observer, the recorder): bytes, JSON that
  is not an object, and records with ``t``, ``x`` or ``u`` missing, mistyped, NaN, of the wrong
  length or beyond the run's end;
- the MAVLink tap key ``.../vessel/V/mavlink/to_hull`` (the recorder): MAVLink frames as below;
- every hull's and every agent's MAVLink UDP port: unsigned frames of any type, frames signed
  with a wrong key, frames signed with the right key but unusable content (NaN, out of range,
  stamped in the future, a wrong frame of reference, a type the process does not take), the same
  signed frame twice (a replay), corrupted and truncated frames, MAVLink 1 frames, unknown
  message ids.

Every input is one that must be refused: none may move a vessel. The fuzzer paces itself on
the receivers' socket queues (it waits while a port has more than 64 KiB queued, from
/proc/net/udp), so that the kernel drops nothing and the counters can be compared exactly; it
reports the kernel's drop counts anyway. It prints one JSON object: what it sent where.
"""

from __future__ import annotations

import json
import math
import pickle
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st

from bridge import mavlink_profile as mp
from bridge import signing
from bridge.vessel_state import MAX_POSITION_M, MAX_SPEED_M_S, SIZE, StateDecodeError, decode_state
from vehicle_agent.peers import RESTART_SEQ

mavlink = mp.mavlink
FUZZ_SYSTEM = 251  # the fuzzer's own MAVLink system id: a stream of its own, never the agent's or the hull's
QUEUE_LIMIT = 64 * 1024
_LAYOUT = struct.Struct("<BBHIddddd")


# --- VesselState payloads ----------------------------------------------------------------

_pos = st.floats(-1e4, 1e4, allow_nan=False)
_vel = st.floats(-30.0, 30.0, allow_nan=False)  # |v| <= 42.5 < MAX_SPEED_M_S
_seq = st.integers(0, 2**32 - 1)


def state_inputs(vid: int, end_s: float):
    """(kind, payload or replay recipe) that no receiver may take as vessel ``vid``'s state."""
    stamp = st.floats(0.0, end_s, allow_nan=False)
    base = st.tuples(_seq, stamp, _pos, _pos, _vel, _vel)

    def pack(version: int, vessel: int, values) -> bytes:
        return _LAYOUT.pack(version, 0, vessel, *values)

    size = st.binary(max_size=200).filter(lambda b: len(b) != SIZE).map(lambda b: ("size", b))
    version = st.tuples(st.integers(0, 255).filter(lambda v: v != 1), base).map(
        lambda a: ("version", pack(a[0], vid, a[1]))
    )
    bad = st.sampled_from([math.nan, math.inf, -math.inf])
    non_finite = st.tuples(base, st.integers(1, 5), bad).map(
        lambda a: ("non_finite", pack(1, vid, (*a[0][: a[1]], a[2], *a[0][a[1] + 1 :])))
    )

    def out_of_range(a) -> tuple[str, bytes]:
        values, which, x = list(a[0]), a[1], a[2]
        if which == 0:
            values[1] = -x  # before the clock started
        elif which == 1:
            values[2] = MAX_POSITION_M * (1.0 + x)
        else:
            values[4] = MAX_SPEED_M_S * (1.0 + x)
        return ("out_of_range", pack(1, vid, values))

    rng = st.tuples(base, st.integers(0, 2), st.floats(1e-3, 1e12, allow_nan=False)).map(out_of_range)
    other_id = st.tuples(st.integers(0, 0xFFFF).filter(lambda v: v != vid), base).map(
        lambda a: ("id_mismatch", pack(1, a[0], a[1]))
    )
    future = st.tuples(base, st.floats(end_s + 10.0, 1e9, allow_nan=False)).map(
        lambda a: ("future", pack(1, vid, (a[0][0], a[1], *a[0][2:])))
    )
    replay = st.tuples(st.integers(0, 63), st.one_of(st.just(0.0), st.floats(-5.0, 5.0, allow_nan=False))).map(
        lambda a: ("replay", a)
    )
    return st.one_of(size, version, non_finite, rng, other_id, future, replay)


def genuine_stamp(payload: bytes, vid: int, end_s: float) -> float | None:
    """The stamp of a state the vessel itself may have sent (our own inputs come back to us too)."""
    try:
        state = decode_state(payload)
    except StateDecodeError:
        return None
    return state.stamp_s if state.id == vid and state.stamp_s <= end_s else None


def replayed(recipe, captured: list[bytes], fallback_end_s: float, vid: int) -> bytes:
    """One of vessel ``vid``'s own recent states again (altered by ``dx`` metres), or, before any
    was captured, a state from the future."""
    index, dx = recipe
    if not captured:
        return _LAYOUT.pack(1, 0, vid, 0, fallback_end_s + 100.0, 0.0, 0.0, 0.0, 0.0)
    fields = list(_LAYOUT.unpack(captured[-1 - index % len(captured)]))
    fields[5] += dx
    return _LAYOUT.pack(*fields)


# --- diagnostics payloads ----------------------------------------------------------------

_json_leaf = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=8))
_json = st.recursive(
    _json_leaf,
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=4), kids, max_size=4),
    max_leaves=12,
)


def diag_inputs(inputs: int, end_s: float):
    """(kind, payload) that fleet up's observer must refuse as vessel diagnostics."""
    good_t = st.floats(0.0, end_s, allow_nan=False)
    good_x = st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=6, max_size=6)
    good_u = st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=inputs, max_size=inputs)
    bad_number = st.one_of(
        st.sampled_from([math.nan, math.inf, -math.inf, True, False, None, "1.0", [], {}]),
    )
    bad_t = st.one_of(bad_number, st.floats(-1e9, -1e-6), st.floats(end_s + 61.0, 1e12))  # fleet up allows 60 s past

    def bad_vector(size):
        return st.one_of(
            bad_number,
            st.lists(st.floats(-1.0, 1.0), max_size=12).filter(lambda v: len(v) != size),
            st.tuples(
                st.lists(st.floats(-1.0, 1.0), min_size=size, max_size=size), st.integers(0, size - 1), bad_number
            ).map(lambda a: [*a[0][: a[1]], a[2], *a[0][a[1] + 1 :]]),
        )

    missing = object()

    def record(t, x, u, extra) -> bytes:
        rec = dict(extra)
        for name, value in (("t", t), ("x", x), ("u", u)):
            if value is not missing:
                rec[name] = value
        return json.dumps(rec).encode()

    extra = st.dictionaries(st.sampled_from(["done", "status", "h", "peers"]), _json, max_size=2)
    wrong_t = st.tuples(st.one_of(bad_t, st.just(missing)), good_x, good_u, extra).map(lambda a: ("t", record(*a)))
    wrong_x = st.tuples(good_t, st.one_of(bad_vector(6), st.just(missing)), good_u, extra).map(
        lambda a: ("x", record(*a))
    )
    wrong_u = st.tuples(good_t, good_x, st.one_of(bad_vector(inputs), st.just(missing)), extra).map(
        lambda a: ("u", record(*a))
    )
    not_object = _json.filter(lambda v: not isinstance(v, dict)).map(lambda v: ("not_object", json.dumps(v).encode()))
    not_json = st.binary(max_size=120).filter(lambda b: not b.strip().startswith(b"{")).map(lambda b: ("bytes", b))
    return st.one_of(wrong_t, wrong_x, wrong_u, not_object, not_json)


# --- MAVLink frames ----------------------------------------------------------------------

_f32 = st.floats(width=32)  # any float32, NaN and inf included
_unit = st.floats(-1.0, 1.0, width=32)


def _packer(key: bytes | None = None, system: int = FUZZ_SYSTEM) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=1)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 7
        mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)  # 10 us since 2015, as pymavlink counts
    return mav


_INTS = {
    "int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-(2**15), 2**15 - 1), "uint16_t": (0, 2**16 - 1),
    "int32_t": (-(2**31), 2**31 - 1), "uint32_t": (0, 2**32 - 1), "int64_t": (-(2**63), 2**63 - 1),
    "uint64_t": (0, 2**64 - 1),
}  # fmt: skip


def _field_strategy(ctype: str, length: int):
    if ctype == "char":
        return st.binary(min_size=0 if length else 1, max_size=length or 1)
    one = _f32 if ctype in ("float", "double") else st.integers(*_INTS[ctype])
    return st.lists(one, min_size=length, max_size=length) if length else one


def _message_strategy(cls):
    """Any message of class ``cls``: every field drawn over its whole type (NaN and inf included)."""
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    fields = zip(cls.fieldnames, cls.fieldtypes, strict=True)
    return st.builds(cls, *[_field_strategy(t, lengths[n]) for n, t in fields])


_CLASSES = sorted(mavlink.mavlink_map.values(), key=lambda c: c.id)
_STRATEGIES = {c: _message_strategy(c) for c in _CLASSES}
_CHOICES: dict[frozenset, object] = {}


def _any_message(data, exclude: frozenset = frozenset()):
    if exclude not in _CHOICES:
        _CHOICES[exclude] = st.sampled_from([c for c in _CLASSES if c.msgname not in exclude])
    return data.draw(_STRATEGIES[data.draw(_CHOICES[exclude])])


def _bad_command(data, thrusters: int):
    """HIL_ACTUATOR_CONTROLS a hull must refuse: a NaN or inf, a control beyond +-1, or a stamp in the future."""
    controls = data.draw(st.lists(_unit, min_size=16, max_size=16))
    time_usec = data.draw(st.integers(0, 10**9))
    defect = data.draw(st.sampled_from(["non_finite", "beyond", "future"]))
    i = data.draw(st.integers(0, 2 * thrusters - 1))
    if defect == "non_finite":
        controls[i] = data.draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    elif defect == "beyond":
        controls[i] = data.draw(st.floats(1.0 + 2.0**-10, 2.0**100, width=32)) * data.draw(st.sampled_from([1.0, -1.0]))
    else:
        time_usec = data.draw(st.integers(10**10, 2**64 - 1))
    mode = data.draw(st.integers(0, 255))
    flags = data.draw(st.integers(0, 2**64 - 1))
    return mavlink.MAVLink_hil_actuator_controls_message(time_usec, controls, mode, flags)


def _bad_odometry(data):
    """ODOMETRY an agent must refuse: non-finite, beyond range, not a unit quaternion, wrong frames, future."""
    half = data.draw(st.floats(-math.pi, math.pi))
    fields = {
        "time_usec": data.draw(st.integers(0, 10**9)),
        "frame_id": mavlink.MAV_FRAME_LOCAL_NED,
        "child_frame_id": mavlink.MAV_FRAME_BODY_FRD,
        "x": data.draw(st.floats(-1e3, 1e3, width=32)),
        "y": data.draw(st.floats(-1e3, 1e3, width=32)),
        "z": 0.0,
        "q": [math.cos(half), 0.0, 0.0, math.sin(half)],
        "vx": data.draw(st.floats(-5, 5, width=32)),
        "vy": data.draw(st.floats(-5, 5, width=32)),
        "vz": 0.0,
        "rollspeed": 0.0,
        "pitchspeed": 0.0,
        "yawspeed": data.draw(st.floats(-1, 1, width=32)),
    }
    defect = data.draw(
        st.sampled_from(["non_finite", "position", "speed", "yaw_rate", "quaternion", "frame", "future"])
    )
    if defect == "non_finite":
        name = data.draw(st.sampled_from(["x", "y", "vx", "vy", "yawspeed"]))
        fields[name] = data.draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    elif defect == "position":
        fields["x"] = data.draw(st.floats(2.0**20, 2.0**100, width=32))
    elif defect == "speed":
        fields["vy"] = data.draw(st.floats(51.0, 2.0**100, width=32))
    elif defect == "yaw_rate":
        fields["yawspeed"] = data.draw(st.floats(10.5, 2.0**100, width=32))
    elif defect == "quaternion":
        scale = data.draw(st.one_of(st.floats(0.0, 0.99), st.floats(1.01, 1e10)))
        fields["q"] = [v * scale for v in fields["q"]]
    elif defect == "frame":
        fields["frame_id"] = data.draw(st.integers(0, 255).filter(lambda v: v != mavlink.MAV_FRAME_LOCAL_NED))
    else:
        fields["time_usec"] = data.draw(st.integers(10**10, 2**64 - 1))
    unknown = [math.nan] + [0.0] * 20
    return mavlink.MAVLink_odometry_message(
        fields["time_usec"], fields["frame_id"], fields["child_frame_id"], fields["x"], fields["y"], fields["z"],
        fields["q"], fields["vx"], fields["vy"], fields["vz"], fields["rollspeed"], fields["pitchspeed"],
        fields["yawspeed"], unknown, unknown, 0, 0, 0,
    )  # fmt: skip


FRAME_KINDS = (
    "unsigned",
    "wrong_key",
    "bad_content",
    "unwanted",
    "replay",
    "corrupt",
    "truncated",
    "mavlink1",
    "unknown_id",
)


HULL_WANTS = frozenset({"HEARTBEAT", "HIL_ACTUATOR_CONTROLS"})
AGENT_WANTS = frozenset({"HEARTBEAT", "ODOMETRY", "ACTUATOR_OUTPUT_STATUS"})


def draw_recipe(kind: str, data, target_kind: str, thrusters: int = 2) -> tuple:
    """Draw (with hypothesis) what one input is made of, for a hull or an agent; :func:`pack_recipe`
    makes the datagrams for one target's key. Drawing once for all targets of a kind keeps it fast."""
    hull = target_kind == "hull"
    if kind in ("bad_content", "replay"):
        return kind, (_bad_command(data, thrusters) if hull else _bad_odometry(data))
    if kind == "unwanted":
        return kind, _any_message(data, HULL_WANTS if hull else AGENT_WANTS)
    if kind == "wrong_key":
        return kind, _any_message(data), data.draw(st.binary(min_size=32, max_size=32))
    if kind == "corrupt":
        return (
            kind,
            _any_message(data),
            data.draw(st.floats(0.0, 1.0, exclude_max=True)),
            data.draw(st.integers(1, 255)),
        )
    if kind == "truncated":
        return kind, _any_message(data), data.draw(st.floats(0.0, 1.0, exclude_max=True))
    if kind in ("unsigned", "mavlink1"):
        return kind, _any_message(data)
    # a well-formed MAVLink 2 frame with a message id outside the dialect
    msg_id = data.draw(st.integers(0, 2**24 - 1).filter(lambda v: v not in mavlink.mavlink_map))
    payload = data.draw(st.binary(min_size=1, max_size=255))
    header = struct.pack("<BBBBBBB", 0xFD, len(payload), 0, 0, 0, FUZZ_SYSTEM, 1) + struct.pack("<I", msg_id)[:3]
    return kind, header + payload + data.draw(st.binary(min_size=2, max_size=2))


def pack_recipe(recipe: tuple, key: bytes, packers: dict) -> list[bytes]:
    """The datagrams of one drawn recipe for a target whose signing key is ``key``; each must be refused."""
    kind, *parts = recipe
    plain = packers.setdefault(None, _packer())

    def signed_by(k: bytes) -> mavlink.MAVLink:
        return packers.setdefault(k, _packer(k))

    if kind == "unknown_id":
        return [parts[0]]
    msg = parts[0]
    if kind == "unsigned":
        return [msg.pack(plain)]
    if kind == "wrong_key":
        other = parts[1] if parts[1] != key else bytes(b ^ 0xFF for b in key)
        return [msg.pack(signed_by(other))]
    if kind in ("bad_content", "unwanted"):
        return [msg.pack(signed_by(key))]
    if kind == "replay":
        frame = msg.pack(signed_by(key))
        return [frame, frame]  # the second is a replay (and the first is refused for its content)
    if kind == "corrupt":
        frame = bytearray(msg.pack(plain))
        frame[int(parts[1] * len(frame))] ^= parts[2]
        return [bytes(frame)]
    if kind == "truncated":
        frame = msg.pack(plain)
        return [frame[: int(parts[1] * len(frame))]]
    if type(msg).id > 255:  # MAVLink 1 has one byte of message id (and some messages have a field called id)
        msg = mavlink.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3)
    return [msg.pack(plain, force_mavlink1=True)]


# --- random bytes ------------------------------------------------------------------------


def random_payloads(rng: np.random.Generator, n: int, oversized: int) -> list[bytes]:
    """``n`` random byte strings: mostly short (a third start like a MAVLink 2 frame), one in ten
    longer than ``oversized``."""
    out = []
    for _ in range(n):
        big = rng.random() < 0.1
        size = int(rng.integers(oversized + 1, 60_000)) if big else int(rng.integers(0, 300))
        data = bytearray(rng.bytes(size))
        if data and rng.random() < 0.33:
            data[0] = 0xFD
        out.append(bytes(data))
    return out


# --- UDP pacing --------------------------------------------------------------------------


def _udp_sockets():
    """(local port, bytes queued for reading, datagrams the kernel dropped, inode) of every UDP socket."""
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        cols = line.split()
        yield int(cols[1].split(":")[1], 16), int(cols[4].split(":")[1], 16), int(cols[-1]), cols[9]


def udp_queues() -> dict[int, tuple[int, int]]:
    """Local UDP port -> (bytes queued for reading, datagrams the kernel dropped)."""
    return {port: (rx, drops) for port, rx, drops, _ in _udp_sockets()}


def udp_port_of(pid: int) -> int:
    """The local port of the one UDP socket process ``pid`` has open (an agent's MAVLink link)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = fd.readlink().name
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = [port for port, _, _, inode in _udp_sockets() if inode in inodes]
    if len(ports) != 1:
        raise SystemExit(f"process {pid} has UDP sockets on {ports}, expected exactly one")
    return ports[0]


class Pacer:
    """Send to a UDP port only while the receiver has room: exact accounting needs no kernel drops."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(True)
        self.sent: dict[int, int] = {}
        self.waits = 0

    def send(self, port: int, data: bytes) -> None:
        count = self.sent.get(port, 0)
        if count % 16 == 0 or len(data) > 1500:  # reading /proc costs; 16 small datagrams fit in any case
            deadline = time.monotonic() + 30.0
            while udp_queues().get(port, (0, 0))[0] > QUEUE_LIMIT:
                self.waits += 1
                if time.monotonic() > deadline:
                    raise RuntimeError(f"port {port} has not read its queue for 30 s")
                time.sleep(0.002)
        self.sock.sendto(data, ("127.0.0.1", port))
        self.sent[port] = count + 1


# --- the run -----------------------------------------------------------------------------


def generate(cfg: dict) -> dict:
    """Draw every structured input with hypothesis, before the fleet starts (drawing is the costly
    part; sending is cheap): ``n`` of each kind, and the random byte strings."""
    n, vid, end_s, thrusters = cfg["n"], cfg["vessel"], cfg["end_s"], cfg["inputs"] // 2
    rng = np.random.default_rng(cfg["seed"])
    drawn: dict[str, list] = {"state": [], "diag": [], "tap": [], "mavlink": []}
    fuzz_settings = settings(
        max_examples=n, database=None, deadline=None, phases=[Phase.generate], suppress_health_check=list(HealthCheck)
    )

    def fuzz_settings_seeded(test):  # the same seed draws the same inputs: a failing run can be repeated
        return seed(cfg["seed"])(fuzz_settings(test))

    @fuzz_settings_seeded
    @given(state_inputs(vid, end_s))
    def states(item):
        drawn["state"].append(item)

    @fuzz_settings_seeded
    @given(diag_inputs(cfg["inputs"], end_s))
    def diags(item):
        drawn["diag"].append(item)

    @fuzz_settings_seeded
    @given(st.sampled_from(FRAME_KINDS), st.data())
    def taps(kind, data):
        drawn["tap"].append(draw_recipe(kind, data, "hull", thrusters))

    @fuzz_settings_seeded
    @given(st.sampled_from(FRAME_KINDS), st.data())
    def frames(kind, data):
        drawn["mavlink"].append({k: draw_recipe(kind, data, k, thrusters) for k in ("hull", "agent")})

    for draw in (states, diags, taps, frames):
        draw()
    for name, oversized in (("state", 4096), ("diag", 4096), ("tap", 4096), ("mavlink", 2048)):
        drawn[f"random_{name}"] = random_payloads(rng, cfg["n_random"], oversized)
    return drawn


def send_zenoh(cfg: dict, drawn: dict, config_path: str) -> dict:
    """Join as the victim vessel, wait until the run is under way, start the MAVLink sender, send
    the Zenoh inputs; then check the run is still going. Returns the report."""
    import zenoh

    from bridge.zenoh_auth import read_credentials
    from bridge.zenoh_bus import client_config, mavlink_tap_key, state_key, vessel_key

    vid, end_s = cfg["vessel"], cfg["end_s"]
    report: dict = {"zenoh": {}}
    with zenoh.open(client_config([cfg["router"]], read_credentials(cfg["credentials"]))) as session:
        own = session.declare_subscriber(state_key(cfg["fleet"], vid), zenoh.handlers.RingChannel(256))
        deadline = time.monotonic() + 120.0
        captured: list[bytes] = []
        while time.monotonic() < deadline:  # begin once the run is under way
            payload = own.recv().payload.to_bytes()
            captured.append(payload)
            if _LAYOUT.unpack(payload)[4] >= cfg["start_after_s"]:
                break
        else:
            raise SystemExit("the run never got going")
        # the MAVLink inputs go out at the same time, from a second process
        targets = list(cfg["mavlink"])
        for name, pid in cfg["agents"].items():
            key_file = cfg["agent_keys"][name]
            port = udp_port_of(pid)
            targets.append({"name": name, "kind": "agent", "port": port, "key_file": key_file, "thrusters": 2})
        mavlink_cfg = Path(config_path).with_suffix(".mavlink.json")
        mavlink_cfg.write_text(json.dumps({**cfg, "mavlink": targets}))
        mavlink_proc = subprocess.Popen(
            [sys.executable, __file__, "mavlink", str(mavlink_cfg), cfg["inputs_file"]],
            stdout=subprocess.PIPE,
            text=True,
        )
        t0 = time.monotonic()

        def publisher(name: str, key: str):
            pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            counts: dict[str, int] = {}

            def put(kind: str, payload: bytes) -> None:
                pub.put(payload)
                counts[kind] = counts.get(kind, 0) + 1
                if sum(counts.values()) % 8 == 0:
                    time.sleep(0.001)  # pace: the receivers are Python processes on a busy machine

            report["zenoh"][name] = counts
            return put

        put_state = publisher("state", state_key(cfg["fleet"], vid))
        for kind, value in drawn["state"]:
            if kind == "replay":
                while (sample := own.try_recv()) is not None:
                    if genuine_stamp(sample.payload.to_bytes(), vid, end_s) is not None:
                        captured.append(sample.payload.to_bytes())
                del captured[:-64]
                usable = [c for c in captured if _LAYOUT.unpack(c)[3] >= RESTART_SEQ]
                value = replayed(value, usable, end_s, vid)
            put_state(kind, value)
        for payload in drawn["random_state"]:
            put_state("random", payload)
        put_diag = publisher("diag", vessel_key(cfg["fleet"], vid, "diag"))
        for kind, payload in drawn["diag"]:
            put_diag(kind, payload)
        for payload in drawn["random_diag"]:
            put_diag("random", payload)
        put_diag("deep", b"[" * 100_000)  # deeper than any JSON parser recurses
        put_tap = publisher("tap", mavlink_tap_key(cfg["fleet"], vid, "to_hull"))
        packers: dict = {}
        for recipe in drawn["tap"]:
            for frame in pack_recipe(recipe, bytes(32), packers):
                put_tap(recipe[0], frame)
        for payload in drawn["random_tap"]:
            put_tap("random", payload)
        report["zenoh"] = {k: {"sent": sum(v.values()), "by_kind": v} for k, v in report["zenoh"].items()}
        report["zenoh_s"] = time.monotonic() - t0
        out, _ = mavlink_proc.communicate(timeout=900)
        if mavlink_proc.returncode != 0:
            raise SystemExit(f"the MAVLink fuzzer failed ({mavlink_proc.returncode})")
        report.update(json.loads(out.strip().splitlines()[-1]))
        newest = None  # the run must still be going, or the last inputs may have met a stopped process
        wait_until = time.monotonic() + 5.0
        while time.monotonic() < wait_until:
            while (sample := own.try_recv()) is not None:
                if (stamp := genuine_stamp(sample.payload.to_bytes(), vid, end_s)) is not None:
                    newest = stamp if newest is None else max(newest, stamp)
                    wait_until = 0.0
            time.sleep(0.05)
        report["newest_stamp_s"] = newest
        report["finished_before_end"] = newest is not None and newest <= end_s - 5.0
        own.undeclare()
    return report


def send_mavlink(cfg: dict, drawn: dict) -> dict:
    """Every hull and every agent: each drawn recipe packed for each target's key, then random bytes."""
    t0 = time.monotonic()
    pacer = Pacer()
    targets = cfg["mavlink"]
    keys = {t["name"]: signing.read_key_file(t["key_file"]) for t in targets}
    packers: dict = {}
    by_kind: dict[str, dict[str, int]] = {t["name"]: {} for t in targets}
    for recipes in drawn["mavlink"]:
        for target in targets:
            recipe = recipes[target["kind"]]
            row = by_kind[target["name"]]
            for frame in pack_recipe(recipe, keys[target["name"]], packers):
                pacer.send(target["port"], frame)
                row[recipe[0]] = row.get(recipe[0], 0) + 1
    for target in targets:
        for payload in drawn["random_mavlink"]:
            pacer.send(target["port"], payload)
            by_kind[target["name"]]["random"] = by_kind[target["name"]].get("random", 0) + 1
    report: dict = {"mavlink": {}, "mavlink_s": time.monotonic() - t0, "pacer_waits": pacer.waits}
    queues = udp_queues()
    for target in targets:
        report["mavlink"][target["name"]] = {
            "port": target["port"],
            "sent": pacer.sent.get(target["port"], 0),
            "by_kind": by_kind[target["name"]],
            "kernel_drops": queues.get(target["port"], (0, 0))[1],
        }
    return report


USAGE = """usage: fuzzing.py generate CONFIG.json OUT.pickle   draw the inputs (before the fleet starts)
       fuzzing.py send CONFIG.json                  send them to a running fleet (CONFIG names OUT.pickle)
       fuzzing.py mavlink CONFIG.json OUT.pickle    (started by send) the MAVLink part"""


def main(argv: list[str]) -> int:
    if len(argv) < 2 or argv[0] not in ("generate", "send", "mavlink"):
        print(USAGE, file=sys.stderr)
        return 2
    cfg = json.loads(Path(argv[1]).read_text())
    if argv[0] == "generate":
        t0 = time.monotonic()
        drawn = generate(cfg)
        Path(argv[2]).write_bytes(pickle.dumps(drawn))
        print(json.dumps({"drawn": {k: len(v) for k, v in drawn.items()}, "generate_s": time.monotonic() - t0}))
        return 0
    drawn = pickle.loads(Path(cfg["inputs_file"] if argv[0] == "send" else argv[2]).read_bytes())
    report = send_zenoh(cfg, drawn, argv[1]) if argv[0] == "send" else send_mavlink(cfg, drawn)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
