"""Fault injection on any python-can bus: ``FaultyBus(inner, plan, seed)``.

``FaultyBus`` is a ``can.BusABC`` that wraps another bus (``virtual``,
``socketcand``, ``socketcan``, ...) and applies the rules of an injection
plan to the frames its node sends (``direction: tx``) or receives
(``direction: rx``).  Every random choice comes from one seeded generator per
rule (``random.Random("<seed>:<rule index>")``), so a plan and a seed give the
same faults on the same frame sequence, and a rule's stream does not change
when another rule is added.  The seed is printed by the nodes and recorded in
their summaries (``stats()``).

Rules, in the order a frame meets them (``rules`` of the plan, in order):

==========  ================================================================
action      what happens to a selected frame
==========  ================================================================
drop        it is lost
silence     every frame of ``ids`` is lost inside the window (sensor loss:
            ``start_s`` + ``duration_s`` on the clock, or ``start`` +
            ``count`` frames); a window is required
duplicate   ``copies`` identical copies follow it
delay       held for ``seconds`` of the clock, then delivered
reorder     held until ``frames`` further frames of ``ids`` have passed, then
            delivered right after them (a stale frame arriving late)
corrupt     ``bits`` distinct random bit flips in the payload (an integer or
            ``[lo, hi]``), within the byte indexes ``bytes`` (``[lo, hi]``,
            default all; ``patterns`` from Python: one tuple of bit positions
            per frame, bit b is bit b % 8 of byte b // 8); ``reseal: true``
            rewrites the E2E CRC of a protected message afterwards -- a
            corruption the CRC misses
dlc         its data length becomes ``dlc`` (an integer or ``[lo, hi]``, never
            the original length): bytes cut off or zeros appended
offset      ``add`` is added to ``signal`` (raw, of the frame's DBC message)
            and the E2E CRC is rewritten: a sensor that reports a wrong value
            in a valid frame (a linear-encoder jump)
inject      foreign frames with ``frame_id`` (an id or ``[lo, hi]``), ``dlc``
            and ``data`` (hex, or ``random``): ``per_frame`` of them after
            every selected frame, or ``rate_hz`` on the clock, or ``flood``
            (the rate that fills a ``bitrate`` bus with them)
spoof       frames of the DBC ``message`` built from ``signals`` (raw
            values, others 0), ``copy`` (signal <- ``Message.Signal`` of the
            last such frame the wrapper saw) and ``e2e`` (``own``: its own
            alive counter; ``follow``: one more than the last counter seen on
            that message; ``none``), after every selected frame or at
            ``rate_hz``: another node sending on someone else's identifier
==========  ================================================================

``inject`` and ``spoof`` send their frames ``to`` the ``bus`` (every other
node sees them), into this node's own receive queue (``local``: as if another
node had sent them) or ``both``.

Selection, common to all rules: ``direction`` (``rx`` default, or ``tx``),
``ids`` (identifiers or DBC message names; absent: every frame), then, in this
order, ``after_trigger`` (dormant until ``trigger()`` has been called that many
times: `press firmware` and `press plant` call it on SIGUSR2, so a rig arms a
fault when it chooses), ``start_s``/``duration_s`` (a window on the clock),
``start`` (skip that many matching frames), ``probability`` (per remaining
frame, default 1) and ``count`` (affect at most that many).  ``inject``/
``spoof`` with ``rate_hz`` emit inside the clock window only.

Counters: per rule ``matched`` (frames that met ``ids`` and the window) and
``applied``; per direction frames in and out; frames injected; held frames
(now and at most, bounded by ``max_held``: beyond it a held frame is released
at once and counted as ``overflow``); and the first ``max_events`` events
(clock time, rule, action, direction, identifier, payload before the fault)
for detection-latency figures.  ``tap(direction, msg)`` (optional) sees
every frame actually delivered (``rx``) or sent (``tx``).

Time: ``clock()`` (seconds, default ``time.monotonic``) stamps events and
paces ``delay``/``rate_hz``; an in-process simulation passes its simulated
clock, so lockstep runs stay bit-for-bit reproducible.

Plans are YAML (``load_plan(path)``, schema ``INJECT_SCHEMA`` in core.schema's
terms: every error names the file, the key path and the allowed range), or
one rule per command-line string (``parse_rule_arg``): a YAML flow mapping
``"{action: drop, ids: [SensorFrame], probability: 0.01}"`` or the short form
``"drop ids=[SensorFrame] probability=0.01"``.  ``add_inject_arguments`` /
``faulty_from_args`` give a node's command line ``--inject FILE``,
``--inject-rule SPEC`` and ``--inject-seed N``.
"""

from __future__ import annotations

import argparse
import collections
import heapq
import json
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import can
import yaml

from core.schema import Bool, ConfigError, Int, List, Map, Node, Num, Str, read_yaml

__all__ = [
    "FaultyBus", "InjectPlan", "Rule", "INJECT_SCHEMA", "ACTIONS", "load_plan", "plan_from_data",
    "parse_rule_arg", "add_inject_arguments", "plan_from_args", "wrap_from_args",
]

ACTIONS = ("drop", "silence", "duplicate", "delay", "reorder", "corrupt", "dlc", "offset", "inject", "spoof")
RX, TX = "rx", "tx"
MAX_ID = (1 << 29) - 1
#: Frames a rate-based rule may emit in one call (a clock that jumps far
#: must not flood memory; the excess is counted as ``rate_capped``).
MAX_EMIT_PER_CALL = 10_000


# ---------------------------------------------------------------------------
# Schema
# ---------------------------------------------------------------------------

class _Id(Node):
    """A CAN identifier (0 .. 2**29-1) or a DBC message name."""

    def check(self, value: Any, file: str, path: str) -> Any:
        if isinstance(value, str):
            s = value.strip()
            try:
                value = int(s, 0)
            except ValueError:
                if not s:
                    raise ConfigError(file, path, "empty message name") from None
                return s
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(file, path, f"expected a CAN identifier (integer 0 .. {MAX_ID:#x}) or a DBC "
                                          f"message name, got {type(value).__name__} {value!r}")
        if not 0 <= value <= MAX_ID:
            raise ConfigError(file, path, f"{value!r} is out of range (allowed integer 0 .. {MAX_ID:#x})")
        return value


@dataclass(frozen=True)
class _IntOrRange(Node):
    """An integer in lo..hi, or a list [a, b] with lo <= a <= b <= hi."""

    lo: int = 0
    hi: int = 0
    unit: str = ""

    def check(self, value: Any, file: str, path: str) -> Any:
        num = Int(lo=self.lo, hi=self.hi, unit=self.unit)
        if isinstance(value, list):
            if len(value) != 2:
                raise ConfigError(file, path, f"expected an integer or a range [lo, hi], got a list of {len(value)}")
            a = num.check(value[0], file, f"{path}[0]")
            b = num.check(value[1], file, f"{path}[1]")
            if a > b:
                raise ConfigError(file, path, f"range [{a}, {b}] is empty (lo must not exceed hi)")
            return (a, b)
        v = num.check(value, file, path)
        return (v, v)


class _Signals(Node):
    """Mapping signal name -> raw integer value."""

    def check(self, value: Any, file: str, path: str) -> Any:
        if value is None:
            return {}
        if not isinstance(value, dict):
            raise ConfigError(file, path, f"expected a mapping of signal name to raw integer, got {value!r}")
        out = {}
        for k, v in value.items():
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(file, f"{path}.{k}", f"expected a raw integer signal value, got {v!r}")
            out[str(k)] = v
        return out


class _Copies(Node):
    """Mapping signal name -> "Message.Signal"."""

    def check(self, value: Any, file: str, path: str) -> Any:
        if value is None:
            return {}
        if not isinstance(value, dict):
            raise ConfigError(file, path, f"expected a mapping of signal name to 'Message.Signal', got {value!r}")
        out = {}
        for k, v in value.items():
            if not isinstance(v, str) or v.count(".") != 1:
                raise ConfigError(file, f"{path}.{k}", f"expected 'Message.Signal', got {v!r}")
            out[str(k)] = tuple(v.split("."))
        return out


class _Hex(Node):
    """Payload bytes as hex text, or ``random``."""

    def check(self, value: Any, file: str, path: str) -> Any:
        if value is None or value == "random":
            return None
        if not isinstance(value, str):
            raise ConfigError(file, path, f"expected hex text (e.g. '00ff10') or 'random', got {value!r}")
        s = value.replace(" ", "")
        try:
            b = bytes.fromhex(s)
        except ValueError:
            raise ConfigError(file, path, f"{value!r} is not hex text (allowed: pairs of 0-9a-f, or 'random')") from None
        if len(b) > 8:
            raise ConfigError(file, path, f"{len(b)} bytes is out of range (allowed 0 .. 8 bytes, classic CAN)")
        return b


_COMMON = {
    "action": Str(choices=ACTIONS),
    "direction": Str(choices=(RX, TX), optional=True, default=RX),
    "ids": List(item=_Id(), min_len=1, max_len=2048, optional=True, default=None),
    "probability": Num(lo=0.0, hi=1.0, optional=True, default=1.0),
    "start": Int(lo=0, hi=1 << 62, unit="frames", optional=True, default=0),
    "count": Int(lo=1, hi=1 << 62, unit="frames", optional=True, default=None),
    "start_s": Num(lo=0.0, hi=1e9, unit="s", optional=True, default=None),
    "duration_s": Num(lo=0.0, hi=1e9, unit="s", optional=True, default=None),
    "after_trigger": Int(lo=1, hi=1_000_000, optional=True, default=None),
    "comment": Str(optional=True, default=""),
}
_EMIT = {
    "per_frame": Int(lo=1, hi=1000, unit="frames", optional=True, default=None),
    "rate_hz": Num(lo=1e-3, hi=1e7, unit="frames/s", optional=True, default=None),
    "to": Str(choices=("bus", "local", "both"), optional=True, default="both"),
}
_ACTION_FIELDS: dict[str, dict[str, Node]] = {
    "drop": {},
    "silence": {},
    "duplicate": {"copies": Int(lo=1, hi=100, unit="copies", optional=True, default=1)},
    "delay": {"seconds": Num(lo=0.0, hi=3600.0, unit="s")},
    "reorder": {"frames": Int(lo=1, hi=1000, unit="frames", optional=True, default=1)},
    "corrupt": {
        "bits": _IntOrRange(lo=1, hi=64, unit="bits", optional=True, default=(1, 1)),
        "bytes": _IntOrRange(lo=0, hi=7, unit="(byte index)", optional=True, default=None),
        "reseal": Bool(optional=True, default=False),
    },
    "dlc": {"dlc": _IntOrRange(lo=0, hi=8, unit="bytes")},
    "offset": {"signal": Str(), "add": Int(lo=-(1 << 31), hi=(1 << 31) - 1, unit="raw")},
    "inject": {
        "frame_id": _IntOrRange(lo=0, hi=0x7FF, unit="(standard id)"),
        "dlc": Int(lo=0, hi=8, unit="bytes", optional=True, default=8),
        "data": _Hex(optional=True, default=None),
        "flood": Bool(optional=True, default=False),
        "bitrate": Int(lo=10_000, hi=1_000_000, unit="bit/s", optional=True, default=1_000_000),
        **_EMIT,
    },
    "spoof": {
        "message": Str(),
        "signals": _Signals(optional=True, default={}),
        "copy": _Copies(optional=True, default={}),
        "e2e": Str(choices=("own", "follow", "none"), optional=True, default="own"),
        "counter": Int(lo=0, hi=14, optional=True, default=0),
        **_EMIT,
    },
}
_RULE_MAPS = {a: Map(fields={**_COMMON, **f}) for a, f in _ACTION_FIELDS.items()}


def _rule_problem(r: dict) -> tuple[str, str] | None:
    a = r["action"]
    if (r["start_s"] is None) != (r["duration_s"] is None):
        return ("duration_s" if r["duration_s"] is None else "start_s",
                "start_s and duration_s go together (a window on the clock)")
    if a == "silence":
        if not r["ids"]:
            return ("ids", "silence needs the identifiers (or message names) to silence")
        if r["duration_s"] is None and r["count"] is None:
            return ("duration_s", "silence needs a window: start_s and duration_s, or start and count")
    if a in ("inject", "spoof"):
        emitters = sum(x is not None and x is not False for x in (r["per_frame"], r["rate_hz"], r.get("flood")))
        if emitters > 1:
            return ("rate_hz", "give one of per_frame, rate_hz or flood")
        if emitters == 0:
            r["per_frame"] = 1
        if r["rate_hz"] is not None and r["ids"]:
            return ("ids", "a rate_hz emitter is paced by the clock, not triggered by frames: drop ids")
    if a == "inject" and r["data"] is not None and len(r["data"]) != r["dlc"]:
        return ("data", f"{len(r['data'])} bytes but dlc is {r['dlc']}")
    return None


class _RuleNode(Node):
    """One rule: the common selection keys plus the keys of its action."""

    def check(self, value: Any, file: str, path: str) -> Any:
        if not isinstance(value, dict):
            raise ConfigError(file, path, f"expected a mapping (a rule), got {type(value).__name__}")
        action = value.get("action")
        if action not in _RULE_MAPS:
            raise ConfigError(file, f"{path}.action" if path else "action",
                              f"{action!r} is not allowed (allowed: {', '.join(ACTIONS)})"
                              if action is not None else f"missing required key (one of {', '.join(ACTIONS)})")
        out = _RULE_MAPS[action].check(value, file, path)
        problem = _rule_problem(out)
        if problem is not None:
            suffix, msg = problem
            raise ConfigError(file, f"{path}.{suffix}" if path else suffix, msg)
        return out


INJECT_SCHEMA = Map(fields={
    "seed": Int(lo=0, hi=(1 << 63) - 1, optional=True, default=None),
    "rules": List(item=_RuleNode(), min_len=0, max_len=256),
})


# ---------------------------------------------------------------------------
# Plans
# ---------------------------------------------------------------------------

@dataclass
class Rule:
    """A validated rule (see the module docstring); ``patterns`` only from Python."""

    action: str
    direction: str = RX
    ids: tuple | None = None
    probability: float = 1.0
    start: int = 0
    count: int | None = None
    start_s: float | None = None
    duration_s: float | None = None
    after_trigger: int | None = None
    options: dict = field(default_factory=dict)
    patterns: Iterable[tuple[int, ...]] | None = None
    comment: str = ""

    @classmethod
    def make(cls, action: str, **kw: Any) -> "Rule":
        """A rule from Python, validated by the same schema as YAML."""
        patterns = kw.pop("patterns", None)
        data = {"action": action, **kw}
        if patterns is not None and action == "corrupt":
            data.setdefault("bits", 1)
        rule = _rule_from_checked(_RuleNode().check(_plain(data), "<Rule.make>", ""))
        rule.patterns = patterns
        return rule


def _plain(d: dict) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def _rule_from_checked(r: dict) -> Rule:
    common = {k: r[k] for k in ("action", "direction", "probability", "start", "count", "start_s", "duration_s",
                                "after_trigger")}
    ids = tuple(r["ids"]) if r["ids"] else None
    opts = {k: v for k, v in r.items() if k not in _COMMON}
    return Rule(ids=ids, options=opts, comment=r.get("comment") or "", **common)


@dataclass
class InjectPlan:
    rules: list[Rule] = field(default_factory=list)
    seed: int | None = None
    source: str = ""

    def describe(self) -> str:
        parts = []
        for r in self.rules:
            what = r.action + (f" p={r.probability:g}" if r.probability < 1 else "")
            if r.ids:
                what += " ids=" + ",".join(i if isinstance(i, str) else f"0x{i:03X}" for i in r.ids)
            parts.append(f"{r.direction}:{what}")
        return "; ".join(parts) or "no rules"


def plan_from_data(data: Any, source: str = "<inject plan>", db=None) -> InjectPlan:
    """Validate a parsed plan (a mapping with ``rules``; a bare list of rules
    is accepted too) and resolve message names with the DBC."""
    if isinstance(data, list):
        data = {"rules": data}
    checked = INJECT_SCHEMA.check(data, source, "")
    rules = [_rule_from_checked(r) for r in checked["rules"]]
    plan = InjectPlan(rules=rules, seed=checked["seed"], source=source)
    _resolve_names(plan, db, source)
    return plan


def load_plan(path: str | Path, db=None) -> InjectPlan:
    """Read and validate an injection plan YAML file."""
    return plan_from_data(read_yaml(path), str(path), db)


def parse_rule_arg(text: str, index: int = 0) -> dict:
    """One ``--inject-rule`` string -> the rule mapping (not yet validated)."""
    where = f"--inject-rule[{index}]"
    s = text.strip()
    if not s:
        raise ConfigError(where, "", "empty rule (form: 'ACTION key=value ...')")
    try:
        if s.startswith("{"):
            value = yaml.safe_load(s)
        else:
            head, *pairs = s.split()
            value = {"action": head}
            for p in pairs:
                if "=" not in p:
                    raise ConfigError(where, "", f"{p!r} is not KEY=VALUE (form: 'ACTION key=value ...')")
                k, v = p.split("=", 1)
                value[k] = yaml.safe_load(v) if v else None
    except yaml.YAMLError as exc:
        raise ConfigError(where, "", f"not a YAML mapping: {exc}") from None
    if not isinstance(value, dict):
        raise ConfigError(where, "", f"expected a mapping, got {value!r}")
    return value


def _resolve_names(plan: InjectPlan, db, source: str) -> None:
    need = any(r.ids and any(isinstance(i, str) for i in r.ids) for r in plan.rules) or any(
        r.action in ("offset", "spoof") for r in plan.rules)
    if not need:
        return
    if db is None:
        from .dbc import load_database
        db = load_database()
    names = {m.name: m for m in db.messages}
    for i, r in enumerate(plan.rules):
        if r.ids:
            out = []
            for j, x in enumerate(r.ids):
                if isinstance(x, str):
                    if x not in names:
                        raise ConfigError(source, f"rules[{i}].ids[{j}]",
                                          f"{x!r} is not a message of the DBC (allowed: {', '.join(names)})")
                    out.append(names[x].frame_id)
                else:
                    out.append(x)
            r.ids = tuple(out)
        if r.action == "spoof":
            msg = names.get(r.options["message"])
            if msg is None:
                raise ConfigError(source, f"rules[{i}].message",
                                  f"{r.options['message']!r} is not a message of the DBC (allowed: {', '.join(names)})")
            sigs = {s.name for s in msg.signals}
            for k in list(r.options["signals"]) + list(r.options["copy"]):
                if k not in sigs:
                    raise ConfigError(source, f"rules[{i}].signals.{k}",
                                      f"{k!r} is not a signal of {msg.name} (allowed: {', '.join(sorted(sigs))})")
            for k, (m, s) in r.options["copy"].items():
                src = names.get(m)
                if src is None or s not in {x.name for x in src.signals}:
                    raise ConfigError(source, f"rules[{i}].copy.{k}", f"{m}.{s} is not a signal of the DBC")
        if r.action == "offset":
            sig = r.options["signal"]
            if not any(sig in {s.name for s in m.signals} for m in db.messages):
                raise ConfigError(source, f"rules[{i}].signal", f"{sig!r} is not a signal of the DBC")


# ---------------------------------------------------------------------------
# The wrapper
# ---------------------------------------------------------------------------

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
            from .dbc import load_database
            self._db = load_database()
        return self._db

    @property
    def codec(self):
        if self._codec is None:
            from .codec import Codec
            self._codec = Codec(self._dbase())
        return self._codec

    def _prepare(self, a: _Active) -> None:
        r, o = a.rule, a.rule.options
        if r.action == "inject":
            lo, hi = o["frame_id"]
            a.emit_ids = (lo, hi)
            if o["flood"]:
                from .busload import frame_bits
                a.rate = o["bitrate"] / frame_bits(o["dlc"])
            else:
                a.rate = o["rate_hz"]
        elif r.action == "spoof":
            from . import e2e
            from .dbc import e2e_data_id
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
                lo, hi = r.start_s, r.start_s + r.duration_s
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
        from . import e2e
        from .dbc import e2e_data_id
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


# ---------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------

def add_inject_arguments(parser: argparse.ArgumentParser) -> None:
    """``--inject FILE.yaml``, ``--inject-rule SPEC`` (repeatable), ``--inject-seed N``."""
    g = parser.add_argument_group("fault injection (bus/inject.py)")
    g.add_argument("--inject", metavar="FILE.yaml", default=None,
                   help="wrap this node's bus in a FaultyBus applying the plan's rules")
    g.add_argument("--inject-rule", metavar="SPEC", action="append", default=[],
                   help="one more rule, e.g. 'drop ids=[SensorFrame] probability=0.01' or a YAML flow mapping")
    g.add_argument("--inject-seed", type=int, default=None, metavar="N",
                   help="seed of the injector's random choices (default: the plan's seed, else 0)")


def plan_from_args(args: argparse.Namespace, db=None) -> InjectPlan | None:
    """The plan of ``--inject`` and ``--inject-rule`` (None: no injection)."""
    path = getattr(args, "inject", None)
    extra = getattr(args, "inject_rule", None) or []
    if not path and not extra:
        return None
    plan = load_plan(path, db) if path else InjectPlan(source="--inject-rule")
    for i, text in enumerate(extra):
        more = plan_from_data({"rules": [parse_rule_arg(text, i)]}, f"--inject-rule[{i}]", db)
        plan.rules.extend(more.rules)
    seed = getattr(args, "inject_seed", None)
    if seed is not None:
        if not 0 <= seed < (1 << 63):
            raise ConfigError("--inject-seed", "", f"{seed} is out of range (allowed integer 0 .. 2**63-1)")
        plan.seed = seed
    return plan


def install_trigger_signal(bus: "FaultyBus") -> None:
    """SIGUSR2 -> ``bus.trigger()`` (main thread only; elsewhere a no-op)."""
    import signal
    try:
        signal.signal(signal.SIGUSR2, lambda signum, frame: bus.trigger())
    except (ValueError, AttributeError):      # not the main thread, or no SIGUSR2 here
        pass


def wrap_from_args(bus: can.BusABC, args: argparse.Namespace, db=None, **kw: Any) -> can.BusABC:
    """``bus`` itself, or a FaultyBus around it when the command line asks."""
    plan = plan_from_args(args, db)
    if plan is None:
        return bus
    return FaultyBus(bus, plan, plan.seed, db=db, **kw)
