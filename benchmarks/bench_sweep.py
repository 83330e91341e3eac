"""`press sweep` on Dask: two workers' throughput against one worker's, and the engine's overhead per case.

The same cases (a Kp list on the nominal machine, one press cycle each, the
bench of rig/bench.py) run through rig/sweep/engine.py on a LocalCluster of
one worker process, then of two (processes=True, threads_per_worker=1).

Rows:
  * ``sweep 2 workers``: cases per second from the first submission to the
    last result (cluster start-up excluded, reported in the note), beside
    one worker on the same cases; target ratio >= 1.8 (2 cores);
  * ``sweep engine overhead``: end-to-end time per case on one worker
    (wall / cases) beside the case's own time inside the worker (run_case's
    wall_s, mean); the overhead (their difference as a share of the case's
    time; target <= 5 %) is in the note, for two workers too (wall x 2 /
    cases against the mean case time).
Other jobs share this 2-core machine: the load average before and after
each run is in the notes.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from rig.sweep.engine import run_cases
from rig.sweep.spec import load_sweep


def _cases(n: int):
    kps = [round(1.5 + 0.1 * i, 3) for i in range(n)]
    d = Path(tempfile.mkdtemp(prefix="bench-sweep-"))
    p = d / "bench.yaml"
    p.write_text(f"name: bench\nseed: 1\nnoise_seed: 1\ncycles: 1\nparameters:\n"
                 f"  controller.pid.segments[0].kp: {{values: {kps}}}\n")
    return load_sweep(p).cases


def _run(cases, workers: int):
    load0 = os.getloadavg()[0]
    res = run_cases(cases, workers=workers, log=None)
    bad = [r for r in res.rows if r["status"] != "ok"]
    if bad:
        raise RuntimeError(f"{len(bad)} cases failed: {bad[0]['error']}")
    case_s = sum(r["wall_s"] for r in res.rows) / len(res.rows)
    return res, case_s, (load0, os.getloadavg()[0])


def run(quick: bool = False) -> list[dict]:
    n = 4 if quick else 12
    cases = _cases(n)
    one, case1, load1 = _run(cases, 1)
    two, case2, load2 = _run(cases, 2)
    rate1, rate2 = n / one.wall_s, n / two.wall_s
    e2e1 = one.wall_s / n
    e2e2 = two.wall_s * 2 / n
    over1 = (e2e1 - case1) / case1 * 100.0
    over2 = (e2e2 - case2) / case2 * 100.0
    return [
        {"benchmark": "sweep 2 workers", "figure": f"throughput, {n} cases of 1 cycle", "value": rate2,
         "unit": "cases/s", "baseline": "1 worker, same cases", "baseline_value": rate1, "ratio": rate2 / rate1,
         "note": f"target >= 1.8; cluster start {one.start_s:.1f} s / {two.start_s:.1f} s (excluded); "
                 f"case time in the worker {case1:.2f} s (1 worker) / {case2:.2f} s (2 workers); load average "
                 f"{load1[0]:.1f}->{load1[1]:.1f} and {load2[0]:.1f}->{load2[1]:.1f}"},
        {"benchmark": "sweep engine overhead", "figure": "end-to-end time per case, 1 worker", "value": e2e1,
         "unit": "s", "baseline": "the case's own time in the worker", "baseline_value": case1,
         "ratio": case1 / e2e1,
         "note": f"overhead {over1:.1f} % of the case's time with 1 worker, {over2:.1f} % with 2 (target <= 5 %)"},
    ]


if __name__ == "__main__":   # the LocalCluster's spawned workers re-import the main module: guard it
    for row in run(quick=True):
        print(row)
