"""Per-tick telemetry: one fixed-layout record of int32 fields per ISR call.

The ISR writes a record into a preallocated ring (a bytearray; in C a
``struct telemetry_record ring[N]``) with one ``struct.pack_into`` call:
nothing is allocated per tick, and ``pack_into`` refuses any value outside
int32 (a free range assertion on every field).  The node drains the ring to
a file between frames (``Ring.drain``), so a long run keeps every record;
records overwritten before a drain are counted in ``dropped``.

Record layout (little endian, 20 x int32 = 80 bytes):
"""

from __future__ import annotations

import struct

import numpy as np

#: (name, meaning) in record order.
FIELDS: tuple[tuple[str, str], ...] = (
    ("seq", "ISR call number (wraps at 2**31)"),
    ("t_us", "sensor frame arrival, wrapped int32 µs (time passed in)"),
    ("k", "crank count from the index (raw field of the frame)"),
    ("r", "r(k), reference punch position, counts"),
    ("y", "y(k), linear-encoder count"),
    ("e", "e(k) = r(k) - y(k), counts"),
    ("p", "P term Kp*Δe, Q16 PID units"),
    ("i", "I term Ki*e (0 when separated or held), Q16 PID units"),
    ("d", "D term Kd*Δ²e, Q16 PID units"),
    ("u", "PID output u(k), Q16 PID units (2**-output_shift counts)"),
    ("corr", "correction in slider command units, u*g(k)"),
    ("uc", "u_c(k), feed-forward slider target, cu"),
    ("up", "u_p(k), slider target sent, cu"),
    ("flags", "bit field, see FLAG_BITS"),
    ("state", "controller state (low 4 bits) | mode << 4 | segment << 8"),
    ("faults", "fault flag word (faults.py)"),
    ("e2e", "E2E check status of the sensor frame (bus.e2e)"),
    ("isr_ns", "ISR execution time, ns (filled by the node; 0 in lockstep)"),
    ("latency_ns", "sensor arrival to command send, ns (node; 0 in lockstep)"),
    ("period_us", "measured crank-pulse period, µs"),
)
NAMES = tuple(n for n, _ in FIELDS)
RECORD = struct.Struct("<" + "i" * len(FIELDS))
SIZE = RECORD.size
IDX = {n: i for i, n in enumerate(NAMES)}
OFF_ISR_NS = 4 * IDX["isr_ns"]
TIMING = struct.Struct("<ii")   # isr_ns, latency_ns at OFF_ISR_NS
DTYPE = np.dtype([(n, "<i4") for n in NAMES])

#: flags bits: (bit, name, meaning)
FLAG_BITS: tuple[tuple[int, str, str], ...] = (
    (0, "integral", "|e| <= ε: PID with integral (clear: PD, separated)"),
    (1, "i_held", "anti-windup withheld the integral"),
    (2, "pid_rate", "Δu clamped to the PID rate limit"),
    (3, "pid_sat_hi", "u clamped to +output limit"),
    (4, "pid_sat_lo", "u clamped to -output limit"),
    (5, "loop_closed", "the PID ran this tick (RUNNING, closed mode, in window)"),
    (6, "slider_rate", "u_p clamped to the slider rate limit"),
    (7, "soft_max", "u_p clamped to slider_max_cu"),
    (8, "soft_min", "u_p clamped to slider_min_cu"),
    (9, "data_used", "the frame passed E2E and plausibility and was used"),
    (10, "enable", "ServoCommand.Enable sent"),
    (11, "quick_stop", "ServoCommand.QuickStop sent"),
)
F_LOOP = 1 << 5
F_SLIDER_RATE = 1 << 6
F_SOFT_MAX = 1 << 7
F_SOFT_MIN = 1 << 8
F_USED = 1 << 9
F_ENABLE = 1 << 10
F_QUICKSTOP = 1 << 11

__doc__ += "\n".join(f"    {i:2d} {n:<10s} {m}" for i, (n, m) in enumerate(FIELDS))
__doc__ += "\n\nflags bits:\n" + "\n".join(f"    {b:2d} {n:<11s} {m}" for b, n, m in FLAG_BITS) + "\n"


class Ring:
    """Preallocated ring of telemetry records.

    The ISR writes the record at ``head`` and advances ``head`` (modulo the
    capacity) and ``written`` (modulo 2**31, like a C uint31 counter); the
    drain side (outside the interrupt) keeps its own totals."""

    __slots__ = ("capacity", "buf", "head", "written", "drained_mark", "total", "dropped")

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.buf = bytearray(capacity * SIZE)
        self.head = 0           # next record index (ISR)
        self.written = 0        # records written, modulo 2**31 (ISR)
        self.drained_mark = 0   # `written` at the last drain
        self.total = 0          # records drained, plus dropped
        self.dropped = 0        # records overwritten before a drain

    def advance(self) -> None:
        """After writing the record at head (the ISR does this in line)."""
        h = self.head + 1
        self.head = 0 if h == self.capacity else h
        self.written = (self.written + 1) & 0x7FFFFFFF

    def last_offset(self) -> int:
        return ((self.head - 1) % self.capacity) * SIZE

    def pending(self) -> int:
        return (self.written - self.drained_mark) & 0x7FFFFFFF

    def drain(self) -> bytes:
        """All records written since the last drain, oldest first (outside
        the ISR: allocates)."""
        n = self.pending()
        self.drained_mark = self.written
        if n > self.capacity:
            self.dropped += n - self.capacity
            self.total += n - self.capacity
            n = self.capacity
        self.total += n
        if n == 0:
            return b""
        start = (self.head - n) % self.capacity
        a = start * SIZE
        b = a + n * SIZE
        cap = self.capacity * SIZE
        if b <= cap:
            return bytes(self.buf[a:b])
        return bytes(self.buf[a:]) + bytes(self.buf[: b - cap])

    def records(self) -> np.ndarray:
        """Undrained records (up to the capacity), oldest first, without
        draining."""
        n = min(self.pending(), self.capacity)
        start = (self.head - n) % self.capacity
        raw = bytes(self.buf[start * SIZE:]) + bytes(self.buf[: start * SIZE])
        return np.frombuffer(raw[: n * SIZE] if n < self.capacity else raw, dtype=DTYPE).copy()


def to_array(raw: bytes) -> np.ndarray:
    """Decode drained record bytes into a structured array."""
    return np.frombuffer(raw, dtype=DTYPE).copy()
