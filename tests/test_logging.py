"""Processes log through the standard logging module: refusals rate-limited per kind, plain or JSON lines."""

from __future__ import annotations

import json
import logging

from bridge.process import JsonLines, RateLimitedLog, RateLimitFilter, rate_limited_logger


def test_a_refusal_of_one_kind_passes_once_per_interval_and_other_kinds_pass_too(caplog):
    refuse = RateLimitedLog("test.refusals", "hull-sitl 1", interval_s=60.0)
    with caplog.at_level(logging.WARNING, logger="test.refusals"):
        for _ in range(5):
            refuse("garbage", "a datagram that is not MAVLink")
        refuse("future", "a command stamped ahead")
    lines = [r.getMessage() for r in caplog.records]
    assert lines == [
        "hull-sitl 1: a datagram that is not MAVLink (rejected as garbage; for 60 s more, only counted)",
        "hull-sitl 1: a command stamped ahead (rejected as future; for 60 s more, only counted)",
    ]
    assert caplog.records[0].kind == "garbage"


def test_records_without_a_kind_are_never_limited(caplog):
    logger = rate_limited_logger("test.plain")
    with caplog.at_level(logging.INFO, logger="test.plain"):
        for i in range(3):
            logger.info("line %d", i)
    assert [r.getMessage() for r in caplog.records] == ["line 0", "line 1", "line 2"]
    assert sum(isinstance(f, RateLimitFilter) for f in rate_limited_logger("test.plain").filters) == 1


def test_json_lines_carry_level_logger_message_and_kind():
    record = logging.LogRecord("vehicle_agent", logging.WARNING, __file__, 1, "peer %d: %s", (2, "stale"), None)
    record.kind = "stale"
    line = json.loads(JsonLines().format(record))
    assert line["level"] == "warning" and line["logger"] == "vehicle_agent"
    assert line["message"] == "peer 2: stale" and line["kind"] == "stale" and line["time"] > 0


def test_a_function_can_stand_in_for_a_logger():
    lines: list[str] = []
    refuse = RateLimitedLog(lines.append, "test", interval_s=60.0)
    refuse("k", "one")
    refuse("k", "two")
    assert lines == ["test: one (rejected as k; for 60 s more, only counted)"]


def test_the_stop_flag_takes_signals_one_inside_another():
    """SIGTERM and SIGINT set the flag; a signal that arrives while the handler runs (the kernel's
    parent-death SIGTERM and a process-group SIGTERM at once) runs the handler again on the same
    thread, which must not wait for anything (threading.Event.set takes a lock, and an agent hung
    there for good)."""
    import os
    import signal

    from bridge.process import StopFlag, stop_flag

    previous = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        flag = stop_flag()
        handler = signal.getsignal(signal.SIGTERM)
        calls = []

        def set_and_be_interrupted():
            calls.append(1)
            StopFlag.set(flag)
            if len(calls) == 1:
                handler(signal.SIGTERM, None)  # a second signal lands inside the first handler

        flag.set = set_and_be_interrupted
        handler(signal.SIGTERM, None)
        assert flag.is_set() and len(calls) == 2
        flag = stop_flag()  # and real signals, one straight after the other
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGTERM)
        assert flag.is_set()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
