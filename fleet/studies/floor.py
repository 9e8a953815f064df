"""The messaging floor of ``fleet bench scale``: one bare process per vessel, no control, no hull.

Each process wakes every control period at the same instants as the fleet's agents (aligned on
a shared start time), publishes what an agent publishes in a tick (a VesselState and payloads
of the sizes the fleet's own recording measured for the diagnostics and the two MAVLink taps),
takes the peers' states from a subscriber callback as an agent does, and measures their latency
from the stamp to the arrival. What the fleet costs beyond this is the cost of control, simulation and bookkeeping.

    python -m fleet.studies.floor --router tcp/127.0.0.1:7447 --fleet floor16 --id 3 \\
        --t0 1797000000.0 --seconds 60 --diag-bytes 900 --tap-bytes 70,80 --out floor-3.json
"""

from __future__ import annotations

import argparse
import json
import time
from collections import deque
from pathlib import Path

import numpy as np

from bridge.vessel_state import VesselState, decode_state, encode_state

PERIOD_S = 0.1


def run(
    router: str,
    fleet: str,
    vid: int,
    t0: float,
    seconds: float,
    diag_bytes: int,
    tap_bytes,
    out: Path,
    phase: float = 0.0,
) -> None:
    import zenoh

    from bridge.zenoh_bus import client_config

    diag = b"d" * diag_bytes
    taps = [b"m" * n for n in tap_bytes]
    latencies: list[float] = []
    late = ticks = 0
    cpu0 = time.process_time()
    with zenoh.open(client_config([router])) as session:
        base = f"fleet/{fleet}/vessel/{vid}"
        state_pub = session.declare_publisher(f"{base}/state")
        diag_pub = session.declare_publisher(f"{base}/diag")
        tap_pubs = [session.declare_publisher(f"{base}/mavlink/{d}") for d in ("to_hull", "from_hull")][: len(taps)]
        box: deque = deque(maxlen=4096)  # as the agent does: the arrival time taken in Zenoh's callback
        sub = session.declare_subscriber(
            f"fleet/{fleet}/vessel/*/state", lambda sample: box.append((time.time(), sample.payload.to_bytes()))
        )
        k = max(0, int((time.time() - t0) / PERIOD_S) + 1)
        while k * PERIOD_S < seconds:
            due = t0 + phase + k * PERIOD_S
            time.sleep(max(0.0, due - time.time()))
            while box:
                arrived, payload = box.popleft()
                peer = decode_state(payload)
                if peer.id != vid:
                    latencies.append(arrived - t0 - peer.stamp_s)
            now = time.time()
            state_pub.put(encode_state(VesselState(vid, k, now - t0, 0.0, 0.0, 0.0, 0.0)))
            diag_pub.put(diag)
            for pub, payload in zip(tap_pubs, taps, strict=False):
                pub.put(payload)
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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="floor", description=__doc__.split("\n\n")[0])
    parser.add_argument("--router", required=True)
    parser.add_argument("--fleet", required=True)
    parser.add_argument("--id", type=int, required=True)
    parser.add_argument("--t0", type=float, required=True, help="the shared start, system time")
    parser.add_argument("--phase", type=float, default=0.0, help="this process ticks at t0 + phase + k period")
    parser.add_argument("--seconds", type=float, required=True)
    parser.add_argument("--diag-bytes", type=int, default=900)
    parser.add_argument("--tap-bytes", default="70,80", help="comma list: sizes of the two MAVLink tap payloads")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    taps = [int(v) for v in args.tap_bytes.split(",") if v]
    run(args.router, args.fleet, args.id, args.t0, args.seconds, args.diag_bytes, taps, args.out, args.phase)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
