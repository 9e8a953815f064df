"""``hull-sitl``: one vessel's hull as a software-in-the-loop process speaking MAVLink 2.

It integrates eq. (4) of its vessel model and serves one MAVLink endpoint (any pymavlink
connection string: ``udpin:127.0.0.1:14550``, ``tcpin:0.0.0.0:5760``, a serial device).

- ``lockstep``: the hull advances exactly one control period for each lockstep command
  stamped with its current time t_k, then reports ODOMETRY(t_k+1). Until the first command
  it repeats ODOMETRY(t_0). A command stamped earlier than t_k (a retry after a lost
  frame) makes it repeat its current state.
- ``realtime[:SPEED]``: the hull holds its start state (repeating ODOMETRY(t_0)) until the
  first armed command, then integrates on the wall clock (SPEED times faster) with the
  latest command and reports every control period.

A second, optional endpoint (``--gcs``) serves ground stations, like a SITL's extra serial
port: HEARTBEAT (surface boat), GLOBAL_POSITION_INT around a documented geodetic origin
(bridge.mavlink_profile.ORIGIN_LAT_DEG/LON_DEG) and ATTITUDE, at most 10 times a wall second.

Fail-safe: a disarmed command, or no (delivered) command for ``--command-timeout`` seconds
of simulation time, means zero thrust; ACTUATOR_OUTPUT_STATUS shows what is applied and
the HEARTBEAT drops the armed flag.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bridge import arguments, signing
from bridge import impairment as impairment_cli
from bridge import mavlink_profile as mp
from bridge.clock import Clock, parse_clock
from bridge.impairment import ImpairedChannel, ImpairmentConfig, link_name
from bridge.mavlink_input import MavlinkInput
from bridge.process import RateLimitedLog, orphan_check, stop_flag

from .config import PlantConfig, load_plant_config
from .hull import CommandHold, Hull


@dataclass
class HullCounters:
    commands: int = 0
    rejected: int = 0  # inputs refused: datagrams (bridge.mavlink_input) and commands with unusable content
    stale_commands: int = 0
    failsafe_ticks: int = 0
    signing: dict | None = None  # signed link: frames accepted and rejected (bridge.signing.counts)
    inputs: dict | None = None  # every datagram's verdict, and the accepted frames refused for their content


def check_command(cmd: mp.ThrusterCommand, hull_time_s: float) -> tuple[str, str] | None:
    """Why a decoded command cannot be used, or None: controls beyond +-1 (the encoder never sends
    them) or a stamp ahead of the hull's clock (an agent stamps with the state it acted on)."""
    if cmd.clipped:
        return "out_of_range", "command with controls beyond +-1"
    if mp.time_usec(cmd.sim_time_s) > mp.time_usec(hull_time_s):
        return "future", f"command stamped {cmd.sim_time_s:.3f} s, ahead of the hull's {hull_time_s:.3f} s"
    return None


def hull_state(hull: Hull) -> mp.HullState:
    """What ODOMETRY carries of the hull at its present time."""
    return mp.HullState(hull.time_s, *hull.x)


def serve(
    hull: Hull,
    endpoint: str,
    clock: Clock,
    *,
    command_timeout_s: float,
    system_id: int,
    stop: threading.Event,
    gcs_endpoint: str | None = None,
    orphaned=lambda: False,
    log=None,
    impairment: ImpairmentConfig | None = None,
    vessel_id: int | None = None,
    signing_key: bytes | None = None,
) -> HullCounters:
    """Run the hull on ``endpoint`` until ``stop`` is set."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(endpoint, source_system=system_id, source_component=1, dialect="common")
    if signing_key is not None:
        signing.enable(conn, signing_key)
    else:
        signing.warn_unsigned("hull-sitl", endpoint)
    mav = conn.mav
    gcs = None
    if gcs_endpoint:
        gcs = mavutil.mavlink_connection(gcs_endpoint, source_system=system_id, source_component=1, dialect="common")
    next_gcs = 0.0
    next_gcs_beat = 0.0
    k = hull.model.n_thrusters
    limits = mp.ThrustLimits(hull.model.limits.f_min_n, hull.model.limits.f_max_n)
    counters = HullCounters()
    started = False  # lockstep: a first command has arrived
    heard = False  # the peer's address is known (udpin learns it from the first packet)
    next_beat = 0.0
    if log is None:

        def log(line: str) -> None:
            print(line, file=sys.stderr, flush=True)

    link_in = MavlinkInput(conn, {"HEARTBEAT", "HIL_ACTUATOR_CONTROLS"}, RateLimitedLog(log, f"hull-sitl {system_id}"))
    # commands go through the link's impairment (bridge.impairment), applied here at the receiver
    vid = system_id if vessel_id is None else vessel_id
    impairment = impairment or ImpairmentConfig()
    link = ImpairedChannel(
        impairment.link("to_hull", None, vid), impairment.seed, link_name("to_hull", None, vid), hull.period_s
    )
    # the newest delivered command; zero thrust once it is older than the timeout (plant.hull)
    hold = CommandHold(command_timeout_s)
    next_tick = time.monotonic() + clock.period_wall(hull.period_s)

    def report() -> None:
        mav.send(mp.encode_odometry(mav, hull_state(hull)))
        mav.send(mp.encode_actuator_status(mav, hull.time_s, hull.applied[:k], hull.applied[k:], limits))

    def step(t: float) -> None:
        """One control period with the command the hold decides on (the same in both clocks)."""
        decision = hold.decide(t)
        if decision.entered_failsafe:
            log(
                f"hull-sitl: fail-safe from t = {t:.2f} s: newest delivered command from "
                f"t = {hold.newest_stamp_s:.2f} s (timeout {command_timeout_s:g} s), zero thrust"
            )
        elif decision.left_failsafe:
            log(f"hull-sitl: commands again from t = {t:.2f} s")
        cmd = decision.command
        if cmd is None:
            hull.apply(None)
        else:
            hull.apply(np.concatenate([cmd.thrust_n, cmd.azimuth_rad]), armed=cmd.armed)
        hull.advance()

    try:
        while not stop.is_set() and not orphaned():
            timeout = 0.02 if clock.lockstep else max(0.0, min(0.02, next_tick - time.monotonic()))
            if not clock.lockstep and (pending := link.next_due()) is not None:
                timeout = max(0.0, min(timeout, pending - time.monotonic()))
            frames = link_in.poll(timeout)
            now = time.monotonic()
            for msg in frames:
                heard = True  # an accepted frame: the address it came from is answered from now on
                if msg.get_type() == "HIL_ACTUATOR_CONTROLS":
                    try:
                        cmd = mp.decode_command(msg, k, limits)
                    except mp.WireError as exc:
                        link_in.refuse(exc.reason, str(exc))
                        cmd = None
                    if cmd is not None and (why := check_command(cmd, hull.time_s)) is not None:
                        link_in.refuse(*why)
                        cmd = None
                    if cmd is not None:
                        counters.commands += 1
                        if clock.lockstep:
                            stamp = mp.time_usec(cmd.sim_time_s)
                            if cmd.lockstep and stamp == mp.time_usec(hull.time_s):
                                # the frame is the clock and always counts; the link decides which
                                # command is applied: the newest delivered, zero thrust once that is
                                # older than the command timeout (as in realtime)
                                started = True
                                link.offer(cmd.sim_time_s, cmd.sim_time_s, cmd)
                                for got in link.due(hull.time_s):
                                    hold.offer(got, got.sim_time_s, got.sim_time_s)
                                step(hull.time_s)
                                report()
                            elif stamp < mp.time_usec(hull.time_s):
                                counters.stale_commands += 1
                                report()  # the agent missed our state: say it again
                        else:
                            link.offer(cmd.sim_time_s, time.monotonic(), cmd)
            if not clock.lockstep:
                for cmd in link.due(time.monotonic()):
                    if not started and cmd.armed:
                        started = True  # the wall clock starts with the first armed command
                        next_tick = time.monotonic() + clock.period_wall(hull.period_s)
                    hold.offer(cmd, cmd.sim_time_s, hull.time_s)  # fresh from its arrival
            if gcs is not None:
                if now >= next_gcs_beat:
                    gcs.mav.send(mp.heartbeat(gcs.mav, hull=True, armed=hull.armed))
                    next_gcs_beat = now + 1.0
                if now >= next_gcs:
                    for gcs_msg in mp.gcs_messages(gcs.mav, hull_state(hull)):
                        gcs.mav.send(gcs_msg)
                    next_gcs = now + 0.1
            if heard and now >= next_beat:
                mav.send(mp.heartbeat(mav, hull=True, armed=hull.armed))
                if not started:
                    report()
                next_beat = now + (0.2 if not started else 1.0)
            if not clock.lockstep and started and now >= next_tick:
                step(hull.time_s)
                if heard:
                    report()
                next_tick += clock.period_wall(hull.period_s)
                if next_tick < now:  # fell behind by more than a period: do not try to catch up
                    next_tick = now + clock.period_wall(hull.period_s)
    finally:
        counters.failsafe_ticks = hold.failsafe_ticks
        if signing_key is not None:
            counters.signing = signing.counts(conn)
        counters.inputs = link_in.summary()
        counters.rejected = link_in.rejected()
        conn.close()
        if gcs is not None:
            gcs.close()
    return counters


def main(argv: list[str] | None = None) -> int:
    from bridge.config import ConfigError

    parser = argparse.ArgumentParser(
        prog="hull-sitl",
        description="One vessel's hull, simulated, served over MAVLink 2 (see docs/wire.md).",
    )
    parser.add_argument(
        "--config",
        required=True,
        type=Path,
        help="hull TOML: vessel, id, start pose, timing (fleet plant-config SCENARIO --id N writes one)",
    )
    parser.add_argument("--mavlink", required=True, help="pymavlink endpoint to serve, e.g. udpin:127.0.0.1:14550")
    parser.add_argument("--clock", default="lockstep", help="lockstep | realtime[:SPEED] (default lockstep)")
    parser.add_argument(
        "--command-timeout",
        type=arguments.positive_float,
        default=mp.COMMAND_TIMEOUT_S,
        help="seconds of simulation time without a (delivered) command before zero thrust "
        f"(default {mp.COMMAND_TIMEOUT_S:g})",
    )
    parser.add_argument(
        "--exit-with-parent",
        action="store_true",
        help="stop when the process that started this one goes away (fleet up sets it)",
    )
    parser.add_argument(
        "--gcs",
        metavar="ENDPOINT",
        help="second endpoint for a ground station, e.g. udpout:127.0.0.1:14560 (MAVProxy --master=udpin:...)",
    )
    parser.add_argument("--system-id", type=arguments.system_id, help="MAVLink system id (default: the vessel id)")
    parser.add_argument(
        "--signing-key-file",
        type=Path,
        metavar="PATH",
        help="MAVLink 2 signing key (64 hex digits, mode 0600; fleet up writes one per vessel): sign what is sent, "
        "accept only frames signed with it; without it the link is unsigned, and the hull says so loudly",
    )
    impairment_cli.add_arguments(parser, "to_hull:delay_s=0.2,loss=0.1 | to_hull:outages=20-25 (drops and comes back)")
    args = parser.parse_args(argv)
    try:
        cfg: PlantConfig = load_plant_config(args.config)
        clock = parse_clock(args.clock)
        links = impairment_cli.from_arguments(args)
        key = None if args.signing_key_file is None else signing.read_key_file(args.signing_key_file)
    except (ConfigError, impairment_cli.ImpairmentError, signing.SigningError, ValueError) as exc:
        print(f"hull-sitl: error: {exc}", file=sys.stderr)
        return 2
    force = cfg.external_force
    hull = Hull(cfg.model(), cfg.start_state(), cfg.control_period_s, cfg.physics_step_s, (force.north_n, force.east_n))
    stop = stop_flag()
    counters = serve(
        hull,
        args.mavlink,
        clock,
        command_timeout_s=args.command_timeout,
        system_id=args.system_id or cfg.id,
        stop=stop,
        gcs_endpoint=args.gcs,
        orphaned=orphan_check(args.exit_with_parent),
        impairment=links,
        vessel_id=cfg.id,
        signing_key=key,
    )
    print(
        f"hull-sitl {cfg.id}: stopped at t = {hull.time_s:.1f} s; commands {counters.commands}, "
        f"rejected {counters.rejected}, stale {counters.stale_commands}, fail-safe ticks {counters.failsafe_ticks}"
        + ("" if counters.signing is None else f"; signing {counters.signing}")
        + f"; inputs {json.dumps(counters.inputs, sort_keys=True)}",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
