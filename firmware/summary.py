"""The controller node's summary (``firmware/summary.json``) as a typed record.

``FirmwareNode.summary()`` builds a ``FirmwareSummary``; the node writes it
with ``to_dict()`` (keys in field order, as README documents them) and the
rig reads it back with ``FirmwareSummary.load(path)`` and attribute access.
Times are µs, counts are per run; ``None`` where nothing was measured
(lockstep without ``measure``, no telemetry).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from core.record import Record


@dataclass
class TimeStats(Record):
    """Median, 99th percentile and maximum of a per-tick time, µs."""
    median_us: float = 0.0
    p99_us: float = 0.0
    max_us: float = 0.0
    n: int = 0


@dataclass
class InterArrival(Record):
    """Sensor-frame inter-arrival from the telemetry stamps, µs."""
    median_us: float = 0.0
    p99_us: float = 0.0
    max_us: float = 0.0
    min_us: float = 0.0


@dataclass
class CommandTarget(Record):
    """TargetPosition extremes sent, counts, beside the image's soft limits and retract position."""
    min: int | None = None
    max: int | None = None
    soft_limits: list[int] | None = None
    retract: int | None = None


@dataclass
class ServoPositionInfo(Record):
    """ServoPosition frames rejected (E2E, outside the soft limits, away from
    the commanded target), those plausible but not confirmed (the servo
    disabled and moved from the previous one: not used), the largest |ActualPosition -
    commanded target| seen while the controller commanded, and the window
    it is held to, cu."""
    rejected: dict[str, int] = field(default_factory=dict)
    unconfirmed: int = 0
    max_deviation_cu: int = 0
    window_cu: int = 0


@dataclass
class TelemetryInfo(Record):
    records: int = 0
    dropped: int = 0
    fields: list[str] = field(default_factory=list)


@dataclass
class FirmwareSummary(Record):
    state: str = "INIT"
    impl: str = "python"                  # the ISR that ran: python, or c (firmware/c)
    inter_arrival: InterArrival | None = None
    mode: str = ""
    faults: dict[str, Any] = field(default_factory=dict)
    servo_fault_codes: list[int] = field(default_factory=list)
    ticks: int = 0
    lockstep: bool = False
    isr_time: TimeStats | None = None
    latency: TimeStats | None = None
    deadline_misses: int = 0
    latency_stamp_fallbacks: int = 0
    deadline_pulses: int = 0
    measured_period_us: int | None = None
    nominal_period_us: int = 0
    rx: dict[str, int] = field(default_factory=dict)
    tx: dict[str, int] = field(default_factory=dict)
    ignored: int = 0
    rejected_dlc: dict[str, int] = field(default_factory=dict)
    safe_commands: int = 0
    command_target_cu: CommandTarget = field(default_factory=CommandTarget)
    operator_commands_rejected: int = 0
    #: refused Arm commands and FaultReset re-arms by reason (supervisor.ARM_BLOCKERS),
    #: and what would refuse one at the end of the run ("ok": nothing)
    arm_refused: dict[str, int] = field(default_factory=dict)
    arm_blocker: str = "ok"
    operator_e2e_rejected: int = 0
    servo_status_e2e_rejected: int = 0
    servo_position: ServoPositionInfo = field(default_factory=ServoPositionInfo)
    parameters: dict[str, Any] = field(default_factory=dict)
    sensor_e2e_counts: dict[str, int] = field(default_factory=dict)
    telemetry: TelemetryInfo = field(default_factory=TelemetryInfo)
    image_error: str | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
