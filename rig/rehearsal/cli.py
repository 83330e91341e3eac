"""`press rehearse SCENARIO.yaml`: the command line (options checked before anything starts)."""

from __future__ import annotations

import sys
from pathlib import Path

from bus.mirror import add_mirror_arguments, bus_args_from
from core.schema import ConfigError
from planner.errors import RevisionError

from ..run import add_fifo_argument, add_hub_argument, node_bus_args
from ..scenario import load_scenario
from ..session import resolve_fifo
from .job import rehearse
from .steps import Options


def register(sub) -> None:
    p = sub.add_parser("rehearse", help="run a rehearsal scenario (steps + expectations): pass or fail, JUnit XML",
                       description="`press rehearse SCENARIO.yaml`: a scripted rehearsal with a pass or fail.")
    p.add_argument("scenario", help="scenario YAML (e.g. config/scenarios/sheet_forging_readiness.yaml)")
    p.add_argument("--external", choices=("firmware", "plant"), default=None,
                   help="this role is real hardware on the bus: start only the other side and the operator station")
    p.add_argument("--external-timeout", type=float, default=10.0,
                   help="seconds to wait for the external side's heartbeat (default: %(default)s)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default=None, help="override the scenario's mode")
    p.add_argument("--runs-dir", default="runs", help="parent of the run directories (default: %(default)s)")
    p.add_argument("--name", default=None, help="run directory name (default: scenario name + timestamp)")
    p.add_argument("--junit", default=None, help="JUnit XML report path (default: RUN_DIR/report.xml)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--impl", choices=("python", "c"), default="python",
                   help="the emulated controller's ISR: Python or its C port (default %(default)s)")
    p.add_argument("--check", action="store_true", help="only validate the scenario file and exit")
    p.add_argument("-i", "--interface", default=None, help="python-can interface (default: a press_ipc channel of the run's own)")
    p.add_argument("-c", "--channel", default=None, help="python-can channel")
    p.add_argument("-b", "--bitrate", type=int, default=None, help="bit rate")
    p.add_argument("--bus-kwargs", nargs="+", default=None, metavar="KEY=VALUE", help="extra bus arguments")
    add_hub_argument(p)
    add_fifo_argument(p)
    add_mirror_arguments(p)
    p.set_defaults(func=cmd_rehearse)


def cmd_rehearse(args) -> int:
    sc = load_scenario(args.scenario)
    if args.check:
        print(f"{args.scenario}: {len(sc.steps)} steps, {len(sc.expect)} expectations: valid")
        return 0
    bus_args = node_bus_args(args)
    if args.fifo is not None:
        resolve_fifo(args.fifo)            # validated before anything starts
    if not 0.1 <= args.external_timeout <= 3600:
        raise ConfigError("--external-timeout", "", f"{args.external_timeout} is out of range (allowed 0.1 .. 3600 s)")
    opts = Options(runs_dir=Path(args.runs_dir), name=args.name, external=args.external, bus_args=bus_args,
                   hub=args.hub, fifo=args.fifo, mode=args.mode, external_timeout_s=args.external_timeout,
                   mirror=bus_args_from(args),
                   plots=not args.no_plots, junit=Path(args.junit) if args.junit else None,
                   impl=args.impl)
    try:
        _, summary = rehearse(sc, opts, log=lambda s: print(s, flush=True))
    except RevisionError as exc:        # the planner refuses the scenario's profile at its speed
        print(f"press rehearse: {args.scenario}: {exc}", file=sys.stderr)
        return 1
    return 0 if summary["rehearsal"]["passed"] else 1
