"""Zenoh authentication and access control under ``fleet up`` (bridge.zenoh_auth): only a vessel
speaks for itself, and a session without valid credentials cannot join."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from helpers import leftovers, run_fleet_beside, short_scenario

from bridge.clock import parse_clock
from fleet.options import RunOptions
from fleet.scenario import load_scenario
from fleet.sim import simulate

pytestmark = pytest.mark.process  # every test here starts processes

_IMPOSTOR = r"""
import sys, time, zenoh
from bridge.vessel_state import VesselState, decode_state, encode_state
from bridge.zenoh_auth import read_credentials
from bridge.zenoh_bus import client_config, state_key
router, fleet, credentials = sys.argv[1], sys.argv[2], sys.argv[3]
sent = 0
with zenoh.open(client_config([router], read_credentials(credentials))) as s:
    states = s.declare_subscriber(state_key(fleet, 1), zenoh.handlers.RingChannel(256))
    pub = s.declare_publisher(state_key(fleet, 2))
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        sample = states.recv()
        one = decode_state(sample.payload.to_bytes())
        if one.stamp_s >= 35.0:
            break
        # a ghost "vessel 2" 3 m from vessel 1, stamped for the next tick, so that it arrives first
        for ahead in (0.1, 0.2):
            pub.put(encode_state(VesselState(2, 7, round(one.stamp_s + ahead, 1), one.north_m + 3.0, one.east_m, 0, 0)))
            sent += 1
print("sent", sent)
"""


@pytest.mark.parametrize("who", ["vessel-3", "vessel-2"])
def test_an_impostor_cannot_speak_for_vessel_2(tmp_path, who):
    """With vessel 3's credentials, ghost states for vessel 2 never reach anyone: the run equals the
    simulator's. With vessel 2's own (stolen) credentials the router cannot tell, and the ghosts get
    through: the same check then fails, which shows it can."""
    import zenoh

    from bridge.zenoh_bus import client_config

    sc = load_scenario(short_scenario(tmp_path, "crossing-drillship", 40.0))
    fleet = f"a{tmp_path.name[-8:]}"
    held: dict = {}

    def impostor(procs, router):
        # no credentials, or a wrong password: the router does not let the session in
        for config in (client_config([router]), _with_password(client_config, router, "vessel-1", "guess")):
            with pytest.raises(zenoh.ZError):
                zenoh.open(config).close()
        held["refused"] = True
        return [sys.executable, "-c", _IMPOSTOR, router, fleet, str(tmp_path / "up" / "zenoh" / f"{who}.credentials")]

    run, (out, err, _) = run_fleet_beside(
        impostor, 60, sc, RunOptions(), parse_clock("lockstep"), tmp_path / "up", fleet
    )
    assert held.get("refused") and int(out.split()[1]) > 100, err
    reference = simulate(sc, RunOptions(wire=True))
    same = np.array_equal(run.result.u, reference.u)
    conflicts = sum(run.final[v]["peer_table"]["conflict"] + run.final[v]["peer_table"]["older"] for v in (1, 3, 4))
    gap = float(np.abs(run.result.x[:, :, :2] - reference.x[:, :, :2]).max())
    print(f"\n{who}: {out.split()[1]} ghost states sent; commands equal the simulator's: {same}; "
          f"conflicting or overtaken states at the agents: {conflicts}; largest position gap {gap:.3g} m")  # fmt: skip
    if who == "vessel-3":
        assert same and conflicts == 0  # access control: nobody heard the ghost
    else:
        assert not same or conflicts > 0  # the ghosts got through: this is what the test guards against
    assert leftovers(str(tmp_path)) == []


def _with_password(client_config, router: str, user: str, password: str):
    from bridge.zenoh_auth import Credentials

    return client_config([router], Credentials(user, password))


def test_credentials_are_private_and_the_rules_name_each_vessel(tmp_path):
    import json
    import os

    from bridge.zenoh_auth import CredentialsError, read_credentials, read_router_auth, write_fleet_credentials

    made = write_fleet_credentials(tmp_path / "z", "demo", [1, 2])
    assert os.stat(tmp_path / "z").st_mode & 0o777 == 0o700
    assert all(os.stat(p).st_mode & 0o777 == 0o600 for p in [made.router, *made.users.values()])
    assert read_credentials(made.for_vessel(2)).user == "vessel-2"
    acl = read_router_auth(made.router)["access_control"]
    assert acl["default_permission"] == "deny"
    own = {r["id"]: r["key_exprs"] for r in acl["rules"] if r["id"].startswith("own-")}
    assert own == {"own-vessel-1": ["fleet/demo/vessel/1/**"], "own-vessel-2": ["fleet/demo/vessel/2/**"]}
    passwords = {read_credentials(p).password for p in made.users.values()}
    assert len(passwords) == len(made.users)  # one each
    assert all(pw not in json.dumps(acl) for pw in passwords)
    os.chmod(made.for_vessel(1), 0o644)
    with pytest.raises(CredentialsError, match="readable by others"):
        read_credentials(made.for_vessel(1))
