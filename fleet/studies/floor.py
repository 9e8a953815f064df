"""The messaging floor of ``fleet bench scale``: one bare process per vessel, no control, no hull.

Each process wakes every control period at the same instants as the fleet's agents (aligned on
a shared start time), publishes what an agent publishes in a tick (a VesselState and payloads
of the sizes the fleet's own recording measured for the diagnostics and the two MAVLink taps),
takes the peers' states from a subscriber callback as an agent does, and measures their latency
from the stamp to the arrival. What the fleet costs beyond this is the cost of control, simulation and bookkeeping.

    python -m fleet.studies.floor --router tcp/127.0.0.1:7447 --fleet floor16 --id 3 \\
        --t0 1797000000.0 --seconds 60 --diag-bytes 900 --tap-bytes 70,80 --out floor-3.json

The skeleton (``--hull-port``, ``--bare-hull``): the fleet's processes with nothing in them.
Each vessel is a stand-in agent and a stand-in hull, the hull sending the bytes of a recorded
ODOMETRY and ACTUATOR_OUTPUT_STATUS datagram at its tick, the agent waking on it, publishing
recorded payloads (``--payloads``: a diagnostics record and the tap frames, so a recorder does
its real work on them) and answering with a recorded command datagram. No control, no physics,
no MAVLink encoding or parsing: what the architecture costs before any of its work.
"""

from __future__ import annotations

import argparse
import json
import select
import socket
import time
from collections import deque
from pathlib import Path

import numpy as np

from bridge.vessel_state import VesselState, decode_state, encode_state

PERIOD_S = 0.1


def _payloads(path: Path | None, diag_bytes: int, tap_bytes) -> dict:
    """What a tick publishes and sends: recorded bytes (``path``, written by fleet.studies.bench),
    or filler of the given sizes."""
    if path is not None:
        raw = json.loads(Path(path).read_text())
        return {
            "diag": bytes.fromhex(raw["diag"]),
            "taps": [(d, bytes.fromhex(h)) for d, h in raw["taps"]],
            "command": bytes.fromhex(raw["command"]),
            "report": bytes.fromhex(raw["report"]),
        }
    taps = [(d, b"m" * n) for d, n in zip(("to_hull", "from_hull"), tap_bytes, strict=False)]
    return {"diag": b"d" * diag_bytes, "taps": taps, "command": b"c" * 60, "report": b"r" * 160}


def _udp(port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.setblocking(False)
    return sock


def _drain_socket(sock: socket.socket) -> int:
    n = 0
    while True:
        try:
            sock.recvfrom(65535)
        except OSError:
            return n
        n += 1


def run(
    router: str,
    fleet: str,
    vid: int,
    t0: float,
    seconds: float,
    payloads: dict,
    out: Path,
    phase: float = 0.0,
    port: int | None = None,
    hull_port: int | None = None,
) -> None:
    """One bare vessel: it wakes at its phase of every period (or, with ``hull_port``, on its
    stand-in hull's datagram, and answers it), takes the peers' states and publishes a tick's
    messages."""
    import zenoh

    from bridge.zenoh_bus import client_config

    latencies: list[float] = []
    late = ticks = 0
    cpu0 = time.process_time()
    sock = _udp(port) if hull_port is not None else None
    with zenoh.open(client_config([router])) as session:
        base = f"fleet/{fleet}/vessel/{vid}"
        state_pub = session.declare_publisher(f"{base}/state")
        diag_pub = session.declare_publisher(f"{base}/diag")
        tap_pubs = {d: session.declare_publisher(f"{base}/mavlink/{d}") for d in ("to_hull", "from_hull")}
        box: deque = deque(maxlen=4096)  # as the agent does: the arrival time taken in Zenoh's callback
        sub = session.declare_subscriber(
            f"fleet/{fleet}/vessel/*/state", lambda sample: box.append((time.time(), sample.payload.to_bytes()))
        )
        k = max(0, int((time.time() - t0) / PERIOD_S) + 1)
        end = t0 + seconds + 2 * PERIOD_S
        while k * PERIOD_S < seconds:
            due = t0 + phase + k * PERIOD_S
            if sock is None:
                time.sleep(max(0.0, due - time.time()))
            else:  # the hull's datagram is the tick, as an agent's ODOMETRY is
                ready, _, _ = select.select([sock], [], [], max(0.0, min(0.2, end - time.time())))
                if not ready:
                    if time.time() >= end:
                        break
                    continue
                _drain_socket(sock)
                k = max(k, round((time.time() - t0 - phase) / PERIOD_S))
                due = t0 + phase + k * PERIOD_S
            while box:
                arrived, payload = box.popleft()
                peer = decode_state(payload)
                if peer.id != vid:
                    latencies.append(arrived - t0 - peer.stamp_s)
            now = time.time()
            state_pub.put(encode_state(VesselState(vid, k, now - t0, 0.0, 0.0, 0.0, 0.0)))
            diag_pub.put(payloads["diag"])
            for direction, payload in payloads["taps"]:
                tap_pubs[direction].put(payload)
            if sock is not None:
                sock.sendto(payloads["command"], ("127.0.0.1", hull_port))
            ticks += 1
            late += time.time() > due + PERIOD_S  # this tick's work ran into the next one
            k += 1
        sub.undeclare()
    lat = np.array(latencies) * 1e3
    result = {
        "id": vid,
        "ticks": ticks,
        "late": late,
        "samples": int(lat.size),
        "p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
        "p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
        "cpu_s": time.process_time() - cpu0,
    }
    out.write_text(json.dumps(result))


def run_hull(port: int, agent_port: int, t0: float, seconds: float, payloads: dict, out: Path, phase: float) -> None:
    """A stand-in hull: at its phase of every period it reads the commands that came (as the SITL
    does once running) and sends the report datagram to its agent."""
    sock = _udp(port)
    cpu0 = time.process_time()
    ticks = commands = 0
    k = max(0, int((time.time() - t0) / PERIOD_S) + 1)
    while k * PERIOD_S < seconds:
        time.sleep(max(0.0, t0 + phase + k * PERIOD_S - time.time()))
        commands += _drain_socket(sock)
        sock.sendto(payloads["report"], ("127.0.0.1", agent_port))
        ticks += 1
        k += 1
    out.write_text(json.dumps({"ticks": ticks, "commands": commands, "cpu_s": time.process_time() - cpu0}))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="floor", description=__doc__.split("\n\n")[0])
    parser.add_argument("--router", help="the router (not for --bare-hull)")
    parser.add_argument("--fleet")
    parser.add_argument("--id", type=int)
    parser.add_argument("--t0", type=float, required=True, help="the shared start, system time")
    parser.add_argument("--phase", type=float, default=0.0, help="this process ticks at t0 + phase + k period")
    parser.add_argument("--seconds", type=float, required=True)
    parser.add_argument("--diag-bytes", type=int, default=900)
    parser.add_argument("--tap-bytes", default="70,80", help="comma list: sizes of the two MAVLink tap payloads")
    parser.add_argument("--payloads", type=Path, help="recorded bytes to publish and send (JSON of hex strings)")
    parser.add_argument("--port", type=int, help="skeleton: this process's UDP port on 127.0.0.1")
    parser.add_argument(
        "--hull-port",
        type=int,
        help="skeleton: the stand-in hull's UDP port (its datagrams are the ticks)",
    )
    parser.add_argument("--agent-port", type=int, help="--bare-hull: the stand-in agent's UDP port")
    parser.add_argument("--bare-hull", action="store_true", help="be the stand-in hull of the skeleton")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    taps = [int(v) for v in args.tap_bytes.split(",") if v]
    payloads = _payloads(args.payloads, args.diag_bytes, taps)
    if args.bare_hull:
        if args.port is None or args.agent_port is None:
            parser.error("--bare-hull needs --port and --agent-port")
        run_hull(args.port, args.agent_port, args.t0, args.seconds, payloads, args.out, args.phase)
        return 0
    if args.router is None or args.fleet is None or args.id is None:
        parser.error("a bare vessel needs --router, --fleet and --id")
    if (args.hull_port is None) != (args.port is None):
        parser.error("--hull-port and --port go together")
    run(
        args.router, args.fleet, args.id, args.t0, args.seconds, payloads, args.out, args.phase,
        port=args.port, hull_port=args.hull_port,
    )  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
