"""What every CAN node process does around its own dispatch: signals, clocks, timing logs, the end.

firmware/node.py and plant/node.py each handle their own frames; this
module is the part they share:

* ``monotonic_us(t0_ns=None)``: the node clock, a callable returning wrapped
  int32 µs since ``t0_ns`` (default: the moment it was made), the same time
  base the ISR's ``now_us`` argument uses.  Nodes take their clock as an
  argument so a test or an in-process bench can drive it.
* ``TimingLog(limit, **columns)``: per-tick timing columns kept by name
  (``array`` of the typecode given), at most ``limit`` rows; ``save(path,
  **extra)`` writes them with ``numpy.savez`` (atomically).
* ``atomic_write_json(path, obj)`` / ``atomic_savez(path, **arrays)``: write
  to ``<name>.tmp`` beside the target, then ``os.replace``: a reader never
  sees half a file, a crash leaves the previous one.
* ``signal_hooks({signum: fn(name)})``: a context manager that installs the
  handlers (main thread only; elsewhere the caller handles signals and the
  hooks are skipped) and restores the previous ones on exit.
* ``NodeBase``: the state and the two helpers every node has: ``bus``,
  ``meta``, ``rx`` / ``tx`` counts per message name, ``ignored``,
  ``stop_requested``, ``closed``; ``_send(packer, data)`` (a standard frame,
  counted) and ``_count(table, name)``.
* ``run_node(node, loop, hooks)``: SIGINT/SIGTERM call ``node.request_stop(
  name)``, the extra hooks (SIGUSR1, SIGUSR2, ...) their own function; the
  loop runs, and whatever happens (return, exception, signal) ``node.close()``
  runs after it, so telemetry, trace and summary are written on every exit.
  An exception is recorded in ``node.meta["stopped_by"]`` before it
  propagates.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import time
from array import array
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import can
import numpy as np

from core.units import wrap32


def monotonic_us(t0_ns: int | None = None, perf_ns: Callable[[], int] = time.perf_counter_ns) -> Callable[[], int]:
    """A clock: wrapped int32 µs of ``perf_ns`` since ``t0_ns`` (default now)."""
    t0 = perf_ns() if t0_ns is None else t0_ns

    def now_us() -> int:
        return wrap32((perf_ns() - t0) // 1000)
    return now_us


# -- files -----------------------------------------------------------------------

def _tmp(path: Path) -> Path:
    return path.with_name(path.name + ".tmp")


def json_default(o: Any) -> Any:
    """numpy scalars as Python numbers; anything else by ``str``."""
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def atomic_write_text(path: str | Path, text: str) -> Path:
    path = Path(path)
    tmp = _tmp(path)
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def atomic_write_json(path: str | Path, obj: Any, *, trailing_newline: bool = True) -> Path:
    """``obj`` as indented JSON at ``path``, via a temporary file and ``os.replace``."""
    return atomic_write_text(path, json.dumps(obj, indent=2, default=json_default) + ("\n" if trailing_newline else ""))


def atomic_savez(path: str | Path, **arrays: Any) -> Path:
    """``numpy.savez`` at ``path`` (which must end in .npz) via a temporary file."""
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    return path


# -- timing capture ------------------------------------------------------------------

class TimingLog:
    """Named per-tick columns (``array`` typecodes), at most ``limit`` rows.

    ``append(*values)`` takes one value per column in the order given;
    ``column(name)`` is the live ``array`` (for in-place updates, e.g. the
    plant filling in when a pulse's command arrived)."""

    def __init__(self, limit: int, **columns: str) -> None:
        self.limit = limit
        self.names = tuple(columns)
        self._cols = tuple(array(tc) for tc in columns.values())
        self._by_name = dict(zip(self.names, self._cols))

    def __len__(self) -> int:
        return len(self._cols[0])

    @property
    def full(self) -> bool:
        return len(self._cols[0]) >= self.limit

    def append(self, *values) -> None:
        if len(self._cols[0]) < self.limit:
            for col, v in zip(self._cols, values, strict=True):
                col.append(v)

    def column(self, name: str) -> array:
        return self._by_name[name]

    def arrays(self) -> dict[str, np.ndarray]:
        return {n: (np.frombuffer(a, dtype=a.typecode) if len(a) else np.zeros(0, a.typecode))
                for n, a in self._by_name.items()}

    def save(self, path: str | Path, **extra: Any) -> Path:
        return atomic_savez(path, **self.arrays(), **extra)


# -- the node's common state ------------------------------------------------------------

class NodeBase:
    """Common state and helpers of a CAN node (see the module docstring)."""

    def __init__(self, bus: can.BusABC, meta: dict | None = None) -> None:
        self.bus = bus
        self.meta: dict[str, Any] = dict(meta or {})
        self.rx: dict[str, int] = {}
        self.tx: dict[str, int] = {}
        self.ignored = 0
        self.stop_requested = False
        self.closed = False

    @staticmethod
    def _count(table: dict, name: str) -> None:
        table[name] = table.get(name, 0) + 1

    def _send(self, packer, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=packer.frame_id, is_extended_id=False, data=data))
        self._count(self.tx, packer.name)

    def request_stop(self, why: str) -> None:
        """End the node's run loop at its next turn (SIGINT/SIGTERM, or a caller)."""
        self.stop_requested = True
        self.meta["stopped_by"] = why


# -- signals and the end ----------------------------------------------------------------

@contextlib.contextmanager
def signal_hooks(hooks: Mapping[int, Callable[[str], None]]) -> Iterator[dict[int, Any]]:
    """Install ``hooks`` (signum -> fn(signal name)); restore the old handlers on exit.
    Outside the main thread nothing is installed (yields the installed ones)."""
    old: dict[int, Any] = {}

    def wrap(fn):
        return lambda signum, frame: fn(signal.Signals(signum).name)  # noqa: ARG005

    try:
        for s, fn in hooks.items():
            try:
                old[s] = signal.signal(s, wrap(fn))
            except (ValueError, OSError):      # not the main thread: the caller handles signals
                pass
        yield old
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def run_node(node, loop: Callable[[], None], hooks: Mapping[int, Callable[[str], None]] | None = None) -> None:
    """Run ``loop()`` with SIGINT/SIGTERM -> ``node.request_stop(name)`` and
    ``hooks``; always ``node.close()`` afterwards (see the module docstring)."""
    all_hooks: dict[int, Callable[[str], None]] = {signal.SIGINT: node.request_stop,
                                                   signal.SIGTERM: node.request_stop}
    all_hooks.update(hooks or {})
    with signal_hooks(all_hooks):
        try:
            loop()
        except BaseException as exc:
            node.meta["stopped_by"] = f"exception: {type(exc).__name__}: {exc}"
            raise
        finally:
            node.close()
