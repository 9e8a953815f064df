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
import re
from typing import Any

import orjson

# An integer of 19 digits or more, which orjson might not hold (it holds -2**63 .. 2**64 - 1): a
# run of digits neither after a digit or a point nor before one, an exponent or a point. (The
# digits of a float's fraction follow its point: 0.0031249999999999993 has 19.)
_INTEGER = r"(?<![0-9.])[0-9]{19,}(?![0-9.eE])"
_LONG_DIGITS = {bytes: re.compile(_INTEGER.encode()), str: re.compile(_INTEGER)}


def loads(payload: bytes | str) -> Any:
    """``json.loads(payload)``, by orjson whenever orjson reads it the same."""
    long_digits = _LONG_DIGITS.get(type(payload))
    if long_digits is None or long_digits.search(payload):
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
