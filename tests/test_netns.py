"""Real network delay between separate hosts: every vessel in its own Linux network namespace.

Opt-in (``pytest -m netns``; root, iproute2). Topology, one /24 per vessel:

    root namespace: Zenoh router on tcp/0.0.0.0:PORT, this test's observer session
        veth  nfA<i> 10.231.<i>.1  <-->  nfB<i> 10.231.<i>.2  namespace nf<pid>v<i>: hull i, agent i

The hull and its agent talk MAVLink over the namespace's own loopback; the agent reaches the
router over the veth, Zenoh over TCP. ``tc netem`` on both ends of every veth adds delay and
loss, so a state from vessel A to vessel B crosses two impaired hops (A's egress, then the
router's egress towards B). The realtime clock is used: lockstep is immune to delay by
construction. Without netem in the kernel the netem case is skipped, saying so; the case
without netem still checks the namespaces and TCP plumbing.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from helpers import leftovers, short_scenario, write_plant_config

from fleet.launch.launcher import free_port

pytestmark = [pytest.mark.netns, pytest.mark.process]

SUBNET = "10.231"
IDS = (1, 2, 3, 4)


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=20)


def _require_namespaces() -> None:
    if os.geteuid() != 0:
        pytest.skip("needs root to create network namespaces (ip netns)")
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            pytest.skip(f"needs iproute2 ({tool} not found)")
    probe = f"nfprobe{os.getpid()}"
    made = _ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        pytest.skip(f"cannot create a network namespace: {made.stderr.strip()}")
    _ip("netns", "del", probe, check=False)


def _netem_missing() -> str | None:
    """None if ``tc qdisc ... netem`` works here, else why not."""
    a, b = f"nfpa{os.getpid() % 100000}", f"nfpb{os.getpid() % 100000}"
    _ip("link", "add", a, "type", "veth", "peer", "name", b)
    try:
        out = subprocess.run(
            ["tc", "qdisc", "add", "dev", a, "root", "netem", "delay", "10ms"], capture_output=True, text=True
        )
        return None if out.returncode == 0 else (out.stderr.strip() or "tc netem failed")
    finally:
        _ip("link", "del", a, check=False)


class Namespaces:
    def __init__(self) -> None:
        self.tag = f"nf{os.getpid() % 100000}"
        self.made: list[str] = []

    def ns(self, vid: int) -> str:
        return f"{self.tag}v{vid}"

    def build(self, netem: list[str] | None) -> None:
        for vid in IDS:
            ns, a, b = self.ns(vid), f"{self.tag}a{vid}", f"{self.tag}b{vid}"
            _ip("netns", "add", ns)
            self.made.append(ns)
            _ip("link", "add", a, "type", "veth", "peer", "name", b)
            _ip("link", "set", b, "netns", ns)
            _ip("addr", "add", f"{SUBNET}.{vid}.1/24", "dev", a)
            _ip("link", "set", a, "up")
            _ip("-n", ns, "addr", "add", f"{SUBNET}.{vid}.2/24", "dev", b)
            _ip("-n", ns, "link", "set", b, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
            if netem:
                subprocess.run(["tc", "qdisc", "add", "dev", a, "root", "netem", *netem], check=True)
                subprocess.run(
                    ["ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", b, "root", "netem", *netem], check=True
                )

    def teardown(self) -> None:
        for vid in IDS:
            _ip("link", "del", f"{self.tag}a{vid}", check=False)
        for ns in self.made:
            _ip("netns", "del", ns, check=False)


def _run_fleet_in_namespaces(tmp_path: Path, netem: list[str] | None, clock: str) -> dict:
    import zenoh

    from bridge.zenoh_bus import client_config, clock_key

    spaces = Namespaces()
    procs: list[subprocess.Popen] = []
    fleet = f"ns{os.getpid() % 100000}"
    scenario = short_scenario(tmp_path, "crossing-drillship", float(os.environ.get("NETNS_SECONDS", 240)))
    port = free_port()
    py = sys.executable
    try:
        spaces.build(netem)
        logs = tmp_path / "logs"
        logs.mkdir()

        def spawn(name: str, argv: list[str]) -> None:
            handle = (logs / f"{name}.log").open("w")
            procs.append(subprocess.Popen(argv, stdout=handle, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL))

        spawn(
            "router",
            [
                py,
                "-m",
                "fleet.cli",
                "router",
                "--listen",
                f"tcp/0.0.0.0:{port}",
                "--pid-file",
                str(tmp_path / "router.pid"),
            ],
        )
        deadline = time.monotonic() + 20
        while not (tmp_path / "router.pid").exists():
            assert time.monotonic() < deadline and procs[0].poll() is None, (logs / "router.log").read_text()
            time.sleep(0.05)
        for vid in IDS:
            cfg = subprocess.run(
                [
                    py,
                    "-m",
                    "fleet.cli",
                    "agent-config",
                    str(scenario),
                    "--id",
                    str(vid),
                    "--fleet",
                    fleet,
                    "--delay-aware",
                ],
                capture_output=True,
                text=True,
                check=True,
            ).stdout
            (tmp_path / f"agent-{vid}.toml").write_text(cfg)
            inside = ["ip", "netns", "exec", spaces.ns(vid)]
            spawn(
                f"hull-{vid}",
                [
                    *inside,
                    py,
                    "-m",
                    "plant.sitl",
                    "--config",
                    str(write_plant_config(scenario, vid, tmp_path)),
                    "--mavlink",
                    "udpin:127.0.0.1:14550",
                    "--clock",
                    clock,
                ],
            )
            spawn(
                f"agent-{vid}",
                [
                    *inside,
                    py,
                    "-m",
                    "vehicle_agent.agent",
                    "--config",
                    str(tmp_path / f"agent-{vid}.toml"),
                    "--mavlink",
                    "udpout:127.0.0.1:14550",
                    "--clock",
                    clock,
                    "--zenoh-connect",
                    f"tcp/{SUBNET}.{vid}.1:{port}",
                    "--wait-start",
                ],
            )
        records: dict[int, dict[float, dict]] = defaultdict(dict)
        with zenoh.open(client_config([f"tcp/127.0.0.1:{port}"])) as session:
            diag = session.declare_subscriber(f"fleet/{fleet}/vessel/*/diag", zenoh.handlers.FifoChannel(1 << 16))
            states = session.declare_subscriber(f"fleet/{fleet}/vessel/*/state", zenoh.handlers.FifoChannel(1 << 12))
            heard: set[int] = set()
            deadline = time.monotonic() + 90
            while heard != set(IDS):  # every agent is up and has its hull's first state
                assert time.monotonic() < deadline, f"only {sorted(heard)} published a state"
                sample = states.recv()
                heard.add(int(str(sample.key_expr).split("/")[3]))
            states.undeclare()  # a full FIFO nobody reads would stall this session's every subscriber
            session.put(clock_key(fleet), f"start {time.time() + 1.0}".encode())
            agents = procs[2::2]
            deadline = time.monotonic() + 600
            drain_until = math.inf
            while time.monotonic() < drain_until:
                assert time.monotonic() < deadline, "the agents did not finish in 600 s"
                for p in procs:  # agents end by themselves (exit 0) once done; nothing else may end
                    code = p.poll()
                    assert code is None or (p in agents and code == 0), f"{p.args[-8:]} exited with {code}"
                if drain_until == math.inf and all(p.poll() is not None for p in agents):
                    drain_until = time.monotonic() + 2.0  # what is still in flight
                sample = diag.try_recv()
                if sample is None:
                    time.sleep(0.01)
                    continue
                vid = int(str(sample.key_expr).split("/")[3])
                rec = json.loads(sample.payload.to_bytes())
                records[vid][round(rec["t"], 1)] = rec
            diag.undeclare()
        return records
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        spaces.teardown()


def _judge(records: dict, d_min: float) -> tuple[float, dict]:
    times = sorted(set.intersection(*(set(t for t, r in records[v].items() if not r["done"]) for v in IDS)))
    pos = np.array([[records[v][t]["x"][:2] for v in IDS] for t in times])
    diff = pos[:, :, None, :] - pos[:, None, :, :]
    dist = np.hypot(diff[..., 0], diff[..., 1])
    dist[:, np.arange(len(IDS)), np.arange(len(IDS))] = math.inf
    latency = {v: next((r.get("peer_latency_ms") for r in records[v].values() if r["done"]), None) for v in IDS}
    return float(dist.min()) / d_min, latency


@pytest.mark.parametrize(
    ("netem", "clock"),
    [
        (None, "realtime:4"),
        (["delay", "50ms", "10ms", "loss", "5%"], "realtime:4"),
    ],
    ids=["namespaces", "netem-50ms-5pct"],
)
def test_fleet_across_namespaces_keeps_its_distance(tmp_path, netem, clock):
    _require_namespaces()
    if netem and (why := _netem_missing()):
        pytest.skip(f"tc netem unavailable in this kernel: {why}")
    records = _run_fleet_in_namespaces(tmp_path, netem, clock)
    ratio, latency = _judge(records, d_min=2.5)
    ticks = {v: len(records[v]) for v in IDS}
    print(f"\nnetem {netem}: smallest distance {ratio:.3f} d_min; peer latency (wall ms) {latency}; records {ticks}")
    steps = round(float(os.environ.get("NETNS_SECONDS", 240)) / 0.1)
    assert all(n >= 0.95 * steps for n in ticks.values()), ticks  # the observer saw the run
    assert ratio >= 0.98
    if netem:
        # two impaired hops between any two vessels: at least twice the netem delay, less its jitter
        assert all(v["p50"] >= 2 * (50 - 10) for v in latency.values()), latency
    assert leftovers(str(tmp_path)) == []
