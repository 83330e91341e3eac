"""`press sweep` on Dask: a LocalCluster of 2 worker processes gives the same
rows as the serial run; a failing case is recorded and the sweep goes on;
--resume runs only the cases missing from the journal."""

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from rig.sweep.case import MEASURED
from rig.sweep.cli import execute
from rig.sweep.report import rerun_command
from rig.sweep.spec import load_sweep
from rig.sweep.store import read_parquet
from tests.helpers import wait_until

# the machine is shared: generous per-test limits (pytest-timeout), no wall-time asserts
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1500)]
REPO = Path(__file__).resolve().parents[2]

# 4 cases of 1 cycle: rpm 35 cannot be planned (the slider would pass its
# 62 mm soft limit: PlanInfeasible inside the case), the other two run
SWEEP = """
name: t
seed: 5
cycles: 1
parameters:
  rpm: {values: [20, 35]}
  controller.pid.segments[0].kp: {values: [1.5, 2.5]}
  machine.ballscrew.backlash_mm: {uniform: {low: 0.005, high: 0.015}}
"""


def _sweep(tmp_path):
    p = tmp_path / "t.yaml"
    p.write_text(SWEEP)
    return load_sweep(p)


def _results(rows):
    return [{k: v for k, v in r.items() if k not in MEASURED} for r in rows]


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    """The reference: the sweep run case after case in this process (no Dask)."""
    d = tmp_path_factory.mktemp("serial")
    sw = _sweep(d)
    assert execute(sw, d / "serial", workers=0) == 0
    return d / "serial", read_parquet(d / "serial" / "results.parquet")


def test_serial_and_two_workers_give_identical_rows(tmp_path, serial):
    sw = _sweep(tmp_path)
    assert execute(sw, tmp_path / "dask", workers=2) == 0
    serial = serial[1]
    dask_rows = read_parquet(tmp_path / "dask" / "results.parquet")
    assert len(serial) == 4 and _results(serial) == _results(dask_rows)
    # the two workers both took cases (other processes than this one)
    workers = {r["worker"] for r in dask_rows}
    assert len(workers) == 2 and all(not w.endswith(f":{os.getpid()}") for w in workers)
    info = json.loads((tmp_path / "dask" / "sweep.json").read_text())
    assert info["workers"] == 2 and info["dashboard"].startswith("http://127.0.0.1:")
    # the failing case: recorded with its error, the others ran
    by_rpm = {}
    for r in serial:
        by_rpm.setdefault(r["rpm"], []).append(r)
    assert all(r["status"] == "failed" and "PlanInfeasible" in r["error"] and "slider_max_mm" in r["error"]
               and r["within"] is False for r in by_rpm[35.0])
    assert all(r["status"] == "ok" and r["dwell_max_counts"] is not None for r in by_rpm[20.0])
    assert info["failed"] == 2 and info["rows"] == 4
    # the report lists the failures first, each with its rerun command
    report = (tmp_path / "dask" / "report.txt").read_text()
    assert "FAILED: PlanInfeasible" in report and "press run --name t-c000" in report
    assert (tmp_path / "dask" / "report.png").stat().st_size > 10_000
    assert (tmp_path / "dask" / "results.csv").read_text().count("\n") == 5


def test_resume_runs_only_what_is_missing(tmp_path, serial):
    p = tmp_path / "t.yaml"
    p.write_text(SWEEP)
    runs = tmp_path / "runs"
    cmd = [sys.executable, "-m", "rig.cli", "sweep", str(p), "--runs-dir", str(runs), "--workers", "0"]
    full = [json.loads(x) for x in (serial[0] / "cases.jsonl").read_text().splitlines()]
    assert len(full) == 4
    (runs / "t").mkdir(parents=True)
    journal = runs / "t" / "cases.jsonl"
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


def test_existing_cluster_via_scheduler_gives_the_same_rows(tmp_path, serial):
    """`dask scheduler` + `dask worker` (2 processes) on loopback; the same sweep
    file with --scheduler gives the serial run's rows."""
    dask_cli = str(Path(sys.executable).parent / "dask")
    sched_file = tmp_path / "scheduler.json"
    procs = []
    try:
        procs.append(subprocess.Popen([dask_cli, "scheduler", "--host", "127.0.0.1", "--port", "0",
                                       "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(sched_file)],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO))
        address = wait_until(lambda: sched_file.exists() and json.loads(sched_file.read_text() or "{}").get("address"),
                             120, "the scheduler file")
        procs.append(subprocess.Popen([dask_cli, "worker", address, "--nworkers", "2", "--nthreads", "1",
                                       "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                      cwd=tmp_path))           # the workers need no files of the sweep
        sw = _sweep(tmp_path)
        assert execute(sw, tmp_path / "cluster", scheduler=address, workers=2) == 0
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
    cluster = read_parquet(tmp_path / "cluster" / "results.parquet")
    assert _results(cluster) == _results(serial[1])
    info = json.loads((tmp_path / "cluster" / "sweep.json").read_text())
    assert info["engine"] == f"scheduler {address}" and info["workers"] == 2


def test_rerun_command_reproduces_the_case_as_press_run(tmp_path):
    """The report's rerun of a case (press run: hub, firmware and plant as
    processes) gives the case's dwell and true punch figures bit for bit."""
    p = tmp_path / "one.yaml"
    p.write_text("name: one\nseed: 9\ncycles: 1\nparameters:\n"
                 "  controller.pid.segments[1].kp: {uniform: {low: 2.5, high: 3.5}}\n"
                 "  machine.ballscrew.backlash_mm: {values: [0.012]}\n  rpm: {values: [19]}\n")
    sw = load_sweep(p)
    assert execute(sw, tmp_path / "one", workers=0) == 0
    row = read_parquet(tmp_path / "one" / "results.parquet")[0]
    assert row["status"] == "ok"
    argv = shlex.split(rerun_command(sw, sw.cases[0]))
    assert argv[:2] == ["press", "run"]
    r = subprocess.run([sys.executable, "-m", "rig.cli", *argv[1:], "--runs-dir", str(tmp_path / "runs"),
                        "--no-progress"], capture_output=True, text=True, cwd=REPO, timeout=600)
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "runs" / f"one-{row['case']}" / "summary.json").read_text())
    assert [d["max_abs_error_counts"] for d in s["dwell"]] == row["dwell_max_per_cycle"]
    assert [d["max_abs_error_counts"] for d in s["dwell_truth"]] == row["truth_max_per_cycle"]
    assert s["plant"]["flywheel_drop_percent"] == row["flywheel_drop_pct"]
    assert s["servo_peak_torque_nm"] == row["peak_torque_nm"]
