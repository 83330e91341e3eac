"""argparse type functions shared by every ``press`` subcommand: checked at parse time.

A bad value on the command line stops the command before anything starts,
with one line naming the option, the value and what is allowed (argparse
prefixes ``argument --rpm:``; rig/cli.py prints it without the usage block):

    press run: error: argument --rpm: 0 is out of range (allowed 1 .. 120 r/min)

* ``number(lo, hi, unit, integer=False, lo_open=False)``: a number in an
  inclusive range (``lo_open``: strictly above ``lo``); ``from_node(node)``
  takes the range and unit of a schema ``Num`` (the YAML files' bounds);
* ``existing_file``: a path naming a readable file (a missing one is
  refused here rather than by the first ``open`` deep in a run).
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import Callable

from .schema import Num


def _fmt(v: float) -> str:
    return str(int(v)) if float(v).is_integer() and abs(v) < 1e15 else f"{v:g}"


def number(lo: float = -math.inf, hi: float = math.inf, unit: str = "", *, integer: bool = False,
           lo_open: bool = False) -> Callable[[str], float]:
    """An argparse ``type``: ``text`` as a (finite) number in the range, else ArgumentTypeError."""
    kind = "an integer" if integer else "a number"
    u = f" {unit}" if unit else ""
    if lo_open and math.isinf(hi):
        allowed = f"{kind} above {_fmt(lo)}{u}"
    elif lo_open:
        allowed = f"{kind} above {_fmt(lo)}, at most {_fmt(hi)}{u}"
    elif math.isinf(lo) and math.isinf(hi):
        allowed = f"{kind}{u}"
    elif math.isinf(hi):
        allowed = f"{kind} >= {_fmt(lo)}{u}"
    elif math.isinf(lo):
        allowed = f"{kind} <= {_fmt(hi)}{u}"
    else:
        allowed = f"{_fmt(lo)} .. {_fmt(hi)}{u}"

    def parse(text: str) -> float:
        try:
            v = int(text, 0) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {kind} (allowed {allowed})") from None
        if not math.isfinite(v) or v < lo or v > hi or (lo_open and v == lo):
            raise argparse.ArgumentTypeError(f"{text} is out of range (allowed {allowed})")
        return v

    parse.__name__ = "integer" if integer else "number"
    return parse


def from_node(node: Num, **kw) -> Callable[[str], float]:
    """``number`` with the range and unit of a schema ``Num`` (keywords override)."""
    args = dict(lo=node.lo, hi=node.hi, unit=node.unit, integer=node.integer)
    args.update(kw)
    return number(args.pop("lo"), args.pop("hi"), args.pop("unit"), **args)


def existing_file(text: str) -> str:
    """An argparse ``type``: a path to a readable regular file (returned as given)."""
    p = Path(text)
    if not p.exists():
        raise argparse.ArgumentTypeError(f"{text}: file not found")
    if p.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: is a directory, not a file")
    if not os.access(p, os.R_OK):
        raise argparse.ArgumentTypeError(f"{text}: not readable (permission denied)")
    return text


#: --deadline-ms (lockstep): how long the plant waits for a pulse's command before it
#: counts a missed deadline.  An emulated guest under a frame flood needs minutes.
MAX_DEADLINE_MS = 3_600_000.0
deadline_ms_arg = number(0.0, MAX_DEADLINE_MS, "ms", lo_open=True)


#: --lockstep-poll-us (both nodes, lockstep): poll the bus this long before blocking,
#: backing off where the polls run out (bus/waiting.py AdaptivePoll); 0 blocks at once.
MAX_LOCKSTEP_POLL_US = 100_000.0
DEFAULT_LOCKSTEP_POLL_US = 200.0        # above a pulse's round trip, far below a deadline
LOCKSTEP_POLL_HELP = ("lockstep: poll the bus this long for the next frame, yielding the CPU between polls, "
                      "before blocking in it: the peer's frame is then picked up without the host's wake-up "
                      "latency; after 4 polls in a row that run out (a loaded host) the node blocks at once "
                      "for a while, so the polls do not take the CPU its peer needs; 0: always block at once "
                      "(default: %(default)g)")


def add_lockstep_poll(p: argparse.ArgumentParser) -> None:
    """``--lockstep-poll-us`` on a node's or a run's parser (``args.lockstep_poll_us``)."""
    p.add_argument("--lockstep-poll-us", type=number(0.0, MAX_LOCKSTEP_POLL_US, "us"),
                   default=DEFAULT_LOCKSTEP_POLL_US, metavar="US", help=LOCKSTEP_POLL_HELP)


__all__ = ["number", "from_node", "existing_file", "deadline_ms_arg", "MAX_DEADLINE_MS", "add_lockstep_poll",
           "DEFAULT_LOCKSTEP_POLL_US",
           "MAX_LOCKSTEP_POLL_US"]
