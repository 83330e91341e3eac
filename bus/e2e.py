"""End-to-end protection of CAN frames: CRC8 + alive counter (AUTOSAR E2E P1/P11 style).

Layout of every protected frame (messages with an ``E2EDataID`` attribute
in config/press.dbc: SensorFrame, ServoCommand, OperatorCommand,
ControllerParameter, ControllerParameterAck, ControllerStatus, ServoStatus,
ServoPosition):

* byte 0          CRC8 SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF, not
                  reflected) over the message's 16-bit data id as two bytes,
                  little endian (low byte first), followed by bytes
                  1 .. len-1 of the frame.  The data id is never sent: a frame
                  of one message can not pass as another's.
* byte 1 bits 0-3 alive counter 0 .. 14, +1 per frame, 14 wraps to 0; 15 is
                  never sent.

Sender (``Protector``), per frame: write the counter nibble, compute the CRC,
store it in byte 0, advance the counter.

Receiver (``Checker``), per reception (``check(frame)``) or per missed
reception (``check(None)``), in this order:

1. ``frame is None``                 -> NO_NEW_DATA (and the tolerated counter
                                        jump grows by one, as in AUTOSAR P1:
                                        frames were probably lost meanwhile);
2. wrong length or CRC mismatch      -> CRC_ERROR (state untouched);
3. counter 15                        -> WRONG_SEQUENCE (invalid sender; state
                                        untouched);
4. first valid frame                 -> OK (synchronises on its counter);
5. delta = (counter - last) mod 15:
   0 -> REPEATED; 1 -> OK; 2 .. max_delta (+ NO_NEW_DATA since last frame,
   at most 14) -> OK_SOME_LOST (delta-1 frames lost); larger ->
   WRONG_SEQUENCE, and the checker resynchronises on the new counter.

The statuses are an ``IntEnum`` with fixed values, so integer-only code may
compare them as plain ints: ``status <= OK_SOME_LOST`` means "fresh, usable
data".  A ``StateMachine`` then turns the status stream into NODATA / INIT /
VALID / INVALID: VALID after ``n_valid`` consecutive good statuses (OK or
OK_SOME_LOST) while fewer than ``m_errors`` of the last ``window`` statuses
were errors; INVALID as soon as ``m_errors`` of the last ``window`` statuses
are errors (REPEATED, NO_NEW_DATA, WRONG_SEQUENCE, CRC_ERROR).

The CRC is table driven; the frame CRC uses the linearity of the CRC over
GF(2): ``crc = K ^ P1[d[1]] ^ ... ^ P(L-1)[d[L-1]]`` where ``K`` folds the
init value, the data id and the final xor, and ``Pj`` is the 256-entry table
of byte ``j``'s contribution (the byte table applied ``L-j`` times).  No loop
and no data dependency between lookups: about 0.5 us per 8-byte frame.

Detection: exhaustive tests (tests/bus/test_bus_e2e.py) show every 1- and 2-bit
flip of any protected frame is a CRC_ERROR.  The code's Hamming distance over
an 8-byte frame is 3, not 4: of the 41,664 3-bit patterns of a 64-bit frame,
198 pass the CRC (measured once; CAN's own CRC-15 sits underneath).

``LeanChecker`` is the receiver for a consumer that keeps its own error
window (the firmware's ISR): the same statuses as ``Checker.check`` for the
same frame sequence (steps 1-5 above, tested side by side), returned as plain
ints, with the per-status counts but without the state machine; the common
case (CRC good, counter = last + 1) is one compare against the expected
counter.
"""

from __future__ import annotations

from enum import IntEnum
from typing import Callable, Iterable

from cantools.database.can import Database, Message

from .dbc import e2e_data_id

__all__ = [
    "Crc8", "CRC8_SAE_J1850", "CRC8_H2F", "CRC8_P01", "E2EStatus", "E2EState",
    "Protector", "Checker", "LeanChecker", "StateMachine", "frame_crc_function", "protector_for", "checker_for",
    "lean_checker_for",
    "OK", "OK_SOME_LOST", "REPEATED", "NO_NEW_DATA", "WRONG_SEQUENCE", "CRC_ERROR",
]

COUNTER_MAX = 14  # alive counter runs 0 .. 14; 15 is never sent
COUNTER_MOD = COUNTER_MAX + 1

#: Defaults of the receiver (AUTOSAR-like magnitudes; callers pass their own).
DEFAULT_MAX_DELTA_COUNTER = 2  # one lost frame still OK_SOME_LOST
DEFAULT_N_VALID = 3
DEFAULT_M_ERRORS = 3
DEFAULT_WINDOW = 10


class Crc8:
    """A non-reflected CRC-8: ``Crc8(poly, init, xorout)(data) -> int``."""

    __slots__ = ("poly", "init", "xorout", "name", "table")

    def __init__(self, poly: int, init: int, xorout: int, name: str = ""):
        self.poly, self.init, self.xorout, self.name = poly & 0xFF, init & 0xFF, xorout & 0xFF, name
        table = []
        for b in range(256):
            r = b
            for _ in range(8):
                r = ((r << 1) ^ self.poly) & 0xFF if r & 0x80 else (r << 1) & 0xFF
            table.append(r)
        self.table: tuple[int, ...] = tuple(table)

    def register(self, data: Iterable[int], reg: int | None = None) -> int:
        """Run the shift register over ``data`` (no final xor)."""
        t = self.table
        r = self.init if reg is None else reg
        for b in data:
            r = t[r ^ b]
        return r

    def __call__(self, data: Iterable[int]) -> int:
        return self.register(data) ^ self.xorout

    def __repr__(self) -> str:
        return f"Crc8({self.name or 'poly=%#04x' % self.poly}, init={self.init:#04x}, xorout={self.xorout:#04x})"


#: CRC8 SAE-J1850 (AUTOSAR Crc_CalculateCRC8): check("123456789") = 0x4B.
CRC8_SAE_J1850 = Crc8(0x1D, 0xFF, 0xFF, "CRC8 SAE-J1850")
#: CRC8H2F (AUTOSAR Crc_CalculateCRC8H2F): check = 0xDF.
CRC8_H2F = Crc8(0x2F, 0xFF, 0xFF, "CRC8H2F")
#: AUTOSAR E2E profile 1 variant (0x1D, start value and final xor 0): check = 0x37.
CRC8_P01 = Crc8(0x1D, 0x00, 0x00, "CRC8 0x1D/0x00 (E2E P01)")


def frame_crc_function(data_id: int, length: int, crc: Crc8 = CRC8_SAE_J1850) -> Callable[[bytes], int]:
    """``f(frame) -> CRC`` over ``data_id`` (2 bytes LE) + ``frame[1:length]``.

    Generated straight-line code (see the module docstring); ``frame`` must
    have at least ``length`` bytes (extra bytes are ignored: the callers
    check the length).
    """
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"E2E data id {data_id} is out of range (allowed 0 .. 65535)")
    if not 2 <= length <= 64:
        raise ValueError(f"protected frame length {length} is out of range (allowed 2 .. 64 bytes)")
    t = crc.table

    def power(x: int, n: int) -> int:  # the byte table applied n times
        for _ in range(n):
            x = t[x]
        return x

    k = length + 1  # bytes through the register: 2 id bytes + length-1 data bytes
    const = power(crc.init, k) ^ power(data_id & 0xFF, k) ^ power(data_id >> 8, k - 1) ^ crc.xorout
    tables = {j: tuple(power(b, length - j) for b in range(256)) for j in range(1, length)}
    expr = " ^ ".join([str(const)] + [f"T{j}[d[{j}]]" for j in range(1, length)])
    params = ", ".join(f"T{j}=T{j}" for j in range(1, length))
    src = f"def frame_crc(d, {params}):\n    return {expr}\n"
    ns = {f"T{j}": tables[j] for j in tables}
    exec(compile(src, f"<bus.e2e crc id={data_id:#06x} len={length}>", "exec"), ns)
    fn = ns["frame_crc"]
    fn.__doc__ = f"CRC8 of data id {data_id:#06x} + bytes 1..{length - 1} ({crc.name})"
    return fn


class E2EStatus(IntEnum):
    """Result of one check; values are fixed (usable as plain ints)."""

    OK = 0
    OK_SOME_LOST = 1
    REPEATED = 2
    NO_NEW_DATA = 3
    WRONG_SEQUENCE = 4
    CRC_ERROR = 5


_STATUSES = tuple(E2EStatus)
OK = E2EStatus.OK
OK_SOME_LOST = E2EStatus.OK_SOME_LOST
REPEATED = E2EStatus.REPEATED
NO_NEW_DATA = E2EStatus.NO_NEW_DATA
WRONG_SEQUENCE = E2EStatus.WRONG_SEQUENCE
CRC_ERROR = E2EStatus.CRC_ERROR


class E2EState(IntEnum):
    NODATA = 0   # nothing but NO_NEW_DATA seen yet
    INIT = 1     # data seen, not yet n_valid good in a row
    VALID = 2
    INVALID = 3


_STATES = tuple(E2EState)
_NODATA = E2EState.NODATA


class StateMachine:
    """VALID after ``n_valid`` good in a row; INVALID at ``m_errors`` errors in ``window``.

    Good statuses are OK and OK_SOME_LOST (``status <= 1``); all others are
    errors.  Leaving INIT/INVALID for VALID also needs fewer than
    ``m_errors`` errors in the window, so the state cannot flap.
    """

    __slots__ = ("n_valid", "m_errors", "window", "_st", "_hist", "_mask", "_run")

    def __init__(self, n_valid: int = DEFAULT_N_VALID, m_errors: int = DEFAULT_M_ERRORS,
                 window: int = DEFAULT_WINDOW):
        if not 1 <= window <= 64:
            raise ValueError(f"E2E window {window} is out of range (allowed 1 .. 64 frames)")
        if not 1 <= m_errors <= window:
            raise ValueError(f"E2E m_errors {m_errors} is out of range (allowed 1 .. window={window})")
        if not 1 <= n_valid <= 1000:
            raise ValueError(f"E2E n_valid {n_valid} is out of range (allowed 1 .. 1000)")
        self.n_valid, self.m_errors, self.window = n_valid, m_errors, window
        self._mask = (1 << window) - 1
        self.reset()

    def reset(self) -> None:
        self._st = 0    # E2EState value, kept as a plain int (fast compares)
        self._hist = 0  # bit i set: the status i updates ago was an error
        self._run = 0   # consecutive good statuses

    @property
    def state(self) -> E2EState:
        return _STATES[self._st]

    @property
    def errors_in_window(self) -> int:
        return self._hist.bit_count()

    def update(self, status: int) -> E2EState:
        st = self._st
        if st == 0:  # NODATA
            if status == 3:  # NO_NEW_DATA
                return _NODATA
            st = 1  # INIT
        if status > 1:  # an error
            h = ((self._hist << 1) | 1) & self._mask
            self._run = 0
        else:
            h = (self._hist << 1) & self._mask
            self._run += 1
        self._hist = h
        if h.bit_count() >= self.m_errors:
            st = 3  # INVALID
        elif st != 2 and self._run >= self.n_valid:
            st = 2  # VALID
        self._st = st
        return _STATES[st]


class Protector:
    """Sender side: sets the alive counter and the CRC of each frame."""

    __slots__ = ("data_id", "length", "counter", "_crc")

    def __init__(self, data_id: int, length: int, counter: int = 0, crc: Crc8 = CRC8_SAE_J1850):
        if not 0 <= counter <= COUNTER_MAX:
            raise ValueError(f"initial alive counter {counter} is out of range (allowed 0 .. {COUNTER_MAX})")
        self.data_id, self.length, self.counter = data_id, length, counter
        self._crc = frame_crc_function(data_id, length, crc)

    def protect(self, frame: bytearray) -> bytearray:
        """Write counter + CRC into ``frame`` in place and advance the counter."""
        if len(frame) != self.length:
            raise ValueError(f"protected frame must have {self.length} bytes, got {len(frame)}")
        c = self.counter
        frame[1] = (frame[1] & 0xF0) | c
        frame[0] = self._crc(frame)
        self.counter = 0 if c >= COUNTER_MAX else c + 1
        return frame

    def seal(self, payload: bytes) -> bytes:
        """Return a protected copy of ``payload`` (bytes 0 and the counter nibble replaced)."""
        b = bytearray(payload)
        self.protect(b)
        return bytes(b)


class Checker:
    """Receiver side of one message: status per reception, plus the state machine."""

    __slots__ = ("data_id", "length", "max_delta", "sm", "last", "no_new", "lost", "counts", "_crc", "_update",
                 "name")

    def __init__(self, data_id: int, length: int, *, max_delta_counter: int = DEFAULT_MAX_DELTA_COUNTER,
                 n_valid: int = DEFAULT_N_VALID, m_errors: int = DEFAULT_M_ERRORS, window: int = DEFAULT_WINDOW,
                 crc: Crc8 = CRC8_SAE_J1850, name: str = ""):
        if not 1 <= max_delta_counter <= COUNTER_MAX:
            raise ValueError(f"max_delta_counter {max_delta_counter} is out of range (allowed 1 .. {COUNTER_MAX})")
        self.data_id, self.length, self.max_delta, self.name = data_id, length, max_delta_counter, name
        self._crc = frame_crc_function(data_id, length, crc)
        self.sm = StateMachine(n_valid, m_errors, window)
        self._update = self.sm.update
        self.reset()

    def reset(self) -> None:
        self.last: int | None = None  # counter of the last accepted frame
        self.no_new = 0               # NO_NEW_DATA since the last valid frame
        self.lost = 0                 # frames inferred lost (sum of delta-1)
        self.counts = [0] * len(E2EStatus)
        self.sm.reset()

    @property
    def state(self) -> E2EState:
        return self.sm.state

    def check(self, frame: bytes | bytearray | None) -> E2EStatus:
        """Status of one reception (``None``: nothing arrived this period)."""
        if frame is None:
            self.no_new += 1
            status = 3  # NO_NEW_DATA
        elif len(frame) != self.length or self._crc(frame) != frame[0]:
            status = 5  # CRC_ERROR
        else:
            rx = frame[1] & 0xF
            last = self.last
            if rx > COUNTER_MAX:
                status = 4  # WRONG_SEQUENCE, state untouched
            elif last is None:
                status = 0  # OK: first frame synchronises
                self.last = rx
                self.no_new = 0
            else:
                delta = (rx - last) % COUNTER_MOD
                if delta == 0:
                    status = 2  # REPEATED
                else:
                    if delta == 1:
                        status = 0  # OK
                    elif delta <= self.max_delta + self.no_new and delta <= COUNTER_MAX:
                        status = 1  # OK_SOME_LOST
                        self.lost += delta - 1
                    else:
                        status = 4  # WRONG_SEQUENCE: resynchronise on this frame
                    self.last = rx
                    self.no_new = 0
        self.counts[status] += 1
        self._update(status)
        return _STATUSES[status]


#: expected next alive counter after counter c (14 wraps to 0)
_NEXT = tuple((c + 1) % COUNTER_MOD for c in range(COUNTER_MOD))


class LeanChecker:
    """Receiver side without the state machine: CRC and alive-counter status only.

    ``check(frame) -> int`` gives the status ``Checker.check`` would give
    (as a plain int, bus.e2e order: ``<= OK_SOME_LOST`` is usable data) and
    keeps ``last``, ``no_new``, ``lost`` and ``counts`` the same way; there is
    no ``state``.  For a consumer with its own error window (firmware/ports.py):
    it saves the state machine's update and the enum conversion per frame.
    """

    __slots__ = ("data_id", "length", "max_delta", "last", "no_new", "lost", "counts", "_crc", "_expect", "name")

    def __init__(self, data_id: int, length: int, *, max_delta_counter: int = DEFAULT_MAX_DELTA_COUNTER,
                 crc: Crc8 = CRC8_SAE_J1850, name: str = ""):
        if not 1 <= max_delta_counter <= COUNTER_MAX:
            raise ValueError(f"max_delta_counter {max_delta_counter} is out of range (allowed 1 .. {COUNTER_MAX})")
        self.data_id, self.length, self.max_delta, self.name = data_id, length, max_delta_counter, name
        self._crc = frame_crc_function(data_id, length, crc)
        self.reset()

    def reset(self) -> None:
        self.last: int | None = None
        self.no_new = 0
        self.lost = 0
        self.counts = [0] * len(E2EStatus)
        self._expect = -1             # no frame accepted yet: never equal to a counter

    def check(self, frame: bytes | bytearray | None) -> int:
        """Status of one reception (``None``: nothing arrived this period)."""
        if frame is not None and len(frame) == self.length and self._crc(frame) == frame[0]:
            rx = frame[1] & 0xF
            if rx == self._expect:    # the common case: the next counter
                self.last = rx
                self._expect = _NEXT[rx]
                self.no_new = 0
                self.counts[0] += 1
                return 0
            return self._sequence(rx)
        if frame is None:
            self.no_new += 1
            status = 3                # NO_NEW_DATA
        else:
            status = 5                # CRC_ERROR (or wrong length)
        self.counts[status] += 1
        return status

    def restore(self, last: int | None, no_new: int) -> None:
        """Put the sequence back to ``last``/``no_new`` (taken before a
        ``check``): a consumer that refuses a frame after checking it (the
        plant: a target outside the stroke) so that the sender's next frame
        is still in order."""
        self.last, self.no_new = last, no_new
        self._expect = -1 if last is None else _NEXT[last]

    def _sequence(self, rx: int) -> int:
        """Steps 3-5 for a valid frame whose counter is not the expected one."""
        last = self.last
        if rx > COUNTER_MAX:
            status = 4                # WRONG_SEQUENCE, state untouched
        elif last is None:
            status = 0                # first frame synchronises
            self.last = rx
            self._expect = _NEXT[rx]
            self.no_new = 0
        else:
            delta = (rx - last) % COUNTER_MOD
            if delta == 0:
                status = 2            # REPEATED
            else:
                if delta == 1:        # only reached while _expect is stale (never, kept for safety)
                    status = 0
                elif delta <= self.max_delta + self.no_new and delta <= COUNTER_MAX:
                    status = 1        # OK_SOME_LOST
                    self.lost += delta - 1
                else:
                    status = 4        # WRONG_SEQUENCE: resynchronise on this frame
                self.last = rx
                self._expect = _NEXT[rx]
                self.no_new = 0
        self.counts[status] += 1
        return status


def _message(db_or_msg: Database | Message, name: str | None) -> Message:
    if isinstance(db_or_msg, Message):
        return db_or_msg
    if name is None:
        raise ValueError("a message name is needed with a Database")
    return db_or_msg.get_message_by_name(name)


def protector_for(db_or_msg: Database | Message, name: str | None = None, **kw) -> Protector:
    """A Protector for a DBC message (data id and length from the database)."""
    msg = _message(db_or_msg, name)
    did = e2e_data_id(msg)
    if did is None:
        raise ValueError(f"message {msg.name} has no E2EDataID attribute: it is not protected")
    return Protector(did, msg.length, **kw)


def checker_for(db_or_msg: Database | Message, name: str | None = None, **kw) -> Checker:
    """A Checker for a DBC message (data id and length from the database)."""
    msg = _message(db_or_msg, name)
    did = e2e_data_id(msg)
    if did is None:
        raise ValueError(f"message {msg.name} has no E2EDataID attribute: it is not protected")
    kw.setdefault("name", msg.name)
    return Checker(did, msg.length, **kw)


def lean_checker_for(db_or_msg: Database | Message, name: str | None = None, **kw) -> LeanChecker:
    """A LeanChecker for a DBC message (data id and length from the database)."""
    msg = _message(db_or_msg, name)
    did = e2e_data_id(msg)
    if did is None:
        raise ValueError(f"message {msg.name} has no E2EDataID attribute: it is not protected")
    kw.setdefault("name", msg.name)
    return LeanChecker(did, msg.length, **kw)
