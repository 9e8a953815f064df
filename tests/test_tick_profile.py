"""The per-part CPU profile of a process's loop (bridge.tick_profile)."""

from __future__ import annotations

import json
import threading
import time

import pytest

from bridge.tick_profile import ENV, TickProfile, per_tick_table


def _burn(seconds: float) -> None:
    end = time.thread_time() + seconds
    while time.thread_time() < end:
        pass


def test_without_the_variable_a_part_is_a_shared_no_op(monkeypatch):
    monkeypatch.delenv(ENV, raising=False)
    profile = TickProfile("agent-1")
    assert not profile.enabled and profile.part("a") is profile.part("b")
    with profile.part("controller"):
        pass
    assert profile.cpu == {} and profile.write() is None


def test_nested_parts_are_exclusive_and_the_report_adds_up(tmp_path, monkeypatch):
    monkeypatch.setenv(ENV, str(tmp_path))
    profile = TickProfile("agent-7")
    with profile.part("MAVLink out"):
        _burn(0.02)
        with profile.part("put MAVLink taps"):
            _burn(0.03)
        _burn(0.01)
    worker = threading.Thread(target=lambda: [profile.part("peer callback").__enter__(), _burn(0.01)])
    worker.start()
    worker.join()
    for _ in range(4):
        profile.tick()
    path = profile.write()
    report = json.loads(path.read_text())
    parts = report["parts"]
    assert parts["MAVLink out"]["cpu_s"] == pytest.approx(0.03, abs=0.01)
    assert parts["put MAVLink taps"]["cpu_s"] == pytest.approx(0.03, abs=0.01)
    assert parts["MAVLink out"]["calls"] == 1 and parts["MAVLink out"]["thread"] == "main"
    assert report["ticks"] == 4 and path.name == f"agent-7-{report['pid']}.json"
    table = {name: ms for name, ms, _ in per_tick_table([report])}
    # the rows add up to the whole process (the unfinished callback part on its thread is "other threads")
    rest = sum(ms for name, ms in table.items() if name != "whole process")
    assert rest == pytest.approx(table["whole process"], rel=0.05)
    assert table["put MAVLink taps"] == pytest.approx(7.5, abs=2.5)  # 30 ms over 4 ticks
