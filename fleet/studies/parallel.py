"""Batch runs over the cores: a spawn pool (zenoh and OSQP are not fork-friendly), results as they finish."""

from __future__ import annotations

import csv
import multiprocessing
import os
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any


def jobs_or_cores(jobs: int | None) -> int:
    return max(1, jobs or os.cpu_count() or 1)


def _worker_start(study_pid: int) -> None:
    """Each worker ends with the study: killed outright (SIGKILL, a crash), a study would
    otherwise leave its workers running their queued scenarios for minutes."""
    from bridge.process import orphan_check

    orphan_check(True, parent=study_pid)


def run_parallel(fn: Callable[[Any], Any], items: Iterable[Any], jobs: int | None) -> Iterator[Any]:
    """``fn(item)`` for every item on ``jobs`` worker processes; yields results in completion order."""
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        max_workers=jobs_or_cores(jobs), mp_context=context, initializer=_worker_start, initargs=(os.getpid(),)
    ) as pool:
        futures = [pool.submit(fn, item) for item in items]
        try:
            for future in as_completed(futures):
                yield future.result()
        except BaseException:
            # a failed run (or Ctrl-C) stops the batch now, not after every queued run has finished
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def run_logged(
    fn: Callable[[Any], dict], items: list, jobs: int | None, describe: Callable[[dict], str], log, what: str
) -> list[dict]:
    """:func:`run_parallel` with a progress line per finished run: ``[n/N] elapsed  describe(result)``."""
    jobs = jobs_or_cores(jobs)
    log(f"{what}: {len(items)} runs on {jobs} worker processes")
    results = []
    start = time.monotonic()
    for n, r in enumerate(run_parallel(fn, items, jobs), start=1):
        results.append(r)
        log(f"[{n:3d}/{len(items)}] {time.monotonic() - start:6.0f} s  {describe(r)}")
    return results


def write_csv(path: Path, rows: list[dict]) -> None:
    with Path(path).open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
