"""bus/waiting.py: ReaderBackpressure on a fake bus and a fake clock; poll_recv on an in-process bus."""

from __future__ import annotations

import threading

import can

from bus.inproc import InProcBus
from bus.waiting import ReaderBackpressure, poll_recv


class _Bus:
    def __init__(self, backlog):
        self.backlog = backlog          # peer -> bytes, a list consumed per unread_bytes() call
        self.stats = {"queue_frames": 100}

    def unread_bytes(self):
        return {p: (v.pop(0) if len(v) > 1 else v[0]) for p, v in self.backlog.items()}


def _bp(bus, **kw):
    t = [0.0]

    def sleep(dt):
        t[0] += dt

    return ReaderBackpressure(bus, every=2, step_s=0.01, give_up_s=1.0, sleep=sleep, clock=lambda: t[0], **kw), t


def test_holds_while_a_reader_is_more_than_half_its_queue_behind():
    limit = 100 * 768 // 2
    bus = _Bus({"rec": [limit + 1, limit + 1, limit + 1, 0], "fw": [0]})
    bp, t = _bp(bus)
    bp.hold()                          # not a check call (every 2)
    assert t[0] == 0.0
    bp.hold()
    assert bp.waits == 1 and abs(t[0] - 0.03) < 1e-9 and bp.given_up == []


def test_gives_up_on_a_reader_that_never_reads():
    bus = _Bus({"stuck": [10**6]})
    bp, t = _bp(bus)
    bp.hold(), bp.hold()
    assert bp.given_up == ["stuck"] and t[0] > 1.0
    t0 = t[0]
    bp.hold(), bp.hold()               # left to drop from then on: no more waiting
    assert t[0] == t0


def test_a_bus_without_backlog_figures_never_holds():
    class Plain:
        pass

    bp, t = _bp(Plain())
    for _ in range(10):
        bp.hold()
    assert t[0] == 0.0 and bp.waits == 0


def test_poll_recv_picks_up_a_frame_that_comes_within_the_budget():
    a, b = InProcBus("poll-recv"), InProcBus("poll-recv")
    try:
        t = threading.Timer(0.02, lambda: a.send(can.Message(arbitration_id=0x10, data=b"\x01")))
        t.start()
        msg = poll_recv(b, 2_000_000_000)                       # within 2 s: the frame, long before
        t.join()
        assert msg is not None and msg.arbitration_id == 0x10 and bytes(msg.data) == b"\x01"
    finally:
        a.shutdown()
        b.shutdown()


def test_poll_recv_gives_up_after_its_budget_or_on_stop():
    b = InProcBus("poll-recv-empty")
    now = [0]

    def clock():                                                # each read moves 10 us on
        now[0] += 10_000
        return now[0]

    try:
        assert poll_recv(b, 100_000, clock_ns=clock) is None
        assert now[0] <= 130_000                                # about ten polls, not more
        calls = []
        assert poll_recv(b, 10**12, stop=lambda: calls.append(1) or len(calls) > 3, clock_ns=clock) is None
        assert len(calls) == 4
    finally:
        b.shutdown()
