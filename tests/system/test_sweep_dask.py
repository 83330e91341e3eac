"""`press sweep` on Dask: a LocalCluster of 2 worker processes gives the same
rows as the serial run; a failing case is recorded and the sweep goes on;
--resume runs only the cases missing from the journal."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from rig.sweep.case import MEASURED
from rig.sweep.cli import execute
from rig.sweep.spec import load_sweep
from rig.sweep.store import read_parquet

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]

# 4 cases of 1 cycle: rpm 24 cannot be planned (the criterion box fails:
# a RevisionError inside the case), the other three run
SWEEP = """
name: t
seed: 5
cycles: 1
parameters:
  rpm: {values: [20, 24]}
  controller.pid.segments[0].kp: {values: [1.5, 2.5]}
  machine.ballscrew.backlash_mm: {uniform: {low: 0.005, high: 0.015}}
"""


def _sweep(tmp_path):
    p = tmp_path / "t.yaml"
    p.write_text(SWEEP)
    return load_sweep(p)


def _results(rows):
    return [{k: v for k, v in r.items() if k not in MEASURED} for r in rows]


def test_serial_and_two_workers_give_identical_rows(tmp_path):
    sw = _sweep(tmp_path)
    assert execute(sw, tmp_path / "serial", workers=0) == 0
    assert execute(sw, tmp_path / "dask", workers=2) == 0
    serial = read_parquet(tmp_path / "serial" / "results.parquet")
    dask_rows = read_parquet(tmp_path / "dask" / "results.parquet")
    assert len(serial) == 4 and _results(serial) == _results(dask_rows)
    # the two workers both took cases (other processes than this one)
    workers = {r["worker"] for r in dask_rows}
    assert len(workers) == 2 and all(not w.endswith(f":{__import__('os').getpid()}") for w in workers)
    info = json.loads((tmp_path / "dask" / "sweep.json").read_text())
    assert info["workers"] == 2 and info["dashboard"].startswith("http://127.0.0.1:")
    # the failing case: recorded with its error, the others ran
    by_rpm = {}
    for r in serial:
        by_rpm.setdefault(r["rpm"], []).append(r)
    assert all(r["status"] == "failed" and "RevisionError" in r["error"] and r["within"] is False
               for r in by_rpm[24.0])
    assert all(r["status"] == "ok" and r["dwell_max_counts"] is not None for r in by_rpm[20.0])
    assert info["failed"] == 2 and info["rows"] == 4
    # the report lists the failures first, each with its rerun command
    report = (tmp_path / "dask" / "report.txt").read_text()
    assert "FAILED: RevisionError" in report and "press run --name t-c000" in report
    assert (tmp_path / "dask" / "report.png").stat().st_size > 10_000
    assert (tmp_path / "dask" / "results.csv").read_text().count("\n") == 5


def test_resume_runs_only_what_is_missing(tmp_path):
    p = tmp_path / "t.yaml"
    p.write_text(SWEEP)
    runs = tmp_path / "runs"
    cmd = [sys.executable, "-m", "rig.cli", "sweep", str(p), "--runs-dir", str(runs), "--workers", "0"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    journal = runs / "t" / "cases.jsonl"
    full = [json.loads(x) for x in journal.read_text().splitlines()]
    assert len(full) == 4
    # keep two cases (as if interrupted), one of them cut mid-line
    journal.write_text(json.dumps(full[0]) + "\n" + json.dumps(full[2]) + "\n" + json.dumps(full[3])[:40])
    # a second run without --resume refuses the directory
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2 and "--resume" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert "2 cases done, 2 to run" in r.stderr
    ran = [line.split()[0] for line in r.stderr.splitlines() if line.startswith("c000")]
    assert ran == [full[1]["case"], full[3]["case"]]
    info = json.loads((runs / "t" / "sweep.json").read_text())
    assert info["ran_now"] == 2 and info["resumed"] == 2 and info["rows"] == 4
    rows = read_parquet(runs / "t" / "results.parquet")
    assert _results(rows) == _results(sorted(full, key=lambda x: x["index"]))
