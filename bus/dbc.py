"""The message database: where config/press.dbc lives and how it is read.

``config/press.dbc`` is the CAN contract between the firmware, the plant and
the monitors; cantools reads it.  Everything in ``bus/`` that needs a
message's layout, rate or protection parameters derives it from the loaded
database (never from constants copied out of the file), through the small
accessors here:

* ``e2e_data_id(msg)``     the message's 16-bit E2E data id (``E2EDataID``
                           attribute; ``None`` when the message is not
                           protected, i.e. the attribute is absent or 0);
* ``send_type(msg)``       ``"Cyclic"``, ``"Event"`` or ``"CrankPulse"``
                           (``GenMsgSendType``);
* ``cycle_time_ms(msg)``   ``GenMsgCycleTime`` (ms, ``None`` if 0/absent);
* ``min_interval_ms(msg)`` ``GenMsgDelayTime`` for event messages (ms);
* ``deadline_pulses(msg)`` ``DeadlinePulses`` for crank-paced messages.

A file that is missing or does not parse raises ``core.schema.ConfigError``
naming the file, so every ``press`` subcommand reports it the same way.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cantools
from cantools.database.can import Database, Message

from core.schema import ConfigError

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_DBC = REPO_ROOT / "config" / "press.dbc"


def load_database(path: str | Path = DEFAULT_DBC) -> Database:
    """Load a DBC file with cantools (strict: overlapping signals are errors)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(p, "", "DBC file not found")
    try:
        db = cantools.database.load_file(str(p), database_format="dbc", strict=True)
    except Exception as exc:  # cantools raises several parser error types
        raise ConfigError(p, "", f"cannot read DBC: {type(exc).__name__}: {exc}") from None
    return db


def _attr(msg: Message, name: str, default: Any = None) -> Any:
    dbc = msg.dbc
    if dbc is not None and name in dbc.attributes:
        return dbc.attributes[name].value
    return default


def e2e_data_id(msg: Message) -> int | None:
    """The message's E2E data id, or None if it carries no protection."""
    v = _attr(msg, "E2EDataID", 0)
    return int(v) if v else None


def send_type(msg: Message) -> str:
    """``GenMsgSendType`` as a string (cantools maps the enum index)."""
    return msg.send_type or "Cyclic"


def cycle_time_ms(msg: Message) -> int | None:
    return msg.cycle_time or None


def min_interval_ms(msg: Message) -> int | None:
    v = _attr(msg, "GenMsgDelayTime", 0)
    return int(v) if v else None


def deadline_pulses(msg: Message) -> int | None:
    v = _attr(msg, "DeadlinePulses", 0)
    return int(v) if v else None


def protected_messages(db: Database) -> list[Message]:
    """Messages carrying the CRC8 + alive-counter layout (E2EDataID set)."""
    return [m for m in db.messages if e2e_data_id(m) is not None]
