"""JSON on the hot paths, by orjson: an agent's diagnostics, the recorder, ``fleet up``'s collector
and the Foxglove channels.

orjson parses and writes JSON several times faster than the standard library: a hull report's
two MAVLink messages in 11 us instead of 74, a diagnostics record parsed in 8 us instead of 46
(docs/results.md). What it reads and writes is the same JSON, with two differences that these
functions hide or that the callers want:

- :func:`loads` reads exactly what ``json.loads`` reads. orjson refuses Python's ``NaN`` and
  ``Infinity`` tokens (an agent's diagnostics may hold them), numbers too large for a double,
  text that is not UTF-8 and nesting deeper than 1024; all of those go to ``json.loads``, which
  then decides as it always did. orjson would read an integer beyond 64 bits as a float, so a
  payload with an integer of 19 digits or more goes there as well.
- :func:`dumps` writes compact JSON (no spaces) and non-finite floats as null, which is what a
  recording's JSON channels need (JSON has no NaN). Floats are written as their shortest
  round-trip form, so they read back to the same doubles as ``json.dumps``'s would.

An agent's diagnostics carry a NaN as NaN to ``fleet up``, which would read null as something
else: a record with a NaN (or a None) in it is written by ``json.dumps`` (bridge.diagnostics).
"""

from __future__ import annotations

import json
from typing import Any

import orjson

# An integer of 19 digits or more, which orjson might not hold (it holds -2**63 .. 2**64 - 1):
# with every digit made "d", the point kept and every other byte made a space, a run of 19 "d"
# after a space or at the start. The digits of a float's fraction follow its point
# (0.0031249999999999993 has 19) and do not count; Python writes no float with 19 digits before
# its point. A table and a substring search: a regular expression took longer than json.loads.
_CLASSES = bytes(ord("d") if 0x30 <= b <= 0x39 else ord(".") if b == 0x2E else ord(" ") for b in range(256))
_RUN = b"d" * 19


def _long_integer(payload: bytes) -> bool:
    classes = payload.translate(_CLASSES)
    return b" " + _RUN in classes or classes.startswith(_RUN)


def loads(payload: bytes | str) -> Any:
    """``json.loads(payload)``, by orjson whenever orjson reads it the same (bytes only)."""
    if type(payload) is not bytes or _long_integer(payload):
        return json.loads(payload)
    try:
        return orjson.loads(payload)
    except orjson.JSONDecodeError:
        return json.loads(payload)


def dumps(value: Any) -> bytes:
    """Compact JSON of numbers, strings, bools, None, lists and dicts with string keys; NaN and
    the infinities as null. Raises TypeError on anything else (bytes, integers beyond 64 bits,
    keys that are not strings, text that is not valid Unicode)."""
    return orjson.dumps(value)  # orjson.JSONEncodeError is a TypeError
