"""Progress on stderr: a redrawn bar on a terminal, a plain line every 10 % elsewhere (CI)."""

from __future__ import annotations

import itertools
import sys
import time
from typing import TextIO


class Progress:
    """Callable with the completed fraction in [0, 1]."""

    def __init__(self, label: str, stream: TextIO | None = None, enabled: bool = True) -> None:
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last = -1
        self._start = time.monotonic()

    def __call__(self, fraction: float) -> None:
        if not self.enabled:
            return
        fraction = min(max(fraction, 0.0), 1.0)
        if self.tty:
            percent = int(fraction * 100)
            if percent != self._last:
                bar = "#" * (percent // 4) + "-" * (25 - percent // 4)
                self.stream.write(f"\r{self.label} [{bar}] {percent:3d}% {time.monotonic() - self._start:5.1f} s")
                if percent == 100:
                    self.stream.write("\n")
                self.stream.flush()
                self._last = percent
        else:
            decile = int(fraction * 10)
            if decile != self._last:
                self.stream.write(f"{self.label}: {decile * 10}% ({time.monotonic() - self._start:.1f} s)\n")
                self.stream.flush()
                self._last = decile


def hearing(rec: dict) -> str:
    """The live table's peers column for one diagnostics record."""
    lost = rec.get("lost") or []
    if not any(lost):
        return "-" if "lost" not in rec else "all heard"
    text = "deaf" if all(lost) else f"lost {sum(lost)}"
    return text + ", hold" if rec.get("holding") else text


class FleetStatus:
    """``fleet up``'s live table: per vessel, the latest time, position, nearest distance,
    QP status, what it hears (``deaf``: no peer; ``lost K``: K peers lost; ``hold``: braking or
    keeping station for a lost peer; vehicle_agent/core/silence.py) and diagnostics rate.
    Redrawn in place on a terminal (at most 4 times a second); elsewhere one plain block every 10 % of the run."""

    def __init__(self, steps: int, stream: TextIO | None = None, enabled: bool = True) -> None:
        self.steps = max(1, steps)
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last_draw = 0.0
        self._last_decile = -1
        self._lines = 0
        self._seen: dict[int, list[float]] = {}
        self._known: dict[int, int] = {}  # per vessel: how many records the last call saw
        self._newest: dict[int, int] = {}  # per vessel: its newest step

    def __call__(self, records: dict[int, dict[int, dict]]) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        for vid, r in records.items():
            n = len(r)
            hist = self._seen.setdefault(vid, [])
            hist.append((now, n))
            while len(hist) > 2 and now - hist[0][0] > 2.0:
                hist.pop(0)
            known = self._known.get(vid, 0)
            if n > known:
                # the steps added since the last call are the dict's last keys: its newest step
                # without going over every step of the run at every record (that was quadratic)
                added = max(itertools.islice(reversed(r), n - known))
                self._newest[vid] = max(self._newest.get(vid, -1), added)
            elif n < known:  # records taken away: look again at what is left
                self._newest[vid] = max(r) if r else -1
            self._known[vid] = n
        slowest = min(self._newest.get(vid, -1) if r else -1 for vid, r in records.items())
        decile = max(0, slowest) * 10 // self.steps
        if self.tty:
            if now - self._last_draw < 0.25:
                return
        elif decile == self._last_decile:
            return
        self._last_draw, self._last_decile = now, decile
        rows = self._rows(records)
        if self.tty and self._lines:
            self.stream.write(f"\x1b[{self._lines}F")
        header = (
            f"{'vessel':>6} {'t [s]':>8} {'north':>9} {'east':>9} {'nearest':>9} {'QP':>12} {'peers':>10} {'diag/s':>7}"
        )
        lines = [header, *rows]
        self.stream.write("\n".join(line + ("\x1b[K" if self.tty else "") for line in lines) + "\n")
        self.stream.flush()
        self._lines = len(lines)

    def _rows(self, records) -> list[str]:
        import math

        latest = {vid: r[self._newest[vid]] for vid, r in records.items() if r}
        rows = []
        for vid in sorted(records):
            rec = latest.get(vid)
            if rec is None:
                rows.append(f"{vid:>6} {'-':>8}")
                continue
            x = rec["x"]
            nearest = min(
                (math.hypot(x[0] - o["x"][0], x[1] - o["x"][1]) for v, o in latest.items() if v != vid),
                default=math.inf,
            )
            hist = self._seen.get(vid, [])
            rate = (
                (hist[-1][1] - hist[0][1]) / (hist[-1][0] - hist[0][0])
                if len(hist) > 1 and hist[-1][0] > hist[0][0]
                else 0.0
            )
            rows.append(
                f"{vid:>6} {rec['t']:8.1f} {x[0]:9.2f} {x[1]:9.2f} {nearest:9.2f} "
                f"{rec.get('status', 'done' if rec.get('done') else '-'):>12} {hearing(rec):>10} {rate:7.1f}"
            )
        return rows
