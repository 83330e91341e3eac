"""`press faults`: run the fault scenarios and print one table.

Scenarios are rig/fault_scenarios/'s (``SCENARIOS``): each runs the real nodes
(in process on the fault bench, or as separate processes through ``press
run``'s ``execute``), injects one kind of fault with bus.inject and
reports the injected fault, the detection latency in crank pulses and
milliseconds (simulated time on the bench; the controller's own clock for the
separate processes), the outcome (safe state and the faults latched, or
tolerated) and whether the invariant held: no command outside the slider's
soft limits, the punch never below the die-protection floor
(press.yaml ``safety.die_floor_mm``), also on the stroke the punch makes from
where the slider came to rest.

    press faults                       every scenario (about 2 minutes here)
    press faults -k spoof -k drops     the scenarios whose name contains a pattern
    press faults --no-process          skip the separate-process runs
    press faults --list                names only
    press faults --json out.json       the rows with every detail

Every random choice takes ``--seed`` (default 1), printed and recorded.
Exit status 0 when every scenario met its own checks (a scenario that shows
a hazard on purpose -- safe_state hold, the amplifier's alarm left out of
the safety chain -- meets them by showing it; its invariant column says
"NO (as designed)" and the note says why), 1 otherwise.
"""

from __future__ import annotations

import json
import sys
import textwrap
import time
from pathlib import Path

from .bench import FIRMWARE_IMPL
from .fault_scenarios import SCENARIOS, FaultScenario, Result


def select(patterns: list[str] | None = None, process: bool = True) -> list[FaultScenario]:
    out = [s for s in SCENARIOS if process or not s.process]
    if patterns:
        out = [s for s in out if any(p in s.name for p in patterns)]
    return out


def run(scenarios: list[FaultScenario], seed: int = 1, log=None) -> list[Result]:
    rows = []
    for s in scenarios:
        t = time.monotonic()
        try:
            r = s.fn(seed)
        except Exception as exc:  # a scenario that crashes is a failed scenario, not a crashed command
            r = Result(name=s.name, injected="-", mode="-", outcome=f"error: {type(exc).__name__}: {exc}",
                       checks={"ran": False})
        r.details["wall_s"] = round(time.monotonic() - t, 2)
        r.details["key"] = s.name
        rows.append(r)
        if log:
            log(f"{s.name}: {'ok' if r.passed else 'FAILED ' + ', '.join(k for k, v in r.checks.items() if not v)}"
                f" ({r.details['wall_s']:.1f} s)")
    return rows


def _fmt_lat(r: Result) -> tuple[str, str]:
    p = "-" if r.latency_pulses is None else str(r.latency_pulses)
    ms = "-" if r.latency_ms is None else f"{r.latency_ms:.1f}"
    return p, ms


#: the plain table's width unless --wide: long cells wrap inside their column
TABLE_COLUMNS = 100
_NARROW_HEAD = ("scenario", "injected", "mode", "pulses", "ms", "outcome", "invariant", "checks")
_WRAPPED = (1, 2, 5)          # injected fault, mode, outcome: share what the other columns leave


def format_table(rows: list[Result], markdown: bool = False, width: int | None = TABLE_COLUMNS) -> str:
    """The table: Markdown, one line per scenario (``width=None``, --wide), or at most ``width``
    columns with long cells wrapped (latency columns: "pulses" and "ms" after the injection)."""
    head = ("scenario", "injected fault", "mode", "latency (pulses)", "latency (ms)", "outcome", "invariant",
            "checks")
    body = []
    for r in rows:
        p, ms = _fmt_lat(r)
        inv = "-" if r.invariant is None else ("yes" if r.invariant else "NO")
        if not r.expect_invariant and not r.invariant:
            inv += " (as designed)"
        body.append((r.name, r.injected, r.mode, p, ms, r.outcome, inv, "pass" if r.passed else "FAIL"))
    if markdown:
        out = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
        out += ["| " + " | ".join(c.replace("|", "/") for c in row) + " |" for row in body]
        return "\n".join(out)
    if width is not None:
        return _wrapped_table(_NARROW_HEAD, body, width)
    w = [max(len(head[i]), *(len(x[i]) for x in body)) if body else len(head[i]) for i in range(len(head))]
    out = ["  ".join(h.ljust(w[i]) for i, h in enumerate(head)), "  ".join("-" * x for x in w)]
    out += ["  ".join(c.ljust(w[i]) for i, c in enumerate(x)) for x in body]
    return "\n".join(out)


def _wrapped_table(head: tuple[str, ...], body: list[tuple[str, ...]], width: int) -> str:
    w = [max([len(head[i])] + [len(x[i]) for x in body]) for i in range(len(head))]
    fixed = sum(x for i, x in enumerate(w) if i not in _WRAPPED) + 2 * (len(w) - 1)
    room = max(8 * len(_WRAPPED), width - fixed)
    want = sum(w[i] for i in _WRAPPED)
    if want > room:
        # each wrapped column keeps its longest word (no word is split); the rest of the room is shared
        # in proportion to what each would take beyond that
        floor = {i: max([len(head[i])] + [len(word) for x in body for word in x[i].split()]) for i in _WRAPPED}
        extra = {i: w[i] - floor[i] for i in _WRAPPED}
        spare = max(0, room - sum(floor.values()))
        total = sum(extra.values()) or 1
        for i in _WRAPPED:
            w[i] = floor[i] + spare * extra[i] // total
    out = ["  ".join(h.ljust(w[i]) for i, h in enumerate(head)).rstrip(), "  ".join("-" * x for x in w)]
    for row in body:
        cells = [textwrap.wrap(c, w[i], break_on_hyphens=False) or [""] for i, c in enumerate(row)]
        for n in range(max(len(c) for c in cells)):
            out.append("  ".join((c[n] if n < len(c) else "").ljust(w[i]) for i, c in enumerate(cells)).rstrip())
    return "\n".join(out)


LEGEND = ("latency: from the injection instant (the first injected fault, or for random faults the one that "
          "caused it) to the controller's fault latch or the amplifier's quick stop, whichever comes first; "
          "milliseconds of simulated time on the bench, of the controller's lockstep clock for the separate "
          "processes.  invariant: controller and amplifier targets and the slider inside the soft limits, the "
          "true punch above safety.die_floor_mm, and, in a safe state, the stroke from where the slider rests "
          "(none when the clutch-brake stopped the crank).")


def format_notes(rows: list[Result]) -> str:
    out = [LEGEND, ""]
    for r in rows:
        line = f"- {r.name}: {r.notes}"
        failed = [k for k, v in r.checks.items() if not v]
        if failed:
            line += f" [failed checks: {', '.join(failed)}]"
        out.append(line)
    return "\n".join(out)


def register(sub) -> None:
    p = sub.add_parser("faults", help="fault injection scenarios: detection latency, outcome, safety invariant",
                       description=__doc__.splitlines()[0])
    p.add_argument("-k", dest="patterns", action="append", default=None, metavar="PATTERN",
                   help="run the scenarios whose name contains PATTERN (repeatable)")
    p.add_argument("--no-process", action="store_true", help="skip the separate-process scenarios")
    p.add_argument("--seed", type=int, default=1, help="seed of every injector and of the plant noise (default 1)")
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    p.add_argument("--json", default=None, metavar="FILE", help="write every row with its details as JSON")
    p.add_argument("--markdown", action="store_true", help="print the table as Markdown")
    p.add_argument("--wide", action="store_true",
                   help=f"one line per scenario however wide (default: at most {TABLE_COLUMNS} columns, long "
                        "cells wrapped; latency in crank pulses and ms)")
    p.add_argument("--impl", choices=("python", "c"), default="python",
                   help="the firmware's ISR in every scenario: Python or its C port (default %(default)s)")
    p.set_defaults(func=cmd_faults)


def cmd_faults(args) -> int:
    chosen = select(args.patterns, process=not args.no_process)
    if args.list:
        for s in chosen:
            print(f"{s.name:22s} {s.group}{'  (separate processes)' if s.process else ''}")
        return 0
    if not chosen:
        print("press faults: no scenario matches", file=sys.stderr)
        return 2
    print(f"press faults: {len(chosen)} scenarios, seed {args.seed}, firmware {args.impl}", file=sys.stderr, flush=True)
    FIRMWARE_IMPL.set(args.impl)
    rows = run(chosen, seed=args.seed, log=lambda s: print("  " + s, file=sys.stderr, flush=True))
    print(format_table(rows, markdown=args.markdown, width=None if args.wide else TABLE_COLUMNS))
    print()
    notes = format_notes(rows)
    if not args.wide:
        notes = "\n".join(textwrap.fill(line, TABLE_COLUMNS, subsequent_indent="  ") if line else ""
                          for line in notes.splitlines())
    print(notes)
    if args.json:
        Path(args.json).write_text(json.dumps({"seed": args.seed, "rows": [r.row() for r in rows]}, indent=2,
                                              default=str) + "\n")
    return 0 if all(r.passed for r in rows) else 1
