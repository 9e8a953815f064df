"""The command line of every child ``fleet up`` starts, as pure functions of what the child needs.

Each returns a full argv (the interpreter first); ``tests/test_launch_argv.py`` parses each one
with the child's own parser, so the launcher cannot drift from what its children accept.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from bridge.clock import Clock
from bridge.impairment import ImpairmentConfig


def impairment_argv(impairment: ImpairmentConfig) -> list[str]:
    """``--impair-seed`` and one ``--impair`` per rule (each process applies the rules for its own links)."""
    out = ["--impair-seed", str(impairment.seed)]
    for rule in impairment.to_specs():
        out += ["--impair", rule]
    return out


def router_argv(python: str, listen: str, pid_file: Path, auth_file: Path) -> list[str]:
    return [
        python,
        "-m",
        "fleet.launch.router",  # fleet router, without the fleet command's imports (router.main)
        "--listen",
        listen,
        "--pid-file",
        str(pid_file),
        "--exit-with-parent",
        str(os.getpid()),  # the launcher: a child that starts after it died still notices
        "--auth-file",
        str(auth_file),
    ]


@dataclass(frozen=True)
class RecorderOptions:
    """What the recorder writes besides the project's channels and what it serves while the run
    goes: Foxglove's channels (``foxglove_channels``), a Rerun viewer (spawned, or at
    ``rerun_url``) and the Foxglove WebSocket server at ``foxglove`` (HOST:PORT)."""

    rerun_url: str | None = None
    rerun_spawn: bool = False
    foxglove: str | None = None
    foxglove_channels: bool = True

    def recorder_flags(self) -> list[str]:
        flags = ["--rerun-url", self.rerun_url] if self.rerun_url else ["--rerun"] if self.rerun_spawn else []
        flags += ["--foxglove", self.foxglove] if self.foxglove else []
        return flags + ([] if self.foxglove_channels else ["--no-foxglove-channels"])


def recorder_argv(
    python: str,
    *,
    fleet: str,
    router: str,
    out: Path,
    metadata_file: Path,
    attach: Path,
    ready_file: Path,
    credentials_file: Path,
    options: RecorderOptions | None = None,
) -> list[str]:
    argv = [
        python,
        "-m",
        "fleet.cli",
        "record",
        "--fleet",
        fleet,
        "--zenoh-connect",
        router,
        "--out",
        str(out),
        "--metadata-file",
        str(metadata_file),
        "--attach",
        str(attach),
        "--ready-file",
        str(ready_file),
        "--exit-with-parent",
        str(os.getpid()),  # the launcher: a child that starts after it died still notices
        "--quiet",
        "--zenoh-credentials-file",
        str(credentials_file),
    ]
    return argv + (options or RecorderOptions()).recorder_flags()


def hull_argv(
    python: str,
    *,
    config: Path,
    port: int,
    clock: Clock,
    key_file: Path,
    impairment: ImpairmentConfig,
    trajectory: Path | None = None,
) -> list[str]:
    return [
        python,
        "-m",
        "plant.sitl",
        "--config",
        str(config),
        "--mavlink",
        f"udpin:127.0.0.1:{port}",
        "--clock",
        str(clock),
        "--exit-with-parent",
        str(os.getpid()),  # the launcher: a child that starts after it died still notices
        "--signing-key-file",
        str(key_file),
        *([] if trajectory is None else ["--trajectory", str(trajectory)]),
        *impairment_argv(impairment),
    ]


def agent_argv(
    python: str,
    *,
    config: Path,
    port: int,
    clock: Clock,
    router: str,
    credentials_file: Path,
    key_file: Path,
    impairment: ImpairmentConfig,
) -> list[str]:
    return [
        python,
        "-m",
        "vehicle_agent.agent",
        "--config",
        str(config),
        "--mavlink",
        f"udpout:127.0.0.1:{port}",
        "--clock",
        str(clock),
        "--zenoh-connect",
        router,
        "--zenoh-credentials-file",
        str(credentials_file),
        "--wait-start",  # both clocks: start-up time is not a message delay
        "--exit-with-parent",
        str(os.getpid()),  # the launcher: a child that starts after it died still notices
        "--signing-key-file",
        str(key_file),
        *impairment_argv(impairment),
    ]
