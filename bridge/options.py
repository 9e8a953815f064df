"""Command-line option groups that several processes share, declared once (argparse ``parents=``).

    zenoh_options()     --zenoh-mode, --zenoh-connect, --zenoh-listen, --zenoh-credentials-file
    signing_options()   --signing-key-file
    clock_options()     --clock
    lifetime_options()  --exit-with-parent
    logging_options()   --log-level, --log-json

``vehicle-agent``, ``hull-sitl``, ``fleet record``, ``fleet router`` and ``fleet up`` take the
groups they need, and turn them into objects with the functions below, so an option means the
same on every command.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from . import signing
from .zenoh_auth import CredentialsError, read_credentials


def _group(title: str) -> tuple[argparse.ArgumentParser, argparse._ArgumentGroup]:
    parent = argparse.ArgumentParser(add_help=False)
    return parent, parent.add_argument_group(title)


def zenoh_options(connect_help: str = "Zenoh endpoint to connect to (router or peer), e.g. tcp/127.0.0.1:7447"):
    parent, group = _group("Zenoh")
    group.add_argument(
        "--zenoh-mode",
        choices=["client", "peer"],
        help="client (through a router) or peer; default: peer if --zenoh-listen is given, else client",
    )
    group.add_argument(
        "--zenoh-connect", action="append", default=[], metavar="ENDPOINT", help=f"{connect_help}; repeatable"
    )
    group.add_argument(
        "--zenoh-listen", action="append", default=[], metavar="ENDPOINT", help="peer mode: listen here; repeatable"
    )
    group.add_argument(
        "--zenoh-credentials-file",
        type=Path,
        metavar="PATH",
        help="user:password (mode 0600) for a router that authenticates (fleet up and fleet credentials write them)",
    )
    return parent


def zenoh_config(args: argparse.Namespace):
    """The Zenoh session configuration the options ask for (raises ValueError on unusable credentials)."""
    from .zenoh_bus import client_config, peer_config

    try:
        credentials = None if args.zenoh_credentials_file is None else read_credentials(args.zenoh_credentials_file)
    except CredentialsError as exc:
        raise ValueError(str(exc)) from None
    mode = args.zenoh_mode or ("peer" if args.zenoh_listen else "client")
    if mode == "client":
        return client_config(args.zenoh_connect, credentials)
    return peer_config(listen=args.zenoh_listen, connect=args.zenoh_connect)


def signing_options(who: str):
    parent, group = _group("MAVLink 2 signing")
    group.add_argument(
        "--signing-key-file",
        type=Path,
        metavar="PATH",
        help=f"signing key shared by the {who} (64 hex digits, mode 0600; fleet up writes one per vessel): sign "
        "what is sent, accept only frames signed with it; without it the link is unsigned, and the process says so "
        "loudly",
    )
    return parent


def signing_key(args: argparse.Namespace) -> bytes | None:
    """The key of ``--signing-key-file``, or None (raises signing.SigningError)."""
    return None if args.signing_key_file is None else signing.read_key_file(args.signing_key_file)


def clock_options():
    parent, group = _group("clock")
    group.add_argument(
        "--clock",
        default="lockstep",
        help="lockstep (deterministic, default) | realtime[:SPEED] (wall clock, SPEED times faster)",
    )
    return parent


def lifetime_options():
    parent, group = _group("lifetime")
    group.add_argument(
        "--exit-with-parent",
        nargs="?",
        type=int,
        const=0,
        default=None,
        metavar="PID",
        help="stop when the process that started this one goes away; with PID, when that process does "
        "(fleet up passes its own, so a launcher killed before this process has started is noticed too)",
    )
    return parent


def logging_options():
    parent, group = _group("logging")
    group.add_argument(
        "--log-level",
        choices=["debug", "info", "warning", "error"],
        default="info",
        help="least severe log lines shown on stderr (default info)",
    )
    group.add_argument("--log-json", action="store_true", help="log one JSON object per line (for machines)")
    return parent


__all__ = [
    "clock_options",
    "lifetime_options",
    "logging_options",
    "signing_key",
    "signing_options",
    "zenoh_config",
    "zenoh_options",
]
