"""What the hull SITL decides, without a socket: when to step, with which command, when to report.

    command (decoded, checked) --on_command--> lockstep: step now and report
                                               realtime: into the link (impairment), applied at ticks
    wall clock ------------------tick_due----> realtime: step every control period (SPEED faster)

``plant.sitl.serve`` feeds it from a MAVLink connection and sends what it says to send; a test
feeds it commands and a fake clock (``tests/test_plant.py``).

- ``lockstep``: the hull advances exactly one control period for each lockstep command stamped
  with its current time t_k, then reports ODOMETRY(t_k+1). A command stamped earlier than t_k
  (a retry after a lost frame) makes it report its current state again.
- ``realtime[:SPEED]``: the hull holds its start state until the first armed command, then
  integrates on the wall clock with the newest delivered command and reports every period.

Fail-safe in both: a disarmed command, or none fresh within the command timeout (simulation
time), means zero thrust (``plant.hull.CommandHold``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from bridge import mavlink_profile as mp
from bridge.clock import Clock
from bridge.impairment import ImpairedChannel, ImpairmentConfig, link_name

from .hull import CommandHold, Hull

LOGGER = "plant.sitl"
IDLE_WAIT_S = 0.1  # the longest wait for input: how soon a stop is noticed when nothing else wakes the loop
CATCH_UP_LIMIT_S = 600.0  # simulation seconds a late hull steps at once to be on the clock again


def log_seconds(t: float) -> str:
    """A hull time for the log, to the microsecond and at least to the hundredth (61.00, 29.225,
    28.10625): a tick phase is whole microseconds, and two decimals would round 29.225 up and
    28.125 down."""
    whole, _, fraction = f"{t:.6f}".rstrip("0").partition(".")
    return f"{whole}.{fraction:0<2}"


@dataclass
class HullCounters:
    commands: int = 0
    rejected: int = 0  # inputs refused: datagrams (bridge.mavlink_input) and commands with unusable content
    stale_commands: int = 0
    failsafe_ticks: int = 0
    late_periods: int = 0  # realtime: periods stepped late, to catch up with the wall clock
    signing: dict | None = None  # signed link: frames accepted and rejected (bridge.signing.counts)
    inputs: dict | None = None  # every datagram's verdict, and the accepted frames refused for their content


class HullServer:
    """The SITL's clock, command hold and impairment around one :class:`Hull`; ``wall`` is a
    monotonic clock in seconds (the SITL passes ``time.monotonic``)."""

    def __init__(
        self,
        hull: Hull,
        clock: Clock,
        *,
        command_timeout_s: float,
        vessel_id: int,
        impairment: ImpairmentConfig | None = None,
        wall_now: float = 0.0,
        on_step=None,
    ) -> None:
        self.hull = hull
        self.on_step = on_step  # called with the hull after every control period it advances
        self.clock = clock
        self.command_timeout_s = command_timeout_s
        self.counters = HullCounters()
        self.started = False  # lockstep: a first command has come; realtime: a first armed one
        # commands go through the link's impairment (bridge.impairment), applied here at the receiver
        impairment = impairment or ImpairmentConfig()
        spec = impairment.link("to_hull", None, vessel_id)
        self.link = ImpairedChannel(spec, impairment.seed, link_name("to_hull", None, vessel_id), hull.period_s)
        self.hold = CommandHold(command_timeout_s)
        self.next_tick = wall_now + clock.period_wall(hull.period_s)
        self.log = logging.getLogger(LOGGER)

    def poll_timeout(self, now: float, longest: float = IDLE_WAIT_S) -> float:
        """How long the loop may wait for a frame before something is due (before its clock has
        started, only a delivery can be: no tick is due, however long the start takes).

        A frame wakes the loop at once; this only bounds the wait for what no frame brings (the
        next period, a delayed delivery, a stop). Every wake-up costs CPU whether or not there is
        work (tens of microseconds on a virtual machine), so it is not shorter than it must be."""
        if self.clock.lockstep:
            return longest
        timeout = max(0.0, min(longest, self.next_tick - now)) if self.started else longest
        if (pending := self.link.next_due()) is not None:
            timeout = max(0.0, min(timeout, pending - now))
        return timeout

    def reads_at_ticks(self) -> bool:
        """Realtime, running, with no impairment on the command link: a command takes effect only at
        the next tick, and when it came between ticks makes no difference, so the loop can sleep
        until the tick and read what came meanwhile, instead of waking for each datagram.

        Before the start it must not: the first armed command starts the clock when it arrives.
        With an impaired link it must not either: the link delays each command from its arrival."""
        return not self.clock.lockstep and self.started and self.link.is_null

    def on_command(self, cmd: mp.ThrusterCommand, now: float) -> bool:
        """A decoded, checked command; True: report the state now (lockstep steps on it)."""
        self.counters.commands += 1
        if not self.clock.lockstep:
            self.link.offer(cmd.sim_time_s, now, cmd)
            return False
        stamp, t = mp.time_usec(cmd.sim_time_s), mp.time_usec(self.hull.time_s)
        if cmd.lockstep and stamp == t:
            # the frame is the clock and always counts; the link decides which command is applied
            self.started = True
            self.link.offer(cmd.sim_time_s, cmd.sim_time_s, cmd)
            for got in self.link.due(self.hull.time_s):
                self.hold.offer(got, got.sim_time_s, got.sim_time_s)
            self._step()
            return True
        if stamp < t:
            self.counters.stale_commands += 1
            return True  # the agent missed our state: say it again
        return False

    def deliver(self, now: float) -> None:
        """Realtime: take what the link has delivered by ``now`` (the first armed command starts the clock)."""
        if self.clock.lockstep:
            return
        for cmd in self.link.due(now):
            if not self.started and cmd.armed:
                self.started = True  # the wall clock starts with the first armed command
                self.next_tick = now + self.clock.period_wall(self.hull.period_s)
            self.hold.offer(cmd, cmd.sim_time_s, self.hull.time_s)  # fresh from its arrival

    def tick_due(self, now: float) -> bool:
        """Realtime: step every control period that is due; True if any was (report the state).

        A hull that woke late (a loaded machine, or a process stopped and continued) steps the
        periods it missed at once, each with the command the hold decides on then (the last one
        until the command timeout, then zero thrust), so that its clock stays the fleet's: the
        water did not wait for the process. Only the newest state is reported. More than
        ``CATCH_UP_LIMIT_S`` of simulation time behind (a machine suspended for long), it steps
        one period and restarts its clock from now (logged) rather than block that long.
        """
        if self.clock.lockstep or not self.started or now < self.next_tick:
            return False
        period = self.clock.period_wall(self.hull.period_s)
        missed = int((now - self.next_tick) / period)  # periods due before the one due now
        limit = round(CATCH_UP_LIMIT_S / self.hull.period_s)
        if missed > limit:
            self.log.warning(
                "hull-sitl: %.1f s of simulation time behind the wall clock at t = %.2f s; not caught up",
                missed * self.hull.period_s,
                self.hull.time_s,
            )
            missed = 0
            self.next_tick = now
        self.counters.late_periods += missed
        for _ in range(missed + 1):
            self._step()
            self.next_tick += period
        return True

    def _step(self) -> None:
        """One control period with the command the hold decides on (the same in both clocks)."""
        t = self.hull.time_s
        decision = self.hold.decide(t)
        if decision.entered_failsafe:
            self.log.warning(
                "hull-sitl: fail-safe from t = %s s: newest delivered command from t = %s s "
                "(timeout %g s), zero thrust",
                log_seconds(t),
                log_seconds(self.hold.newest_stamp_s),
                self.command_timeout_s,
            )
        elif decision.left_failsafe:
            self.log.warning("hull-sitl: commands again from t = %s s", log_seconds(t))
        cmd = decision.command
        if cmd is None:
            self.hull.apply(None)
        else:
            self.hull.apply(np.concatenate([cmd.thrust_n, cmd.azimuth_rad]), armed=cmd.armed)
        self.hull.advance()
        self.counters.failsafe_ticks = self.hold.failsafe_ticks
        if self.on_step is not None:
            self.on_step(self.hull)
