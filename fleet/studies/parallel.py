"""Batch runs on Dask: a local cluster sized to the cores, or any running Dask cluster.

    study --submit--> Dask scheduler --> workers (processes: zenoh and OSQP are not fork-friendly)
          <--results, as they finish--

- No ``scheduler``: a ``LocalCluster`` of ``jobs`` single-threaded worker processes (default one
  per core), started for the study and closed with it; its workers end with a study killed
  outright too (``_orphan_check_plugin``). ``scheduler="tcp://HOST:PORT"``: a cluster someone started
  (docs/deployment.md), whose workers have the project installed. A worker that dies mid-run
  costs nothing but time: the scheduler runs its task again elsewhere.
- Each item's scenario file travels with it (``_with_files``): a worker on another host reads the
  same bytes, not a file of the same name that may differ or be missing.
- A run that raised is reported with its item and traceback and the study goes on
  (:func:`run_logged`); only :func:`run_parallel`, for studies that need every run, stops.
- ``resume``: every finished run is stored under ``<out>/runs/<key>.pkl``, keyed by the
  function, the item's fields and the content of its scenario file (:func:`run_key`); a study
  run again with ``resume`` takes what is stored and submits only the rest.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import logging
import os
import pickle
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any


@dataclasses.dataclass(frozen=True)
class Engine:
    """Where a study's runs go (the studies' ``--jobs``, ``--scheduler`` and ``--resume``)."""

    jobs: int | None = None  # local cluster: worker processes (default one per core)
    scheduler: str | None = None  # tcp://HOST:PORT of a running Dask scheduler; None: a local cluster
    resume: bool = False  # take the runs already stored under the study's output directory

    def describe(self, n: int) -> str:
        if self.scheduler:
            return f"{n} runs on the Dask cluster at {self.scheduler}"
        return f"{n} runs on {jobs_or_cores(self.jobs)} worker processes"


def jobs_or_cores(jobs: int | None) -> int:
    return max(1, jobs or os.cpu_count() or 1)


@dataclasses.dataclass
class Failure:
    """A run that raised: what it was given and where it broke."""

    item: Any
    error: str
    traceback: str


def _orphan_check_plugin(study_pid: int):
    """A Dask worker plugin: a local cluster's worker ends when the study that started it dies
    (bridge.process.orphan_check), instead of running on with nobody to report to."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class OrphanCheck(WorkerPlugin):
        def __init__(self, pid: int) -> None:
            self.study_pid = pid

        def setup(self, worker) -> None:
            from bridge.process import orphan_check

            orphan_check(True, parent=self.study_pid)

    return OrphanCheck(study_pid)


def _files_of(item: Any) -> dict[str, bytes]:
    """The scenario file an item names (a dataclass with a ``scenario`` path), by its path."""
    path = getattr(item, "scenario", None)
    if isinstance(path, str) and dataclasses.is_dataclass(item) and Path(path).is_file():
        return {path: Path(path).read_bytes()}
    return {}


def _with_files(fn: Callable[[Any], Any], item: Any, files: dict[str, bytes]) -> Any:
    """On the worker: ``fn(item)``, with the item's scenario file read from the bytes it came with
    when the worker's copy at that path is missing or differs (a worker on another host). The
    result names the study's path, not the worker's temporary one."""
    stale = {p: data for p, data in files.items() if not (Path(p).is_file() and Path(p).read_bytes() == data)}
    if not stale:
        return fn(item)
    with tempfile.TemporaryDirectory(prefix="fleet-study-") as tmp:
        ((path, data),) = stale.items()
        local = Path(tmp) / Path(path).name
        local.write_bytes(data)
        result = fn(dataclasses.replace(item, scenario=str(local)))
    if isinstance(result, dict):
        result = {k: (path if v == str(local) else v) for k, v in result.items()}
    return result


def run_key(fn: Callable, item: Any) -> str:
    """What identifies a run for ``--resume``: the function, the item's fields, and the content of
    its scenario file (a file edited since is a different run)."""
    fields = dataclasses.asdict(item) if dataclasses.is_dataclass(item) else {"item": item}
    for data in _files_of(item).values():
        fields["scenario"] = hashlib.sha256(data).hexdigest()
    text = json.dumps({"fn": f"{fn.__module__}.{fn.__qualname__}", "item": fields}, sort_keys=True, default=repr)
    return hashlib.blake2b(text.encode(), digest_size=12).hexdigest()


class _Store:
    """Finished runs, one pickle each, written whole before they count (a study killed mid-write
    leaves a temporary file, never a torn result)."""

    def __init__(self, directory: Path | None) -> None:
        self.directory = directory
        if directory is not None:
            directory.mkdir(parents=True, exist_ok=True)

    def get(self, key: str) -> tuple[bool, Any]:
        if self.directory is None or not (self.directory / f"{key}.pkl").is_file():
            return False, None
        with (self.directory / f"{key}.pkl").open("rb") as f:
            return True, pickle.load(f)

    def put(self, key: str, result: Any) -> None:
        if self.directory is None:
            return
        tmp = self.directory / f".{key}.{os.getpid()}.tmp"
        tmp.write_bytes(pickle.dumps(result))
        tmp.replace(self.directory / f"{key}.pkl")


# A worker's own bookkeeping shares its process (and the GIL) with the run: Dask's statistical
# profiler samples the running thread every 10 ms and the system monitor reads psutil every
# 0.5 s. Neither is of use to a study; with them on, 12 runs took 14 % longer than on the pool
# this replaced.
QUIET_WORKERS = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.system-monitor.interval": "5s",
}


def _client(engine: Engine):
    import dask
    from dask.distributed import Client, LocalCluster

    dask.config.set(QUIET_WORKERS)

    if engine.scheduler:
        return Client(engine.scheduler, timeout="30s"), None
    logging.getLogger("distributed").setLevel(logging.WARNING)  # the in-process scheduler's chatter
    cluster = LocalCluster(
        n_workers=jobs_or_cores(engine.jobs),
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        silence_logs=logging.ERROR,
    )
    client = Client(cluster)
    client.register_plugin(_orphan_check_plugin(os.getpid()), name="fleet-orphan-check")
    return client, cluster


def run_outcomes(
    fn: Callable[[Any], Any], items: Iterable[Any], engine: Engine, store_dir: Path | None = None
) -> Iterator[tuple[Any, Any, Failure | None, bool]]:
    """``fn(item)`` for every item on the engine; yields (item, result, failure, stored) in
    completion order, the runs already stored first (``stored`` True) when resuming."""
    items = list(items)
    store = _Store(store_dir)
    keys = [run_key(fn, item) for item in items]
    todo = []
    for item, key in zip(items, keys, strict=True):
        found, result = store.get(key) if engine.resume else (False, None)
        if found:
            yield item, result, None, True
        else:
            todo.append((item, key))
    if not todo:
        return
    from dask.distributed import as_completed

    client, cluster = _client(engine)
    try:
        futures = {}
        for item, key in todo:
            future = client.submit(_with_files, fn, item, _files_of(item), key=f"fleet-{key}", pure=False, retries=0)
            futures[future] = (item, key)
        for future in as_completed(futures):
            item, key = futures[future]
            if future.status == "error":
                exc, tb = future.exception(), future.traceback()
                text = "".join(traceback.format_tb(tb)) if tb is not None else ""
                yield item, None, Failure(item, f"{type(exc).__name__}: {exc}", text), False
                continue
            result = future.result()
            store.put(key, result)
            yield item, result, None, False
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_parallel(
    fn: Callable[[Any], Any],
    items: Iterable[Any],
    jobs: int | None = None,
    engine: Engine | None = None,
    store_dir: Path | None = None,
) -> Iterator[Any]:
    """``fn(item)`` for every item; yields results in completion order; the first run that raised
    stops the batch (for studies that need every run)."""
    engine = engine or Engine(jobs=jobs)
    for _item, result, failure, _stored in run_outcomes(fn, items, engine, store_dir):
        if failure is not None:
            raise RuntimeError(f"{failure.item}: {failure.error}\n{failure.traceback}")
        yield result


def run_logged(
    fn: Callable[[Any], dict],
    items: list,
    engine: Engine | int | None,
    describe: Callable[[dict], str],
    log,
    what: str,
    store_dir: Path | None = None,
) -> list:
    """Every run on the engine with a progress line as each finishes (``[n/N] elapsed  time-left  describe``);
    a run that raised gets its item and traceback in the log and is left out of the results;
    ``store_dir`` keeps finished runs for ``--resume``. Returns the results of the runs that
    finished (this time or stored); a RuntimeError if there are none."""
    if not isinstance(engine, Engine):
        engine = Engine(jobs=engine)
    log(f"{what}: {engine.describe(len(items))}" + (f"; finished runs kept in {store_dir}" if store_dir else ""))
    results, failures, stored = [], [], 0
    start = time.monotonic()
    for n, (item, result, failure, was_stored) in enumerate(run_outcomes(fn, items, engine, store_dir), start=1):
        if failure is not None:
            failures.append(failure)
            log(f"[{n:3d}/{len(items)}] {time.monotonic() - start:6.0f} s  FAILED {item}: {failure.error}")
            log(failure.traceback.rstrip())
            continue
        stored += was_stored
        results.append(result)
        elapsed = time.monotonic() - start
        left = _time_left(elapsed, n - stored, len(items) - n)
        log(f"[{n:3d}/{len(items)}] {elapsed:6.0f} s {left:>9s}  {describe(result)}" + (" (stored)" * was_stored))
    if stored:
        log(f"{what}: {stored} of {len(items)} runs taken from {store_dir} (--resume)")
    if failures:
        log(f"{what}: {len(failures)} of {len(items)} runs raised (above); the tables leave them out")
    if not results:
        raise RuntimeError(f"{what}: every one of the {len(items)} runs raised (above)")
    return results


def _time_left(elapsed_s: float, ran: int, remaining: int) -> str:
    """The study's time left at the pace of the runs run so far ('' before the first one)."""
    if ran <= 0 or remaining <= 0:
        return ""
    left = elapsed_s / ran * remaining
    return f"~{left / 60:.0f} min" if left >= 90 else f"~{left:.0f} s"


def write_csv(path: Path, rows: list[dict]) -> None:
    with Path(path).open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
