"""Opening a python-can bus from configuration (every ``press`` command that touches a bus).

``open_bus(interface, channel, bitrate, **kwargs)`` resolves the bus
configuration exactly as python-can does (``can.util.load_config``): the
given arguments win, then ``can.rc``, the ``CAN_INTERFACE`` /
``CAN_CHANNEL`` / ``CAN_BITRATE`` / ``CAN_CONFIG`` (JSON) environment
variables, then the ``[default]`` section of the config files (on Linux
``~/can.conf``, ``/etc/can.conf``, ``~/.can``, ``~/.canrc``; later ones
win) or of ``config_file``; an argument given as ``None`` is simply not
given.
Then, for the ``socketcand`` interface and our lean client of the same
protocol, ``press_socketcand`` (bus/socketcand.py), the defaults of our
loopback hub are filled in where nothing configured them: host 127.0.0.1, port 29536,
channel ``can0``, ``tcp_tune=True`` (TCP_NODELAY; without it Nagle's
algorithm and delayed ACKs add up to ~40 ms to small frames).

Supported and tested: ``virtual`` (in-process), ``socketcand`` (``press hub``
or a real socketcand daemon), ``socketcan`` (vcan0/can0 where the kernel has
AF_CAN; this project's CI machine has not, so those tests skip with the
reason), ``press_ipc`` (bus/ipc.py, the hub-less local bus; a bad channel
name or ``queue_frames`` is a ConfigError).  Any other python-can interface
works by construction: its options pass through ``**kwargs`` / ``--bus-kwargs``.

``peer_closed(bus)`` tells a quiet socketcand bus from one whose server went
away (python-can's client does not notice end of stream).

``add_bus_arguments(parser)`` adds python-can's own CLI options
(``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``, ``--fd``,
``--data-bitrate``, ``--timing``, ``--bus-kwargs KEY=VALUE ...``; the same
as ``python -m can.logger``), and ``bus_from_args(args)`` opens the bus
from the parsed namespace.  ``-i`` takes any interface python-can knows
(``can.VALID_INTERFACES``: its own and those installed through the
``can.interface`` entry points); ``interface_name`` is that argparse type,
shared by every subcommand, with a "did you mean" for a misspelt one.

Before a bus is opened, ``check_reachable`` refuses (ConfigError, one line)
what would otherwise fail late or obscurely: ``socketcan`` on a kernel
without AF_CAN (python-can's ``OSError: [Errno 97]`` names neither the
channel nor SocketCAN), and, with ``probe=True`` (the commands a user
points at a server: ``press record``, ``press monitor``, the rig's -i), a
socketcand address nobody listens on (python-can retries the connection for
10 s, then raises TimeoutError).  The probe is one TCP connection closed at
once (a hub counts it as a rejected client), so the nodes the rig starts
on its own hub do not probe.
"""

from __future__ import annotations

import argparse
import difflib
import errno
import logging
import socket
from typing import Any

import can
import can.cli
import can.util

from core.schema import ConfigError

#: seconds to wait for a socketcand server's TCP accept before calling it unreachable
PROBE_TIMEOUT_S = 2.0

DEFAULT_SOCKETCAND_HOST = "127.0.0.1"
DEFAULT_SOCKETCAND_PORT = 29536
DEFAULT_SOCKETCAND_CHANNEL = "can0"

#: python-can's socketcand client and ours (bus/socketcand.py): the same protocol and defaults
SOCKETCAND_INTERFACES = ("socketcand", "press_socketcand")

_ORIGIN = "python-can bus configuration"
_NAMESPACE_KEYS = ("interface", "channel", "bitrate", "fd", "data_bitrate", "timing", "can_filters")


def resolve_bus_config(interface: str | None = None, channel: Any = None, bitrate: int | None = None, *,
                       context: str | None = None, config_file: str | None = None, **kwargs: Any) -> dict:
    """The keyword arguments ``can.Bus`` will get (see the module docstring)."""
    given: dict[str, Any] = {k: v for k, v in kwargs.items() if v is not None}
    for key, value in (("interface", interface), ("channel", channel), ("bitrate", bitrate)):
        if value is not None:
            given[key] = value
    try:
        cfg = dict(can.util.load_config(path=config_file, config=given, context=context))
    except can.CanInterfaceNotImplementedError as exc:
        if given.get("interface") is None and "None" in str(exc):
            raise ConfigError(
                _ORIGIN, "interface",
                "no CAN interface given: pass -i/--interface (e.g. -i socketcand for `press hub`, -i virtual), "
                "set CAN_INTERFACE, or add an `interface =` line to the [default] section of ~/.canrc") from None
        raise ConfigError(_ORIGIN, "interface",
                          f"{exc} (allowed: {', '.join(sorted(can.VALID_INTERFACES))})") from None
    except (ValueError, TypeError) as exc:
        raise ConfigError(_ORIGIN, "", str(exc)) from None
    if cfg.get("interface") in SOCKETCAND_INTERFACES:
        cfg.setdefault("host", DEFAULT_SOCKETCAND_HOST)
        cfg.setdefault("port", DEFAULT_SOCKETCAND_PORT)
        cfg.setdefault("tcp_tune", True)
        if cfg.get("channel") is None:
            cfg["channel"] = DEFAULT_SOCKETCAND_CHANNEL
    return cfg


def open_bus(interface: str | None = None, channel: Any = None, bitrate: int | None = None, *,
             probe: bool = False, **kwargs: Any) -> can.BusABC:
    """Open a python-can Bus; ``None`` arguments fall back to python-can's configuration.

    Extra keyword arguments go to the interface (``host``/``port`` for
    socketcand, ``receive_own_messages`` for virtual ...); ``context`` and
    ``config_file`` select a section / file of python-can's configuration.
    """
    cfg = resolve_bus_config(interface, channel, bitrate, **kwargs)
    cfg.pop("context", None)
    cfg.pop("config_file", None)
    check_reachable(cfg, probe=probe)
    if cfg.get("interface") == "socketcand":
        _quiet_socketcand_client()
    try:
        return can.Bus(**cfg)
    except (can.CanInterfaceNotImplementedError, ImportError) as exc:
        raise ConfigError(_ORIGIN, "interface", f"{cfg.get('interface')}: {exc}") from None
    except can.CanInitializationError as exc:
        if isinstance(exc, ValueError):      # a bad argument (bus.ipc.IpcArgumentError): exit 2, one line
            raise ConfigError(_ORIGIN, "channel" if "channel" in str(exc) else "bus-kwargs", str(exc)) from None
        raise
    except OSError as exc:
        if exc.errno == errno.EAFNOSUPPORT and cfg.get("interface") == "socketcan":
            raise ConfigError("-i socketcan", "", f"cannot open channel {cfg.get('channel')!r}: this kernel has "
                              "no SocketCAN (AF_CAN); use `press hub` and -i socketcand, or -i press_ipc") from None
        if isinstance(exc, TimeoutError):
            raise _unreachable(cfg, exc) from None
        raise


def _unreachable(cfg: dict, exc: Exception) -> ConnectionError:
    where = f"{cfg.get('host')}:{cfg.get('port')}"
    return ConnectionError(f"cannot reach a socketcand server at {where} (is `press hub` running?): {exc}")


def check_reachable(cfg: dict, probe: bool = True) -> None:
    """ConfigError now for a bus that cannot be opened (see the module docstring)."""
    iface = cfg.get("interface")
    if iface == "socketcan":
        ok, why = af_can_available()
        if not ok:
            raise ConfigError("-i socketcan", "", f"cannot open channel {cfg.get('channel')!r}: no SocketCAN "
                              f"on this host ({why}); use `press hub` and -i socketcand, or -i press_ipc")
    elif iface in SOCKETCAND_INTERFACES and probe:
        host, port = cfg.get("host"), cfg.get("port")
        try:
            socket.create_connection((host, int(port)), timeout=PROBE_TIMEOUT_S).close()
        except (TypeError, ValueError):
            raise ConfigError(f"-i {iface}", "port", f"{port!r} is not a TCP port (allowed 1 .. 65535)") from None
        except OSError as exc:
            raise ConfigError(f"-i {iface}", "", f"nothing listens at {host}:{port} ({exc.strerror or exc}): "
                              "start `press hub` first, or name the server with --bus-kwargs host=H port=P"
                              ) from None


def _quiet_socketcand_client() -> None:
    """python-can's socketcand client logs a WARNING for every TCP read that
    ends inside a frame ("Got incomplete message"), which is normal stream
    behaviour and would flood stderr at thousands of frames/s.  Raise that
    logger to ERROR unless the user configured its level."""
    lg = logging.getLogger("can.interfaces.socketcand.socketcand")
    if lg.level == logging.NOTSET:
        lg.setLevel(logging.ERROR)


def interface_name(text: str) -> str:
    """argparse ``type`` of ``-i/--interface``: a python-can interface name, else a one-line error."""
    allowed = sorted(can.VALID_INTERFACES)
    if text in allowed:
        return text
    close = difflib.get_close_matches(text, allowed, n=1, cutoff=0.6)
    hint = f"did you mean {close[0]!r}? " if close else ""
    raise argparse.ArgumentTypeError(f"{text!r} is not a python-can interface ({hint}allowed: {', '.join(allowed)})")


INTERFACE_HELP = ("python-can interface: any of python-can's or an installed plug-in's (socketcand for `press "
                  "hub`, press_ipc, virtual, socketcan, pcan, kvaser ...)")


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add python-can's bus options (-i/-c/-b, --fd, --timing, --bus-kwargs ...); -i takes ``interface_name``."""
    can.cli.add_bus_arguments(parser)
    for action in parser._actions:
        if action.dest == "interface":
            action.choices = None            # python-can's fixed list, checked by interface_name instead
            action.type = interface_name
            action.metavar = "INTERFACE"
            action.help = INTERFACE_HELP + "; default: python-can's configuration (CAN_INTERFACE, ~/.canrc)"


def bus_from_args(args: argparse.Namespace, *, probe: bool = False, **overrides: Any) -> can.BusABC:
    """Open the bus described by ``add_bus_arguments``' options (absent ones fall back);
    ``probe``: refuse a socketcand server nobody runs at once (see ``check_reachable``)."""
    kw: dict[str, Any] = {}
    for key in _NAMESPACE_KEYS:
        if getattr(args, key, None) is not None:
            kw[key] = getattr(args, key)
    kw.update(getattr(args, "bus_kwargs", None) or {})
    kw.update(overrides)
    return open_bus(probe=probe, **kw)


def af_can_available() -> tuple[bool, str]:
    """Whether this kernel offers SocketCAN (AF_CAN raw sockets), and why not."""
    if not hasattr(socket, "AF_CAN"):
        return False, "this Python has no socket.AF_CAN (not Linux?)"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return False, f"the kernel refuses AF_CAN sockets ({exc.strerror}); load the can/can_raw/vcan modules"
    s.close()
    return True, ""


def peer_closed(bus: can.BusABC) -> bool:
    """True if a TCP-based bus (python-can's socketcand client) reached end of stream.

    python-can 4.6.1's socketcand client does not notice that the server went
    away: an empty read just yields no frame, so ``recv(timeout)`` spins
    until the timeout and returns None, forever.  Call this after a ``None``
    to tell "quiet bus" from "hub gone" (it peeks at the client's socket;
    other interfaces always answer False).
    """
    own = getattr(bus, "peer_closed", None)
    if callable(own):                       # bus.socketcand.PressSocketcandBus knows
        return own()
    sock = getattr(bus, "_SocketCanDaemonBus__socket", None)
    if not isinstance(sock, socket.socket):
        return False
    try:
        return sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
    except (BlockingIOError, InterruptedError):
        return False
    except OSError:
        return True
