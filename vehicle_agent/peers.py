"""What a vessel believes about its neighbours (pure; the agent and the simulator share it).

The table keeps the newest VesselState delivered from each expected peer and turns it into
the peer rows of the barrier functions for the present time t:

- ``plain`` (the paper): the newest message as it is, as if it described now;
- ``extrapolate`` (the delay-aware barrier, docs/design.md "Delay and loss"): the message's
  position carried forward to t at its velocity (the paper's own eq. 18 assumption), with
  the message's age t - stamp returned so the barrier can widen d_min by a staleness margin.

A peer that goes quiet is never forgotten: after ``timeout_s`` of simulation time without a
newer message it is held as a stationary obstacle (velocity zero) where it was last
believed to be. With ``carry_after_s`` set (the silent-peer rule, core/silence.py), a peer
unheard for longer than that is instead carried forward from its newest state at that
state's velocity, for as long as it stays quiet, whatever the model. What is not accepted, with a counter for each:

- ``future``: a stamp more than ``future_tolerance_s`` ahead of the present (a lockstep peer
  may be one control period ahead, never more; a clock that is far ahead would pin the
  table to a state nobody is in);
- ``stale``: a stamp more than ``max_age_s`` behind the present (a far-past replay);
- ``older``: older than what is held (overtaken under reordering: normal, and ignored);
- ``repeat``: the same stamp and content under a newer seq: the peer said it again (an agent
  repeats its t_0 state until the fleet starts, so that late joiners hear it); harmless;
- ``duplicate``: the same stamp and content again under a seq that is not newer (a replay);
- ``conflict``: the same stamp with different content, i.e. two senders for one id; the
  first one is kept;
- an older stamp whose seq is small (< ``RESTART_SEQ``) and far below the held one (by more
  than ``RESTART_GAP``) is a restart: the peer started again, clock and all, and its stream
  is taken afresh (``restarts``). A message overtaken by a few periods, or a replayed old
  message with a large seq, stays ``older``. (A peer whose agent restarts while its hull
  runs on keeps stamping forward and needs no rule.)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from bridge.vessel_state import VesselState

PEER_MODELS = ("plain", "extrapolate")
RESTART_SEQ = 16
RESTART_GAP = 64  # a restart's seq is this far below the held one (reordering moves seq by a few)
PEER_TIMEOUT_S = 5.0  # the agent's --peer-timeout default


class Verdict(StrEnum):
    """What became of a peer state (the module docstring says when each applies)."""

    ACCEPTED = "accepted"
    FUTURE = "future"
    STALE = "stale"
    OLDER = "older"
    REPEAT = "repeat"
    DUPLICATE = "duplicate"
    CONFLICT = "conflict"
    RESTART = "restarts"


@dataclass
class PeerCounters:
    """One count per verdict (the field names are the verdicts' values, as the diagnostics carry them)."""

    accepted: int = 0
    future: int = 0
    stale: int = 0
    older: int = 0
    repeat: int = 0
    duplicate: int = 0
    conflict: int = 0
    restarts: int = 0

    def count(self, verdict: Verdict) -> None:
        name = _FIELD[verdict]
        setattr(self, name, getattr(self, name) + 1)


_FIELD = {v: v.value for v in Verdict}  # a StrEnum's .value is a property: looked up once here


@dataclass
class PeerTable:
    ids: tuple[int, ...]
    timeout_s: float = PEER_TIMEOUT_S
    model: str = "plain"
    future_tolerance_s: float = 1.0
    max_age_s: float = 60.0
    carry_after_s: float | None = None  # the silent-peer rule: lost peers carried at their velocity
    latest: dict[int, VesselState] = field(default_factory=dict)
    counters: PeerCounters = field(default_factory=PeerCounters)

    def __post_init__(self) -> None:
        self._screened: dict[int, VesselState] = {}
        if self.model not in PEER_MODELS:
            raise ValueError(f"peer model {self.model!r}: one of {PEER_MODELS}")

    def screen(self, state: VesselState, now_s: float | None) -> bool:
        """Before the link: drop (and count) future and far-past stamps, and a repeat of the
        stamp last screened for that peer (``duplicate`` if the same, ``conflict`` if not)."""
        return self.check(state, now_s) is Verdict.ACCEPTED

    def check(self, state: VesselState, now_s: float | None) -> Verdict:
        """:meth:`screen`, returning the verdict (ACCEPTED or the counter the message went to)."""
        verdict = self._judge_time(state, now_s)
        if verdict is None:
            last = self._screened.get(state.id)
            if last is not None and last.stamp_s == state.stamp_s:
                verdict = _same_stamp(last, state)
        if verdict is not None:
            self.counters.count(verdict)
            return verdict
        self._screened[state.id] = state
        return Verdict.ACCEPTED

    def add(self, state: VesselState, now_s: float | None = None) -> Verdict:
        """Take a delivered message; returns what became of it."""
        verdict = self._judge(state, now_s)
        if verdict in (Verdict.ACCEPTED, Verdict.RESTART):
            self.latest[state.id] = state
            self.counters.count(Verdict.ACCEPTED)
        if verdict is not Verdict.ACCEPTED:
            self.counters.count(verdict)
        return verdict

    def _judge_time(self, state: VesselState, now_s: float | None) -> Verdict | None:
        if now_s is not None:
            if state.stamp_s > now_s + self.future_tolerance_s:
                return Verdict.FUTURE
            if state.stamp_s < now_s - self.max_age_s:
                return Verdict.STALE
        return None

    def _judge(self, state: VesselState, now_s: float | None) -> Verdict:
        verdict = self._judge_time(state, now_s)
        if verdict is not None:
            return verdict
        old = self.latest.get(state.id)
        if old is None or state.stamp_s > old.stamp_s:
            return Verdict.ACCEPTED
        if state.stamp_s == old.stamp_s:
            return _same_stamp(old, state)
        if state.seq < RESTART_SEQ and old.seq - state.seq > RESTART_GAP:
            return Verdict.RESTART
        return Verdict.OLDER

    def snapshot(self, t_s: float) -> tuple[list[int], np.ndarray, np.ndarray]:
        """Peers heard of, their rows (n, 4) north/east/v_north/v_east for time t, and each one's age.

        The age is t - stamp of the newest message (negative if a peer's clock runs ahead).
        """
        ids, rows, ages = [], [], []
        for pid in self.ids:
            last = self.latest.get(pid)
            if last is None:
                continue  # never heard of: nothing to avoid yet
            age = t_s - last.stamp_s
            ids.append(pid)
            ages.append(age)
            row = last.as_peer_row()
            if self.carry_after_s is not None and age > self.carry_after_s:
                # lost (core/silence.py): where it is if it kept its velocity
                rows.append((row[0] + row[2] * age, row[1] + row[3] * age, row[2], row[3]))
                continue
            if self.model == "extrapolate":
                ahead = min(age, self.timeout_s)  # negative: carried back to t
                row = (row[0] + row[2] * ahead, row[1] + row[3] * ahead, row[2], row[3])
            if age > self.timeout_s:  # gone quiet: a stationary obstacle where it was last believed to be
                row = (row[0], row[1], 0.0, 0.0)
            rows.append(row)
        return ids, np.array(rows, dtype=float).reshape(-1, 4), np.array(ages, dtype=float)


def _same_stamp(held: VesselState, new: VesselState) -> Verdict:
    """A second state with the stamp of one already seen: said again, replayed, or a second sender."""
    if new.as_peer_row() != held.as_peer_row():
        return Verdict.CONFLICT
    return Verdict.REPEAT if new.seq > held.seq else Verdict.DUPLICATE
