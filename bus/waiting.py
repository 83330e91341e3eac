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

``AdaptivePoll(budget_ns).recv(bus, timeout, stop)``: ``poll_recv`` for
the budget, then a blocking ``bus.recv(timeout)``, and it stops polling
where that does not pay.  A poll that runs its budget out (the peer did not answer in
time: it is starved of CPU, or slow) counts a miss; ``miss_limit``
consecutive misses make the next ``backoff`` receives block at once, each
further run of misses doubling the back-off (to ``max_backoff``), and a hit
resets it.  On a host with a free core per node every poll hits and the loop
runs without wake-ups; on a loaded one the poll soon stops taking the CPU
that the peer needs.  ``stats()``: polls, hits, misses, back-offs.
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


class AdaptivePoll:
    """Poll, then block; with a back-off when polling does not pay (module docstring)."""

    def __init__(self, budget_ns: int, miss_limit: int = 4, backoff: int = 64, max_backoff: int = 4096,
                 clock_ns=time.perf_counter_ns) -> None:
        self.budget_ns = int(budget_ns)
        self.miss_limit, self.backoff0, self.max_backoff = miss_limit, backoff, max_backoff
        self._clock_ns = clock_ns
        self._run = 0               # consecutive misses
        self._backoff = backoff     # the next back-off's length
        self._left = 0              # receives left to block at once
        self.polls = self.hits = self.misses = self.backoffs = 0

    def recv(self, bus, timeout: float | None, stop=lambda: False):
        if not self.budget_ns:
            return bus.recv(timeout=timeout)
        if self._left:
            self._left -= 1
            return bus.recv(timeout=timeout)
        self.polls += 1
        msg = poll_recv(bus, self.budget_ns, stop, self._clock_ns)
        if msg is not None:
            self.hits += 1
            self._run = 0
            self._backoff = self.backoff0
            return msg
        self.misses += 1
        self._run += 1
        if self._run >= self.miss_limit:
            self._run = 0
            self._left = self._backoff
            self._backoff = min(2 * self._backoff, self.max_backoff)
            self.backoffs += 1
        return bus.recv(timeout=timeout)

    def stats(self) -> dict:
        return {"budget_us": self.budget_ns / 1000, "polls": self.polls, "hits": self.hits,
                "misses": self.misses, "backoffs": self.backoffs}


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
