"""fleet router and credentials: the Zenoh router and its users, for fleets on several hosts."""

from __future__ import annotations

import argparse
from pathlib import Path

from bridge import options
from bridge.config import ConfigError
from fleet.cli.common import EXIT_OK
from fleet.launch.router import add_arguments as add_router_arguments
from fleet.launch.router import serve as serve_router_from


def register(sub) -> None:
    router = sub.add_parser(
        "router", help="run a Zenoh router (for agents on several hosts)", parents=[options.lifetime_options()]
    )
    add_router_arguments(router)

    creds = sub.add_parser(
        "credentials",
        help="write Zenoh users and access control for a fleet spread over several hosts",
        description="Writes, into OUT (mode 0700): router-auth.json for 'fleet router --auth-file', and one "
        "user:password file (0600) per vessel (vessel-N.credentials, for 'vehicle-agent --zenoh-credentials-file') "
        "and per observer (recorder, launcher). Vessel N may publish only under fleet/FLEET/vessel/N/ and subscribe "
        "to peers' states and the clock; the recorder may only subscribe; everything else is denied. Copy each file "
        "to the host that needs it, and only there (docs/deployment.md).",
    )
    creds.add_argument("--fleet", required=True)
    creds.add_argument("--vessels", required=True, help="comma list of vessel ids, e.g. 1,2,3,4")
    creds.add_argument("--out", type=Path, required=True)
    router.set_defaults(run=serve_router_from)  # fleet.launch.router, which python -m runs too
    creds.set_defaults(run=run_credentials)


def run_credentials(args: argparse.Namespace) -> int:
    from bridge.zenoh_auth import write_fleet_credentials

    try:
        ids = [int(v) for v in args.vessels.split(",")]
    except ValueError:
        raise ConfigError(f"--vessels {args.vessels!r}: a comma list of integers") from None
    made = write_fleet_credentials(args.out, args.fleet, ids)
    print(f"router: {made.router}")
    for user, path in made.users.items():
        print(f"{user}: {path}")
    return EXIT_OK
