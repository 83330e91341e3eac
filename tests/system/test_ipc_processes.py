"""press_ipc (bus/ipc.py) across processes: fan-out, a killed peer, a peer that never reads, can.logger."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import can
import pytest

from bus import ipc
from tests.helpers import wait_until

REPO = Path(__file__).resolve().parents[2]
NODE = Path(__file__).resolve().parent / "ipc_node.py"

pytestmark = pytest.mark.slow


@pytest.fixture
def channel():
    name = f"t-{os.getpid()}-{uuid.uuid4().hex[:10]}"
    yield name
    assert not ipc.channel_dir(name).exists(), f"{ipc.channel_dir(name)} left behind"


def _node(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(NODE), *args], cwd=REPO, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)


def _line(p: subprocess.Popen) -> dict:
    line = p.stdout.readline()
    assert line, f"node exited early (rc {p.poll()})"
    return json.loads(line)


def _wait(cond, timeout=20.0):
    wait_until(cond, timeout, "the condition")


def test_fan_out_three_processes(channel):
    k = 250                     # below the queue depth (256): no frame may drop however the nodes are scheduled
    nodes = [_node("fanout", channel, str(i), "3", str(k)) for i in range(3)]
    try:
        for p in nodes:
            assert _line(p) == {"ready": True}
        for p in nodes:
            p.stdin.write("go\n")
            p.stdin.flush()
        res = [_line(p) for p in nodes]
    finally:
        for p in nodes:
            p.communicate(timeout=60)
    for r in res:
        others = {str(i) for i in range(3)} - {str(r["idx"])}
        assert r["own"] == 0
        assert set(r["counts"]) == others and all(r["counts"][s] == k for s in others), r
        assert all(r["complete"][s] for s in others), r
        assert r["stats"]["rx_dropped"] == 0 and r["stats"]["tx"] == k and r["stats"]["tx_dropped_full"] == 0


def test_killed_peer_does_not_block_the_sender_and_is_dropped(channel):
    sender = can.Bus(interface="press_ipc", channel=channel)
    healthy = can.Bus(interface="press_ipc", channel=channel)
    victim = _node("lazy", channel)
    try:
        name = _line(victim)["name"]
        _wait(lambda: sender.stats["peers"] == 2 and healthy.stats["peers"] == 2)
        assert (ipc.channel_dir(channel) / name).exists()
        victim.send_signal(signal.SIGKILL)
        victim.wait(20)
        n = 100
        for i in range(n):
            sender.send(can.Message(arbitration_id=0x20, is_extended_id=False, data=i.to_bytes(2, "little")))
        got = []
        while len(got) < n and (m := healthy.recv(2.0)) is not None:
            got.append(int.from_bytes(m.data, "little"))
        assert got == list(range(n))
        st = sender.stats
        assert st["peers"] == 1 and st["peers_dead"] == 1 and st["tx"] == n
        assert sender.peer_names == [healthy.node_name]
        assert not (ipc.channel_dir(channel) / name).exists()       # its stale file removed
        healthy.recv(0.05)
        assert healthy.stats["peers"] == 1                          # noticed the dead one's end of stream
    finally:
        victim.kill()
        victim.communicate(timeout=20)
        sender.shutdown()
        healthy.shutdown()


def test_peer_that_never_reads_drops_and_counts(channel):
    sender = can.Bus(interface="press_ipc", channel=channel)
    lazy = _node("lazy", channel)
    try:
        name = _line(lazy)["name"]
        _wait(lambda: sender.stats["peers"] == 1)
        n = 2000
        for i in range(n):                      # never blocks: the lazy peer's queue fills, the rest drops
            sender.send(can.Message(arbitration_id=0x30, is_extended_id=False, data=i.to_bytes(4, "little")))
        st = sender.stats
        depth = n - st["tx_dropped_full"]
        assert depth == st["queue_frames"] == 256
        assert st["tx_dropped_full_per_peer"] == {name: n - depth} and st["peers"] == 1
        lazy.stdin.write(f"drain {depth}\n")
        lazy.stdin.flush()
        assert _line(lazy)["got"] == list(range(depth))
        sender.send(can.Message(arbitration_id=0x31, is_extended_id=False, data=b"\x00"))
        res = _line(lazy)
        assert res["marker"] == 0x31
        assert res["stats"]["rx_dropped"] == n - depth and res["stats"]["rx"] == depth + 1
    finally:
        if lazy.poll() is None and not lazy.stdin.closed:
            lazy.kill()
        lazy.communicate(timeout=30)
        sender.shutdown()


def test_stock_can_logger_records_every_frame(channel, tmp_path):
    log = tmp_path / "frames.log"
    sender = can.Bus(interface="press_ipc", channel=channel)
    logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "press_ipc", "-c", channel, "-f", str(log)],
                              cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait(lambda: sender.stats["peers"] == 1 or logger.poll() is not None)
        assert logger.poll() is None, logger.communicate()
        sent = []
        for k in range(500):
            ext = k % 5 == 2
            m = can.Message(arbitration_id=(0x1000000 + k) if ext else 0x100 + k % 0x600, is_extended_id=ext,
                            data=bytes((k + i) & 0xFF for i in range(k % 9)))
            sent.append((m.arbitration_id, m.is_extended_id, bytes(m.data)))
            sender.send(m)
            if k % 100 == 99:                    # keep within the queue: wait until the logger has read it
                _wait(lambda: sum(sender.unread_bytes().values()) == 0)
        # a sentinel read after everything else means every frame before it went to the logger's writer
        _wait(lambda: sum(sender.unread_bytes().values()) == 0)
        sender.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"END"))
        _wait(lambda: sum(sender.unread_bytes().values()) == 0)
        assert sender.stats["tx_dropped_full"] == 0
    finally:
        logger.send_signal(signal.SIGINT)
        out, err = logger.communicate(timeout=30)
        sender.shutdown()
    assert logger.returncode == 0, err
    assert "PressIpcBus" in out
    got = [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in can.LogReader(str(log))]
    if got and got[-1] == (0x7FF, False, b"END"):
        got.pop()
    assert len(got) == len(sent)
    assert got == sent
