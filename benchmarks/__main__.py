"""`make bench`: run every benchmark module and print one table.

Each ``benchmarks/bench_*.py`` defines ``run(quick=False) -> list[dict]``;
a row has the keys

    benchmark       short name of the thing measured ("codec SensorFrame")
    figure          what the number is ("encode+decode per frame")
    value, unit     our measurement
    baseline        what it is compared with, measured in the same run
    baseline_value  the baseline's measurement, same unit
    ratio           how many times better ours is (>1 is better), or None
    note            optional remark

``python -m benchmarks [--quick] [--json FILE] [NAME ...]`` runs all or the
named modules (``codec`` runs bench_codec.py).
"""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys
import time
from pathlib import Path


def _modules(names: list[str]) -> list[str]:
    here = Path(__file__).resolve().parent
    found = sorted(m.name for m in pkgutil.iter_modules([str(here)]) if m.name.startswith("bench_"))
    if not names:
        return found
    wanted = [n if n.startswith("bench_") else f"bench_{n}" for n in names]
    missing = [w for w in wanted if w not in found]
    if missing:
        raise SystemExit(f"unknown benchmark(s): {', '.join(missing)} (have: {', '.join(found)})")
    return wanted


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        if v == 0:
            return "0"
        if abs(v) >= 1000:
            return f"{v:,.0f}"
        if abs(v) >= 10:
            return f"{v:.1f}"
        return f"{v:.3g}"
    return str(v)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="benchmark modules to run (default: all)")
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")
    ap.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = ap.parse_args(argv)

    rows: list[dict] = []
    failed = []
    for name in _modules(args.names):
        t0 = time.perf_counter()
        print(f"running {name} ...", file=sys.stderr, flush=True)
        try:
            mod = importlib.import_module(f"benchmarks.{name}")
            got = mod.run(quick=args.quick)
        except Exception as exc:  # a broken benchmark must not hide the others
            failed.append(name)
            print(f"  {name} failed: {type(exc).__name__}: {exc}", file=sys.stderr)
            continue
        for r in got:
            r.setdefault("module", name)
        rows.extend(got)
        print(f"  {name}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)

    cols = ["benchmark", "figure", "value", "unit", "baseline", "baseline_value", "ratio"]
    table = [[_fmt(r.get(c)) for c in cols] for r in rows]
    widths = [max(len(c), *(len(t[i]) for t in table)) if table else len(c) for i, c in enumerate(cols)]
    line = "  ".join(c.ljust(w) for c, w in zip(cols, widths))
    print(line)
    print("-" * len(line))
    for t in table:
        print("  ".join(v.ljust(w) for v, w in zip(t, widths)))
    notes = [(r["benchmark"], r["note"]) for r in rows if r.get("note")]
    for b, n in notes:
        print(f"note: {b}: {n}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
