"""The launcher speaks its children's language: every argv fleet up builds parses with the child's
own parser and means what the launcher meant (no process is started)."""

from __future__ import annotations

from pathlib import Path

from bridge.clock import parse_clock
from bridge.impairment import ImpairmentConfig, parse_spec
from fleet.cli import parser as fleet_parser
from fleet.launch import argv
from fleet.launch.router import parser as router_parser
from plant.sitl import parser as hull_parser
from vehicle_agent.agent import parser as agent_parser

PY = "/usr/bin/python3"
IMPAIR = ImpairmentConfig(seed=7, rules=(parse_spec("peer:delay_s=0.2,loss=0.1"), parse_spec("to_hull:2:outages=5-6")))


def test_hull_argv():
    cmd = argv.hull_argv(
        PY,
        config=Path("/r/hull-2.toml"),
        port=14552,
        clock=parse_clock("realtime:4"),
        key_file=Path("/k"),
        impairment=IMPAIR,
    )
    assert cmd[:3] == [PY, "-m", "plant.sitl"]
    args = hull_parser().parse_args(cmd[3:])
    assert args.config == Path("/r/hull-2.toml") and args.mavlink == "udpin:127.0.0.1:14552"
    assert args.clock == "realtime:4" and args.exit_with_parent and args.signing_key_file == Path("/k")
    assert args.impair_seed == 7 and args.impair == ["peer:delay_s=0.2,loss=0.1", "to_hull:2:outages=5.0-6.0"]


def test_agent_argv():
    cmd = argv.agent_argv(
        PY,
        config=Path("/r/agent-2.toml"),
        port=14552,
        clock=parse_clock("lockstep"),
        router="tcp/127.0.0.1:7447",
        credentials_file=Path("/c"),
        key_file=Path("/k"),
        impairment=ImpairmentConfig(),
    )
    assert cmd[:3] == [PY, "-m", "vehicle_agent.agent"]
    args = agent_parser().parse_args(cmd[3:])
    assert args.mavlink == "udpout:127.0.0.1:14552" and args.zenoh_connect == ["tcp/127.0.0.1:7447"]
    assert args.zenoh_credentials_file == Path("/c") and args.wait_start and args.exit_with_parent
    assert args.clock == "lockstep" and args.impair == [] and args.impair_seed == 0


def test_router_and_recorder_argv():
    cmd = argv.router_argv(PY, "tcp/127.0.0.1:7447", Path("/r/pid"), Path("/a"))
    assert cmd[:3] == [PY, "-m", "fleet.launch.router"]  # fleet router's own entry point, without the fleet command
    for router in (router_parser().parse_args(cmd[3:]), fleet_parser().parse_args(["router", *cmd[3:]])):
        assert router.listen == ["tcp/127.0.0.1:7447"] and router.exit_with_parent and router.auth_file == "/a"
        assert router.pid_file == "/r/pid"
    cmd = argv.recorder_argv(
        PY,
        fleet="up",
        router="tcp/127.0.0.1:7447",
        out=Path("/r/run.mcap"),
        metadata_file=Path("/r/m.json"),
        attach=Path("/r/scenario.toml"),
        ready_file=Path("/r/ready"),
        credentials_file=Path("/c"),
        options=argv.RecorderOptions(rerun_url="rerun+http://127.0.0.1:9876/proxy", foxglove="127.0.0.1:8765"),
    )
    rec = fleet_parser().parse_args(cmd[3:])
    assert rec.command == "record" and rec.out == Path("/r/run.mcap") and rec.attach == [Path("/r/scenario.toml")]
    assert rec.zenoh_connect == ["tcp/127.0.0.1:7447"] and rec.zenoh_credentials_file == Path("/c")
    assert rec.rerun_url.startswith("rerun+http") and not rec.rerun and rec.quiet
    assert rec.foxglove == "127.0.0.1:8765" and not rec.no_foxglove_channels


def test_free_port_never_gives_out_a_port_twice_before_its_child_can_bind_it():
    """fleet up picks every hull's UDP port before the hulls have bound theirs; a port that looks
    free because its hull is still importing must not be picked again (two hulls on one port, one
    agent's commands at the other's hull). 500 picks from the 12 000 ports below the ephemeral
    range would repeat one almost surely if the picks did not remember."""
    import socket

    from fleet.launch.launcher import free_port

    ports = [free_port(socket.SOCK_DGRAM) for _ in range(500)]
    assert len(set(ports)) == len(ports)
