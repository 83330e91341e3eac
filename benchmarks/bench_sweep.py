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
    wall_s, mean); the overhead, their difference as a share of the case's
    time, is the row's ratio - 1 and in the note (target <= 5 %), for two
    workers too (wall x 2 / cases against the mean case time).
Both figures need the cores to themselves: every row's note has the load
average (1 min) before and after each phase, the core count, and the
case's processor time beside its wall time (on a loaded machine the wall
time is longer: the other jobs' share).  The standalone run
``python -m benchmarks.bench_sweep`` prints the same figures.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

from rig.sweep.engine import default_workers, run_cases
from rig.sweep.spec import load_sweep

RATIO_TARGET = 1.8
OVERHEAD_TARGET_PCT = 5.0


def _cases(n: int):
    kps = [round(1.5 + 0.1 * i, 3) for i in range(n)]
    d = Path(tempfile.mkdtemp(prefix="bench-sweep-"))
    p = d / "bench.yaml"
    p.write_text(f"name: bench\nseed: 1\nnoise_seed: 1\ncycles: 1\nparameters:\n"
                 f"  controller.pid.segments[0].kp: {{values: {kps}}}\n")
    return load_sweep(p).cases


def _run(cases, workers: int) -> dict:
    load0 = os.getloadavg()[0]
    res = run_cases(cases, workers=workers, log=None)
    bad = [r for r in res.rows if r["status"] != "ok"]
    if bad:
        raise RuntimeError(f"{len(bad)} cases failed: {bad[0]['error']}")
    n = len(res.rows)
    case_s = sum(r["wall_s"] for r in res.rows) / n
    cpu_s = sum(r["cpu_s"] for r in res.rows) / n
    e2e = res.wall_s * workers / n           # the time a worker spent per case, end to end
    return {"res": res, "rate": n / res.wall_s, "case_s": case_s, "cpu_s": cpu_s, "e2e_s": e2e,
            "overhead_pct": (e2e - case_s) / case_s * 100.0, "load": (load0, os.getloadavg()[0])}


def _verdict(ok: bool) -> str:
    return "met" if ok else "MISSED"


def run(quick: bool = False) -> list[dict]:
    n = 4 if quick else 12
    cases = _cases(n)
    one = _run(cases, 1)
    two = _run(cases, 2)
    ratio = two["rate"] / one["rate"]
    loads = (f"load average {one['load'][0]:.2f}->{one['load'][1]:.2f} (1 worker), {two['load'][0]:.2f}->"
             f"{two['load'][1]:.2f} (2 workers) on {os.cpu_count()} cores ({default_workers()} usable)")
    times = (f"case {one['case_s']:.2f} s wall / {one['cpu_s']:.2f} s cpu (1 worker), {two['case_s']:.2f} s wall / "
             f"{two['cpu_s']:.2f} s cpu (2 workers)")
    return [
        {"benchmark": "sweep 2 workers", "figure": f"throughput, {n} cases of 1 cycle", "value": two["rate"],
         "unit": "cases/s", "baseline": "1 worker, same cases", "baseline_value": one["rate"], "ratio": ratio,
         "note": f"ratio {ratio:.2f} (target >= {RATIO_TARGET}: {_verdict(ratio >= RATIO_TARGET)}); cluster start "
                 f"{one['res'].start_s:.1f} s / {two['res'].start_s:.1f} s (excluded); {times}; {loads}"},
        {"benchmark": "sweep engine overhead", "figure": "end-to-end time per case, 1 worker", "value": one["e2e_s"],
         "unit": "s", "baseline": "the case's own time in the worker", "baseline_value": one["case_s"],
         "ratio": one["case_s"] / one["e2e_s"],
         "note": f"overhead {one['overhead_pct']:.1f} % of the case's time with 1 worker, "
                 f"{two['overhead_pct']:.1f} % with 2 (target <= {OVERHEAD_TARGET_PCT:g} %: "
                 f"{_verdict(max(one['overhead_pct'], two['overhead_pct']) <= OVERHEAD_TARGET_PCT)}); {loads}"},
    ]


if __name__ == "__main__":   # the LocalCluster's spawned workers re-import the main module: guard it
    for row in run(quick="--quick" in sys.argv):
        print(f"{row['benchmark']}: {row['value']:.3f} {row['unit']} against {row['baseline']} "
              f"{row['baseline_value']:.3f} (ratio {row['ratio']:.2f})\n  {row['note']}")
