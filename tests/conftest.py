"""Shared fixtures: full-length scenario runs are cached per session (each takes seconds)."""

from __future__ import annotations

import functools

import pytest

from fleet.options import RunOptions
from fleet.results.metrics import summarize
from fleet.scenario import load_scenario
from fleet.sim import simulate


@functools.cache
def cached_run(scenario: str, options: RunOptions):
    result = simulate(load_scenario(scenario), options)
    return result, summarize(result)


@pytest.fixture(scope="session")
def run_case():
    return cached_run


# --- lanes -------------------------------------------------------------------------------
# ``process``: the test starts a process (a fleet, a hull, a router, a worker pool, a python -c);
# ``slow``: it runs a full-length scenario. ``make check`` runs neither. A test that starts a
# process without saying so fails here, so the fast lane cannot drift into spawning.
# ``serial``: a process test that make test runs alone, after the others (which run on both
# cores): a realtime fleet's deadlines and latencies, a wall-clock bound, datagrams the kernel may
# drop under load. A lockstep fleet computes the same bits at any load, so it is not serial.


def pytest_configure(config):
    # The first import of matplotlib on a machine lists its fonts by running fc-list. On a fresh
    # machine, whichever test imported it first did that, and one that may not start processes
    # failed (it happened: the paper-run tests, from a new home directory). Every worker makes
    # the list here, before any test, and reads the cached one from then on.
    import matplotlib.font_manager  # noqa: F401


def pytest_collection_modifyitems(config, items):
    stray = [i.nodeid for i in items if i.get_closest_marker("serial") and not i.get_closest_marker("process")]
    if stray:
        raise pytest.UsageError("marked serial but not process (serial is a kind of process test): " + ", ".join(stray))


def _refuse_to_spawn(*args, **kwargs):
    raise RuntimeError("this test starts a process: mark it @pytest.mark.process (see tests/conftest.py)")


@pytest.fixture(autouse=True)
def _processes_only_where_marked(request, monkeypatch):
    if request.node.get_closest_marker("process") is None:
        import multiprocessing.process
        import subprocess

        monkeypatch.setattr(subprocess.Popen, "__init__", _refuse_to_spawn)
        monkeypatch.setattr(multiprocessing.process.BaseProcess, "start", _refuse_to_spawn)
