"""Building a codec (a node restarted, a fault injector per episode) against compiling its source, same run.

Rows:
* ``codec build`` / ``Codec(db)``: a codec of a database compiled before
  (its generated functions shared) against one compiling its source
  again (the cache emptied first).

Times are the best of several repeats, in microseconds.
"""

from __future__ import annotations

import time

from bus import codec as codec_mod
from bus.dbc import load_database

from .bench_codec import _row


def _best_us(fn, n: int, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def run(quick: bool = False) -> list[dict]:
    repeats = 2 if quick else 3
    rows = []
    db = load_database()
    codec_mod.Codec(db)
    k = 5 if quick else 20

    def shared():
        for _ in range(k):
            codec_mod.Codec(db)

    def compiling():
        for _ in range(k):
            codec_mod._COMPILED.clear()
            codec_mod.Codec(db)

    rows.append(_row("codec build", "Codec(db)", round(_best_us(shared, k, repeats), 1),
                     "compiling its source again", round(_best_us(compiling, k, repeats), 1),
                     "config/press.dbc"))
    return rows
