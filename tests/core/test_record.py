"""core/record.py: typed JSON records keep key order, nested records and unknown keys."""

from __future__ import annotations

from dataclasses import dataclass, field

from core.record import Record
from firmware.summary import FirmwareSummary, TimeStats
from plant.summary import PlantSummary


@dataclass
class Inner(Record):
    a: int = 0


@dataclass
class Outer(Record):
    name: str = ""
    inner: Inner | None = None
    items: list[int] = field(default_factory=list)
    extra: dict = field(default_factory=dict)


def test_round_trip_with_nested_records_and_unknown_keys():
    d = {"name": "x", "inner": {"a": 3}, "items": [1, 2], "later": True}
    r = Outer.from_dict(d)
    assert r.inner == Inner(a=3) and r.extra == {"later": True}
    assert Outer.from_json(r.to_json()) == r
    assert list(r.to_dict()) == ["name", "inner", "items", "later"]


def test_missing_keys_take_the_defaults_and_none_stays_none(tmp_path):
    r = Outer.from_dict({"inner": None})
    assert r == Outer()
    assert Outer.load(tmp_path / "nope.json") is None


def test_the_node_summaries_read_their_own_output():
    fs = FirmwareSummary(state="RUNNING", isr_time=TimeStats(median_us=1.5, p99_us=2.0, max_us=3.0, n=4))
    back = FirmwareSummary.from_json(fs.to_json())
    assert back == fs and back.isr_time.median_us == 1.5 and back.latency is None
    ps = PlantSummary.from_dict({"commands": {"taken": 7, "rejected_e2e": {"CRC_ERROR": 1}}})
    assert ps.commands.taken == 7 and ps.commands.rejected_e2e["CRC_ERROR"] == 1
    assert list(ps.to_dict())[:3] == ["mode", "seed", "idle_crank_rpm"]
