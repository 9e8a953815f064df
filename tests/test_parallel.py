"""The study pool: results as they finish, and no worker outlives a study killed outright."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from fleet.studies.parallel import run_parallel

pytestmark = pytest.mark.process


def _square(x: int) -> int:
    return x * x


def test_results_of_every_item():
    assert sorted(run_parallel(_square, range(6), jobs=2)) == [0, 1, 4, 9, 16, 25]


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is gone for our purposes
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_workers_end_with_a_killed_study(tmp_path):
    script = tmp_path / "study.py"
    script.write_text(
        textwrap.dedent(
            """
            import time
            from fleet.studies.parallel import run_parallel

            if __name__ == "__main__":
                for _ in run_parallel(time.sleep, [60.0] * 4, jobs=2):
                    pass
            """
        )
    )
    study = subprocess.Popen([sys.executable, str(script)], cwd=os.getcwd())
    try:
        deadline = time.monotonic() + 60
        workers: list[int] = []
        while time.monotonic() < deadline:
            workers = [p for p in _children(study.pid) if "spawn_main" in open(f"/proc/{p}/cmdline").read()]
            if len(workers) == 2:
                break
            time.sleep(0.05)
        assert len(workers) == 2, "the pool did not start its two workers"
        os.kill(study.pid, signal.SIGKILL)
        study.wait(timeout=10)
        deadline = time.monotonic() + 20
        while any(_alive(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [p for p in workers if _alive(p)], "workers outlived the study"
    finally:
        if study.poll() is None:
            study.kill()
            study.wait()
