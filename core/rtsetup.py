"""Process set-up for timing runs: garbage collector, CPU affinity, timer slack, scheduling.

A node process (``press firmware``/``press plant``) given ``--rt-gc``,
``--rt-cpus``, ``--rt-timer-slack-ns`` or ``--rt-fifo`` applies them once,
before its loop starts (``apply``), and records what it actually got (the
request, the result, or why it failed) in its summary (``meta.timing_setup``),
so a timing report states the conditions it was measured under:

* ``gc``: ``freeze`` collects once, moves every object alive into the
  permanent generation (``gc.freeze``) and disables the collector for the
  rest of the process (the nodes allocate per frame but create no cycles
  in the loop, so reference counting frees it all); ``off`` only disables;
  ``on`` leaves Python's default;
* ``cpus``: ``os.sched_setaffinity`` to these CPUs (refused CPUs are
  reported, not fatal);
* ``timer_slack_ns``: ``prctl(PR_SET_TIMERSLACK)``; Linux rounds every
  ``select`` timeout of a normal thread up by 50 µs by default, a sixth of
  the 300 µs crank period at 20 r/min;
* ``fifo``: ``SCHED_FIFO`` at this priority (root or CAP_SYS_NICE; off by
  default: it shifts the machine's load onto everyone else's jobs).

No logging is set up here: the nodes log nothing per frame, and python-can's
socketcand client logger is raised to ERROR by bus.transport.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import os
from typing import Any

PR_SET_TIMERSLACK = 29
GC_MODES = ("on", "off", "freeze")


def add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("timing set-up (recorded in the summary's meta.timing_setup)")
    g.add_argument("--rt-gc", choices=GC_MODES, default=None,
                   help="garbage collector in the loop: freeze (collect, gc.freeze, disable), off, on")
    g.add_argument("--rt-cpus", default=None, metavar="LIST", help="CPU affinity, e.g. 1 or 0,1")
    g.add_argument("--rt-timer-slack-ns", type=int, default=None, metavar="NS",
                   help="timer slack of the process (Linux default 50000 ns)")
    g.add_argument("--rt-fifo", type=int, default=None, metavar="PRIO", help="SCHED_FIFO at this priority (1..99)")


def parse_cpus(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-")
            out.extend(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def _libc():
    return ctypes.CDLL(None, use_errno=True)


def timer_slack_ns() -> int | None:
    """The process's timer slack (ns, its main thread's), None where unknown."""
    try:
        with open(f"/proc/{os.getpid()}/timerslack_ns") as fh:
            return int(fh.read())
    except (OSError, ValueError):
        return None


def apply(gc_mode: str | None = None, cpus: list[int] | None = None, timer_slack: int | None = None,
          fifo: int | None = None) -> dict[str, Any]:
    """Apply the requested settings; return what is in force afterwards (and errors)."""
    got: dict[str, Any] = {"pid": os.getpid()}
    if gc_mode == "freeze":
        gc.collect()
        gc.freeze()
        gc.disable()
    elif gc_mode == "off":
        gc.disable()
    got["gc"] = {"requested": gc_mode or "on", "enabled": gc.isenabled(), "frozen_objects": gc.get_freeze_count()}
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
        except (OSError, ValueError) as exc:
            got["cpus_error"] = f"{type(exc).__name__}: {exc}"
    try:
        got["cpus"] = sorted(os.sched_getaffinity(0))
    except OSError:
        got["cpus"] = None
    if timer_slack is not None:
        try:
            if _libc().prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(timer_slack), 0, 0, 0) != 0:
                got["timer_slack_error"] = os.strerror(ctypes.get_errno())
        except (OSError, AttributeError) as exc:
            got["timer_slack_error"] = str(exc)
    got["timer_slack_ns"] = timer_slack_ns()
    if fifo is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
        except (OSError, AttributeError) as exc:
            got["fifo_error"] = f"{type(exc).__name__}: {exc}"
    try:
        pol = os.sched_getscheduler(0)
        got["scheduler"] = {os.SCHED_OTHER: "SCHED_OTHER", getattr(os, "SCHED_FIFO", -1): "SCHED_FIFO"}.get(pol, pol)
        got["priority"] = os.sched_getparam(0).sched_priority
    except (OSError, AttributeError):
        pass
    return got


def apply_from_args(args: argparse.Namespace) -> dict[str, Any] | None:
    """``apply`` for the ``add_arguments`` options; None when none was given."""
    gc_mode, cpus = getattr(args, "rt_gc", None), getattr(args, "rt_cpus", None)
    slack, fifo = getattr(args, "rt_timer_slack_ns", None), getattr(args, "rt_fifo", None)
    if gc_mode is None and cpus is None and slack is None and fifo is None:
        return None
    return apply(gc_mode, parse_cpus(cpus) if cpus else None, slack, fifo)
