"""``fleet router``: a Zenoh router from this project's own dependencies (no zenohd needed).

    fleet router --listen tcp/0.0.0.0:7447

Agents on any host then join with ``vehicle-agent --zenoh-connect tcp/<router-host>:7447``.
With ``--auth-file`` (written by ``fleet up`` or ``fleet credentials``) only sessions with
valid credentials join, and each may publish and subscribe only as its role allows
(bridge.zenoh_auth).
"""

from __future__ import annotations

import signal
import sys
import threading

WATCHDOG_GRACE_S = 5.0  # a router closes in well under a second; fleet up waits 3 s before SIGKILL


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
