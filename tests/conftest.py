"""Shared fixtures: full-length scenario runs are cached per session (each takes seconds)."""

from __future__ import annotations

import functools

import pytest

from fleet.metrics import summarize
from fleet.scenario import load_scenario
from fleet.sim import RunOptions, simulate


@functools.cache
def cached_run(scenario: str, options: RunOptions):
    result = simulate(load_scenario(scenario), options)
    return result, summarize(result)


@pytest.fixture(scope="session")
def run_case():
    return cached_run
