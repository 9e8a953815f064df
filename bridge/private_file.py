"""Files only their owner may read: where keys and passwords live (signing keys, Zenoh credentials)."""

from __future__ import annotations

import os
import stat
from pathlib import Path


def write_private(path: str | Path, text: str, *, exclusive: bool = False) -> Path:
    """Write ``text`` to a file of mode 0600 (``exclusive``: fail if it exists rather than replace it)."""
    path = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_EXCL if exclusive else os.O_TRUNC)
    fd = os.open(path, flags, 0o600)
    with os.fdopen(fd, "w") as handle:
        handle.write(text)
    os.chmod(path, 0o600)  # an existing file keeps its old mode through O_TRUNC
    return path


def read_private(path: str | Path, what: str, error: type[Exception]) -> str:
    """The text of a private file, or ``error`` naming ``what`` and the reason it cannot be trusted."""
    path = Path(path)
    try:
        info = path.stat()
    except FileNotFoundError:
        raise error(f"{what} {path}: no such file") from None
    if not stat.S_ISREG(info.st_mode):
        raise error(f"{what} {path}: not a regular file")
    if info.st_mode & 0o077:
        raise error(f"{what} {path}: readable by others (mode {stat.S_IMODE(info.st_mode):04o}); chmod 600 {path}")
    if hasattr(os, "getuid") and info.st_uid != os.getuid():
        raise error(f"{what} {path}: owned by another user")
    return path.read_text()
