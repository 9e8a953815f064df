"""What every process of the fleet does alike: stop cleanly on SIGTERM and SIGINT."""

from __future__ import annotations

import signal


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
