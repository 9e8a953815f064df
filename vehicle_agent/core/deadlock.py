"""Deadlock resolution: a starboard bias on the desired acceleration (pure).

Why it is needed. Each vessel's barrier row assumes its neighbours keep their velocity
(eq. 18). In the perfectly symmetric four-corner crossing all four vessels brake together
and come to rest in a square around the centre; from rest, any tangential move would
bring some pair closer, so the rows forbid it, and the PID keeps pushing straight at the
centre. Nothing breaks the symmetry and nobody arrives.

What it does. While some neighbour is ahead (within +-90 degrees of the bow) and within
``range_m``, the PID's desired NED acceleration gets an extra component to the vessel's
starboard side (body +y):

    a_bias = w a_max [-sin yaw, cos yaw],   w = max_j clip((range_m - d_j) / (range_m - d_min), 0, 1)

It starts well before close quarters (``range_m`` several d_min), grows as the encounter
tightens, and vanishes once every neighbour within range is abaft the beam. It also fades
out over the last d_min before the vessel's own goal (weight times min(1, distance to goal /
d_min)): a vessel that has arrived has no deadlock to break, and a bias held at the goal
would only push it off by a steady-state error (random encounters showed 1.1 m, past the
1 m arrival tolerance, with a neighbour parked 30 m ahead). The condition
is "ahead", not "closing": in the stalled square nobody is closing (everyone is at rest),
and a rule that waits for closing speed switches itself off exactly where it is needed. With every vessel yielding to
starboard the encounter turns into a roundabout, the spirit of COLREGs rules 14-15
(head-on and crossing: alter course to starboard). The bias only shapes tau_d; the
barrier rows in the allocation still decide what is safe. It is a tuning, not a
guarantee: ``enabled = false`` gives the paper's plain method.

Holding the PID back (``yield_accel_m_s2``, used with braking rows). While the bias acts
with weight w, the PID's own acceleration demand is scaled down until its component towards
every neighbour ahead within range is at most yield / w (scaled, not projected: the direction
is kept, so a large demand cannot turn into a push backwards). A stalled group pressed
together by PIDs pushing at their goals cannot get apart otherwise: braking envelopes let
vessels beside each other only separate (docs/design.md "Barrier rows: braking").

Backing off (``clearance_d_min``, with the yield). A vessel pressed against a neighbour that
sits on its way (most often one parked at its goal) cannot go round it at that distance: any
sideways speed grows its braking envelope faster than the gap, so the rows hold it at rest
(random drillship encounters: a vessel 2.61 m from a parked one, d_min 2.5 m, for 260 s).
Within ``clearance_d_min`` d_min of a neighbour ahead it is pushed away from it, by 2 yield
at d_min down to nothing at the clearance, so it settles at a distance from which the
starboard bias can take it round. Within the clearance the bias's own component towards such a
neighbour is taken out too, in proportion to the same closeness (all of it at d_min). Without
that, a neighbour parked on the starboard bow got the bias pressing the vessel into it: the
back-off balances the held PID, not the bias, so the vessel sat at 1.07 d_min, where its
braking envelope allows only a creep past (0.03-0.1 m/s; random milliAmpere encounters: 7 of 9
runs that did not arrive, one vessel each, 16 m from a parked neighbour with d_min 15 m).

Which way is ahead (``frame``). ``bow`` measures "ahead" and "starboard" from the hull's
heading, as above. ``goal`` measures them from the bearing to the vessel's own goal. A DP
vessel holds its start heading and moves sideways when pushed off its line; with ``bow`` its
"starboard" can then point straight away from its goal, so the bias and the goal-seeking PID
cancel and the vessel stops short (random drillship encounters: 15 m short, with 2.5 m d_min,
for the whole 500 s). With ``goal``, the bias always acts across the vessel's way to its goal.
It can still press a vessel into a neighbour on its starboard bow (the bias then has a
component towards it; a milliAmpere pair was held 15.7 m apart for 35 s). Pointing the bias
to starboard of the line of sight to the nearest neighbour instead was tried and arrived less
often (5 of 39 random milliAmpere runs short against 1), so it is not offered.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from . import kernels


class BiasFrame(enum.StrEnum):
    """What "ahead" and "starboard" are measured from (module docstring)."""

    BOW = "bow"  # the hull's heading
    GOAL = "goal"  # the bearing from the vessel to its own goal


@dataclass(frozen=True)
class DeadlockResolution:
    enabled: bool = True
    accel_m_s2: float = 0.05
    range_m: float = 60.0
    # with it, while the bias acts the PID's own acceleration demand is scaled down until its
    # component towards each neighbour ahead is at most yield_accel_m_s2 / weight (None: not held)
    yield_accel_m_s2: float | None = None
    frame: BiasFrame = BiasFrame.BOW
    # with yield_accel_m_s2: within clearance_d_min * d_min of a neighbour ahead the vessel
    # backs away from it, at up to 2 yield_accel_m_s2 at d_min (None: it does not; module docstring)
    clearance_d_min: float | None = None

    def __post_init__(self) -> None:
        if self.accel_m_s2 < 0 or self.range_m <= 0:
            raise ValueError("accel_m_s2 must be >= 0 and range_m > 0")
        if self.yield_accel_m_s2 is not None and not self.yield_accel_m_s2 > 0:
            raise ValueError("yield_accel_m_s2 must be > 0")
        if self.clearance_d_min is not None and not self.clearance_d_min > 1:
            raise ValueError("clearance_d_min must be > 1")
        if self.clearance_d_min is not None and self.yield_accel_m_s2 is None:
            raise ValueError("clearance_d_min needs yield_accel_m_s2")
        object.__setattr__(self, "frame", BiasFrame(self.frame))


def _none() -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    return np.zeros(2), 0.0, np.zeros((0, 2)), np.zeros(2)


def deadlock_terms(
    params: DeadlockResolution,
    d_min_m: float,
    own_pos: np.ndarray,
    course_rad: float,
    peers: np.ndarray,
    to_goal_m: float = math.inf,
) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """From the neighbours' rows (n, 4) and the course "ahead" is measured from (the heading,
    or the bearing to the goal: ``frame``, applied by the caller): the starboard bias (2,) in
    NED, its weight w in [0, 1], unit NED vectors (m, 2) to every neighbour
    ahead within range (the directions ``yield_accel_m_s2`` holds the PID back along), and the
    push (2,) away from those within ``clearance_d_min`` (zero without it)."""
    if not params.enabled or peers.shape[0] == 0 or params.accel_m_s2 == 0.0:
        return _none()
    clearance = 0.0 if params.clearance_d_min is None else params.clearance_d_min
    yield_accel = 0.0 if params.yield_accel_m_s2 is None else params.yield_accel_m_s2
    return kernels.deadlock_terms(
        params.accel_m_s2,
        params.range_m,
        d_min_m,
        clearance,
        yield_accel,
        float(own_pos[0]),
        float(own_pos[1]),
        math.cos(course_rad),
        math.sin(course_rad),
        np.asarray(peers, dtype=float),
        float(to_goal_m),
    )
