"""Studies on Dask as a user runs them on several hosts: a scheduler and two workers started as
their own processes (on loopback), ``fleet evaluate --scheduler``, a worker killed mid-study,
and ``--resume`` after Ctrl-C. Every process started here is accounted for at the end."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import BIN, leftovers

from fleet.launch.launcher import free_port, wait_for_tcp

pytestmark = [pytest.mark.process, pytest.mark.cluster]

# six runs of the library's defaults: six random encounters of 4-8 milliAmperes, braking rows
STUDY = ["--vessel", "milliampere", "--random", "6", "--no-library", "--barrier-rows", "braking",
         "--deadlock-resolution", "on"]  # fmt: skip
RUNS = 6


def _evaluate(out: Path, *extra: str, **popen) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "fleet.cli", "evaluate", *STUDY, "--out", str(out), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **popen,
    )


def _finished(proc: subprocess.Popen, timeout: float = 300) -> tuple[str, str]:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err[-3000:]
    return out, err


def _per_run(out: Path) -> list[str]:
    return (out / "evaluate.csv").read_text().splitlines()


class _Cluster:
    """``dask scheduler`` and two ``dask worker`` processes, each in its own session."""

    def __init__(self, tmp_path: Path) -> None:
        port = free_port()
        self.address = f"tcp://127.0.0.1:{port}"
        dask = str(BIN / "dask")
        logs = tmp_path / "dask-logs"
        logs.mkdir()
        scheduler = [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard",
                     "--pid-file", str(tmp_path / "scheduler.pid")]  # fmt: skip
        self.procs = [self._start(scheduler, logs / "scheduler.log", tmp_path)]
        wait_for_tcp(port, time.monotonic() + 60)
        for name in ("w1", "w2"):
            command = [dask, "worker", self.address, "--name", name, "--nworkers", "1", "--nthreads", "1",
                       "--no-dashboard", "--host", "127.0.0.1", "--local-directory", str(tmp_path / name)]  # fmt: skip
            self.procs.append(self._start(command, logs / f"{name}.log", tmp_path))
        from dask.distributed import Client

        with Client(self.address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)

    @staticmethod
    def _start(command, log: Path, cwd: Path) -> subprocess.Popen:
        with log.open("w") as handle:
            return subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT, cwd=cwd, start_new_session=True)

    def kill(self, index: int) -> None:
        os.killpg(self.procs[index].pid, signal.SIGKILL)
        self.procs[index].wait()

    def close(self) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in self.procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


def test_a_study_on_a_dask_cluster_gives_the_local_results_and_survives_a_dead_worker(tmp_path):
    local = tmp_path / "local"
    _finished(_evaluate(local, "--jobs", "2"))
    cluster = _Cluster(tmp_path)
    try:
        remote = tmp_path / "remote"
        proc = _evaluate(remote, "--scheduler", cluster.address)
        # kill worker 1 as soon as the first run has come back: what it held is run again elsewhere
        seen = []
        for line in proc.stderr:
            seen.append(line)
            if line.startswith("[  1/"):
                cluster.kill(1)
                break
        _out, err = proc.communicate(timeout=300)
        err = "".join(seen) + err
        assert proc.returncode == 0, err[-3000:]
        assert f"{RUNS} runs on the Dask cluster at {cluster.address}" in err
        assert f"[  {RUNS}/{RUNS}]" in err and "FAILED" not in err
        assert _per_run(remote) == _per_run(local)  # every run's summary, to the last digit
        assert (remote / "evaluate_summary.csv").read_text() == (local / "evaluate_summary.csv").read_text()
    finally:
        cluster.close()
    assert leftovers(str(tmp_path)) == []


def test_resume_after_ctrl_c_runs_only_what_was_missing(tmp_path):
    out = tmp_path / "study"
    proc = _evaluate(out, "--jobs", "2", start_new_session=True)
    done = 0
    for line in proc.stderr:
        done += line.startswith("[")
        if done == 2:
            os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C at the terminal reaches the whole group
            break
    proc.communicate(timeout=120)
    assert proc.returncode != 0
    stored = len(list((out / "runs").glob("*.pkl")))
    assert 2 <= stored < RUNS, stored
    _, err = _finished(_evaluate(out, "--jobs", "2", "--resume"))
    progress = [line for line in err.splitlines() if line.startswith("[")]
    assert f"{stored} of {RUNS} runs taken from" in err and len(progress) == RUNS
    assert sum("(stored)" in line for line in progress) == stored  # the rest, and only the rest, ran
    assert len(list((out / "runs").glob("*.pkl"))) == RUNS and len(_per_run(out)) == RUNS + 1
    assert leftovers(str(tmp_path)) == []
