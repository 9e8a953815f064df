"""The two clocks of a distributed run: ``lockstep`` and ``realtime[:SPEED]``."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Clock:
    lockstep: bool
    speed: float = 1.0  # realtime only: simulated seconds per wall second

    def period_wall(self, period_s: float) -> float:
        return period_s / self.speed

    def __str__(self) -> str:
        return "lockstep" if self.lockstep else f"realtime:{self.speed:g}"


def parse_clock(text: str) -> Clock:
    """``lockstep``, ``realtime`` or ``realtime:SPEED`` (SPEED > 0, e.g. realtime:10)."""
    if text == "lockstep":
        return Clock(lockstep=True)
    if text == "realtime":
        return Clock(lockstep=False)
    if text.startswith("realtime:"):
        try:
            speed = float(text.split(":", 1)[1])
        except ValueError:
            speed = -1.0
        if speed > 0 and speed < 1e4:
            return Clock(lockstep=False, speed=speed)
    raise ValueError(f"clock {text!r}: expected lockstep, realtime or realtime:SPEED with SPEED > 0")
