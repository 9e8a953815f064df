"""What every process of the fleet does alike: stop cleanly on SIGTERM and SIGINT, log refusals sparingly."""

from __future__ import annotations

import ctypes
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable

PR_SET_PDEATHSIG = 1  # linux/prctl.h


def stop_flag() -> threading.Event:
    """An event that SIGTERM and SIGINT set; event loops poll ``is_set()``."""
    flag = threading.Event()

    def on_signal(signum, frame):
        flag.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    return flag


def orphan_check(enabled: bool) -> Callable[[], bool]:
    """A function that is True once the process that started us has gone (we were re-parented).

    ``fleet up`` starts its children with this on, so a launcher killed outright (SIGKILL, a
    crash) cannot leave hulls and agents running; processes started by hand keep their own life.
    Where Linux offers it, the kernel also sends SIGTERM when the parent dies
    (``PR_SET_PDEATHSIG``), which the stop flag turns into a clean shutdown at once; the poll
    of the parent's pid stays as the fallback everywhere else.
    """
    if not enabled:
        return lambda: False
    parent = os.getppid()
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        except (OSError, AttributeError):
            pass  # no prctl here: the poll below is all there is
        if os.getppid() != parent:  # the parent died before the request took effect
            os.kill(os.getpid(), signal.SIGTERM)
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
