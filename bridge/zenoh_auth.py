"""Who may join a fleet's Zenoh network and what each may do: user/password authentication
and access control, with Zenoh's own mechanisms (transport/auth/usrpwd, access_control).

Roles, for fleet F:

| user | may publish | may subscribe to |
|---|---|---|
| ``vessel-<i>`` | ``fleet/F/vessel/<i>/**`` (its own state, diagnostics, MAVLink tap) | peers' states, the clock |
| ``recorder`` | nothing | ``fleet/F/**`` |
| ``launcher`` | ``fleet/F/clock`` (the start grant) | ``fleet/F/**`` |

Recovery (bridge.zenoh_bus: Zenoh's advanced publishers and subscribers) runs under
``<key>/@adv/**`` beside each key: a vessel may offer its cache (queryable, liveliness token,
heartbeat, replies) only under its own keys; observers may ask any vessel's cache.

The router authenticates every session against a dictionary of users and refuses sessions
without valid credentials; it then applies the rules to what it lets in (ingress) and out
(egress); everything else is denied. Credentials travel as files readable only by their
owner (``user:password``, mode 0600), never on a command line.
"""

from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from .private_file import read_private, write_private

OBSERVERS = ("recorder", "launcher")
RECOVER = ("recover", "recover-deliveries")
VESSEL_COMMON = ("interest", "cache-requests")


class CredentialsError(ValueError):
    """A credentials or access-control file that cannot be used, with why."""


@dataclass(frozen=True)
class Credentials:
    user: str
    password: str


def vessel_user(vessel_id: int) -> str:
    return f"vessel-{int(vessel_id)}"


def read_credentials(path: str | Path) -> Credentials:
    user, sep, password = read_private(path, "credentials file", CredentialsError).strip().partition(":")
    if not sep or not user or not password:
        raise CredentialsError(f"credentials file {path}: expected one line user:password")
    return Credentials(user, password)


def access_control(fleet: str, vessel_ids) -> dict:
    """Zenoh's access_control table for the roles above (default: deny)."""
    prefix = f"fleet/{fleet}"
    rules = [
        {
            "id": "peer-subscriptions",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["declare_subscriber"],
            "key_exprs": [f"{prefix}/vessel/*/state", f"{prefix}/clock"],
        },
        {
            # a publisher sends only where it knows of a subscriber: every session may learn who
            # subscribes to what in the fleet (it learns nothing else by it)
            "id": "interest",
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["declare_subscriber"],
            "key_exprs": [f"{prefix}/**"],
        },
        {
            "id": "peer-deliveries",
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["put"],
            "key_exprs": [f"{prefix}/vessel/*/state", f"{prefix}/clock"],
        },
        {
            "id": "observe",
            "permission": "allow",
            "flows": ["ingress", "egress"],
            "messages": ["declare_subscriber"],
            "key_exprs": [f"{prefix}/**"],
        },
        {
            "id": "observe-deliveries",
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["put"],
            "key_exprs": [f"{prefix}/**"],
        },
        {
            "id": "start-grant",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["put"],
            "key_exprs": [f"{prefix}/clock"],
        },
    ]
    adv = f"{prefix}/**/@adv/**"  # the advanced publishers' and subscribers' own keys (bridge.zenoh_bus)
    rules += [
        {
            # observers learn of every cache and heartbeat, and ask the caches for what they missed
            "id": "recover",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"],
            "key_exprs": [adv],
        },
        {
            "id": "recover-deliveries",
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["put", "reply", "liveliness_token", "declare_queryable", "declare_subscriber"],
            "key_exprs": [adv, f"{prefix}/**"],
        },
        {
            # a vessel hears the observers' requests for its cache (and who listens for its heartbeat)
            "id": "cache-requests",
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["query", "declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
            "key_exprs": [adv],
        },
    ]
    subjects = [{"id": "recorder", "usernames": ["recorder"]}, {"id": "launcher", "usernames": ["launcher"]}]
    policies = [
        {"rules": ["observe", "observe-deliveries", "interest", *RECOVER], "subjects": ["recorder"]},
        {"rules": ["observe", "observe-deliveries", "interest", "start-grant", *RECOVER], "subjects": ["launcher"]},
    ]
    for vid in vessel_ids:
        user = vessel_user(vid)
        rules.append(
            {
                "id": f"own-{user}",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["put"],
                "key_exprs": [f"{prefix}/vessel/{int(vid)}/**"],
            }
        )
        rules.append(
            {
                "id": f"cache-{user}",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["put", "reply", "declare_queryable", "liveliness_token"],
                "key_exprs": [f"{prefix}/vessel/{int(vid)}/**/@adv/**", f"{prefix}/vessel/{int(vid)}/**"],
            }
        )
        subjects.append({"id": user, "usernames": [user]})
        policies.append(
            {
                "rules": [f"own-{user}", f"cache-{user}", "peer-subscriptions", "peer-deliveries", *VESSEL_COMMON],
                "subjects": [user],
            }
        )
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


@dataclass(frozen=True)
class FleetCredentials:
    router: Path  # the router's auth file (JSON: usrpwd with the dictionary, access_control)
    users: dict[str, Path]  # user -> credentials file

    def for_vessel(self, vessel_id: int) -> Path:
        return self.users[vessel_user(vessel_id)]


def write_fleet_credentials(directory: str | Path, fleet: str, vessel_ids) -> FleetCredentials:
    """Fresh passwords for every role and the router's configuration, in ``directory`` (0700)."""
    directory = Path(directory)
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    users = [vessel_user(v) for v in vessel_ids] + list(OBSERVERS)
    passwords = {u: secrets.token_urlsafe(24) for u in users}
    dictionary = write_private(directory / "users.txt", "".join(f"{u}:{p}\n" for u, p in passwords.items()))
    files = {u: write_private(directory / f"{u}.credentials", f"{u}:{p}\n") for u, p in passwords.items()}
    router = {
        "usrpwd": {"user": "router", "password": secrets.token_urlsafe(24), "dictionary_file": str(dictionary)},
        "access_control": access_control(fleet, vessel_ids),
    }
    auth = write_private(directory / "router-auth.json", json.dumps(router, indent=2))
    return FleetCredentials(router=auth, users=files)


def read_router_auth(path: str | Path) -> dict:
    text = read_private(path, "router auth file", CredentialsError)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CredentialsError(f"router auth file {path}: not JSON ({exc})") from None
    if not isinstance(data, dict) or set(data) - {"usrpwd", "access_control"} or "usrpwd" not in data:
        raise CredentialsError(f"router auth file {path}: expected keys usrpwd and access_control")
    return data
