"""What every process of the fleet does alike: stop cleanly on SIGTERM and SIGINT, go when its
parent goes, and log through ``logging``, refusals at most once per kind every 10 s."""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Callable

PR_SET_PDEATHSIG = 1  # linux/prctl.h


class StopFlag:
    """What a process's event loop polls to know it should stop: ``set()`` and ``is_set()``, as a
    ``threading.Event`` has them, but safe to set from a signal handler.

    ``threading.Event.set`` takes a lock. A second signal that arrives while the first handler is
    inside it (SIGTERM from the kernel when the parent dies, and another from whoever stops the
    process group) runs the handler again on the same thread, which then waits for the lock it
    holds itself for ever: a fresh-clone test found an orphaned agent hung that way. Setting an
    attribute takes no lock.
    """

    def __init__(self) -> None:
        self._set = False

    def set(self) -> None:
        self._set = True

    def is_set(self) -> bool:
        return self._set


def stop_flag() -> StopFlag:
    """A flag that SIGTERM and SIGINT set; event loops poll ``is_set()``."""
    flag = StopFlag()

    def on_signal(signum, frame):
        flag.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    return flag


def orphan_check(enabled: bool | int | None, parent: int | None = None) -> Callable[[], bool]:
    """A function that is True once the process that started us has gone (we were re-parented).

    ``fleet up`` starts its children with this on, so a launcher killed outright (SIGKILL, a
    crash) cannot leave hulls and agents running; processes started by hand keep their own life.
    Where Linux offers it, the kernel also sends SIGTERM when the parent dies
    (``PR_SET_PDEATHSIG``), which the stop flag turns into a clean shutdown at once; the poll
    of the parent's pid stays as the fallback everywhere else. ``parent``: the pid the caller
    knows started us (a worker pool passes it), which also catches a parent that died before
    this call; None: whoever is our parent now. ``enabled`` may be the value of
    ``--exit-with-parent [PID]`` itself: None is off, 0 on, a PID on with that parent.
    """
    if enabled is None or enabled is False:
        return lambda: False
    if parent is None and enabled is not True and int(enabled) > 0:
        parent = int(enabled)
    parent = os.getppid() if parent is None else parent
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        except (OSError, AttributeError):
            pass  # no prctl here: the poll below is all there is
        if os.getppid() != parent:  # the parent died before the request took effect
            os.kill(os.getpid(), signal.SIGTERM)
    return lambda: os.getppid() != parent


LOG_INTERVAL_S = 10.0


class RateLimitFilter(logging.Filter):
    """Lets a record that carries a ``kind`` (``extra={"kind": ...}``) through at most once per
    logger and kind every ``interval_s`` seconds; the others are dropped here and only counted by
    whoever logged them. Records without a kind pass untouched."""

    def __init__(self, interval_s: float = LOG_INTERVAL_S) -> None:
        super().__init__()
        self.interval_s = interval_s
        self._last: dict[tuple[str, str], float] = {}

    def filter(self, record: logging.LogRecord) -> bool:
        kind = getattr(record, "kind", None)
        if kind is None:
            return True
        now = time.monotonic()
        key = (record.name, kind)
        if now - self._last.get(key, -math.inf) < self.interval_s:
            return False
        self._last[key] = now
        record.msg = f"{record.msg} (rejected as {kind}; for {self.interval_s:g} s more, only counted)"
        return True


def rate_limited_logger(name: str, interval_s: float = LOG_INTERVAL_S) -> logging.Logger:
    """``logging.getLogger(name)`` with a :class:`RateLimitFilter` on it (added once)."""
    logger = logging.getLogger(name)
    if not any(isinstance(f, RateLimitFilter) for f in logger.filters):
        logger.addFilter(RateLimitFilter(interval_s))
    return logger


class RateLimitedLog:
    """``refuse(kind, line)``: a warning on a rate-limited logger, ``prefix: line``, tagged with ``kind``.

    ``log`` is a logger name (the usual way: route, silence or raise it with ``logging``) or, for
    tests, a function taking the finished line.
    """

    def __init__(self, log: str | Callable[[str], None], prefix: str, interval_s: float = LOG_INTERVAL_S) -> None:
        if isinstance(log, str):
            self.logger = rate_limited_logger(log, interval_s)
        else:
            self.logger = logging.getLogger(f"{__name__}.{id(self)}")
            self.logger.propagate = False
            self.logger.addFilter(RateLimitFilter(interval_s))
            handler = logging.Handler()
            handler.emit = lambda record: log(record.getMessage())
            self.logger.addHandler(handler)
        self.prefix = prefix

    def __call__(self, kind: str, line: str) -> None:
        self.logger.warning("%s: %s", self.prefix, line, extra={"kind": kind})


class JsonLines(logging.Formatter):
    """One JSON object per record: time (unix s), level, logger, message, and the kind if any."""

    def format(self, record: logging.LogRecord) -> str:
        out = {"time": record.created, "level": record.levelname.lower(), "logger": record.name}
        out["message"] = record.getMessage()
        if hasattr(record, "kind"):
            out["kind"] = record.kind
        return json.dumps(out)


def setup_logging(level: str = "info", json_lines: bool = False) -> None:
    """A process's logging: records at ``level`` and above to stderr, as plain lines or JSON lines."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonLines() if json_lines else logging.Formatter("%(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())


_WATCHED: list = []


def exit_watchdog(orphaned: Callable[[], bool], grace_s: float, name: str) -> None:
    """End the process for sure once it has been told to stop (SIGTERM, SIGINT) or its parent has
    gone, if it has not ended by itself ``grace_s`` later.

    The stop flag's handler is Python: it runs only when the main thread is back in the
    interpreter. A main thread stuck in native code (a Zenoh session that never finishes opening
    or closing; a fresh-clone test once found a router so, orphaned, in an untimed futex wait)
    never gets there and never exits. This thread does not depend on it: the signal reaches it
    through ``signal.set_wakeup_fd``, which the C-level handler writes to at once, and it polls
    the parent itself. Call it from the main thread, after the signal handlers are installed.
    """
    import select
    import socket
    import threading

    reader, writer = socket.socketpair()
    reader.setblocking(False)
    writer.setblocking(False)
    signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
    _WATCHED.append((reader, writer))  # the sockets live as long as the process (a closed fd would take the wakeup)

    def watch() -> None:
        while True:
            ready, _, _ = select.select([reader], [], [], 0.5)
            told = False
            if ready:
                try:
                    told = any(b in (signal.SIGTERM, signal.SIGINT) for b in reader.recv(64))
                except BlockingIOError:
                    pass
            if told or orphaned():
                break
        time.sleep(grace_s)
        logging.getLogger(__name__).error("%s: still running %g s after being told to stop; exiting now", name, grace_s)
        logging.shutdown()
        os._exit(3)

    threading.Thread(target=watch, name="exit-watchdog", daemon=True).start()


PROFILE_ENV = "CBF_FLEET_PROFILE_DIR"


@contextlib.contextmanager
def profiled(name: str):
    """With ``CBF_FLEET_PROFILE_DIR`` set, profile the block (cProfile) and write
    ``<dir>/<name>-<pid>.prof`` when it ends; otherwise nothing. For finding what a process's
    ticks cost (``python -m pstats FILE``), e.g. every agent of a ``fleet up`` run:
    ``CBF_FLEET_PROFILE_DIR=/tmp/prof fleet up ...``."""
    directory = os.environ.get(PROFILE_ENV)
    if not directory:
        yield
        return
    import cProfile

    profile = cProfile.Profile()
    profile.enable()
    try:
        yield
    finally:
        profile.disable()
        os.makedirs(directory, exist_ok=True)
        profile.dump_stats(os.path.join(directory, f"{name}-{os.getpid()}.prof"))
