"""A precise wait: sleep to near the due time, then yield-spin to it.

``Pacer.wait_until(t)`` on an injected clock (``clock``: seconds, the
clock ``t`` is on; ``sleep(dt)``; ``yield_()``):

1. coarse: while more than ``margin_s`` remains, sleep ``remaining -
   margin_s`` (or call the caller's ``coarse(dt)`` instead, e.g. a bus
   receive with that timeout that handles what arrives);
2. fine: below ``margin_s``, spin on the clock, yielding the CPU
   (``os.sched_yield``) on every round while more than ``busy_s`` remains,
   and in a tight loop only for the last ``busy_s`` (default 20 µs);
3. return the lateness ``clock() - t`` at the return (>= 0; large when the
   coarse sleep itself woke after ``t``).

``margin_s`` is the host's wake-up latency: ``calibrate`` sleeps ``n``
times for ``probe_s`` and takes the ``quantile`` (default 0.9) of how late
each sleep woke, bounded to [``MIN_MARGIN_S``, ``MAX_MARGIN_S``]; so nine
coarse sleeps in ten wake before the due time and the spin takes them the
rest of the way.  A larger quantile buys punctuality with CPU: the spin
burns the CPU from the wake-up to the due time (``stats``: the spin's share
of the wall time and of the process's CPU, ``time.thread_time``), but every
round yields, so another runnable task on the same CPU runs instead.

No clock is read outside the injected ``clock``: the unit tests drive
every step with a fake clock.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

MIN_MARGIN_S = 20e-6
MAX_MARGIN_S = 2e-3
DEFAULT_BUSY_S = 20e-6


@dataclass
class PaceStats:
    waits: int = 0
    late: int = 0                 # waits that returned after the due time by more than busy_s
    coarse_calls: int = 0
    yields: int = 0
    spin_s: float = 0.0           # wall time spent in the fine phase
    spin_cpu_s: float = 0.0       # CPU time spent in the fine phase (thread_time)
    lateness_max_s: float = 0.0

    def as_dict(self, wall_s: float | None = None) -> dict:
        d = {"waits": self.waits, "late": self.late, "coarse_calls": self.coarse_calls, "yields": self.yields,
             "spin_s": round(self.spin_s, 6), "spin_cpu_s": round(self.spin_cpu_s, 6),
             "lateness_max_us": round(self.lateness_max_s * 1e6, 1)}
        if wall_s:
            d["spin_share_of_wall"] = round(self.spin_s / wall_s, 4)
            d["spin_cpu_share_of_wall"] = round(self.spin_cpu_s / wall_s, 4)
        return d


def calibrate(n: int = 200, probe_s: float = 200e-6, quantile: float = 0.9, *, clock=time.monotonic,
              sleep=time.sleep) -> dict:
    """The wake-up latency of ``sleep(probe_s)`` here and the margin it gives."""
    over = []
    for _ in range(n):
        t0 = clock()
        sleep(probe_s)
        over.append(max(0.0, clock() - t0 - probe_s))
    over.sort()
    q = over[min(len(over) - 1, int(quantile * len(over)))] if over else MAX_MARGIN_S
    margin = min(max(q, MIN_MARGIN_S), MAX_MARGIN_S)
    return {"n": n, "probe_us": probe_s * 1e6, "quantile": quantile,
            "median_us": round(over[len(over) // 2] * 1e6, 1) if over else None,
            "quantile_us": round(q * 1e6, 1), "max_us": round(over[-1] * 1e6, 1) if over else None,
            "margin_us": round(margin * 1e6, 1)}


class Pacer:
    """See the module docstring."""

    def __init__(self, margin_s: float, *, busy_s: float = DEFAULT_BUSY_S, clock=time.monotonic,
                 sleep=time.sleep, yield_=os.sched_yield, cpu_clock=time.thread_time) -> None:
        self.margin_s = float(margin_s)
        self.busy_s = float(busy_s)
        self.clock, self.sleep, self.yield_, self.cpu_clock = clock, sleep, yield_, cpu_clock
        self.stats = PaceStats()

    @classmethod
    def calibrated(cls, **kw) -> tuple["Pacer", dict]:
        cal = calibrate(**{k: kw[k] for k in ("n", "probe_s", "quantile", "clock", "sleep") if k in kw})
        kw = {k: v for k, v in kw.items() if k not in ("n", "probe_s", "quantile")}
        return cls(cal["margin_us"] * 1e-6, **kw), cal

    def wait_until(self, t: float, coarse=None, spin=None) -> float:
        """Return at (or just after) ``t``; the lateness in seconds (see the module docstring).

        ``coarse(dt)`` replaces the coarse sleep, ``spin()`` the yield of a
        fine round (a non-blocking poll, say); either returning True ends the
        wait early (the lateness is then negative: the time still left)."""
        clock = self.clock
        st = self.stats
        st.waits += 1
        rem = t - clock()
        margin = self.margin_s
        while rem > margin:
            st.coarse_calls += 1
            if coarse is None:
                self.sleep(rem - margin)
            elif coarse(rem - margin):
                return clock() - t
            rem = t - clock()
        if rem > 0:
            rem = self._fine(t, self.yield_ if spin is None else spin)
            if rem > 0:
                return -rem
        late = clock() - t
        if late > self.busy_s:
            st.late += 1
        if late > st.lateness_max_s:
            st.lateness_max_s = late
        return late

    def spin_until(self, t: float, spin) -> bool:
        """The fine phase alone, from now to ``t`` however far off: ``spin()``
        every round (yielding while more than ``busy_s`` remains) until it
        returns True (then True) or ``t`` passes (False).  For a frame that is
        expected within microseconds: polling for it instead of sleeping means
        its sender's send wakes no one (a wake-up costs the sender ~10 µs per
        frame on this host)."""
        return self.clock() < t and self._fine(t, spin) > 0

    def _fine(self, t: float, y) -> float:
        """Spin until ``t`` or ``y()`` returns True; the time left (> 0: ended by ``y``)."""
        clock = self.clock
        st = self.stats
        c0 = self.cpu_clock()
        now = w0 = clock()
        busy = self.busy_s
        while True:
            now = clock()
            rem = t - now
            if rem <= 0:
                break
            if rem > busy:
                st.yields += 1
                if y():
                    break
        st.spin_s += now - w0
        st.spin_cpu_s += self.cpu_clock() - c0
        return rem
