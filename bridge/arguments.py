"""argparse types that refuse what no option of this harness can mean: NaN, inf, negative
durations, ports and ids out of range. argparse turns the ValueError into ``error: argument
--x: invalid <name> value`` and exit status 2, with the message below in the help text."""

from __future__ import annotations

import argparse
import math


def _number(text: str, kind, what: str):
    try:
        value = kind(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not {what} (finite)")
    return value


def positive_float(text: str) -> float:
    value = _number(text, float, "a number")
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be > 0")
    return value


def non_negative_float(text: str) -> float:
    value = _number(text, float, "a number")
    if value < 0.0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be >= 0")
    return value


def int_in(low: int, high: int):
    """An integer in [low, high]."""

    def parse(text: str) -> int:
        value = _number(text, int, "an integer")
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{text!r}: must be {low}..{high}")
        return value

    parse.__name__ = f"integer {low}..{high}"
    return parse


vessel_id = int_in(0, 0xFFFF)  # VesselState carries a uint16
system_id = int_in(1, 255)  # MAVLink system ids
port = int_in(1, 65535)
count = int_in(1, 1_000_000)
seed = int_in(0, 2**63 - 1)
