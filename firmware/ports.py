"""The bus layer plugged into the firmware: codec packers and E2E from bus/.

``sensor_ports(db, max_delta_counter)`` gives the ISR its ``Ports``:
bus.e2e's LeanChecker for SensorFrame (CRC and alive-counter status only:
the ISR keeps its own E2E window, so the Checker's state machine would be
wasted), bus.codec's SensorFrame unpack and ServoCommand pack, and bus.e2e's
Protector for ServoCommand.  No CRC or bit
layout is written in firmware/: the DBC and bus/ are the only source.
"""

from __future__ import annotations

from cantools.database.can import Database

from bus import e2e
from bus.codec import Codec

from .isr import Ports


def sensor_ports(db: Database, codec: Codec | None = None, *, max_delta_counter: int = 2) -> Ports:
    codec = codec or Codec(db)
    checker = e2e.lean_checker_for(db, "SensorFrame", max_delta_counter=max_delta_counter)
    protector = e2e.protector_for(db, "ServoCommand")
    return Ports(checker.check, codec.packer("SensorFrame").unpack, codec.packer("ServoCommand").pack,
                 protector.protect, int(e2e.OK), int(e2e.OK_SOME_LOST))
