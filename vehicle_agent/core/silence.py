"""What a vessel does about neighbours it no longer hears (pure; docs/design.md "Silent peers").

A peer whose newest state is older than ``after_s`` is *lost*. From then on:

- its row is its last state carried forward at its last velocity (the peer table does that,
  ``PeerTable.carry_after_s``), and the vessel takes the whole of that pair: the peer is treated
  as one that avoids nobody (with braking rows: an evasion row, braking.py). A lost peer that
  keeps its velocity is then exactly where the row says;
- when a lost peer is within ``hold_range_m`` of the vessel (its carried-forward position or
  its last known one), the vessel *holds*: it runs its backup manoeuvre (brake along its
  velocity, braking.backup_force) until it is at rest, then keeps station where it stopped, its
  rows against every neighbour still on. A vessel at rest cannot close on anyone: a lost peer
  that still hears it and runs the same rule keeps the pair apart on its own, and one that
  brakes too stays inside its own braking envelope, apart from ours by the barrier's h >= 0;
- it goes on towards its goal when no lost peer is within range any more (heard again, or
  carried out of range), or after ``hold_max_s`` of holding: from there the guarantee against
  a lost peer that keeps moving and no longer hears it lapses, and the summary says so.

A vessel that hears none of its peers (deaf: every peer lost, e.g. its link to the router is
gone) follows the same rule, which is the point: two deaf vessels both brake.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

HOLD_RANGE_D_MIN = 6.0  # the default hold range, in d_min


@dataclass(frozen=True)
class SilencePolicy:
    """The silent-peer rule's settings (a scenario's ``[silence]`` table, an agent config's too)."""

    enabled: bool | None = None  # None: on with braking rows, off with the paper's and shared rows
    after_s: float = 1.0  # a peer unheard this long is lost (ten control periods at 10 Hz)
    hold_range_m: float | None = None  # a lost peer this close makes the vessel hold (None: 6 d_min)
    hold_max_s: float = 60.0  # the longest hold; the vessel then goes on, the guarantee lapsed

    def __post_init__(self) -> None:
        if not (math.isfinite(self.after_s) and self.after_s > 0):
            raise ValueError("silence after_s must be a positive number of seconds")
        if self.hold_range_m is not None and not (math.isfinite(self.hold_range_m) and self.hold_range_m >= 0):
            raise ValueError("silence hold_range_m must be >= 0")
        if not self.hold_max_s >= 0:
            raise ValueError("silence hold_max_s must be >= 0")

    def active(self, braking_rows: bool) -> bool:
        return braking_rows if self.enabled is None else bool(self.enabled)

    def range_m(self, d_min_m: float) -> float:
        return HOLD_RANGE_D_MIN * d_min_m if self.hold_range_m is None else self.hold_range_m


@dataclass(frozen=True)
class HoldState:
    """The rule's memory, part of the controller state: how long the vessel has held, where it
    came to rest (None while still braking), and whether the hold ran out in this loss."""

    ticks: int = 0  # control periods held so far (0: not holding)
    pose: np.ndarray | None = None
    expired: bool = False

    @property
    def holding(self) -> bool:
        return self.ticks > 0


NOT_HOLDING = HoldState()


def lost_peers(ages: np.ndarray | None, n: int, policy: SilencePolicy) -> np.ndarray:
    """(n,) bool: the peers unheard for longer than ``policy.after_s``."""
    if ages is None:
        return np.zeros(n, dtype=bool)
    return np.asarray(ages, dtype=float) > policy.after_s


def last_heard(rows: np.ndarray, ages: np.ndarray) -> np.ndarray:
    """(m, 2): where peers carried forward at their velocity (rows (m, 4), ``ages`` (m,)) were
    when they were last heard of."""
    return rows[:, :2] - rows[:, 2:4] * np.asarray(ages, dtype=float)[:, None]


def near_lost(own_pos: np.ndarray, peers: np.ndarray, ages: np.ndarray, lost: np.ndarray, range_m: float) -> bool:
    """Whether a lost peer is within ``range_m``: where it is carried to, or where it was last heard of."""
    if not lost.any():
        return False
    rows = peers[lost]
    here = np.hypot(rows[:, 0] - own_pos[0], rows[:, 1] - own_pos[1])
    last = last_heard(rows, np.asarray(ages, dtype=float)[lost])
    there = np.hypot(last[:, 0] - own_pos[0], last[:, 1] - own_pos[1])
    return bool((np.minimum(here, there) < range_m).any())


def next_hold(hold: HoldState, near: bool, any_lost: bool, period_s: float, policy: SilencePolicy) -> HoldState:
    """The hold for this tick from the last one: enter when a lost peer is near (unless a hold
    already ran out in this loss), leave when none is or after ``hold_max_s``."""
    if hold.holding:
        if not near:
            return NOT_HOLDING
        if hold.ticks * period_s >= policy.hold_max_s:
            return HoldState(expired=True)
        return HoldState(ticks=hold.ticks + 1, pose=hold.pose)
    if near and not hold.expired:
        return HoldState(ticks=1)
    if hold.expired and any_lost:
        return HoldState(expired=True)
    return NOT_HOLDING
