"""Wire emulation for the hub: one classic CAN bus per channel, so a timing run sees a real bus's latency.

a. a received frame is *pending* on its channel's wire from the moment the
   hub read it (its release);
b. whenever the wire is idle, the pending frame with the highest priority
   wins arbitration (``arbitration_key``): the lowest identifier, a standard
   frame before an extended one with the same 11-bit base (``bus.busload``
   ordering), equal identifiers in arrival order.  Only frames pending at
   the moment the wire went idle compete; a frame arriving at an idle wire
   starts at once;
c. the winner occupies the wire for its transmission time, the worst-case
   stuffed length of ``bus.busload.frame_bits`` (incl. the 3-bit
   interframe space) divided by the bitrate -- the lengths the
   response-time analysis uses (exact stuffing would be up to ~20 % shorter);
d. at the end of its transmission the frame is handed to ``on_done`` (the
   hub fans it out stamped with that moment) and the wire goes idle (b).

Times are ``time.monotonic`` seconds passed in by the caller; each wire
keeps its own virtual timeline, so a late wake-up still schedules frames at
their exact virtual times, and the lag (actual - virtual end) is measured.
At most ``queue_frames`` frames wait per wire; the surplus is dropped and
counted.  ``stats()``: per channel frames, busy share, response times
(release to end) per identifier and lag, in µs.
"""

from __future__ import annotations

import logging
from typing import Any, Callable

from .busload import frame_bits

__all__ = ["WireEmulator", "arbitration_key"]

log = logging.getLogger("bus.hub")


def arbitration_key(can_id: int, ext: bool) -> tuple[int, int, int]:
    """CAN arbitration order (smaller wins): base id, standard before extended, full id."""
    return (can_id >> 18, 1, can_id) if ext else (can_id, 0, 0)


class _Wire:
    """One emulated bus (a channel): pending frames, the frame on the wire, statistics."""

    __slots__ = ("pending", "current", "free_at", "seq", "busy_s", "first_s", "last_s", "response",
                 "lag", "frames", "dropped")

    def __init__(self) -> None:
        # pending item: (arbitration key, seq, release, src, can_id, ext, hexdata, tx_s)
        self.pending: list[tuple] = []
        self.current: tuple | None = None     # (end, item) of the frame on the wire
        self.free_at = 0.0                    # when the wire went / goes idle (virtual time)
        self.seq = 0
        self.busy_s = 0.0
        self.first_s: float | None = None
        self.last_s = 0.0
        self.response: dict[tuple[int, bool], list[float]] = {}   # release -> end, s
        self.lag: list[float] = []            # actual fan-out time - virtual end, s
        self.frames = 0
        self.dropped = 0


def _pct(sorted_v: list[float], q: float) -> float:
    return sorted_v[min(len(sorted_v) - 1, int(q * len(sorted_v)))]


class WireEmulator:
    """The emulated wires of every channel (see the module docstring).

    ``on_done(channel, src, can_id, ext, hexdata, end)`` is called for each
    frame at the end of its transmission, in wire order."""

    def __init__(self, bitrate: int, queue_frames: int,
                 on_done: Callable[[str, Any, int, bool, bytes, float], None]) -> None:
        self.bitrate = bitrate
        self.queue_frames = queue_frames
        self.on_done = on_done
        self.wires: dict[str, _Wire] = {}
        self._tx_s = {(n, ext): frame_bits(n, ext) / bitrate for n in range(9) for ext in (False, True)}

    def next_end(self) -> float | None:
        """The earliest end of a transmission in progress (None: every wire idle)."""
        ends = [w.current[0] for w in self.wires.values() if w.current is not None]
        return min(ends) if ends else None

    def enqueue(self, ch: str, src: Any, frames: list[tuple[int, bool, bytes]], now: float) -> int:
        """Step a: the batch becomes pending on ``ch``'s wire; returns the frames dropped."""
        w = self.wires.get(ch)
        if w is None:
            w = self.wires[ch] = _Wire()
        if w.first_s is None:
            w.first_s = now
        tx = self._tx_s
        dropped = 0
        for can_id, ext, hexdata in frames:
            if len(w.pending) >= self.queue_frames:   # offered load above the bus capacity for too long
                w.dropped += 1
                dropped += 1
                if w.dropped == 1 or w.dropped % 10000 == 0:
                    log.warning("wire %s: %d frames pending, dropped %d so far", ch, len(w.pending), w.dropped)
                continue
            w.seq += 1
            w.pending.append((arbitration_key(can_id, ext), w.seq, now, src, can_id, ext, hexdata,
                              tx[len(hexdata) >> 1, ext]))
        self._run(ch, w, now)
        return dropped

    def run(self, now: float) -> None:
        """Steps b-d up to ``now`` on every busy wire."""
        for ch, w in self.wires.items():
            if w.current is not None or w.pending:
                self._run(ch, w, now)

    def _run(self, ch: str, w: _Wire, now: float) -> None:
        while True:
            cur = w.current
            if cur is not None:
                end, item = cur
                if end > now:
                    return
                w.current = None
                _key, _seq, release, src, can_id, ext, hexdata, _tx = item
                w.frames += 1
                w.last_s = end
                w.response.setdefault((can_id, ext), []).append(end - release)
                w.lag.append(now - end)
                self.on_done(ch, src, can_id, ext, hexdata, end)
                t_idle = end
            else:
                t_idle = w.free_at
            pend = w.pending
            if not pend:
                return
            first = min(x[2] for x in pend)
            start = t_idle if t_idle >= first else first       # an idle wire starts the first arrival
            win = min(x for x in pend if x[2] <= start)        # (key, seq): arbitration, then arrival
            pend.remove(win)
            end = start + win[7]
            w.current = (end, win)
            w.free_at = end
            w.busy_s += win[7]

    def stats(self) -> dict:
        """Per channel: frames, busy share, response times per identifier and wake-up lag (µs)."""
        out = {}
        for ch, w in list(self.wires.items()):
            span = (w.last_s - w.first_s) if w.first_s is not None else 0.0

            def summ(v: list[float]) -> dict:
                v = sorted(v)
                return {"n": len(v), "median_us": _pct(v, 0.5) * 1e6, "p99_us": _pct(v, 0.99) * 1e6,
                        "p999_us": _pct(v, 0.999) * 1e6, "max_us": v[-1] * 1e6} if v else {"n": 0}

            out[ch] = {
                "bitrate": self.bitrate, "frames": w.frames, "dropped": w.dropped, "span_s": span,
                "busy_s": w.busy_s, "utilisation": (w.busy_s / span) if span > 0 else None,
                "response": {(f"0x{i:08X}" if e else f"0x{i:03X}"): summ(v)
                             for (i, e), v in sorted(w.response.items(), key=lambda kv: arbitration_key(*kv[0]))},
                "lag": summ(w.lag),
            }
        return out
