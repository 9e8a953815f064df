"""``fleet router``: a Zenoh router from this project's own dependencies (no zenohd needed).

    fleet router --listen tcp/0.0.0.0:7447

Agents on any host then join with ``vehicle-agent --zenoh-connect tcp/<router-host>:7447``.
With ``--auth-file`` (written by ``fleet up`` or ``fleet credentials``) only sessions with
valid credentials join, and each may publish and subscribe only as its role allows
(bridge.zenoh_auth).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

WATCHDOG_GRACE_S = 5.0  # a router closes in well under a second; fleet up waits 3 s before SIGKILL
DEFAULT_LISTEN = "tcp/0.0.0.0:7447"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The router's switches, for ``fleet router`` and for :func:`main` alike."""
    parser.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"e.g. {DEFAULT_LISTEN} (repeatable; default {DEFAULT_LISTEN})",
    )
    parser.add_argument("--pid-file", help="write the router's process id to this file once it listens")
    parser.add_argument(
        "--auth-file",
        metavar="PATH",
        help="users and access control (router-auth.json from 'fleet credentials' or fleet up); without it, "
        "anyone may join",
    )


def parser() -> argparse.ArgumentParser:
    from bridge import options

    top = argparse.ArgumentParser(
        prog="fleet router", description="A Zenoh router.", parents=[options.lifetime_options()]
    )
    add_arguments(top)
    return top


def main(argv: list[str] | None = None) -> int:
    """``python -m fleet.launch.router``: ``fleet router`` without the rest of the ``fleet`` command,
    whose parser imports the whole control stack (half a second before the router can listen;
    fleet up starts its router this way, the rest of the fleet waits for it)."""
    return serve(parser().parse_args(argv))


def serve(args: argparse.Namespace) -> int:
    """:func:`serve_router` with the switches of :func:`add_arguments` (and ``--exit-with-parent``)."""
    return serve_router(args.listen or [DEFAULT_LISTEN], args.pid_file, args.exit_with_parent, args.auth_file)


def serve_router(
    listen: list[str],
    pid_file: str | None = None,
    exit_with_parent: bool | int | None = None,
    auth_file: str | None = None,
) -> int:
    import os

    # who started us, taken before the slow session start: a launcher killed while zenoh.open
    # runs would otherwise leave a router that takes its new parent for its own (fleet up names
    # itself, which also covers a launcher killed before this line ran)
    named = isinstance(exit_with_parent, int) and not isinstance(exit_with_parent, bool) and exit_with_parent > 0
    parent = exit_with_parent if named else os.getppid()

    import zenoh

    from bridge.process import exit_watchdog, orphan_check
    from bridge.zenoh_auth import CredentialsError, read_router_auth
    from bridge.zenoh_bus import router_config

    try:
        auth = None if auth_file is None else read_router_auth(auth_file)
    except CredentialsError as exc:
        print(f"fleet router: error: {exc}", file=sys.stderr)
        return 2
    if auth is None:
        print(
            "fleet router: WARNING: no --auth-file: any session that reaches this router may join and publish "
            "as any vessel (fleet up and 'fleet credentials' make one)",
            file=sys.stderr,
            flush=True,
        )

    stopped = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stopped.set())
    signal.signal(signal.SIGINT, lambda *_: stopped.set())
    orphaned = orphan_check(exit_with_parent, parent=parent)
    exit_watchdog(orphaned, WATCHDOG_GRACE_S, "fleet router")  # even if zenoh's open or close never returns
    with zenoh.open(router_config(listen, auth)):
        if pid_file:
            with open(pid_file, "w") as handle:
                handle.write(f"{os.getpid()}\n")
        print(f"fleet router: listening on {', '.join(listen)}", file=sys.stderr, flush=True)
        while not stopped.wait(0.5) and not orphaned():
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
