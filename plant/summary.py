"""The plant node's summary (``plant/summary.json``) as a typed record.

``PlantNode.summary()`` builds a ``PlantSummary``; the node writes it with
``to_dict()`` (keys in field order, as README documents them) and the rig
reads it back with ``PlantSummary.load(path)`` and attribute access
(``s.commands.rejected_e2e``, ``s.amplifier.fault_code``).  Speeds r/min,
torques N*m, forces kN, times s unless the name says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from core.record import Record


@dataclass
class CommandCounts(Record):
    """ServoCommands taken and refused (E2E status name -> count; stale, out of range, in conflict)."""
    taken: int = 0
    late: int = 0
    rejected_e2e: dict[str, int] = field(default_factory=dict)
    rejected_stale: int = 0
    rejected_range: int = 0
    conflicts: int = 0
    rejected_total: int = 0


@dataclass
class AmplifierState(Record):
    mode: str = "disabled"
    fault_code: int = 0
    commands_taken: int = 0
    target_min_cu: int | None = None
    target_max_cu: int | None = None
    stroke_cu: list[int] = field(default_factory=list)


@dataclass
class CrankStats(Record):
    idle_rpm: float = 0.0
    min_rpm: float = 0.0
    max_rpm: float = 0.0
    flywheel_drop_percent: float = 0.0
    flywheel_rise_percent: float = 0.0


@dataclass
class ServoPeaks(Record):
    peak_torque_nm: float = 0.0
    peak_torque_percent_rated: float = 0.0
    peak_speed_rpm: float = 0.0


@dataclass
class PlantSummary(Record):
    mode: str = "lockstep"
    seed: int = 0
    idle_crank_rpm: float = 0.0
    pulses: int = 0
    cycles: float = 0.0
    simulated_s: float = 0.0
    wall_s: float = 0.0
    real_time_factor: float | None = None
    commands: CommandCounts = field(default_factory=CommandCounts)
    missed_deadlines: int = 0
    missed_while_catching_up: int = 0
    amplifier: AmplifierState = field(default_factory=AmplifierState)
    crank: CrankStats = field(default_factory=CrankStats)
    clutch_brake: dict[str, Any] = field(default_factory=dict)     # plant/clutch_brake.py summary()
    servo: ServoPeaks = field(default_factory=ServoPeaks)
    forming: dict[str, Any] = field(default_factory=dict)
    rx: dict[str, int] = field(default_factory=dict)
    tx: dict[str, int] = field(default_factory=dict)
    ignored: int = 0
    controller_status_rejected: int = 0
    trace_rows: int = 0
    # real time: publish lateness, commands after the cut-off, the pacer (plant/node.py _rt_summary)
    realtime: dict[str, Any] | None = None
    # real time with --linger: the pulses published after the cycles until the rig stopped the press
    epilogue: dict[str, Any] | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
