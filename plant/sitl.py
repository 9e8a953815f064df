"""``hull-sitl``: one vessel's hull as a software-in-the-loop process speaking MAVLink 2.

It integrates eq. (4) of its vessel model and serves one MAVLink endpoint (any pymavlink
connection string: ``udpin:127.0.0.1:14550``, ``tcpin:0.0.0.0:5760``, a serial device).

When it steps and with which command is ``plant.server.HullServer`` (lockstep: one control
period per command stamped t_k; realtime: the wall clock from the first armed command); this
module is the process around it. Until the first command it repeats ODOMETRY(t_0).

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
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

from bridge import arguments, mavlink_pack, options, signing
from bridge import impairment as impairment_cli
from bridge import mavlink_profile as mp
from bridge.clock import Clock, parse_clock, step_of
from bridge.impairment import ImpairmentConfig
from bridge.mavlink_input import BURST, MavlinkInput
from bridge.process import RateLimitedLog, StopFlag, orphan_check, profiled, setup_logging, stop_flag
from bridge.tick_profile import TickProfile

from .config import PlantConfig, Resume, load_plant_config
from .hull import Hull
from .server import LOGGER, HullCounters, HullServer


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
    stop: StopFlag,
    gcs_endpoint: str | None = None,
    orphaned=lambda: False,
    impairment: ImpairmentConfig | None = None,
    vessel_id: int | None = None,
    signing_key: bytes | None = None,
    running_from: float | None = None,
    on_step=None,
) -> HullCounters:
    """Run the hull on ``endpoint`` until ``stop`` is set; ``running_from`` (a monotonic instant,
    see :func:`resume`): the clock is running already and the next period ends then."""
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
    heard = False  # the peer's address is known (udpin learns it from the first packet)
    next_beat = 0.0
    link_in = MavlinkInput(
        conn, {"HEARTBEAT", "HIL_ACTUATOR_CONTROLS"}, RateLimitedLog(LOGGER, f"hull-sitl {system_id}")
    )
    vid = system_id if vessel_id is None else vessel_id
    server = HullServer(
        hull,
        clock,
        command_timeout_s=command_timeout_s,
        vessel_id=vid,
        impairment=impairment,
        wall_now=time.monotonic(),
        on_step=on_step,
    )
    if running_from is not None and not clock.lockstep:
        server.started = True
        server.next_tick = running_from
    prof = TickProfile(f"hull-{vid}")  # CPU per part of the loop, with CBF_FLEET_TICK_PROFILE set

    def report() -> None:
        with prof.part("MAVLink out"):  # both frames in one datagram: the agent wakes once for them
            frames = mavlink_pack.report_frames(mav, hull_state(hull), hull.applied[:k], hull.applied[k:], limits)
            mavlink_pack.write(mav, *frames)

    def commands(frames) -> None:
        nonlocal heard
        for msg in frames:
            heard = True  # an accepted frame: the address it came from is answered from now on
            if msg.get_type() != "HIL_ACTUATOR_CONTROLS":
                continue
            try:
                cmd = mp.decode_command(msg, k, limits)
            except mp.WireError as exc:
                link_in.refuse(exc.reason, str(exc))
                continue
            if (why := check_command(cmd, hull.time_s)) is not None:
                link_in.refuse(*why)
                continue
            with prof.part("command and lockstep step"):
                step_now = server.on_command(cmd, time.monotonic())
            if step_now:
                report()

    try:
        while not stop.is_set() and not orphaned():
            with prof.part("MAVLink in"):
                wait = server.poll_timeout(time.monotonic())
                if heard:  # the heartbeat is due too
                    wait = min(wait, max(0.0, next_beat - time.monotonic()))
                # one wake-up a period, not two (docs/design.md); not while datagrams flood in
                # faster than a poll reads them, which the socket's buffer would drop uncounted
                if server.reads_at_ticks() and link_in.burst < BURST:
                    time.sleep(wait)
                    wait = 0.0
                frames = link_in.poll(wait)
                now = time.monotonic()
                commands(frames)
            server.deliver(time.monotonic())
            if gcs is not None:
                if now >= next_gcs_beat:
                    gcs.mav.send(mp.heartbeat(gcs.mav, hull=True, armed=hull.armed))
                    next_gcs_beat = now + 1.0
                if now >= next_gcs:
                    for gcs_msg in mp.gcs_messages(gcs.mav, hull_state(hull)):
                        gcs.mav.send(gcs_msg)
                    next_gcs = now + 0.1
            if heard and now >= next_beat:
                with prof.part("MAVLink out"):
                    mav.send(mp.heartbeat(mav, hull=True, armed=hull.armed))
                if not server.started:
                    report()
                next_beat = now + (0.2 if not server.started else 1.0)
            with prof.part("physics"):
                due = server.tick_due(now)
            if due and heard:
                report()
    finally:
        prof.ticks = hull.step
        prof.write()
        counters = server.counters
        if signing_key is not None:
            counters.signing = signing.counts(conn)
        counters.inputs = link_in.summary()
        counters.rejected = link_in.rejected()
        conn.close()
        if gcs is not None:
            gcs.close()
    return counters


class TrajectoryLog:
    """``--trajectory FILE``: the hull's own record of where it was, one CSV line per control period
    (t, north, east, yaw, u, v, r, then the applied input), appended and written through line by
    line, so that a killed SITL loses at most the line it was writing. ``fleet up`` fills the
    steps no agent reported (an agent that was away) from it."""

    def __init__(self, path: Path | None) -> None:
        self.handle = None if path is None else Path(path).open("a", buffering=1)

    def __call__(self, hull: Hull) -> None:
        if self.handle is not None:
            values = (hull.time_s, *hull.x, *hull.applied)
            self.handle.write(",".join(repr(float(v)) for v in values) + "\n")

    def close(self) -> None:
        if self.handle is not None:
            self.handle.close()


def read_trajectory(path: Path, n_inputs: int, period_s: float) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """A ``--trajectory`` file as {step: (x, applied)}; a torn last line is skipped."""
    out = {}
    try:
        text = Path(path).read_text()
    except OSError:
        return out
    for line in text.splitlines():
        try:
            values = [float(v) for v in line.split(",")]
        except ValueError:
            continue
        if len(values) != 7 + n_inputs or not all(math.isfinite(v) for v in values):
            continue
        out[step_of(values[0], period_s)] = (np.array(values[1:7]), np.array(values[7:]))
    return out


def resume(
    hull: Hull,
    state: Resume,
    clock: Clock,
    now_unix: float,
    now_mono: float,
    on_step=None,
    command_timeout_s: float = mp.COMMAND_TIMEOUT_S,
) -> float | None:
    """Put a restarted hull where ``state`` says. Realtime with the fleet's start instant: integrate
    it forward to the present period as the SITL would have if it had run on without a new command
    (the last command until the command timeout, then the fail-safe's zero thrust: its agent sends
    nothing while it has no odometry), and return the monotonic instant that period ends (the
    hull then runs on the fleet's clock at once). None: wait for a command, as at the start."""
    hull.x = tuple(float(v) for v in state.state)
    hull.step = step_of(state.time_s, hull.period_s)
    if clock.lockstep or state.fleet_start_unix is None:
        return None
    period_wall = clock.period_wall(hull.period_s)
    start = state.fleet_start_unix + clock.period_wall(hull.phase_s)  # the wall instant of its t_0
    present = max(hull.step, math.floor((now_unix - start) / period_wall))
    held_until = hull.step + round(command_timeout_s / hull.period_s) if state.command else hull.step
    while hull.step < present:
        hull.apply(np.array(state.command) if hull.step < held_until else None)
        hull.advance()
        if on_step is not None:
            on_step(hull)
    return now_mono + (start + (present + 1) * period_wall - now_unix)


def parser() -> argparse.ArgumentParser:
    """The command line (fleet up builds its argv with fleet.launch.argv; a test parses it with this)."""
    parser = argparse.ArgumentParser(
        prog="hull-sitl",
        description="One vessel's hull, simulated, served over MAVLink 2 (see docs/wire.md).",
        parents=[
            options.clock_options(),
            options.signing_options("hull and its agent"),
            options.lifetime_options(),
            options.logging_options(),
        ],
    )
    parser.add_argument(
        "--config",
        required=True,
        type=Path,
        help="hull TOML: vessel, id, start pose, timing (fleet plant-config SCENARIO --id N writes one)",
    )
    parser.add_argument("--mavlink", required=True, help="pymavlink endpoint to serve, e.g. udpin:127.0.0.1:14550")
    parser.add_argument(
        "--command-timeout",
        type=arguments.positive_float,
        default=mp.COMMAND_TIMEOUT_S,
        help="seconds of simulation time without a (delivered) command before zero thrust "
        f"(default {mp.COMMAND_TIMEOUT_S:g})",
    )
    parser.add_argument(
        "--gcs",
        metavar="ENDPOINT",
        help="second endpoint for a ground station, e.g. udpout:127.0.0.1:14560 (MAVProxy --master=udpin:...)",
    )
    parser.add_argument("--system-id", type=arguments.system_id, help="MAVLink system id (default: the vessel id)")
    parser.add_argument(
        "--trajectory",
        type=Path,
        metavar="FILE",
        help="append the hull's state and applied input to FILE every control period (CSV; fleet up uses it "
        "to fill in the steps no agent reported)",
    )
    impairment_cli.add_arguments(parser, "to_hull:delay_s=0.2,loss=0.1 | to_hull:outages=20-25 (drops and comes back)")
    return parser


def main(argv: list[str] | None = None) -> int:
    from bridge.config import ConfigError

    args = parser().parse_args(argv)
    setup_logging(args.log_level, args.log_json)
    log = logging.getLogger(LOGGER)
    try:
        cfg: PlantConfig = load_plant_config(args.config)
        clock = parse_clock(args.clock)
        links = impairment_cli.from_arguments(args)
        key = options.signing_key(args)
    except (ConfigError, impairment_cli.ImpairmentError, signing.SigningError, ValueError) as exc:
        log.error("hull-sitl: error: %s", exc)
        return 2
    force = cfg.external_force
    hull = Hull(
        cfg.model(),
        cfg.start_state(),
        cfg.control_period_s,
        cfg.physics_step_s,
        (force.north_n, force.east_n),
        cfg.phase_s,
    )
    running_from = None
    trajectory = TrajectoryLog(args.trajectory)
    if cfg.resume is not None:
        running_from = resume(hull, cfg.resume, clock, time.time(), time.monotonic(), trajectory, args.command_timeout)
        back = cfg.resume.time_s
        log.warning("hull-sitl %d: resumed at t = %.1f s from its state at %.1f s", cfg.id, hull.time_s, back)
    with profiled(f"hull-{cfg.id}"):
        counters = serve(
            hull,
            args.mavlink,
            clock,
            command_timeout_s=args.command_timeout,
            system_id=args.system_id or cfg.id,
            stop=stop_flag(),
            gcs_endpoint=args.gcs,
            orphaned=orphan_check(args.exit_with_parent),
            impairment=links,
            vessel_id=cfg.id,
            signing_key=key,
            running_from=running_from,
            on_step=trajectory,
        )
    trajectory.close()
    log.info(
        f"hull-sitl {cfg.id}: stopped at t = {hull.time_s:.1f} s; commands {counters.commands}, "
        f"rejected {counters.rejected}, stale {counters.stale_commands}, fail-safe ticks {counters.failsafe_ticks}, "
        f"late periods {counters.late_periods}"
        + ("" if counters.signing is None else f"; signing {counters.signing}")
        + f"; inputs {json.dumps(counters.inputs, sort_keys=True)}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
