"""Forward a bus's traffic to a second python-can bus (``press run --mirror-*``).

A ``Mirror`` is a python-can ``Listener``: every frame it is given (by a
``can.Notifier`` on the rig's own bus client, or by the rig for the frames
it sends itself) goes out on the mirror bus -- any python-can interface: a
second adapter, ``socketcan`` vcan1, ``virtual`` for an in-process tool, a
``socketcand`` server another host's tool connects to -- so an external
monitor (``cantools monitor``, ``python -m can.viewer``, a vendor tool on a
second adapter) sees the run without joining its bus.

The mirror never slows the run down or stops it: a send that fails (a full
transmit queue, an adapter gone) is counted in ``dropped`` with the first
error kept in ``error``; frames are copied (``can.Message``) so the mirror
bus may stamp them.  ``bus_args_from(args, prefix)`` turns
``--mirror-interface/--mirror-channel/--mirror-bitrate/--mirror-bus-kwargs``
into ``open_bus`` keyword arguments.
"""

from __future__ import annotations

import threading
from typing import Any

import can
import can.util

from core.schema import ConfigError

from .transport import open_bus


class Mirror(can.Listener):
    def __init__(self, bus: can.BusABC, *, timeout: float = 0.0) -> None:
        self.bus = bus
        self.timeout = timeout
        self.sent = 0
        self.dropped = 0
        self.error: str | None = None
        self._lock = threading.Lock()
        self._closed = False

    def on_message_received(self, msg: can.Message) -> None:
        copy = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                           is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame,
                           is_fd=msg.is_fd, dlc=msg.dlc, data=bytes(msg.data), timestamp=msg.timestamp,
                           check=False)
        with self._lock:
            if self._closed:
                return
            try:
                self.bus.send(copy, timeout=self.timeout)
                self.sent += 1
            except (can.CanError, OSError, ValueError) as exc:
                self.dropped += 1
                if self.error is None:
                    self.error = f"{type(exc).__name__}: {exc}"

    __call__ = on_message_received

    def stats(self) -> dict:
        return {"channel": str(getattr(self.bus, "channel_info", "?")), "sent": self.sent,
                "dropped": self.dropped, "error": self.error}

    def stop(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self.bus.shutdown()

    close = stop


def add_mirror_arguments(parser) -> None:
    """``--mirror-interface``, ``--mirror-channel``, ``--mirror-bitrate``, ``--mirror-bus-kwargs``."""
    g = parser.add_argument_group("mirror (forward the run's bus to a second python-can interface)")
    g.add_argument("--mirror-interface", default=None, metavar="INTERFACE",
                   help="python-can interface of the mirror bus (e.g. socketcan, pcan, virtual); off by default")
    g.add_argument("--mirror-channel", default=None, metavar="CHANNEL", help="channel of the mirror bus")
    g.add_argument("--mirror-bitrate", type=int, default=None, metavar="BITRATE", help="bit rate of the mirror bus")
    g.add_argument("--mirror-bus-kwargs", nargs="+", default=None, metavar="KEY=VALUE",
                   help="extra arguments of the mirror bus (e.g. host=127.0.0.1 port=29537)")


def bus_args_from(args) -> dict[str, Any] | None:
    """open_bus keyword arguments of the mirror options (None: no mirror)."""

    iface = getattr(args, "mirror_interface", None)
    if not iface:
        if getattr(args, "mirror_channel", None) or getattr(args, "mirror_bus_kwargs", None):
            raise ConfigError("--mirror-channel/--mirror-bus-kwargs", "", "a mirror needs --mirror-interface too")
        return None
    kw: dict[str, Any] = {"interface": iface}
    if args.mirror_channel is not None:
        kw["channel"] = args.mirror_channel
    if args.mirror_bitrate is not None:
        kw["bitrate"] = args.mirror_bitrate
    for item in args.mirror_bus_kwargs or []:
        if "=" not in item:
            raise ConfigError("--mirror-bus-kwargs", "", f"{item!r} is not KEY=VALUE")
        k, v = item.split("=", 1)
        kw[k] = can.util.cast_from_string(v)      # python-can's own --bus-kwargs conversion
    return kw


def open_mirror(kw: dict[str, Any] | None) -> Mirror | None:
    if not kw:
        return None

    return Mirror(open_bus(**kw))
