"""`press rehearse SCENARIO.yaml`: the command line (options checked before anything starts)."""

from __future__ import annotations

import errno
import socket
import sys
from pathlib import Path

from bus.mirror import add_mirror_arguments, bus_args_from
from core.cliargs import existing_file, number
from core.schema import ConfigError
from planner.errors import RevisionError

from ..run import add_fifo_argument, add_node_bus_arguments, node_bus_args
from ..session import check_bus, check_run_name
from ..scenario import load_scenario
from ..session import resolve_fifo
from .job import rehearse
from .steps import Options


def register(sub) -> None:
    p = sub.add_parser("rehearse", help="run a rehearsal scenario (steps + expectations): pass or fail, JUnit XML",
                       description="`press rehearse SCENARIO.yaml`: a scripted rehearsal with a pass or fail.")
    p.add_argument("scenario", type=existing_file, help="scenario YAML (e.g. config/scenarios/sheet_forging_readiness.yaml)")
    p.add_argument("--external", choices=("firmware", "plant"), default=None,
                   help="this role is real hardware on the bus: start only the other side and the operator station")
    p.add_argument("--external-timeout", type=number(0.1, 3600, "s"), default=10.0,
                   help="seconds to wait for the external side's heartbeat (default: %(default)s)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default=None, help="override the scenario's mode")
    p.add_argument("--runs-dir", default="runs", help="parent of the run directories (default: %(default)s)")
    p.add_argument("--name", default=None, help="run directory name (default: scenario name + timestamp)")
    p.add_argument("--junit", default=None, help="JUnit XML report path (default: RUN_DIR/report.xml)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--impl", choices=("python", "c"), default="python",
                   help="the emulated controller's ISR: Python or its C port (default %(default)s)")
    p.add_argument("--check", action="store_true", help="only validate the scenario file and exit")
    p.add_argument("--port", type=number(1, 65535, integer=True), default=None,
                   help="TCP port of the loopback hub (implies --hub; default: a free one), so a monitor can "
                        "attach: press monitor -i socketcand --bus-kwargs port=PORT")
    add_node_bus_arguments(p)
    add_fifo_argument(p)
    add_mirror_arguments(p)
    p.set_defaults(func=cmd_rehearse)


def cmd_rehearse(args) -> int:
    sc = load_scenario(args.scenario)
    if args.check:
        print(f"{args.scenario}: {len(sc.steps)} steps, {len(sc.expect)} expectations: valid")
        return 0
    bus_args = node_bus_args(args)
    if args.port is not None:
        if bus_args:
            raise ConfigError("--port", "", "the port is the loopback hub's: do not combine it with -i/-c")
        _check_port_free(args.port)
    check_bus(bus_args)
    if args.name is not None:
        check_run_name(args.name)
    if args.fifo is not None:
        resolve_fifo(args.fifo)            # validated before anything starts
    opts = Options(hub_port=args.port, runs_dir=Path(args.runs_dir), name=args.name, external=args.external,
                   bus_args=bus_args, hub=args.hub or args.port is not None, fifo=args.fifo, mode=args.mode,
                   external_timeout_s=args.external_timeout, mirror=bus_args_from(args),
                   plots=not args.no_plots, junit=Path(args.junit) if args.junit else None,
                   impl=args.impl)
    try:
        _, summary = rehearse(sc, opts, log=lambda s: print(s, flush=True))
    except RevisionError as exc:        # the planner refuses the scenario's profile at its speed
        print(f"press rehearse: {args.scenario}: {exc}", file=sys.stderr)
        return 1
    return 0 if summary["rehearsal"]["passed"] else 1


def _check_port_free(port: int) -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)      # as the hub binds
    try:
        s.bind(("127.0.0.1", port))
    except OSError as exc:
        what = "already in use (another hub running?)" if exc.errno == errno.EADDRINUSE else exc.strerror
        raise ConfigError("--port", "", f"{port}: {what} (allowed: a free TCP port 1 .. 65535)") from None
    finally:
        s.close()
