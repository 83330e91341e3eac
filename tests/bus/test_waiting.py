"""bus/waiting.py: ReaderBackpressure on a fake bus and a fake clock; poll_recv on an in-process bus;
AdaptivePoll on a scripted bus."""

from __future__ import annotations

import threading

import can

from bus.inproc import InProcBus
from bus.waiting import AdaptivePoll, ReaderBackpressure, poll_recv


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


class _Scripted:
    """recv(0) answers from a script (True: a frame at the first poll, False:
    none within the poll); recv(timeout) is the blocking receive, counted."""

    def __init__(self, script):
        self.script = list(script)
        self.polling = None
        self.blocking = 0
        self.polls = 0

    def recv(self, timeout=None):
        if timeout == 0:
            self.polls += 1
            return "frame" if self.polling else None
        self.blocking += 1
        return "frame"


def _adaptive_run(script, **kw):
    bus = _Scripted(script)
    now = [0]

    def clock():                                    # each read moves 50 us on
        now[0] += 50_000
        return now[0]

    ap = AdaptivePoll(200_000, clock_ns=clock, **kw)
    polled = []
    for hit in script:
        bus.polling = hit
        before = bus.polls
        assert ap.recv(bus, 0.05) == "frame"
        polled.append(bus.polls > before)
    return ap, bus, polled


def test_adaptive_poll_keeps_polling_while_the_polls_hit():
    ap, bus, polled = _adaptive_run([True] * 50)
    assert all(polled) and bus.blocking == 0
    assert ap.stats() == {"budget_us": 200.0, "polls": 50, "hits": 50, "misses": 0, "backoffs": 0}


def test_adaptive_poll_backs_off_after_misses_and_doubles_the_back_off():
    # 4 misses in a row: the next 8 receives block at once; 4 more misses: 16
    ap, bus, polled = _adaptive_run([False] * 4 + [False] * 8 + [False] * 4 + [True] * 16 + [True] * 3,
                                    backoff=8, max_backoff=64)
    assert polled[:4] == [True] * 4 and not any(polled[4:12])
    assert polled[12:16] == [True] * 4 and not any(polled[16:32])
    assert all(polled[32:])                         # a hit resets the back-off
    assert ap.backoffs == 2 and ap.hits == 3 and ap.misses == 8
    assert bus.blocking == 8 + 8 + 16               # every miss and every backed-off receive blocked


def test_adaptive_poll_with_no_budget_always_blocks():
    bus = _Scripted([True])
    bus.polling = True
    ap = AdaptivePoll(0)
    assert ap.recv(bus, 0.05) == "frame" and bus.polls == 0 and bus.blocking == 1
