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
