"""The hub bridging a press_ipc channel: socketcand clients and press_ipc nodes see each other's frames."""

from __future__ import annotations

import os
import uuid

import can
import pytest

from bus import ipc
from bus.hub import Hub
from bus.transport import open_bus
from tests.helpers import hub_ready, poll


@pytest.fixture
def channel():
    name = f"br-{os.getpid()}-{uuid.uuid4().hex[:10]}"
    yield name
    assert not ipc.channel_dir(name).exists(), f"{ipc.channel_dir(name)} left behind"


def _frames(bus, n, timeout=5.0):
    out = []

    def more():
        m = bus.recv(0.05)
        if m is not None:
            out.append((m.arbitration_id, m.is_extended_id, bytes(m.data)))
        return len(out) >= n

    poll(more, timeout)
    return out


def test_bridge_both_ways_in_order(channel):
    bridge_bus = can.Bus(interface="press_ipc", channel=channel)
    node = can.Bus(interface="press_ipc", channel=channel)
    try:
        with Hub(port=0, settle_s=0.05, bridges={"can0": bridge_bus}) as hub:
            client = open_bus("socketcand", "can0", host="127.0.0.1", port=hub.port)
            try:
                hub_ready(hub, 1)
                assert poll(lambda: node.stats["peers"] == 1, 5.0)
                sent = [(0x100 + k, k % 3 == 1, bytes(range(k % 9))) for k in range(50)]
                for i, e, d in sent:
                    node.send(can.Message(arbitration_id=i, is_extended_id=e, data=d))
                assert _frames(client, 50) == sent            # press_ipc -> hub clients
                back = [(0x7E0 + k % 8, False, bytes([k])) for k in range(20)]
                for i, e, d in back:
                    client.send(can.Message(arbitration_id=i, is_extended_id=e, data=d))
                assert _frames(node, 20) == back              # hub clients -> press_ipc
                st = hub.bridge_stats()[0]
                assert st["frames_in"] == 50 and st["frames_out"] == 20 and st["errors"] == 0
            finally:
                client.shutdown()
    finally:
        node.shutdown()
        bridge_bus.shutdown()


def test_bridge_only_on_its_hub_channel(channel):
    bridge_bus = can.Bus(interface="press_ipc", channel=channel)
    node = can.Bus(interface="press_ipc", channel=channel)
    try:
        with Hub(port=0, settle_s=0.05, bridges={"can1": bridge_bus}) as hub:
            other = open_bus("socketcand", "can0", host="127.0.0.1", port=hub.port)
            mine = open_bus("socketcand", "can1", host="127.0.0.1", port=hub.port)
            try:
                hub_ready(hub, 2)
                other.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01"))
                mine.send(can.Message(arbitration_id=0x321, is_extended_id=False, data=b"\x02"))
                assert _frames(node, 1) == [(0x321, False, b"\x02")]
                assert node.recv(0.2) is None
            finally:
                other.shutdown()
                mine.shutdown()
    finally:
        node.shutdown()
        bridge_bus.shutdown()


def test_bad_bridge_channel_is_refused(channel):
    b = can.Bus(interface="press_ipc", channel=channel)
    try:
        with pytest.raises(ValueError, match="bridge hub channel"):
            Hub(port=0, bridges={"bad channel!": b})
    finally:
        b.shutdown()
