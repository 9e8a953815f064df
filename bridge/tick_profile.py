"""Where a process's CPU goes, part by part of its tick (opt-in, for the scale benchmark).

With ``CBF_FLEET_TICK_PROFILE=DIR`` in its environment, an agent or a hull times the parts of
its loop (decoding MAVLink, the controller, encoding diagnostics, each kind of Zenoh put, ...)
in CPU time of the thread that runs them, and writes ``DIR/<name>-<pid>.json`` when it ends:

    {"name", "pid", "ticks", "wall_s", "process_cpu_s", "main_cpu_s",
     "parts": {part: {"cpu_s", "calls", "thread": "main" | "other"}}}

Parts are exclusive: a put made inside ``mavlink out`` (the MAVLink tap of a sent frame) counts
to its own part, not to both. ``process_cpu_s`` includes every thread (Zenoh's runtime runs
its own); what the main thread spent outside any part is ``main_cpu_s`` less its parts.
``fleet bench scale --tick-profile`` sets the variable for its fleets and prints the table.
Without the variable, :meth:`TickProfile.part` returns one shared no-op context.
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
import time
from pathlib import Path

ENV = "CBF_FLEET_TICK_PROFILE"
_NOTHING = contextlib.nullcontext()


class _Part:
    __slots__ = ("name", "profile", "start")

    def __init__(self, profile: TickProfile, name: str) -> None:
        self.profile, self.name, self.start = profile, name, 0.0

    def __enter__(self) -> None:
        stack = self.profile._stack()
        now = time.thread_time()
        if stack:  # the enclosing part pauses while this one runs
            outer = stack[-1]
            self.profile._add(outer.name, now - outer.start, 0)
        self.start = now
        stack.append(self)

    def __exit__(self, *exc) -> None:
        stack = self.profile._stack()
        now = time.thread_time()
        stack.pop()
        self.profile._add(self.name, now - self.start, 1)
        if stack:
            stack[-1].start = now


class TickProfile:
    """CPU time per part of a process's loop; disabled (and free) unless ``directory`` or ``ENV`` is set."""

    def __init__(self, name: str, directory: str | os.PathLike | None = None) -> None:
        chosen = directory if directory is not None else os.environ.get(ENV) or None
        self.directory = None if chosen is None else Path(chosen)
        self.enabled = self.directory is not None
        self.name = name
        self.ticks = 0
        self.cpu: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self.threads: dict[str, str] = {}
        self._local = threading.local()
        self._main = threading.get_ident()
        self._lock = threading.Lock()
        self._wall0 = time.monotonic()
        self._process0 = time.process_time()
        self._main0 = time.thread_time()

    def part(self, name: str):
        """A context that times its block as ``name`` (a no-op when disabled)."""
        return _Part(self, name) if self.enabled else _NOTHING

    def tick(self) -> None:
        self.ticks += 1

    def _stack(self) -> list[_Part]:
        stack = getattr(self._local, "stack", None)
        if stack is None:
            stack = self._local.stack = []
        return stack

    def _add(self, name: str, seconds: float, calls: int) -> None:
        with self._lock:
            self.cpu[name] = self.cpu.get(name, 0.0) + seconds
            self.calls[name] = self.calls.get(name, 0) + calls
            if name not in self.threads:
                self.threads[name] = "main" if threading.get_ident() == self._main else "other"

    def report(self) -> dict:
        """What :meth:`write` writes (call it from the main thread: ``main_cpu_s`` is its CPU)."""
        with self._lock:
            parts = {
                n: {"cpu_s": self.cpu[n], "calls": self.calls[n], "thread": self.threads[n]} for n in sorted(self.cpu)
            }
        return {
            "name": self.name,
            "pid": os.getpid(),
            "ticks": self.ticks,
            "wall_s": time.monotonic() - self._wall0,
            "process_cpu_s": time.process_time() - self._process0,
            "main_cpu_s": time.thread_time() - self._main0,
            "parts": parts,
        }

    def write(self) -> Path | None:
        if not self.enabled:
            return None
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self.directory / f"{self.name}-{os.getpid()}.json"
        path.write_text(json.dumps(self.report(), indent=1))
        return path


def per_tick_table(reports: list[dict]) -> list[tuple[str, float, float]]:
    """(part, median CPU ms per tick over the processes, share of their process CPU) for one kind of
    process; with "rest of the main loop" (main thread outside every part) and "other threads"
    (Zenoh's runtime and whatever no part covers there), so that the parts add up to the process."""
    import statistics

    rows: dict[str, list[float]] = {}
    shares: dict[str, list[float]] = {}
    for r in reports:
        ticks = max(r["ticks"], 1)
        total = max(r["process_cpu_s"], 1e-12)
        main_parts = sum(p["cpu_s"] for p in r["parts"].values() if p["thread"] == "main")
        other_parts = sum(p["cpu_s"] for p in r["parts"].values() if p["thread"] != "main")
        values = {name: p["cpu_s"] for name, p in r["parts"].items()}
        values["rest of the main loop"] = max(r["main_cpu_s"] - main_parts, 0.0)
        values["other threads"] = max(r["process_cpu_s"] - r["main_cpu_s"] - other_parts, 0.0)
        values["whole process"] = r["process_cpu_s"]
        for name, seconds in values.items():
            rows.setdefault(name, []).append(1000.0 * seconds / ticks)
            shares.setdefault(name, []).append(seconds / total)
    order = sorted(rows, key=lambda n: (n == "whole process", -statistics.median(rows[n])))
    return [(n, statistics.median(rows[n]), statistics.median(shares[n])) for n in order]
