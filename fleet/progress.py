"""Progress on stderr: a redrawn bar on a terminal, a plain line every 10 % elsewhere (CI)."""

from __future__ import annotations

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
