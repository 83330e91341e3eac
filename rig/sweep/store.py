"""Sweep results on disk: the journal, results.parquet and results.csv.

``cases.jsonl`` is the journal: one JSON row per finished case, appended and
flushed as each case comes back, so an interrupted sweep keeps every result
it had and ``--resume`` knows what is done (rows by case hash; a row whose
status is ``lost`` -- the worker died, nothing deterministic -- is run again).
``write_tables(rows)`` writes the current sweep's rows in case order:
``results.parquet`` (pyarrow; list columns stay lists) and ``results.csv``
(lists as JSON).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

JOURNAL = "cases.jsonl"


class Store:
    def __init__(self, run_dir: Path):
        self.dir = Path(run_dir)
        self.journal = self.dir / JOURNAL
        self._fh = None

    def done(self) -> dict[str, dict]:
        """Rows of the journal by case hash (last one wins), lost ones left out."""
        out: dict[str, dict] = {}
        if not self.journal.exists():
            return out
        for line in self.journal.read_text().splitlines():
            try:
                row = json.loads(line)
            except ValueError:          # a line cut by a crash
                continue
            if row.get("status") != "lost":
                out[row["hash"]] = row
            else:
                out.pop(row["hash"], None)
        return out

    def append(self, row: dict) -> None:
        if self._fh is None:
            self.dir.mkdir(parents=True, exist_ok=True)
            self._fh = self.journal.open("a")
        self._fh.write(json.dumps(row, default=_plain) + "\n")
        self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def write_tables(self, rows: list[dict]) -> tuple[Path, Path]:
        # pyarrow takes about 1 s to import: only when the tables are written
        import pyarrow as pa
        import pyarrow.parquet as pq

        cols = columns(rows)
        data = {c: [_nan_none(r.get(c)) for r in rows] for c in cols}
        table = pa.table({c: pa.array(v) for c, v in data.items()}) if rows else pa.table({})
        pq_path, csv_path = self.dir / "results.parquet", self.dir / "results.csv"
        tmp = pq_path.with_suffix(".parquet.tmp")
        pq.write_table(table, tmp)
        tmp.replace(pq_path)
        with csv_path.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for r in rows:
                w.writerow([_csv(r.get(c)) for c in cols])
        return pq_path, csv_path


def columns(rows: list[dict]) -> list[str]:
    seen: dict[str, None] = {}
    for r in rows:
        for k in r:
            seen.setdefault(k, None)
    return list(seen)


def read_parquet(path: Path) -> list[dict]:
    # pyarrow is heavy to import: see write_tables
    import pyarrow.parquet as pq
    return pq.read_table(path).to_pylist()


def _plain(v):
    if hasattr(v, "item"):
        return v.item()
    return str(v)


def _nan_none(v):
    return None if isinstance(v, float) and math.isnan(v) else v


def _csv(v):
    if v is None:
        return ""
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return v
