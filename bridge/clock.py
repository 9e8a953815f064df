"""The two clocks of a distributed run: ``lockstep`` and ``realtime[:SPEED]``."""

from __future__ import annotations

import math
from dataclasses import dataclass

# A hull's control instants are t_k = k T + phase with 0 <= phase < T (fleet up spreads the
# phases over the period, docs/design.md "Tick phases"), so a stamp belongs to the instant at or
# just before it: floor, not round. The slack, a millionth of a period, keeps a stamp that the
# arithmetic of k T left a few ulps short of k T in step k; a phase must stay below T less it.
STEP_SLACK = 1e-6


def step_of(t_s: float, period_s: float) -> int:
    """The control step k of a stamp t_s = k T + phase (0 <= phase < T (1 - STEP_SLACK))."""
    return math.floor(t_s / period_s + STEP_SLACK)


def phase_fits(phase_s: float, period_s: float) -> bool:
    """Whether a tick phase leaves :func:`step_of` naming its stamps' steps."""
    return math.isfinite(phase_s) and 0.0 <= phase_s < period_s * (1.0 - 2.0 * STEP_SLACK)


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
