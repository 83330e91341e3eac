"""Waiting on a python-can bus with microsecond resolution.

``bus.recv(timeout)`` sleeps with the interface's own primitive; some round
the timeout up to whole milliseconds (``epoll``: press_ipc; ``poll``), so a
150 µs wait becomes 1 ms.  ``readable_waiter(bus)`` returns ``wait(dt) ->
bool``: ``select.select`` on ``bus.fileno()`` (microseconds; an epoll
descriptor is itself pollable), True when a frame may be ready to
``recv(0)``; or None when the bus has no descriptor (python-can
``virtual``), in which case the caller keeps ``recv(timeout)``.

``ReaderBackpressure(bus)``: lockstep only.  press_ipc never blocks a
sender: a reader more than its queue behind loses frames.  A lockstep run
has no wall clock to keep, so the node that paces it (the plant) calls
``hold()`` once a pulse; every ``every`` calls it reads the backlog of each
peer (``bus.unread_bytes()``, SIOCOUTQ) and, while one holds more than half
its queue, sleeps in ``step_s`` steps, so a slow recorder (a normal-priority
rig on a loaded host) slows the run instead of losing frames.  A peer that
stays above for ``give_up_s`` (a stuck or stopped reader) is left to drop
from then on, and counted.  A bus without ``unread_bytes`` (other
interfaces, an injector's wrapper) makes ``hold`` a no-op.

``poll_recv(bus, budget_ns, stop)``: lockstep, before a blocking ``recv``:
``recv(0)`` in a loop, yielding the CPU between polls, for at most
``budget_ns`` (or until ``stop()``).  A frame that comes within the budget
is picked up without the host's wake-up latency (tens of microseconds on a
virtual machine, twice per crank pulse across two processes), for the CPU
of the poll; the caller blocks as before when it returns None.
"""

from __future__ import annotations

import os
import select
import time


def poll_recv(bus, budget_ns: int, stop=lambda: False, clock_ns=time.perf_counter_ns):
    """The first frame ``bus.recv(0)`` gives within ``budget_ns``, else None (module docstring)."""
    recv, yield_ = bus.recv, os.sched_yield
    end = clock_ns() + budget_ns
    while True:
        msg = recv(0)
        if msg is not None:
            return msg
        if clock_ns() >= end or stop():
            return None
        yield_()


def recv_polled(bus, poll_ns: int, timeout: float | None, stop=lambda: False):
    """``poll_recv`` for ``poll_ns`` (0: not at all), then ``bus.recv(timeout)``."""
    msg = poll_recv(bus, poll_ns, stop) if poll_ns else None
    return bus.recv(timeout=timeout) if msg is None else msg


def readable_waiter(bus):
    try:
        fd = bus.fileno()
    except (NotImplementedError, AttributeError, OSError, ValueError):
        return None
    if not isinstance(fd, int) or fd < 0:
        return None
    sel = select.select
    rl = [fd]

    def wait(dt: float) -> bool:
        return bool(sel(rl, (), (), max(dt, 0.0))[0])

    return wait


class ReaderBackpressure:
    """Lockstep: let the slowest reader catch up (see the module docstring)."""

    def __init__(self, bus, every: int = 64, step_s: float = 0.0005, give_up_s: float = 2.0,
                 skb_bytes: int = 768, sleep=time.sleep, clock=time.monotonic) -> None:
        self._unread = getattr(bus, "unread_bytes", None)
        stats = getattr(bus, "stats", None)
        depth = stats.get("queue_frames") if isinstance(stats, dict) else None
        if self._unread is None or not depth:
            self._unread = None
        self.limit = (depth or 0) * skb_bytes // 2
        self.every, self.step_s, self.give_up_s = every, step_s, give_up_s
        self._sleep, self._clock = sleep, clock
        self._n = 0
        self.waits = 0              # hold() calls that slept
        self.waited_s = 0.0
        self.given_up: list[str] = []

    def hold(self) -> None:
        if self._unread is None:
            return
        self._n += 1
        if self._n % self.every:
            return
        t0 = None
        while True:
            behind = [p for p, b in self._unread().items() if b > self.limit and p not in self.given_up]
            if not behind:
                break
            now = self._clock()
            if t0 is None:
                t0 = now
                self.waits += 1
            elif now - t0 > self.give_up_s:
                self.given_up.extend(behind)
                break
            self._sleep(self.step_s)
        if t0 is not None:
            self.waited_s += self._clock() - t0

    def stats(self) -> dict:
        return {"waits": self.waits, "waited_s": round(self.waited_s, 4), "given_up": list(self.given_up)}
