"""``fleet up``'s fault schedule: the scenario's ``kill`` and ``freeze`` faults, carried out on
the running processes.

    simulation time (the slowest vessel's newest diagnostics) reaches from_s --> SIGKILL (kill) or SIGSTOP (freeze)
    restart_after_s wall seconds later                                      --> start it again (kill)
    thaw_after_s wall seconds later                                         --> SIGCONT (freeze)

What each process does when it comes back (docs/design.md "Restarts"):

- ``router``: the same command line, on the same port; every client connects again by itself
  and the observers fetch what they missed from the vessels' caches (bridge.zenoh_bus).
- ``recorder``: a new file beside the first (``run-2.mcap``, ...); on start it fetches what
  the caches hold, so the files overlap instead of leaving a hole.
- ``agent``: the same command line; it finds its hull running and joins at once, from the
  hull's odometry (vehicle_agent.agent).
- ``hull``: a new hull TOML with ``[resume]``: the last state and command its agent reported,
  integrated to the fleet's present instant with that command for the command timeout and
  zero thrust after (plant.sitl.resume).
- a frozen ``hull``: continued, it steps the periods it missed the same way and is on the
  fleet's clock again (plant.server.HullServer.tick_due).

A router or recorder that dies when no fault said so is started again at once, up to
``UNPLANNED_RESTARTS`` times: the fleet is better off with them than without.
"""

from __future__ import annotations

import signal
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
    kind: str = "kill"  # kill, freeze, or died (nobody planned it)
    at_s: float | None = None  # simulation time when it was killed or stopped (None: it died by itself)
    at_wall: float | None = None  # monotonic
    back_after_s: float | None = None  # wall seconds until it ran again (restarted, or continued)
    back_unix: float | None = None  # system time it ran again
    note: str = ""

    def summary(self) -> dict:
        return {
            "process": self.target,
            "kind": self.kind,
            "planned": self.planned,
            "at_s": None if self.at_s is None else round(self.at_s, 3),
            "back_after_s": None if self.back_after_s is None else round(self.back_after_s, 3),
            "back_unix": self.back_unix,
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
    _frozen: dict[str, object] = field(default_factory=dict)  # name -> the stopped child
    _fired: set[int] = field(default_factory=set)
    _unplanned: int = 0

    def poll(self, procs, sim_t: float | None, now: float | None = None) -> list[str]:
        """Kill or stop what is due, restart or continue what has waited long enough; lines to report."""
        now = time.monotonic() if now is None else now
        lines = []
        for i, fault in enumerate(self.faults):
            if i in self._fired or sim_t is None or sim_t < fault.from_s:
                continue
            self._fired.add(i)
            child = procs.get(fault.target)
            event = FaultEvent(fault.target, True, kind=fault.kind, at_s=sim_t, at_wall=now)
            self.events.append(event)
            if child is None or child.proc.poll() is not None:
                event.note = "was not running"
                continue
            if fault.kind == "freeze":
                child.proc.send_signal(signal.SIGSTOP)
                self._frozen[fault.target] = child
                self._pending.append((now + fault.thaw_after_s, fault.target, event))
                lines.append(f"fault: stopped {fault.target} (SIGSTOP) at t = {sim_t:.1f} s")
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
                event.back_unix = time.time()
                if event.kind == "freeze":
                    self._thaw(name)
                    done = f"continued {name} (SIGCONT)"
                else:
                    self.restart(name)
                    done = f"started {name} again"
                event.back_after_s = time.monotonic() - event.at_wall
                lines.append(f"fault: {done} after {event.back_after_s:.1f} s")
        return lines

    def _thaw(self, name: str) -> None:
        child = self._frozen.pop(name, None)
        if child is not None and child.proc.poll() is None:
            child.proc.send_signal(signal.SIGCONT)

    def died(self, child, now: float | None = None) -> bool:
        """A child died by itself: True if it was started again (a router or a recorder)."""
        name = child.name
        if name not in RESTARTABLE or self._unplanned >= UNPLANNED_RESTARTS:
            return False
        if any(pending_name == name for _, pending_name, _ in self._pending):
            return True  # a planned restart is coming
        self._unplanned += 1
        now = time.monotonic() if now is None else now
        event = FaultEvent(name, False, kind="died", at_wall=now, note=f"exited with code {child.proc.returncode}")
        self.events.append(event)
        event.back_unix = time.time()
        self.restart(name)
        event.back_after_s = time.monotonic() - now
        return True
