"""Running a sweep's cases: serially in this process, or as Dask tasks.

``run_cases(cases, ...)`` sends every case to ``rig.sweep.case.run_case``:

* ``workers=0``: one after the other in this process (no Dask; the reference
  the cluster runs are compared with);
* default: a ``distributed.LocalCluster`` of ``workers`` (default: one per
  core) worker processes with one thread each (``processes=True,
  threads_per_worker=1``: the bench is pure Python and holds the GIL), its
  dashboard on 127.0.0.1 at a free port;
* ``scheduler="tcp://HOST:8786"``: an existing cluster (``dask scheduler`` /
  ``dask worker``, each worker with this package installed); ``workers`` then
  waits for that many workers.  A case carries its file contents, so a
  worker needs no files.

Results come back in completion order; each is handed to ``on_row`` at once
(the journal) and the rows are returned in case order.  A case that raises
is a row with status ``failed`` (run_case catches it); a task that Dask
itself lost (a worker died) is a row with status ``lost`` and the error.
Case results do not depend on the worker count or order (each case is a pure
function of its dict).  Ctrl-C cancels what is pending and closes the
cluster; the rows already handed to ``on_row`` are kept.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Callable

from tqdm import tqdm

from core.schema import ConfigError

from .case import base_row, run_case


@dataclass
class EngineRun:
    rows: list[dict] = field(default_factory=list)
    workers: int = 0
    where: str = "serial"
    dashboard: str | None = None
    start_s: float = 0.0          # cluster start-up and connection
    wall_s: float = 0.0           # first submission to last result


def default_workers() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def run_cases(cases: list[dict], *, scheduler: str | None = None, workers: int | None = None,
              on_row: Callable[[dict], None] = lambda r: None, log=print, progress: bool = False) -> EngineRun:
    res = EngineRun()
    bar = None
    if progress and cases:
        bar = tqdm(total=len(cases), unit="case", desc="press sweep", file=sys.stderr, dynamic_ncols=True)

    def take(row: dict) -> None:
        res.rows.append(row)
        on_row(row)
        line = _line(row)
        if bar is not None:
            bar.update(1)
            bar.write(line, file=sys.stderr)
        elif log:
            log(line)

    try:
        if workers == 0 and scheduler is None:
            res.workers, res.where = 1, "serial (this process)"
            t0 = time.perf_counter()
            for c in cases:
                take(run_case(c))
            res.wall_s = time.perf_counter() - t0
        else:
            _run_dask(cases, scheduler, workers, take, res, log)
    finally:
        if bar is not None:
            bar.close()
    res.rows.sort(key=lambda r: r["index"])
    return res


def _run_dask(cases, scheduler, workers, take, res: EngineRun, log) -> None:
    # dask and distributed take 1-2 s to import: only when a sweep runs on Dask,
    # not in every `press` process (rig/commands.py registers `press sweep`)
    import dask
    from distributed import Client, LocalCluster, as_completed

    t0 = time.perf_counter()
    cluster = None
    if scheduler is None:
        n = workers or default_workers()
        # the statistical profiler samples the worker's stack every 10 ms: a
        # cost on a pure-Python task, and nothing a sweep reads
        with dask.config.set({"distributed.worker.profile.enabled": False}):
            cluster = LocalCluster(n_workers=n, processes=True, threads_per_worker=1,
                                   dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR)
        client = Client(cluster)
        res.where = f"LocalCluster {n} worker processes x 1 thread"
    else:
        try:
            client = Client(scheduler, timeout="30s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise ConfigError("--scheduler", "", f"cannot connect to {scheduler!r}: {' '.join(str(exc).split())[:200]} "
                                                 "(allowed: the address of a running dask scheduler, "
                                                 "tcp://HOST:8786)") from None
        if workers:
            try:
                client.wait_for_workers(workers, timeout=120)
            except TimeoutError:
                joined = len(client.nthreads())
                client.close()
                raise ConfigError("--workers", "", f"{workers} workers did not join {scheduler} within 120 s "
                                                   f"({joined} did)") from None
        res.where = f"scheduler {scheduler}"
    try:
        res.workers = len(client.nthreads()) if scheduler else n
        res.dashboard = client.dashboard_link
        res.start_s = time.perf_counter() - t0
        log(f"dask: {res.where}, {res.workers} workers; dashboard {res.dashboard}")
        t1 = time.perf_counter()
        futures = client.map(run_case, cases, pure=False)
        by_key = {f.key: c for f, c in zip(futures, cases)}
        try:
            for fut in as_completed(futures):
                if fut.status == "finished":
                    take(fut.result())
                else:
                    row = base_row(by_key[fut.key])
                    try:
                        exc = fut.exception()
                    except Exception as e:      # cancelled
                        exc = e
                    row.update(status="lost", error=" ".join(f"{type(exc).__name__}: {exc}".split())[:500],
                               within=False)
                    take(row)
                fut.release()
        except BaseException:
            client.cancel(futures)
            raise
        res.wall_s = time.perf_counter() - t1
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _line(row: dict) -> str:
    head = f"{row['case']} seed {row['seed']}"
    if row["status"] != "ok":
        return f"{head}: {row['status'].upper()}: {row.get('error')}"
    parts = []
    if row.get("dwell_max_counts") is not None:
        parts.append(f"dwell max {row['dwell_max_counts']}")
    if row.get("truth_max_counts") is not None:
        parts.append(f"truth {row['truth_max_counts']:.2f}")
    if row.get("faults_latched"):
        parts.append(f"faults {row['faults_latched']}")
    parts.append("within" if row.get("within") else "OUT")
    return f"{head}: {', '.join(parts)} ({row.get('wall_s', 0):.1f} s)"
