"""``press`` subcommands of the CAN layer: hub, busload, record, decode.

* ``press hub``      the loopback socketcand hub (bus/hub.py); prints
                     ``listening on HOST:PORT`` on stdout, counters on
                     stderr every ``--stats-interval`` s and at exit;
                     SIGINT/SIGTERM stop it cleanly (exit 0).
* ``press busload``  bus load and worst-case response times (bus/busload.py);
                     exit 2 if the loop frames cannot meet their deadline.
* ``press record``   record a bus (-i/-c/-b, python-can conventions) into a
                     log (candump .log by default; .blf/.asc/... by suffix).
* ``press decode``   a log of any python-can format -> CSV of DBC signals.
* ``press monitor``  live decoded view of the loop on any bus (bus/monitor.py).

Defaults come from config/bus.yaml (``--bus-config``); options override.
Exit status follows rig/cli.py: 0 ok, 1 failed, 2 bad input.
"""

from __future__ import annotations

import argparse
import errno
import logging
import signal
import sys
import threading
from pathlib import Path
import json

import can

from core.cliargs import existing_file, number
from core.schema import ConfigError
from core import rtsetup
from core.config import DEFAULT_MACHINE, load_machine

from .config import DEFAULT_BUS_CONFIG, load_bus_config
from .transport import DEFAULT_SOCKETCAND_CHANNEL, add_bus_arguments, bus_from_args
from .hub import Hub
from .busload import BusloadError, check_loop_deadlines, divider_table, format_analysis, format_divider_table
from .dbc import load_database
from .recorder import StopRequest, default_log_path, record, stop_signals, decode_log
from .monitor import Monitor, run_curses, run_plain


def _pick(option, configured):
    """A command-line option if given (even 0), else the configured value."""
    return configured if option is None else option


def _cfg(args: argparse.Namespace):
    return load_bus_config(args.bus_config)


def _log_to_stderr(name: str, level: int) -> None:
    lg = logging.getLogger(name)
    if not lg.handlers:
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
        lg.addHandler(h)
    lg.setLevel(level)
    lg.propagate = False


# -- press hub ---------------------------------------------------------------

def _shutdown_bridges(bridges: dict) -> None:
    for b in bridges.values():
        if isinstance(b, can.BusABC):
            b.shutdown()


def _cmd_hub(args: argparse.Namespace) -> int:
    cfg = _cfg(args).hub
    host = _pick(args.host, cfg.host)
    port = _pick(args.port, cfg.port)
    interval = _pick(args.stats_interval, cfg.stats_interval_s)
    _log_to_stderr("bus.hub", logging.WARNING if args.quiet else logging.INFO)
    bridges: dict = {}
    for spec in args.bridge or ():
        name, _, hub_ch = spec.partition("=")
        try:
            bridges[hub_ch or DEFAULT_SOCKETCAND_CHANNEL] = can.Bus(interface="press_ipc", channel=name)
        except (ValueError, can.CanInitializationError) as exc:
            print(f"press hub: error: --bridge {spec!r}: {exc} (allowed: a press_ipc channel name, "
                  f"optionally =HUB_CHANNEL)", file=sys.stderr)
            _shutdown_bridges(bridges)
            return 2
    try:
        hub = Hub(host, port, queue_frames=_pick(args.queue_frames, cfg.queue_frames),
                  settle_s=_pick(args.settle, cfg.settle_s), bitrate=args.bitrate, bridges=bridges)
    except ValueError as exc:
        print(f"press hub: error: {exc}", file=sys.stderr)
        _shutdown_bridges(bridges)
        return 2
    try:
        bound = hub.bind()
    except OSError as exc:
        _shutdown_bridges(bridges)
        if exc.errno == errno.EADDRINUSE:
            print(f"press hub: error: {host}:{port} is already in use (another hub running? use --port)",
                  file=sys.stderr)
        else:
            print(f"press hub: error: cannot listen on {host}:{port}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    setup = rtsetup.apply_from_args(args)   # before the loop thread starts: it inherits affinity and policy
    if setup:
        print(f"press hub: timing set-up {setup}", file=sys.stderr, flush=True)
    done = threading.Event()

    def on_signal(signum, frame):
        done.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        hub.start()
        wire = f"; emulating a {args.bitrate:,} bit/s wire" if args.bitrate else ""
        print(f"press hub: listening on {host}:{bound} (socketcand protocol; connect with "
              f"-i socketcand -c can0 --bus-kwargs host={host} port={bound}){wire}", flush=True)
        for hub_ch, b in bridges.items():
            print(f"press hub: bridging press_ipc channel {b.channel} to hub channel {hub_ch}", flush=True)
        while not done.wait(interval if interval > 0 else None):
            if hub.error is not None:
                break
            print(f"press hub: {hub.stats().summary()}", file=sys.stderr, flush=True)
            if hub._thread is not None and not hub._thread.is_alive():
                break
    finally:
        hub.stop()
        _shutdown_bridges(bridges)
        for s, h in old.items():
            signal.signal(s, h)
    st = hub.stats()
    print(f"press hub: stopped; {st.summary()}", file=sys.stderr, flush=True)
    if args.stats_json:
        doc = {"frames_in": st.frames_in, "frames_out": st.frames_out, "dropped": st.dropped,
               "clients_total": st.clients_total, "bitrate": args.bitrate, "wire": hub.wire_stats(),
               "bridges": hub.bridge_stats()}
        Path(args.stats_json).write_text(json.dumps(doc, indent=2) + "\n")
    for c in st.closed:
        if c.dropped:
            print(f"press hub: client {c.cid} ({c.peer}) lost {c.dropped} frames on a full queue", file=sys.stderr)
    return 1 if hub.error is not None else 0


# -- press busload ------------------------------------------------------------

def _int_list(text: str) -> list[int]:
    try:
        out = []
        for part in text.split(","):
            if "-" in part:
                a, b = part.split("-")
                out.extend(range(int(a), int(b) + 1))
            elif part.strip():
                out.append(int(part))
        return out
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a list like 1,2,4 or 1-6, got {text!r}") from None


def _cmd_busload(args: argparse.Namespace) -> int:
    cfg = _cfg(args)
    b = cfg.busload
    db = load_database(args.dbc or cfg.dbc)
    if args.pulses_per_rev is not None:
        ppr = args.pulses_per_rev
    else:
        ppr = load_machine(args.machine or DEFAULT_MACHINE).crank_encoder.pulses_per_rev
    divider = _pick(args.divider, b.control_divider)
    dividers = _pick(args.dividers, list(b.dividers))
    kw = dict(bitrate=_pick(args.bitrate, b.bitrate), crank_speed_rpm=_pick(args.rpm, b.crank_speed_rpm),
              pulses_per_rev=ppr, warn_utilisation=_pick(args.warn_utilisation, b.warn_utilisation),
              jitter_us=dict(b.jitter_us),
              isr_us=_pick(args.isr_us, b.isr_us))
    try:
        rows = divider_table(db, sorted(set(dividers) | {divider}), **kw)
    except BusloadError as exc:
        print(f"press busload: error: {exc}", file=sys.stderr)
        return 2
    chosen = next(a for a in rows if a.divider == divider)
    print(format_analysis(chosen))
    print()
    print(format_divider_table(rows, selected=divider))
    for w in chosen.warnings:
        print(f"press busload: warning: {w}", file=sys.stderr)
    try:
        check_loop_deadlines(chosen)
    except BusloadError as exc:
        ok = [a.divider for a in rows if a.loop_ok]
        hint = f"; smallest divider in the table that meets it: N={min(ok)}" if ok else ""
        print(f"press busload: error: {exc}{hint}", file=sys.stderr)
        return 2
    return 0


# -- press record / decode --------------------------------------------------------

def _cmd_record(args: argparse.Namespace) -> int:
    cfg = _cfg(args)
    path = Path(args.output) if args.output else default_log_path()
    flush = _pick(args.flush_interval, cfg.record.flush_interval_s)
    stop = StopRequest()        # a signal ends the loop at its next turn (flush_interval at most)
    with stop_signals(stop):
        bus = bus_from_args(args, probe=True)
        try:
            print(f"press record: recording {bus.channel_info} into {path}", file=sys.stderr, flush=True)
            s = record(bus, path, duration=args.duration, max_frames=args.max_frames,
                       idle_timeout=args.idle_timeout, flush_interval=flush, relative=args.relative_timestamps,
                       stop=stop)
        finally:
            bus.shutdown()
    print(f"press record: {s.frames} frames in {s.seconds:.1f} s -> {s.path} ({s.reason})", file=sys.stderr)
    return 1 if s.reason.startswith("bus error") else 0


def _cmd_decode(args: argparse.Namespace) -> int:
    cfg = _cfg(args)
    db = load_database(args.dbc or cfg.dbc)
    e2e = cfg.e2e.to_dict()
    src = Path(args.log)
    if not src.is_file():
        raise ConfigError(src, "", "log file not found")
    try:
        if args.output:
            Path(args.output).parent.mkdir(parents=True, exist_ok=True)
            with open(args.output, "w", newline="", encoding="utf-8") as out:
                s = decode_log(src, db, out, scaling=not args.raw, decode_choices=args.choices, e2e_options=e2e)
        else:
            s = decode_log(src, db, sys.stdout, scaling=not args.raw, decode_choices=args.choices, e2e_options=e2e)
    except ValueError as exc:  # python-can: unknown suffix / unreadable format
        raise ConfigError(src, "", f"cannot read log: {exc}") from None
    print(f"press decode: {src}: {s}" + (f" -> {args.output}" if args.output else ""), file=sys.stderr)
    return 0


def _cmd_monitor(args: argparse.Namespace) -> int:
    cfg = _cfg(args)
    db = load_database(args.dbc or cfg.dbc)
    mon = Monitor(db, e2e_options=cfg.e2e.to_dict(), window_s=args.window)
    with_curses = not args.plain and sys.stdout.isatty()
    with stop_signals():
        bus = bus_from_args(args, probe=True)
        try:
            if with_curses:
                n = run_curses(bus, mon, interval=args.interval, duration=args.duration)
            else:
                n = run_plain(bus, mon, interval=args.interval, duration=args.duration)
        except KeyboardInterrupt:
            n = mon.frames
        finally:
            bus.shutdown()
    print(f"press monitor: {n} frames", file=sys.stderr)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--bus-config", type=existing_file, default=str(DEFAULT_BUS_CONFIG), metavar="YAML",
                        help="CAN layer settings (default: config/bus.yaml)")

    p = subparsers.add_parser("hub", parents=[common], help="loopback CAN hub speaking the socketcand protocol",
                              description="Fan frames out between python-can socketcand clients (no SocketCAN "
                                          "needed).  Binds to loopback unless --host says otherwise.")
    p.add_argument("--host", default=None, help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=number(0, 65535, integer=True), default=None,
                   help="TCP port (default 29536; 0 picks a free one)")
    p.add_argument("--queue-frames", type=number(1, integer=True), default=None, help="per-client backlog before frames are dropped")
    p.add_argument("--settle", type=number(0, 60, "s"), default=None, metavar="S",
                   help="hold a new client's frames this long after its rawmode ok (default 0.1 s)")
    p.add_argument("--stats-interval", type=number(0, unit="s"), default=None, metavar="S",
                   help="print counters every S seconds (0: only at exit)")
    p.add_argument("-q", "--quiet", action="store_true", help="log only warnings (drops, rejected clients)")
    p.add_argument("--bitrate", type=number(1000, 1_000_000, "bit/s", integer=True), default=None, metavar="BIT/S",
                   help="emulate a classic CAN wire at this bit rate: frames delivered after their worst-case "
                        "stuffed transmission time, pending frames arbitrated by identifier (default: off)")
    p.add_argument("--bridge", action="append", default=None, metavar="NAME[=HUB_CHANNEL]",
                   help="join the press_ipc channel NAME to the hub channel HUB_CHANNEL (default can0): "
                        "socketcand clients see its frames and theirs go to it (repeatable)")
    p.add_argument("--stats-json", default=None, metavar="FILE",
                   help="at exit write the counters and the wire's response times per identifier to FILE")
    rtsetup.add_arguments(p)
    p.set_defaults(func=_cmd_hub)

    p = subparsers.add_parser("busload", parents=[common], help="bus load and worst-case response times",
                              description="Per message: worst-case stuffed length, rate, bus share and "
                                          "response time (Davis et al. 2007); a table of control dividers.  "
                                          "Exit 2 if the loop frames cannot meet their deadline.")
    p.add_argument("--dbc", type=existing_file, default=None, help="message database (default: config/press.dbc)")
    p.add_argument("--machine", type=existing_file, default=None, help="machine file for pulses/rev (default: config/press.yaml)")
    p.add_argument("--rpm", type=number(0, unit="r/min", lo_open=True), default=None,
                   help="crank speed, r/min (default 20)")
    p.add_argument("--pulses-per-rev", type=int, default=None, help="crank encoder pulses per revolution")
    p.add_argument("-b", "--bitrate", type=int, default=None, help="bit/s (default 1000000)")
    p.add_argument("-N", "--divider", type=int, default=None, help="control divider N (default 1)")
    p.add_argument("--dividers", type=_int_list, default=None, help="dividers for the table, e.g. 1-6 or 1,2,4")
    p.add_argument("--warn-utilisation", type=float, default=None, help="warn above this share (0..1)")
    p.add_argument("--isr-us", type=float, default=None, help="sensor reception -> command queued, us")
    p.set_defaults(func=_cmd_busload)

    p = subparsers.add_parser("record", parents=[common], help="record a CAN bus to a log file",
                              description="Record with python-can's writers: candump .log by default, "
                                          ".blf/.asc/.csv/.trc by suffix.  Flushed periodically; closed on "
                                          "exit, Ctrl-C, SIGTERM and when the bus connection closes.")
    add_bus_arguments(p)
    p.add_argument("-o", "--output", default=None, help="log file (default runs/bus-YYYYmmdd-HHMMSS.log)")
    p.add_argument("--duration", type=number(0, unit="s", lo_open=True), default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--max-frames", type=number(1, integer=True), default=None, help="stop after this many frames")
    p.add_argument("--idle-timeout", type=number(0, unit="s", lo_open=True), default=None, metavar="S",
                   help="stop after S s without frames")
    p.add_argument("--relative-timestamps", action="store_true",
                   help="timestamps in seconds from the first frame (default: the receive time, Unix epoch)")
    p.add_argument("--flush-interval", type=number(0, unit="s", lo_open=True), default=None, metavar="S",
                   help="flush at least every S s")
    p.set_defaults(func=_cmd_record)

    p = subparsers.add_parser("monitor", parents=[common], help="live decoded view of the loop frames on a bus",
                              description="Every message of the DBC in identifier order (the loop frames first): "
                                          "frames, rate, E2E status and the signals in engineering units, with "
                                          "the controller's state, mode and faults, the amplifier's state and the "
                                          "nodes' NMT states on top.  Curses when stdout is a terminal (q quits), "
                                          "else printed every --interval s.  Listens only.")
    add_bus_arguments(p)
    p.add_argument("--dbc", type=existing_file, default=None, help="message database (default: config/press.dbc)")
    p.add_argument("--interval", type=number(0.05, 60, "s"), default=1.0, metavar="S",
                   help="refresh every S seconds (default: %(default)s)")
    p.add_argument("--window", type=number(0.1, 60, "s"), default=1.0, metavar="S",
                   help="rates over the last S seconds (default: %(default)s)")
    p.add_argument("--duration", type=number(0, unit="s", lo_open=True), default=None, metavar="S",
                   help="stop after S seconds (default: until q, Ctrl-C or SIGTERM)")
    p.add_argument("--plain", action="store_true", help="print the screen every --interval s instead of curses")
    p.set_defaults(func=_cmd_monitor)

    p = subparsers.add_parser("decode", parents=[common], help="decode a CAN log into a CSV of DBC signals",
                              description="Read any log python-can's LogReader reads (.log, .asc, .blf, "
                                          ".csv, .trc ...) and decode it with the DBC.")
    p.add_argument("log", type=existing_file, help="log file")
    p.add_argument("-o", "--output", default=None, help="CSV file (default: stdout)")
    p.add_argument("--dbc", type=existing_file, default=None, help="message database (default: config/press.dbc)")
    p.add_argument("--raw", action="store_true", help="raw integer signal values (no scale/offset)")
    p.add_argument("--choices", action="store_true", help="value-table names instead of numbers")
    p.set_defaults(func=_cmd_decode)
