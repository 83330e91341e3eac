"""The injection plan's schema: ``INJECT_SCHEMA`` in core.schema's terms.

A plan is a mapping ``{seed: int >= 0 | absent, rules: [rule, ...]}`` (at most
256 rules); each rule is one of ``ACTIONS`` with the common selection keys and
its own option keys (docs/fault-injection.md).  ``_RuleNode`` checks one rule
and every error names the file, the key path and the allowed range.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from core.schema import Bool, ConfigError, Int, List, Map, Node, Num, Str

ACTIONS = ("drop", "silence", "duplicate", "delay", "reorder", "corrupt", "dlc", "offset", "inject", "spoof")
RX, TX = "rx", "tx"
MAX_ID = (1 << 29) - 1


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
        if not isinstance(action, str) or action not in _RULE_MAPS:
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

