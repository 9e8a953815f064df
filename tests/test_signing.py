"""Signed MAVLink on the agent-hull link (bridge.signing): key files, what is accepted and what
is not, and a rogue sender against a running hull, with signing on (the attack changes nothing)
and off (the same attack works, so the test can fail)."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import SHIPPED, leftovers, write_plant_config

from bridge import mavlink_profile as mp
from bridge import signing
from fleet.launch.launcher import free_port


def _pair(port: int):
    from pymavlink import mavutil

    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, dialect="common")
    tx = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=2, dialect="common")
    return rx, tx


def _deliver(rx, tx, n: int = 1, raw: bytes | None = None) -> list:
    """Send n heartbeats from tx (or the raw bytes), return what rx accepted."""
    for _ in range(n):
        if raw is None:
            tx.mav.send(mp.heartbeat(tx.mav, hull=False, armed=True))
        else:
            tx.write(raw)
    got, deadline = [], time.monotonic() + 2.0
    while time.monotonic() < deadline:
        msg = rx.recv_match(blocking=True, timeout=0.05)
        if msg is None and got:
            break
        if msg is not None:
            got.append(msg.get_type())
    return got


def test_key_files_are_private_and_well_formed(tmp_path):
    path = signing.write_key_file(tmp_path / "k.key")
    assert os.stat(path).st_mode & 0o777 == 0o600
    assert len(signing.read_key_file(path)) == 32
    with pytest.raises(FileExistsError):
        signing.write_key_file(path)  # never overwrite a key
    os.chmod(path, 0o644)
    with pytest.raises(signing.SigningError, match=r"readable by others.*chmod 600"):
        signing.read_key_file(path)
    bad = tmp_path / "bad.key"
    bad.write_text("not hex")
    os.chmod(bad, 0o600)
    with pytest.raises(signing.SigningError, match="64 hex digits"):
        signing.read_key_file(bad)
    with pytest.raises(signing.SigningError, match="no such file"):
        signing.read_key_file(tmp_path / "missing.key")


def test_signed_frames_pass_and_unsigned_wrong_key_and_replayed_ones_do_not():
    key, other = os.urandom(32), os.urandom(32)
    rx, tx = _pair(free_port(socket.SOCK_DGRAM))
    try:
        signing.enable(rx, key)
        assert "BAD_DATA" in _deliver(rx, tx)  # unsigned
        signing.enable(tx, other)
        assert "BAD_DATA" in _deliver(rx, tx)  # signed, wrong key
        signing.enable(tx, key)
        assert _deliver(rx, tx, 3).count("HEARTBEAT") == 3  # signed with the link's key
        captured = []
        tx.mav.set_send_callback(lambda m: captured.append(bytes(m.get_msgbuf())))
        tx.mav.send(mp.heartbeat(tx.mav, hull=False, armed=True))
        assert _deliver(rx, tx, n=0) == ["HEARTBEAT"]
        assert _deliver(rx, tx, raw=captured[-1]) == ["BAD_DATA"]  # the same frame again: a replay
        counts = signing.counts(rx)
        assert counts == {"good": 4, "bad_signature": 1, "replayed": 1, "unsigned": 1}, counts
    finally:
        rx.close()
        tx.close()


def test_a_forged_far_future_timestamp_does_not_lock_the_sender_out():
    """pymavlink alone would record a forged frame's timestamp before checking its signature."""
    key = os.urandom(32)
    rx, tx = _pair(free_port(socket.SOCK_DGRAM))
    forger = None
    try:
        from pymavlink import mavutil

        signing.enable(rx, key)
        signing.enable(tx, key)
        forger = mavutil.mavlink_connection(f"udpout:127.0.0.1:{rx.port.getsockname()[1]}", source_system=2)
        forger.setup_signing(os.urandom(32), sign_outgoing=True, initial_timestamp=2**47)  # same stream, later
        assert _deliver(rx, forger) == ["BAD_DATA"]
        assert _deliver(rx, tx, 2).count("HEARTBEAT") == 2  # the genuine sender still gets through
    finally:
        for c in (rx, tx, forger):
            if c is not None:
                c.close()


def _solo(tmp_path: Path) -> Path:
    """One milliAmpere holding its position for 60 s (no peers)."""
    head, _, _ = (SHIPPED / "crossing-milliampere.toml").read_text().partition("[[vessels]]")
    solo = tmp_path / "solo.toml"
    solo.write_text(
        head.replace("duration_s = 400.0", "duration_s = 60.0")
        + "[[vessels]]\nid = 1\nstart = { north_m = 0.0, east_m = 0.0, yaw_deg = 0.0 }\n"
        + "goal = { north_m = 0.0, east_m = 0.0 }\n"
    )
    return solo


ROGUE_AZIMUTH = 1.234  # rad: a value this agent never commands holding station at 0 deg


def _attack(tmp_path: Path, signed: bool) -> tuple[int, int, str]:
    """A hull and its agent (realtime), and a rogue pymavlink sender on the hull's port sending full
    thrust at a strange azimuth, stamped with the hull's latest time so that it looks as new as the
    agent's. A witness (the rogue itself when the link is unsigned; a key holder with a system id of
    its own when it is signed: a signed hull answers only senders it accepted) reads the applied
    thrust (ACTUATOR_OUTPUT_STATUS). Returns how many reports showed the rogue's azimuth, how many
    frames the rogue sent, and the hull's exit line."""
    from pymavlink import mavutil

    from vehicle_agent.vessel_spec import load_vessel

    solo = _solo(tmp_path)
    port = free_port(socket.SOCK_DGRAM)  # the hull's MAVLink endpoint (UDP)
    cfg = tmp_path / "agent-1.toml"
    cfg.write_text(
        subprocess.run(
            [sys.executable, "-m", "fleet.cli", "agent-config", str(solo), "--id", "1", "--fleet", "sig"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    )
    key_args: list[str] = []
    if signed:
        key_file = signing.write_key_file(tmp_path / "vessel-1.key")
        key_args = ["--signing-key-file", str(key_file)]
    clock = ["--clock", "realtime:2"]
    hull = subprocess.Popen(
        [sys.executable, "-m", "plant.sitl", "--config", str(write_plant_config(solo, 1, tmp_path)), "--mavlink",
         f"udpin:127.0.0.1:{port}", *clock, *key_args],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    agent = subprocess.Popen(
        [sys.executable, "-m", "vehicle_agent.agent", "--config", str(cfg), "--mavlink", f"udpout:127.0.0.1:{port}",
         "--zenoh-mode", "peer", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", *clock, *key_args],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    rogue = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=66, dialect="common")
    witness = rogue
    if signed:
        witness = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=77, dialect="common")
        signing.enable(witness, signing.read_key_file(key_file))
    model = load_vessel("milliampere").model
    limits = mp.ThrustLimits(model.limits.f_min_n, model.limits.f_max_n)
    hijacked = sent = 0
    hull_time = 0.0
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # the agent has the hull moving (armed): the fight starts
            msg = witness.recv_match(type="ACTUATOR_OUTPUT_STATUS", blocking=True, timeout=0.2)
            if msg is None:
                witness.mav.send(mp.heartbeat(witness.mav, hull=False, armed=True))  # be heard, so the hull answers
                continue
            hull_time = msg.time_usec / 1e6
            if msg.time_usec > 2_000_000:
                break
        else:
            raise AssertionError("the hull never got going")
        until = time.monotonic() + 6.0
        while time.monotonic() < until:
            cmd = mp.ThrusterCommand(hull_time, np.full(2, limits.f_max_n), np.full(2, ROGUE_AZIMUTH), True, False)
            rogue.mav.send(mp.encode_command(rogue.mav, cmd, limits))
            sent += 1
            while (msg := witness.recv_match(type="ACTUATOR_OUTPUT_STATUS", blocking=False)) is not None:
                hull_time = max(hull_time, msg.time_usec / 1e6)
                _, _, azimuth = mp.decode_actuator_status(msg, 2, limits)
                hijacked += bool(np.all(np.abs(azimuth - ROGUE_AZIMUTH) < 1e-3))
            time.sleep(0.02)
    finally:
        rogue.close()
        witness.close()
        for proc in (agent, hull):
            proc.terminate()
        _, hull_err = hull.communicate(timeout=20)
        agent.communicate(timeout=20)
    line = next(ln for ln in hull_err.splitlines() if ln.startswith("hull-sitl 1: stopped"))
    return hijacked, sent, line


@pytest.mark.serial
@pytest.mark.process
def test_a_rogue_sender_commands_an_unsigned_hull(tmp_path):
    hijacked, sent, line = _attack(tmp_path, signed=False)
    print(f"\nunsigned: {hijacked} applied-thrust reports showed the rogue's command; {sent} rogue frames; {line}")
    assert sent > 100 and hijacked > 10, (hijacked, sent, line)  # the attack works: this test can fail
    assert leftovers(str(tmp_path)) == []


@pytest.mark.serial
@pytest.mark.process
def test_a_rogue_sender_changes_nothing_on_a_signed_hull(tmp_path):
    hijacked, sent, line = _attack(tmp_path, signed=True)
    print(f"\nsigned: {hijacked} applied-thrust reports showed the rogue's command; {sent} rogue frames; {line}")
    assert hijacked == 0, line
    unsigned = int(re.search(r"'unsigned': (\d+)", line).group(1))
    assert unsigned >= sent, line  # every rogue frame rejected and counted (its heartbeats too)
    assert int(re.search(r"'good': (\d+)", line).group(1)) > 50  # while the agent's frames got through
    assert leftovers(str(tmp_path)) == []
