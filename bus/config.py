"""Schema and loader of config/bus.yaml (the CAN layer's settings).

``load_bus_config(path)`` returns a read-only ``core.config.Section``; every
bad value raises ``core.schema.ConfigError`` naming the file, the key path and
the allowed range.  The DBC path is resolved relative to the YAML file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from core.config import Section
from core.schema import Check, ConfigError, Int, List, Map, Node, Num, Str, load

from .dbc import REPO_ROOT

DEFAULT_BUS_CONFIG = REPO_ROOT / "config" / "bus.yaml"


class _JitterMap(Node):
    """Mapping message name -> queuing jitter in microseconds (>= 0)."""

    def check(self, value: Any, file: str, path: str) -> Any:
        if value is None:
            return {}
        if not isinstance(value, dict):
            raise ConfigError(file, path, f"expected a mapping of message name to microseconds, got {value!r}")
        j = Num(lo=0.0, hi=1e6, unit="us")
        return {str(k): j.check(v, file, f"{path}.{k}") for k, v in value.items()}


def _divider_rule(d: dict) -> tuple[str, str] | None:
    if len(set(d["dividers"])) != len(d["dividers"]):
        return ("dividers", "entries must be distinct")
    return None


def _window_rule(d: dict) -> tuple[str, str] | None:
    if d["m_errors"] > d["window"]:
        return ("m_errors", f"{d['m_errors']} must not exceed window {d['window']}")
    return None


BUS_SCHEMA = Map(
    fields={
        "dbc": Str(),
        "busload": Check(
            inner=Map(
                fields={
                    "bitrate": Int(lo=10_000, hi=1_000_000, unit="bit/s"),
                    "crank_speed_rpm": Num(lo=0.1, hi=200.0, unit="r/min"),
                    "control_divider": Int(lo=1, hi=1000),
                    "dividers": List(item=Int(lo=1, hi=1000), min_len=1, max_len=50),
                    "warn_utilisation": Num(lo=0.05, hi=1.0),
                    "jitter_us": _JitterMap(optional=True, default={}),
                    "isr_us": Num(lo=0.0, hi=1e6, unit="us", optional=True, default=0.0),
                }
            ),
            rule=_divider_rule,
        ),
        "hub": Map(
            fields={
                "host": Str(),
                "port": Int(lo=0, hi=65535),
                "queue_frames": Int(lo=16, hi=10_000_000, unit="frames"),
                "settle_s": Num(lo=0.0, hi=5.0, unit="s"),
                "stats_interval_s": Num(lo=0.0, hi=86400.0, unit="s"),
            }
        ),
        "record": Map(fields={"flush_interval_s": Num(lo=0.01, hi=60.0, unit="s")}),
        "e2e": Check(
            inner=Map(
                fields={
                    "max_delta_counter": Int(lo=1, hi=14),
                    "n_valid": Int(lo=1, hi=1000),
                    "m_errors": Int(lo=1, hi=64),
                    "window": Int(lo=1, hi=64),
                }
            ),
            rule=_window_rule,
        ),
    }
)


def load_bus_config(path: str | Path = DEFAULT_BUS_CONFIG, *, data: Any = None) -> Section:
    """Load and validate config/bus.yaml; ``dbc`` becomes an absolute path."""
    p = Path(path)
    kw = {} if data is None else {"data": data}
    raw = load(p, BUS_SCHEMA, **kw)
    dbc = Path(raw["dbc"])
    raw["dbc"] = str(dbc if dbc.is_absolute() else (p.resolve().parent / dbc))
    return Section(raw)
