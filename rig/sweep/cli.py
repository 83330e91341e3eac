"""`press sweep SWEEP.yaml`: tolerance, load, speed and gain studies on Dask.

Steps: validate and expand the sweep file (rig/sweep/spec.py; a bad file
exits 2 before any case runs); make ``runs/<name>/`` (or, with ``--resume``,
read its journal and keep the cases already done, by case hash); run the
remaining cases (rig/sweep/engine.py: a LocalCluster, an existing scheduler
or serially), appending each row to the journal as it comes; write
results.parquet / results.csv (every case of the sweep, in case order),
report.txt and report.png (rig/sweep/report.py) and sweep.json (seed, cluster,
timings, yield).  Exit status 0 when every case has a row (failed cases are
results), 1 when a task was lost, 2 bad input, 130 interrupted (Ctrl-C or SIGTERM: the
journal, the tables and the report keep what finished).
"""

from __future__ import annotations

import json
import re
import shutil
import signal
import sys
import time
from pathlib import Path

from core.schema import ConfigError

from .engine import run_cases
from .report import plot, text_report, yield_of
from .spec import load_sweep
from .store import Store


def register(sub) -> None:
    p = sub.add_parser(
        "sweep", help="parameter sweep (tolerances, load, speed, gains, faults) of bench cases on Dask",
        description="Expands a sweep file (config/sweeps/*.yaml) into cases, runs each on the in-process bench "
                    "(real firmware and plant, lockstep) as a Dask task and writes runs/<name>/results.parquet, "
                    "results.csv, report.txt and report.png.")
    p.add_argument("sweep", help="the sweep file")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing Dask scheduler (tcp://HOST:8786); default: a LocalCluster")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="LocalCluster worker processes (default: one per core; 0: serially in this process, no "
                        "Dask); with --scheduler, wait for N workers")
    p.add_argument("--name", default=None, help="run directory name (default: the sweep's name)")
    p.add_argument("--runs-dir", default="runs", help="parent of the run directory (default: %(default)s)")
    p.add_argument("--resume", action="store_true", help="continue runs/<name>: skip the cases already done")
    p.add_argument("--check", action="store_true", help="validate and expand only: print the cases and exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("-q", "--quiet", action="store_true", help="no line per case")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args) -> int:
    log = lambda s: print(s, file=sys.stderr, flush=True)   # noqa: E731
    if args.workers is not None and args.workers < 0:
        raise ConfigError("--workers", "", f"{args.workers} is out of range (allowed integer >= 0)")
    if args.workers == 0 and args.scheduler:
        raise ConfigError("--workers", "", "0 (serial) cannot go with --scheduler (allowed integer >= 1 there)")
    sweep = load_sweep(args.sweep, args.name)
    if not re.fullmatch(r"[A-Za-z0-9._-]+", sweep.name):
        raise ConfigError("--name", "", f"{sweep.name!r} is not a valid run name (letters, digits, . _ -)")
    log(f"sweep {sweep.name}: {len(sweep.cases)} cases from {args.sweep} ({len(sweep.params)} parameters: "
        f"{', '.join(f'{p.key} {p.kind}' for p in sweep.params)}), {sweep.cycles} cycles each, seed {sweep.seed} "
        f"(case seed = SeedSequence({sweep.seed}, spawn_key=(case index,)))")
    if args.check:
        for c in sweep.cases:
            print(f"{c['id']} seed {c['seed']} hash {c['hash']}: "
                  + ", ".join(f"{k}={v!r}" for k, v in c["values"].items()))
        return 0
    run_dir = Path(args.runs_dir) / sweep.name
    if run_dir.exists() and any(run_dir.iterdir()) and not args.resume:
        raise ConfigError("--name", "", f"run directory {run_dir} already exists and is not empty "
                                        "(--resume continues it, or give another --name)")
    def on_term(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, on_term)     # SIGTERM as Ctrl-C: the tables and the report are written
    try:
        return execute(sweep, run_dir, scheduler=args.scheduler, workers=args.workers, resume=args.resume,
                       progress=not args.no_progress and sys.stderr.isatty(), quiet=args.quiet, log=log)
    finally:
        signal.signal(signal.SIGTERM, old)


def execute(sweep, run_dir: Path, *, scheduler=None, workers=None, resume=False, progress=False, quiet=False,
            log=print) -> int:
    created = not run_dir.exists()
    run_dir.mkdir(parents=True, exist_ok=True)
    store = Store(run_dir)
    done = store.done() if resume else {}
    current = {c["hash"] for c in sweep.cases}
    kept = {h: r for h, r in done.items() if h in current}
    todo = [c for c in sweep.cases if c["hash"] not in kept]
    if resume:
        log(f"resume {run_dir}: {len(kept)} cases done, {len(todo)} to run")
    try:
        shutil.copy2(sweep.path, run_dir / "sweep.yaml")
    except shutil.SameFileError:
        pass
    t0 = time.time()
    status, eng = "interrupted", None
    new: list[dict] = []
    abandoned = False

    def on_row(row: dict) -> None:
        new.append(row)
        store.append(row)

    def finish() -> dict:
        by_hash = {**kept, **{r["hash"]: r for r in new}}
        rows = [by_hash[c["hash"]] for c in sweep.cases if c["hash"] in by_hash]
        pq_path, csv_path = store.write_tables(rows)
        ok, total = yield_of(rows)
        walls = [r["wall_s"] for r in new if r.get("wall_s") is not None and r.get("status") == "ok"]
        info = {
            "status": status if len(rows) == len(sweep.cases) or status != "completed" else "incomplete",
            "cases": len(sweep.cases), "rows": len(rows), "ran_now": len(new), "resumed": len(kept),
            "failed": sum(1 for r in rows if r.get("status") == "failed"),
            "lost": sum(1 for r in rows if r.get("status") == "lost"),
            "yield": {"within": ok, "of": total, "share": ok / total if total else None,
                      "metric": sweep.yield_metric, "max_counts": sweep.yield_max},
            "seed": sweep.seed, "seed_rule": "SeedSequence(seed, spawn_key=(case index,)), 63 bits",
            "engine": eng.where if eng else None, "workers": eng.workers if eng else None,
            "dashboard": eng.dashboard if eng else None,
            "cluster_start_s": eng.start_s if eng else None, "wall_s": eng.wall_s if eng else time.time() - t0,
            "case_wall_s_sum": sum(walls), "case_wall_s_mean": (sum(walls) / len(walls)) if walls else None,
        }
        if eng and new and eng.wall_s > 0:
            info["end_to_end_s_per_case"] = eng.wall_s * max(eng.workers, 1) / len(new)
        (run_dir / "sweep.json").write_text(json.dumps(info, indent=2, default=str))
        run_info = {"run": str(run_dir), "engine": info["engine"], "wall time": f"{info['wall_s']:.1f} s "
                    f"for {len(new)} cases run now ({len(kept)} resumed)"}
        (run_dir / "report.txt").write_text(text_report(sweep, rows, run_info))
        if rows:
            try:
                plot(sweep, rows, run_dir / "report.png")
            except Exception as exc:     # the tables and the text report stand without the plot
                log(f"report.png not written: {type(exc).__name__}: {exc}")
        log(f"yield {ok}/{total} = {100.0 * ok / max(total, 1):.1f} % ({sweep.yield_metric} <= {sweep.yield_max:g}); "
            f"{info['failed']} failed, {info['lost']} lost")
        log(f"results: {pq_path}, {csv_path}; report: {run_dir / 'report.txt'}, {run_dir / 'report.png'}")
        return info

    try:
        eng = run_cases(todo, scheduler=scheduler, workers=workers, on_row=on_row, log=None if quiet else log,
                        progress=progress)
        status = "completed"
    except ConfigError:
        # bad input found before any case ran (an unreachable scheduler): leave no run behind
        store.close()
        if not new:
            abandoned = True
            if created:
                shutil.rmtree(run_dir, ignore_errors=True)
            raise
        status = "failed"
        raise
    finally:
        store.close()
        if not abandoned:
            info = finish()
    return 1 if info["lost"] else 0
