"""bridge.jsonio: orjson where it reads and writes the same JSON as the standard library."""

import json
import math
import random

import pytest

from bridge import jsonio


def _same(a, b) -> bool:
    """Equal values, floats to the bit (NaN equal to NaN, -0.0 not equal to 0.0)."""
    if isinstance(a, float) and isinstance(b, float):
        return math.copysign(1.0, a) == math.copysign(1.0, b) and (a == b or (math.isnan(a) and math.isnan(b)))
    if type(a) is not type(b):
        return False
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    return a == b


def _random_value(rng: random.Random, depth: int = 0):
    kind = rng.randrange(8 if depth < 3 else 5)
    if kind == 0:
        return rng.choice([0.0, -0.0, 1e-5, 1e16, 5e-324, 1.7976931348623157e308, 0.1 + 0.2, 2.0**-30])
    if kind == 1:
        return rng.uniform(-1e6, 1e6) * 10.0 ** rng.randrange(-20, 20)
    if kind == 2:
        return rng.choice([0, -1, 2**63 - 1, -(2**63), 2**64 - 1, 42])
    if kind == 3:
        return rng.choice(["", "text", "é ü", "tab\there", 'quote "x"', "\u2603", "\x00\x1f"])
    if kind == 4:
        return rng.choice([True, False, None])
    if kind in (5, 6):
        return [_random_value(rng, depth + 1) for _ in range(rng.randrange(5))]
    return {f"k{i}": _random_value(rng, depth + 1) for i in range(rng.randrange(5))}


def test_what_it_writes_reads_back_as_the_standard_librarys_json_does():
    rng = random.Random(7)
    for _ in range(2000):
        value = _random_value(rng)
        data = jsonio.dumps(value)
        assert isinstance(data, bytes)
        assert _same(json.loads(data), json.loads(json.dumps(value))), value
        assert _same(jsonio.loads(data), value)


def test_non_finite_floats_are_written_as_null_and_what_json_cannot_hold_is_refused():
    assert json.loads(jsonio.dumps({"h": [1.0, math.nan, math.inf, -math.inf]})) == {"h": [1.0, None, None, None]}
    for bad in (b"bytes", {1: "a key that is not text"}, 2**64, "\ud800"):
        with pytest.raises(TypeError):
            jsonio.dumps(bad)


@pytest.mark.parametrize(
    "payload",
    [
        b'{"t": 0.1, "h": [NaN, Infinity, -Infinity]}',  # Python's own tokens (an agent's diagnostics)
        b'{"n": 123456789012345678901234567890}',  # beyond 64 bits: orjson would make it a float
        b'{"n": -9999999999999999999, "m": 18446744073709551615}',
        b'{"s": "1234567890123456789012 in a string", "f": 0.30000000000000004}',
        b"[0.0031249999999999993, 1.2345678901234567890123e5, 12345678901234567890123.5, 1234567890123456789012e-3]",
        '{"t": 1.5, "s": "\u00e9"}'.encode("utf-16"),  # json.loads detects UTF-16 and UTF-32
        b'{"a": 1, "a": 2}',  # the last of a repeated key
        b"[" * 5000 + b"]" * 5000,  # deeper than orjson goes
        b'{"x": 1e400}',  # too large for a double: inf
        b"",
        b"{",
        b'{"t": 0.1,}',
        b"\xff\xfe\x00",
        b"nul",
        '{"t": 1.5}',  # text as well as bytes
        bytearray(b'{"t": 1.5}'),
    ],
)
def test_it_reads_exactly_what_the_standard_library_reads(payload):
    """What orjson reads differently (or not at all) goes to json.loads; the rest reads the same."""
    try:
        want = json.loads(payload)
    except (ValueError, RecursionError, UnicodeDecodeError) as exc:
        with pytest.raises(type(exc)):
            jsonio.loads(payload)
        return
    assert _same(jsonio.loads(payload), want)


def test_the_floats_python_writes_take_orjsons_path():
    """A float's long fraction is not taken for a long integer (which orjson could not hold)."""
    rng = random.Random(3)
    values = [rng.uniform(-1, 1) * 10.0 ** rng.randrange(-5, 17) for _ in range(500)] + [0.0031249999999999993]
    payload = json.dumps({"h": values, "i": [10**18 - 1, -(10**18) + 1]}).encode()
    assert not jsonio._long_integer(payload)
    assert jsonio._long_integer(b'{"n": 1000000000000000000000}')
    assert jsonio._long_integer(b"[-12345678901234567890]")
    assert jsonio._long_integer(b"[9223372036854775807]")  # 19 digits: json.loads, to be sure
