"""The control core imports no transport, logging or plotting library (pure core, thin edges)."""

from __future__ import annotations

import subprocess
import sys

FORBIDDEN = ("zenoh", "pymavlink", "mcap", "rerun", "matplotlib", "fleet", "bridge", "recordings")


def test_core_imports_nothing_with_io():
    code = (
        "import sys\n"
        "import vehicle_agent.core, vehicle_agent.core.allocation, vehicle_agent.core.controller\n"
        f"bad = [m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r}]\n"
        "print(','.join(sorted(bad)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == ""
