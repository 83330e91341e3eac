"""Waiting on a python-can bus with microsecond resolution.

``bus.recv(timeout)`` sleeps with the interface's own primitive; some round
the timeout up to whole milliseconds (``epoll``: press_ipc; ``poll``), so a
150 µs wait becomes 1 ms.  ``readable_waiter(bus)`` returns ``wait(dt) ->
bool``: ``select.select`` on ``bus.fileno()`` (microseconds; an epoll
descriptor is itself pollable), True when a frame may be ready to
``recv(0)``; or None when the bus has no descriptor (python-can
``virtual``), in which case the caller keeps ``recv(timeout)``.
"""

from __future__ import annotations

import select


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
