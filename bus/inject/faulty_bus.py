"""``FaultyBus``: a ``can.BusABC`` that applies an ``InjectPlan`` to a wrapped bus.

Each rule owns one ``random.Random("<seed>:<rule index>")``; a frame meets
the rules in plan order; held frames (``delay``, ``reorder``) wait in a heap
keyed by the injected ``clock()`` (seconds) and are bounded by ``max_held``;
rate-based emitters send at most ``MAX_EMIT_PER_CALL`` frames per call.
Same plan, seed, clock and frame sequence: same faults
(docs/fault-injection.md).
"""

from __future__ import annotations

import collections
import heapq
import json
import random
import time
from pathlib import Path
from typing import Callable, Iterator

import can

from .plan import InjectPlan, Rule, _resolve_names
from .schema import RX, TX
from ..dbc import load_database, e2e_data_id
from ..codec import Codec
from ..busload import frame_bits
from .. import e2e

#: Frames a rate-based rule may emit in one call (a clock that jumps far
#: must not flood memory; the excess is counted as ``rate_capped``).
MAX_EMIT_PER_CALL = 10_000


def _copy(msg: can.Message, *, data=None, is_rx: bool | None = None) -> can.Message:
    d = bytearray(msg.data if data is None else data)
    return can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id,
                       is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                       is_error_frame=msg.is_error_frame, channel=msg.channel, dlc=len(d), data=d,
                       is_fd=msg.is_fd, is_rx=msg.is_rx if is_rx is None else is_rx, check=False)


class _Active:
    """Run-time state of one rule."""

    __slots__ = ("i", "rule", "rng", "ids", "matched", "selected", "applied", "held_wait", "next_emit",
                 "rate", "emit_ids", "protector", "packer", "copies", "base", "pattern_iter", "capped")

    def __init__(self, i: int, rule: Rule, seed: int):
        self.i, self.rule = i, rule
        self.rng = random.Random(f"{seed}:{i}")
        self.ids = frozenset(rule.ids) if rule.ids else None
        self.matched = self.selected = self.applied = self.capped = 0
        self.held_wait: list = []      # reorder: [remaining, frame]
        self.next_emit: float | None = None
        self.rate = None
        self.protector = self.packer = None
        self.copies: dict = {}
        self.base: list[int] | None = None
        self.pattern_iter: Iterator | None = iter(rule.patterns) if rule.patterns is not None else None


class FaultyBus(can.BusABC):
    """A bus wrapper that applies an ``InjectPlan`` (see the module docstring)."""

    def __init__(self, inner: can.BusABC, plan: InjectPlan | None = None, seed: int | None = None, *,
                 clock: Callable[[], float] = time.monotonic, db=None, tap=None, max_held: int = 4096,
                 max_events: int = 2000, name: str = "") -> None:
        self.inner = inner
        self.plan = plan or InjectPlan()
        self.seed = int(seed if seed is not None else (self.plan.seed if self.plan.seed is not None else 0))
        self.clock = clock
        self.tap = tap
        self.name = name
        self.max_held, self.max_events = max_held, max_events
        self.channel_info = f"faulty({getattr(inner, 'channel_info', '?')})"
        self._db = db
        self._codec = None
        self._fixers: dict = {}
        if any(r.ids and any(isinstance(i, str) for i in r.ids) for r in self.plan.rules):
            _resolve_names(self.plan, self._dbase(), self.plan.source or "<inject plan>")
        self._ready: collections.deque = collections.deque()     # frames due for delivery (rx)
        self._timed: list = []                                   # heap (release_t, seq, direction, frame)
        self._seq = 0
        self.held_max = 0
        self.overflow = 0
        self.injected = 0
        self.frames = {"rx_in": 0, "rx_out": 0, "tx_in": 0, "tx_out": 0}
        self.events: list[dict] = []
        self.events_dropped = 0
        self._last: dict[int, bytes] = {}                        # last payload per id (spoof copy/follow)
        self.triggers = 0                                        # trigger() calls (after_trigger rules)
        self.trigger_times: list[float] = []
        self._active = [_Active(i, r, self.seed) for i, r in enumerate(self.plan.rules)]
        self._rules = {RX: [a for a in self._active if a.rule.direction == RX and not _is_emitter(a.rule)],
                       TX: [a for a in self._active if a.rule.direction == TX and not _is_emitter(a.rule)]}
        self._triggers = {RX: [a for a in self._active if a.rule.direction == RX and _is_triggered(a.rule)],
                          TX: [a for a in self._active if a.rule.direction == TX and _is_triggered(a.rule)]}
        self._rated = [a for a in self._active if _is_emitter(a.rule) and not _is_triggered(a.rule)]
        self._watch: set[int] = set()
        for a in self._active:
            self._prepare(a)
        self._quiet = {d: not self._rules[d] and not self._triggers[d] for d in (RX, TX)}
        super().__init__(channel=getattr(inner, "channel", None))

    # -- set-up --------------------------------------------------------------
    def _dbase(self):
        if self._db is None:
            self._db = load_database()
        return self._db

    @property
    def codec(self):
        if self._codec is None:
            self._codec = Codec(self._dbase())
        return self._codec

    def _prepare(self, a: _Active) -> None:
        r, o = a.rule, a.rule.options
        if r.action == "inject":
            lo, hi = o["frame_id"]
            a.emit_ids = (lo, hi)
            if o["flood"]:
                a.rate = o["bitrate"] / frame_bits(o["dlc"])
            else:
                a.rate = o["rate_hz"]
        elif r.action == "spoof":
            p = self.codec.packer(o["message"])
            a.packer = p
            did = e2e_data_id(p.message)
            if o["e2e"] != "none" and did is not None:
                a.protector = e2e.Protector(did, p.length, counter=o["counter"])
            a.base = [o["signals"].get(s, 0) for s in p.signals]
            for sig, (m, s) in o["copy"].items():
                src = self.codec.packer(m)
                a.copies[p.index[sig]] = (src.frame_id, src, src.index[s])
                self._watch.add(src.frame_id)
            if o["e2e"] == "follow":
                self._watch.add(p.frame_id)
            a.rate = o["rate_hz"]

    def trigger(self) -> None:
        """Arm the rules with ``after_trigger`` = the number of calls so far
        (the nodes call it on SIGUSR2: a rig arms a fault at a moment it
        chooses).  Safe to call from a signal handler."""
        self.triggers += 1
        self.trigger_times.append(self.clock())

    # -- python-can interface ----------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.frames["tx_in"] += 1
        if self._rated or self._timed:
            self._service()
        if self._watch and msg.arbitration_id in self._watch:
            self._last[msg.arbitration_id] = bytes(msg.data)
        if self._quiet[TX]:
            self._out(TX, msg, timeout)
            return
        for f in self._process(TX, msg):
            self._out(TX, f, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._rated or self._timed:
                self._service()
            if self._ready:
                return self._deliver(self._ready.popleft()), False
            if end is None:
                wait = None if not (self._timed or self._rated) else 0.001
            else:
                wait = max(0.0, end - time.monotonic())
                if self._timed or self._rated:
                    wait = min(wait, 0.001)
            msg = self.inner.recv(wait)
            if msg is not None:
                self.frames["rx_in"] += 1
                if self._watch and msg.arbitration_id in self._watch:
                    self._last[msg.arbitration_id] = bytes(msg.data)
                if self._quiet[RX]:
                    return self._deliver(msg), False
                self._ready.extend(self._process(RX, msg))
                continue
            if self._ready:
                continue
            if end is not None and time.monotonic() >= end:
                return None, False

    def fileno(self) -> int:
        """The wrapped bus's descriptor (readable when it has a frame), so a
        node's precise waits (bus/waiting.py) and selectors work through the
        injector; without one a real-time node falls back to ``recv`` timeouts,
        whole milliseconds on press_ipc.  Frames the injector holds (delay
        faults) come out of the next ``recv`` call, not by waking the
        descriptor: every real-time node polls ``recv(0)`` at least once a
        pulse."""
        return self.inner.fileno()

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        try:
            self.inner.shutdown()
        finally:
            super().shutdown()

    @property
    def state(self):
        return self.inner.state

    @property
    def protocol(self):
        return self.inner.protocol

    # -- delivery ----------------------------------------------------------------
    def _deliver(self, msg: can.Message) -> can.Message:
        self.frames["rx_out"] += 1
        if self.tap is not None:
            self.tap(RX, msg)
        return msg

    def _out(self, direction: str, msg: can.Message, timeout=None) -> None:
        if direction == RX:
            self._ready.append(msg)
            return
        self.frames["tx_out"] += 1
        if self.tap is not None:
            self.tap(TX, msg)
        self.inner.send(msg, timeout)

    def _emit(self, a: _Active, frame: can.Message, out: list | None, direction: str) -> None:
        """A frame made by an inject/spoof rule: to the bus, the local queue, or both."""
        to = a.rule.options["to"]
        self.injected += 1
        if to in ("bus", "both"):
            if direction == TX and out is not None:
                out.append(frame)
            else:
                self.frames["tx_out"] += 1
                if self.tap is not None:
                    self.tap(TX, frame)
                self.inner.send(frame)
        if to in ("local", "both"):
            local = _copy(frame, is_rx=True)
            if direction == RX and out is not None:
                out.append(local)
            else:
                self._ready.append(local)

    # -- the rules -----------------------------------------------------------------
    def _selected(self, a: _Active, msg: can.Message, now: float) -> bool:
        r = a.rule
        if a.ids is not None and msg.arbitration_id not in a.ids:
            return False
        if r.after_trigger is not None and self.triggers < r.after_trigger:
            return False
        if r.start_s is not None and not (r.start_s <= now < r.start_s + r.duration_s):
            return False
        a.matched += 1
        if a.matched <= r.start:
            return False
        if r.count is not None and a.applied >= r.count:
            return False
        if r.probability < 1.0 and a.rng.random() >= r.probability:
            return False
        a.applied += 1
        return True

    def _event(self, a: _Active, direction: str, msg: can.Message, now: float) -> None:
        if len(self.events) < self.max_events:
            self.events.append({"t": now, "rule": a.i, "action": a.rule.action, "dir": direction,
                                "id": msg.arbitration_id, "n": a.matched, "data": bytes(msg.data).hex()})
        else:
            self.events_dropped += 1

    def _process(self, direction: str, msg: can.Message) -> list[can.Message]:
        now = self.clock()
        frames = [msg]
        for a in self._rules[direction]:
            nxt: list[can.Message] = []
            if a.rule.action == "reorder":
                for f in frames:
                    nxt.extend(self._reorder(a, direction, f, now))
            else:
                for f in frames:
                    nxt.extend(self._apply(a, direction, f, now))
            frames = nxt
        out = list(frames)
        for a in self._triggers[direction]:
            if self._selected(a, msg, now):
                self._event(a, direction, msg, now)
                for _ in range(a.rule.options["per_frame"]):
                    self._emit(a, self._make(a, now), out, direction)
        return out

    def _reorder(self, a: _Active, direction: str, msg: can.Message, now: float) -> list[can.Message]:
        """Held frames wait for ``frames`` further frames of ``ids`` to arrive
        (held or not); a released frame goes out right after the frame that
        released it, i.e. after a newer one."""
        released = []
        if a.held_wait and (a.ids is None or msg.arbitration_id in a.ids):
            keep = []
            for item in a.held_wait:
                item[0] -= 1
                (released if item[0] <= 0 else keep).append(item)
            a.held_wait = keep
            released = [item[1] for item in released]
        if self._selected(a, msg, now):
            self._event(a, direction, msg, now)
            if self._held_count() >= self.max_held:
                self.overflow += 1
                return [msg] + released
            a.held_wait.append([a.rule.options["frames"], _copy(msg)])
            self._note_held()
            return released
        return [msg] + released

    def _apply(self, a: _Active, direction: str, msg: can.Message, now: float) -> list[can.Message]:
        act = a.rule.action
        if not self._selected(a, msg, now):
            return [msg]
        self._event(a, direction, msg, now)
        o = a.rule.options
        if act == "drop" or act == "silence":
            return []
        if act == "duplicate":
            return [msg] + [_copy(msg) for _ in range(o["copies"])]
        if act == "delay":
            self._hold_timed(now + o["seconds"], direction, _copy(msg))
            return []
        if act == "corrupt":
            return [self._corrupt(a, msg)]
        if act == "dlc":
            return [self._dlc(a, msg)]
        if act == "offset":
            return [self._offset(a, msg)]
        raise AssertionError(act)  # pragma: no cover

    def _held_count(self) -> int:
        return len(self._timed) + sum(len(a.held_wait) for a in self._active)

    def _note_held(self) -> None:
        n = self._held_count()
        if n > self.held_max:
            self.held_max = n

    def _hold_timed(self, release: float, direction: str, frame: can.Message) -> None:
        if self._held_count() >= self.max_held:
            self.overflow += 1
            self._out(direction, frame)
            return
        self._seq += 1
        heapq.heappush(self._timed, (release, self._seq, direction, frame))
        self._note_held()

    def _service(self) -> None:
        """Release timed frames that are due and emit rate-paced frames."""
        now = self.clock()
        while self._timed and self._timed[0][0] <= now:
            _, _, direction, frame = heapq.heappop(self._timed)
            self._out(direction, frame)
        for a in self._rated:
            r = a.rule
            if r.after_trigger is not None and self.triggers < r.after_trigger:
                continue
            if r.start_s is not None:
                lo = r.start_s
                if now < lo:
                    continue
                if a.next_emit is None:
                    a.next_emit = lo
            elif a.next_emit is None:
                a.next_emit = now
            n = 0
            period = 1.0 / a.rate
            while a.next_emit <= now and (r.start_s is None or a.next_emit < r.start_s + r.duration_s):
                if r.count is not None and a.applied >= r.count:
                    break
                if n >= MAX_EMIT_PER_CALL:
                    skipped = int((now - a.next_emit) / period) + 1
                    a.capped += skipped
                    a.next_emit += skipped * period
                    break
                a.matched += 1
                a.applied += 1
                n += 1
                frame = self._make(a, a.next_emit)
                if a.applied == 1:
                    self._event(a, r.direction, frame, now)
                self._emit(a, frame, None, r.direction)
                a.next_emit += period

    # -- frame surgery -------------------------------------------------------------
    def _crc_fixer(self, frame_id: int):
        try:
            p = self.codec.packer_for_id(frame_id)
        except Exception:
            return None
        did = e2e_data_id(p.message)
        if did is None:
            return None
        return p.length, e2e.frame_crc_function(did, p.length)

    def _reseal(self, frame_id: int, data: bytearray) -> None:
        fx = self._fixers.get(frame_id, False)
        if fx is False:
            fx = self._fixers[frame_id] = self._crc_fixer(frame_id)
        if fx is not None and len(data) == fx[0]:
            data[0] = fx[1](data)

    def _corrupt(self, a: _Active, msg: can.Message) -> can.Message:
        data = bytearray(msg.data)
        nbits = 8 * len(data)
        if nbits == 0:
            return msg
        if a.pattern_iter is not None:
            try:
                bits = tuple(next(a.pattern_iter))
            except StopIteration:
                return msg
        else:
            lo, hi = a.rule.options["bits"]
            region = a.rule.options.get("bytes")
            b0, b1 = (0, nbits) if region is None else (8 * region[0], min(nbits, 8 * region[1] + 8))
            if b1 <= b0:
                return msg
            k = min(a.rng.randint(lo, hi), b1 - b0)
            bits = tuple(a.rng.sample(range(b0, b1), k))
        for b in bits:
            data[b // 8] ^= 1 << (b % 8)
        if a.rule.options.get("reseal"):
            self._reseal(msg.arbitration_id, data)
        return _copy(msg, data=data)

    def _dlc(self, a: _Active, msg: can.Message) -> can.Message:
        lo, hi = a.rule.options["dlc"]
        n0 = len(msg.data)
        choices = [n for n in range(lo, hi + 1) if n != n0]
        if not choices:
            return msg
        n = choices[a.rng.randrange(len(choices))] if len(choices) > 1 else choices[0]
        data = bytes(msg.data[:n]) + bytes(max(0, n - n0))
        return _copy(msg, data=data)

    def _offset(self, a: _Active, msg: can.Message) -> can.Message:
        o = a.rule.options
        try:
            p = self.codec.packer_for_id(msg.arbitration_id, msg.is_extended_id)
        except Exception:
            return msg
        if o["signal"] not in p.index or len(msg.data) != p.length:
            return msg
        raw = list(p.unpack(bytes(msg.data)))
        raw[p.index[o["signal"]]] += o["add"]
        data = bytearray(p.pack(*raw))
        self._reseal(msg.arbitration_id, data)
        return _copy(msg, data=data)

    def _make(self, a: _Active, t: float) -> can.Message:
        o = a.rule.options
        if a.rule.action == "inject":
            lo, hi = a.emit_ids
            fid = lo if lo == hi else a.rng.randint(lo, hi)
            data = o["data"] if o["data"] is not None else bytes(a.rng.getrandbits(8) for _ in range(o["dlc"]))
            return can.Message(timestamp=t, arbitration_id=fid, is_extended_id=False, dlc=len(data), data=data,
                               check=False)
        p = a.packer
        raw = list(a.base)
        for j, (src_id, src, si) in a.copies.items():
            last = self._last.get(src_id)
            if last is not None and len(last) == src.length:
                raw[j] = src.unpack(last)[si]
        data = bytearray(p.pack(*raw))
        if a.protector is not None:
            if o["e2e"] == "follow":
                last = self._last.get(p.frame_id)
                if last is not None and len(last) > 1:
                    c = last[1] & 0xF
                    a.protector.counter = 0 if c >= 14 else c + 1
            a.protector.protect(data)
        return can.Message(timestamp=t, arbitration_id=p.frame_id, is_extended_id=p.is_extended, dlc=len(data),
                           data=data, check=False)

    # -- reporting -------------------------------------------------------------------
    def stats(self) -> dict:
        """Counters and the first events (plain data for summaries)."""
        return {
            "seed": self.seed,
            "plan": self.plan.source or None,
            "rules": [{"index": a.i, "action": a.rule.action, "direction": a.rule.direction,
                       "matched": a.matched, "applied": a.applied, **({"rate_capped": a.capped} if a.capped else {}),
                       **({"comment": a.rule.comment} if a.rule.comment else {})} for a in self._active],
            "frames": dict(self.frames),
            "injected": self.injected,
            "held": self._held_count(),
            "held_max": self.held_max,
            "overflow": self.overflow,
            "events": list(self.events),
            "events_dropped": self.events_dropped,
            "triggers": list(self.trigger_times),
        }

    def write_stats(self, path: str | Path) -> Path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(self.stats(), indent=2) + "\n")
        return p


def _is_emitter(rule: Rule) -> bool:
    return rule.action in ("inject", "spoof")


def _is_triggered(rule: Rule) -> bool:
    return _is_emitter(rule) and rule.options.get("per_frame") is not None

