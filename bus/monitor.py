"""``press monitor``: a live, decoded view of the press loop on any python-can bus.

``Monitor(db)`` is fed every received frame (``on_message``, a python-can
listener) and renders a screen (``render(width, height)``):

* a header with the controller's state, mode and latched faults (from
  ControllerStatus, the DBC's value tables), the amplifier's state and fault
  code (ServoStatus), each node's NMT state (``<Node>Heartbeat``), the bus
  rate and the frames no message of the DBC describes;
* one row per message seen, in identifier order -- the order of priority,
  so the loop frames SensorFrame and ServoCommand come first: identifier,
  name, frames, rate over the last ``window_s`` (default 1 s) on the
  monitor's clock, E2E status of protected messages (``bus.e2e.Checker``
  state machine; the counts of lost, repeated, wrong-sequence and CRC-error
  frames since start) and the signals decoded with the DBC's scaling, units
  and value-table names.

The clock is injected (``clock``, default ``time.monotonic``).  Display:
curses when stdout is a terminal (q quits), else (or with ``--plain``) the
screen is printed every ``--interval`` s.  It only listens: nothing is sent.
"""

from __future__ import annotations

import collections
import curses
import shutil
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, TextIO

import can
from cantools.database.can import Database, Message

from .dbc import e2e_data_id
from .e2e import E2EStatus, checker_for

#: signals whose value is 1 when a controller fault is latched: ControllerStatus.Fault<Name>
_FAULT_PREFIX = "Fault"


@dataclass
class _Seen:
    msg: Message | None
    count: int = 0
    arrivals: collections.deque = field(default_factory=collections.deque)
    values: dict | None = None
    raw: bytes = b""
    error: str = ""
    checker: object = None
    e2e_last: str = ""


def _fmt_value(sig, v) -> str:
    if isinstance(v, str) or hasattr(v, "name"):
        return str(v)
    if isinstance(v, float):
        text = f"{v:.4f}".rstrip("0").rstrip(".") if abs(v) < 1e6 else f"{v:.6g}"
    else:
        text = str(v)
    return f"{text} {sig.unit}" if sig is not None and sig.unit else text


class Monitor(can.Listener):
    """Per-message state of the bus (see the module docstring)."""

    def __init__(self, db: Database, *, e2e_options: dict | None = None, window_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic):
        self.db = db
        self.window_s = window_s
        self.clock = clock
        self.t0 = clock()
        self.frames = 0
        self.unknown: collections.Counter = collections.Counter()
        self._seen: dict[int, _Seen] = {}
        self._all: collections.deque = collections.deque()
        self._e2e_options = e2e_options or {}
        self._by_id = {m.frame_id: m for m in db.messages}

    # -- input ---------------------------------------------------------------------------------
    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            return
        now = self.clock()
        self.frames += 1
        self._all.append(now)
        m = self._by_id.get(msg.arbitration_id)
        if m is None:
            self.unknown[msg.arbitration_id] += 1
            return
        s = self._seen.get(msg.arbitration_id)
        if s is None:
            s = self._seen[msg.arbitration_id] = _Seen(m)
            if e2e_data_id(m) is not None:
                s.checker = checker_for(m, **self._e2e_options)
        s.count += 1
        s.arrivals.append(now)
        data = bytes(msg.data)
        s.raw = data
        try:
            s.values = m.decode(data, decode_choices=True, scaling=True)
            s.error = ""
        except Exception as exc:      # a frame of the wrong length: shown, not fatal
            s.error = f"{type(exc).__name__}: {exc}"
        if s.checker is not None:
            s.e2e_last = s.checker.check(data).name

    __call__ = on_message_received

    # -- figures ---------------------------------------------------------------------------------
    def _rate(self, arrivals: collections.deque, now: float) -> float:
        while arrivals and arrivals[0] < now - self.window_s:
            arrivals.popleft()
        span = min(self.window_s, max(now - self.t0, 1e-9))
        return len(arrivals) / span

    def rates(self) -> dict[str, float]:
        """Frames per second over the last window, per message name."""
        now = self.clock()
        return {s.msg.name: self._rate(s.arrivals, now) for s in self._seen.values()}

    def values(self, name: str) -> dict | None:
        for s in self._seen.values():
            if s.msg.name == name:
                return s.values
        return None

    def e2e(self, name: str) -> str:
        """``"VALID (OK)"``-style E2E summary of a protected message ("" if unprotected or unseen)."""
        for s in self._seen.values():
            if s.msg.name == name and s.checker is not None:
                c = s.checker.counts
                bad = {"lost": s.checker.lost, "repeated": c[E2EStatus.REPEATED],
                       "sequence": c[E2EStatus.WRONG_SEQUENCE], "crc": c[E2EStatus.CRC_ERROR]}
                extra = ", ".join(f"{k} {v}" for k, v in bad.items() if v)
                return f"{s.checker.state.name} ({s.e2e_last}{'; ' + extra if extra else ''})"
        return ""

    def header(self) -> list[str]:
        now = self.clock()
        out = []
        st = self.values("ControllerStatus")
        if st is not None:
            faults = [k[len(_FAULT_PREFIX):] for k, v in st.items()
                      if k.startswith(_FAULT_PREFIX) and k != "FaultReserved" and v == 1]
            stop = "  CRANK STOP REQUESTED" if st.get("CrankStopRequest") == 1 else ""
            out.append(f"controller  {st.get('State')}  mode {st.get('Mode')}  faults {', '.join(faults) or 'none'}"
                       f"  following error {_fmt_value(None, st.get('FollowingError'))} mm{stop}")
        else:
            out.append("controller  (no ControllerStatus yet)")
        sv = self.values("ServoStatus")
        if sv is not None:
            bits = [n for n in ("Ready", "Enabled", "QuickStopActive", "Fault") if sv.get(n) == 1]
            out.append(f"amplifier   {' '.join(bits) or 'not ready'}  fault code {sv.get('FaultCode')}")
        nmt = []
        for m in self.db.messages:
            if m.name.endswith("Heartbeat"):
                v = self.values(m.name)
                if v is not None:
                    nmt.append(f"{m.name[:-len('Heartbeat')]} {next(iter(v.values()))}")
        if nmt:
            out.append("nodes       " + "  ".join(nmt))
        unknown = sum(self.unknown.values())
        out.append(f"bus         {self._rate(self._all, now):,.0f} frames/s, {self.frames:,} frames in "
                   f"{now - self.t0:.1f} s" + (f", {unknown:,} of ids not in the DBC "
                                              f"({', '.join(f'0x{i:03X}' for i in sorted(self.unknown)[:6])})"
                                              if unknown else ""))
        return out

    def table(self) -> list[str]:
        now = self.clock()
        out = [f"{'id':>5}  {'message':<22} {'frames':>9} {'rate/s':>8}  {'E2E':<24} signals"]
        for fid in sorted(self._seen):
            s = self._seen[fid]
            rate = self._rate(s.arrivals, now)
            if s.error:
                sig = f"{s.error} [{s.raw.hex(' ')}]"
            else:
                sig = "  ".join(f"{k}={_fmt_value(s.msg.get_signal_by_name(k), v)}" for k, v in (s.values or {}).items()
                                if not (k.endswith("CRC") or k.endswith("Alive")))
            out.append(f"0x{fid:03X}  {s.msg.name:<22} {s.count:>9,} {rate:>8,.1f}  {self.e2e(s.msg.name):<24} {sig}")
        return out

    def render(self, width: int = 140, height: int = 45) -> list[str]:
        lines = self.header() + [""] + self.table()
        return [ln[:width] for ln in lines[:height]]


# -- running ---------------------------------------------------------------------------------------

def run_plain(bus: can.BusABC, mon: Monitor, *, interval: float = 1.0, duration: float | None = None,
              out: TextIO | None = None, width: int | None = None, stop: Callable[[], bool] | None = None) -> int:
    """Receive into ``mon``; print the screen every ``interval`` s (and at the end). Returns frames seen."""
    out = sys.stdout if out is None else out
    t_end = None if duration is None else time.monotonic() + duration
    next_print = time.monotonic() + interval
    w = width or shutil.get_terminal_size((140, 45)).columns
    while True:
        now = time.monotonic()
        if (t_end is not None and now >= t_end) or (stop is not None and stop()):
            break
        msg = bus.recv(timeout=max(0.0, min(0.05, next_print - now)))
        if msg is not None:
            mon.on_message_received(msg)
        if time.monotonic() >= next_print:
            out.write("\n".join(mon.render(w, 10_000)) + "\n\n")
            out.flush()
            next_print += interval
    out.write("\n".join(mon.render(w, 10_000)) + "\n")
    out.flush()
    return mon.frames


def run_curses(bus: can.BusABC, mon: Monitor, *, interval: float = 0.5, duration: float | None = None) -> int:
    def loop(scr) -> None:
        scr.nodelay(True)
        t_end = None if duration is None else time.monotonic() + duration
        next_draw = 0.0
        while t_end is None or time.monotonic() < t_end:
            msg = bus.recv(timeout=0.02)
            while msg is not None:
                mon.on_message_received(msg)
                msg = bus.recv(timeout=0)
            if time.monotonic() >= next_draw:
                h, w = scr.getmaxyx()
                scr.erase()
                for i, line in enumerate(mon.render(w - 1, h - 1)):
                    scr.addstr(i, 0, line)
                scr.addstr(h - 1, 0, "press monitor: q quits"[: w - 1])
                scr.refresh()
                next_draw = time.monotonic() + interval
            if scr.getch() in (ord("q"), ord("Q")):
                break

    curses.wrapper(loop)
    return mon.frames


__all__ = ["Monitor", "run_plain", "run_curses"]
