"""``fleet up``'s fault schedule: the scenario's ``kill`` faults, carried out on the running processes.

    simulation time (the slowest vessel's newest diagnostics) reaches from_s --> SIGKILL the process
    restart_after_s wall seconds later                                      --> start it again

What each process does when it comes back (docs/design.md "Restarts"):

- ``router``: the same command line, on the same port; every client connects again by itself
  and the observers fetch what they missed from the vessels' caches (bridge.zenoh_bus).
- ``recorder``: a new file beside the first (``run-2.mcap``, ...); on start it fetches what
  the caches hold, so the files overlap instead of leaving a hole.
- ``agent``: the same command line; it finds its hull running and joins at once, from the
  hull's odometry (vehicle_agent.agent).
- ``hull``: a new hull TOML with ``[resume]``: the last state its agent reported, carried
  forward at constant velocity to the fleet's present instant (plant.config.Resume).

A router or recorder that dies when no fault said so is started again at once, up to
``UNPLANNED_RESTARTS`` times: the fleet is better off with them than without.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

from fleet.scenario import Fault

UNPLANNED_RESTARTS = 3
RESTARTABLE = ("router", "recorder")  # restarted even when no fault killed them


@dataclass
class FaultEvent:
    """What happened to one fault (or one unplanned death), for the run's summary."""

    target: str
    planned: bool
    killed_at_s: float | None = None  # simulation time when it was killed (None: it died by itself)
    killed_wall: float | None = None  # monotonic
    restarted_after_s: float | None = None  # wall seconds from the kill to the new process's start
    restarted_unix: float | None = None  # system time of the new process's start
    note: str = ""

    def summary(self) -> dict:
        return {
            "process": self.target,
            "planned": self.planned,
            "killed_at_s": None if self.killed_at_s is None else round(self.killed_at_s, 3),
            "restarted_after_s": None if self.restarted_after_s is None else round(self.restarted_after_s, 3),
            "restarted_unix": self.restarted_unix,
            "note": self.note,
        }


@dataclass
class FaultSchedule:
    """Carries out ``faults`` on a running ``Fleet``; ``restart(name)`` starts a child anew."""

    faults: tuple[Fault, ...]
    restart: Callable[[str], None]
    events: list[FaultEvent] = field(default_factory=list)
    abandoned: list[str] = field(default_factory=list)  # killed for good: the caller takes them off
    _pending: list[tuple[float, str, FaultEvent]] = field(default_factory=list)  # (due, name, event)
    _fired: set[int] = field(default_factory=set)
    _unplanned: int = 0

    def poll(self, procs, sim_t: float | None, now: float | None = None) -> list[str]:
        """Kill what is due, restart what has waited long enough; lines to report."""
        now = time.monotonic() if now is None else now
        lines = []
        for i, fault in enumerate(self.faults):
            if i in self._fired or sim_t is None or sim_t < fault.from_s:
                continue
            self._fired.add(i)
            child = procs.get(fault.target)
            event = FaultEvent(fault.target, True, killed_at_s=sim_t, killed_wall=now)
            self.events.append(event)
            if child is None or child.proc.poll() is not None:
                event.note = "was not running"
                continue
            procs.kill(child)
            lines.append(f"fault: killed {fault.target} at t = {sim_t:.1f} s")
            if fault.restart_after_s is not None:
                self._pending.append((now + fault.restart_after_s, fault.target, event))
            else:
                event.note = "not restarted"
                self.abandoned.append(fault.target)
        for entry in list(self._pending):
            due, name, event = entry
            if now >= due:
                self._pending.remove(entry)
                event.restarted_unix = time.time()
                self.restart(name)
                event.restarted_after_s = time.monotonic() - event.killed_wall
                lines.append(f"fault: started {name} again after {event.restarted_after_s:.1f} s")
        return lines

    def died(self, child, now: float | None = None) -> bool:
        """A child died by itself: True if it was started again (a router or a recorder)."""
        name = child.name
        if name not in RESTARTABLE or self._unplanned >= UNPLANNED_RESTARTS:
            return False
        if any(pending_name == name for _, pending_name, _ in self._pending):
            return True  # a planned restart is coming
        self._unplanned += 1
        now = time.monotonic() if now is None else now
        event = FaultEvent(name, False, killed_wall=now, note=f"exited with code {child.proc.returncode}")
        self.events.append(event)
        event.restarted_unix = time.time()
        self.restart(name)
        event.restarted_after_s = time.monotonic() - now
        return True
