"""What every process of the fleet does alike: stop cleanly on SIGTERM and SIGINT, log refusals sparingly."""

from __future__ import annotations

import math
import signal
import time
from collections.abc import Callable


def stop_flag() -> list[bool]:
    """A one-element flag that SIGTERM and SIGINT set; event loops poll ``flag[0]``."""
    flag = [False]

    def on_signal(signum, frame):
        flag[0] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    return flag


def orphan_check(enabled: bool):
    """A function that is True once the process that started us has gone (we were re-parented).

    ``fleet up`` starts its children with this on, so a launcher killed outright (SIGKILL, a
    crash) cannot leave hulls and agents running; processes started by hand keep their own life.
    """
    import os

    parent = os.getppid()
    if not enabled:
        return lambda: False
    return lambda: os.getppid() != parent


LOG_INTERVAL_S = 10.0


class RateLimitedLog:
    """One line per kind every ``interval_s`` seconds; the rest only counted (by the caller)."""

    def __init__(self, log: Callable[[str], None], prefix: str, interval_s: float = LOG_INTERVAL_S) -> None:
        self.log = log
        self.prefix = prefix
        self.interval_s = interval_s
        self._last: dict[str, float] = {}

    def __call__(self, kind: str, line: str) -> None:
        now = time.monotonic()
        if now - self._last.get(kind, -math.inf) >= self.interval_s:
            self._last[kind] = now
            self.log(f"{self.prefix}: {line} (rejected as {kind}; for {self.interval_s:g} s more, only counted)")
