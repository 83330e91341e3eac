"""A node's connection to the DBC: packers, E2E protectors and checkers, value tables, ids.

Every bus client (firmware/node.py, plant/node.py, rig/operator.py) takes
what it needs from config/press.dbc through one ``Wiring(db)``:

* ``packer(name)``       the message's ``bus.codec`` packer (cached);
* ``frame_id(name)``     its CAN id;
* ``protector(name)``    a fresh ``bus.e2e.Protector`` (own alive counter);
* ``checker(name, **kw)``a fresh ``bus.e2e.Checker`` (own receive state);
* ``values(message, signal)`` the signal's value table as ``{spelling: raw}``
  where the spelling is the DBC's label in snake case (``"FaultReset"`` ->
  ``"fault_reset"``, ``"OpenLoop"`` -> ``"open_loop"``, ``"PID"`` ->
  ``"pid"``): the same spelling the YAML files and the command line use;
* ``names(message, signal)`` the reverse, ``{raw: "FAULT"}`` with the DBC's
  own labels (for reports);
* ``heartbeats()``       ``{node: frame id}`` of the ``<Node>Heartbeat``
  messages (``"controller"``, ``"amplifier"``, ``"plant"``).

A message or signal the DBC lacks raises ``KeyError`` naming it, so a
node built against a different file fails at construction, not mid-run.
"""

from __future__ import annotations

import re

from cantools.database.can import Database

from . import e2e
from .codec import Codec, CodecError, Packer

_CAMEL = re.compile(r"(?<=[a-z0-9])(?=[A-Z])|(?<=[A-Z])(?=[A-Z][a-z])")


def snake(label: str) -> str:
    """The DBC's CamelCase label in the YAML/CLI spelling: FaultReset -> fault_reset, PID -> pid."""
    return _CAMEL.sub("_", label).lower()


class Wiring:
    """One node's view of the DBC (see the module docstring)."""

    def __init__(self, db: Database, codec: Codec | None = None) -> None:
        self.db = db
        self.codec = codec if codec is not None else Codec(db)
        self._packers: dict[str, Packer] = {}

    def packer(self, name: str) -> Packer:
        p = self._packers.get(name)
        if p is None:
            try:
                p = self._packers[name] = self.codec.packer(name)
            except CodecError as exc:
                raise KeyError(f"{name}: not a message of the DBC ({exc})") from None
        return p

    def frame_id(self, name: str) -> int:
        return self.packer(name).frame_id

    def protector(self, name: str, **kw) -> e2e.Protector:
        return e2e.protector_for(self.db, name, **kw)

    def checker(self, name: str, **kw) -> e2e.Checker:
        return e2e.checker_for(self.db, name, **kw)

    def _choices(self, message: str, signal: str) -> dict[int, str]:
        sig = self.db.get_message_by_name(message).get_signal_by_name(signal)
        if not sig.choices:
            raise KeyError(f"{message}.{signal} has no value table in the DBC")
        return {int(k): str(v) for k, v in sig.choices.items()}

    def values(self, message: str, signal: str) -> dict[str, int]:
        """``{snake-case label: raw value}``, in raw-value order."""
        return {snake(v): k for k, v in sorted(self._choices(message, signal).items())}

    def names(self, message: str, signal: str) -> dict[int, str]:
        """``{raw value: DBC label}``."""
        return dict(sorted(self._choices(message, signal).items()))

    def heartbeats(self) -> dict[str, int]:
        return {snake(m.name[: -len("Heartbeat")]): m.frame_id for m in self.db.messages
                if m.name.endswith("Heartbeat")}
