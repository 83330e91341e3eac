"""A stop request ends the firmware node's loop at once: it handles no more
of the frames waiting on its bus, and its timers do not run after the
request.  (A controller far behind its bus, stopped by the rig, had latched
sensor_timeout on the silence after its backlog.)"""

from __future__ import annotations

from collections import deque

import can
import pytest

from bus.dbc import load_database
from bus.inproc import CaptureBus
from firmware.config import load_params
from firmware.node import FirmwareNode
from firmware.synthetic import synthetic_image

UNOWNED = 0x7E5     # an identifier nobody owns: the node counts it as ignored


class BacklogBus(CaptureBus):
    """Holds a backlog of frames; the first receive asks the node to stop."""

    def __init__(self, frames: int) -> None:
        super().__init__()
        self.backlog = deque(can.Message(arbitration_id=UNOWNED, is_extended_id=False, data=b"")
                             for _ in range(frames))
        self.node: FirmwareNode | None = None
        self.sent_at_stop: int | None = None

    def recv(self, timeout=None):  # noqa: ARG002
        if self.sent_at_stop is None:
            self.sent_at_stop = len(self.sent)
            self.node.request_stop("test")
        return self.backlog.popleft() if self.backlog else None


@pytest.mark.parametrize("spin", [False, True])
def test_a_stop_ends_the_drain_and_the_timers(spin):
    bus = BacklogBus(frames=20)
    clock = [0]

    def now_us() -> int:
        clock[0] += 1_000_000          # a second per reading: every timer would be due
        return clock[0]

    node = FirmwareNode(bus, synthetic_image(), load_params(), load_database(), lockstep=False, measure=False,
                        clock_us=now_us, spin=spin)
    bus.node = node
    node.run()
    assert node.ignored <= 1 and len(bus.backlog) >= 19     # at most the frame in hand
    assert len(bus.sent) == bus.sent_at_stop                 # no timer sent a frame after the request
    assert node.sup.faults.flags == 0
