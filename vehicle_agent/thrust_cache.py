"""The braking envelope's thrust LPs, solved once per machine rather than once per process.

``vehicle_agent.core.braking.worst_direction_thrust`` solves 72 small LPs with scipy's
``linprog``; with the import of ``scipy.optimize`` that takes about half a second, and every
agent paid it at start, four or more at once on two cores, after the launcher had paid it
already. The result depends only on the model's thrust set and on the LP code, so this module
keeps it in a file, as numba keeps the compiled kernels: the key is a digest of the inputs, the
source of the function that solves the LPs, and the versions of scipy and numpy; the value is
the float itself, written as ``float.hex`` so that it reads back to the bit.

The core stays free of I/O: this edge reads the file and hands the value to the core
(``braking.remember_worst_direction_thrust``). A missing, unreadable or foreign file means the
LPs are solved as before and the file is written again; nothing here can stop a vessel.
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import scipy

from vessel_models.model import VesselModel

from .core import braking

ENV_DIR = "CBF_FLEET_CACHE_DIR"  # where the file goes, if set; otherwise beside numba's cache


def cache_dir() -> Path:
    configured = os.environ.get(ENV_DIR)
    return Path(configured) if configured else Path(braking.__file__).parent / "__pycache__"


def _digest(key: tuple) -> str:
    source = inspect.getsource(braking._worst_direction_thrust)
    text = json.dumps([repr(key), source, scipy.__version__, np.__version__])
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def recall_worst_direction_thrust(model: VesselModel) -> float:
    """``braking.worst_direction_thrust(model)``, from the file if an earlier process wrote it
    for the same inputs and code; otherwise solved here and written for the next one."""
    key = braking.worst_direction_thrust_key(model)
    digest = _digest(key)
    path = cache_dir() / f"worst-direction-thrust-{digest}.json"
    try:
        stored = json.loads(path.read_text())
        if stored.get("digest") == digest and stored.get("key") == repr(key):
            value = float.fromhex(stored["value"])
            braking.remember_worst_direction_thrust(key, value)
            return value
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        pass  # not there yet, or not ours: solve it
    value = braking.worst_direction_thrust(model)
    _write(path, {"digest": digest, "key": repr(key), "value": value.hex(), "decimal": repr(value)})
    return value


def _write(path: Path, content: dict) -> None:
    """Write whole or not at all (a reader never sees half a file); a read-only place is fine."""
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(content, f)
        os.replace(tmp, path)
    except OSError:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
