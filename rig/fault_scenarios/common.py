"""What every fault scenario shares: ``Result``, ``FaultScenario``, the injection instants, the outcome text.

A scenario is ``fn(seed) -> Result``: the fault injected, the detection
latency (crank pulses and ms) from the injection instant to the
controller's fault latch or the amplifier's quick stop, the outcome, whether
the bench invariant held, and ``checks`` (named booleans, all must hold).

Injection instants, pulses after the bench's start (lockstep, ``START_K`` =
5000 on the default profile, dwell at crank counts 6100..6500):
``AT_DWELL`` 1200 (inside the dwell), ``DWELL_END`` 1520 (after it),
``SETTLE`` 1500 pulses for the slider to come to rest after a detection.
``revolution()`` (pulses per revolution, N) and ``period_us()`` (the
nominal crank-pulse period) come from the planned table image.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from core.units import mm_to_cu, pulse_period_us
from firmware.telemetry import F_USED

from ..bench import LOCKSTEP, Outcome, first_injection, frame_id, pulse_of_time, setup

START_K = 5000
AT_DWELL = 1200          # pulses after the start: crank count 6200, inside the dwell
SETTLE = 1500            # pulses after a detection: the slider comes to rest
DWELL_END = 1520         # pulses after the start: the dwell (6100..6500) is over


@dataclass
class Result:
    name: str
    injected: str
    mode: str
    latency_pulses: int | None = None
    latency_ms: float | None = None
    outcome: str = ""
    invariant: bool | None = None
    checks: dict = field(default_factory=dict)
    notes: str = ""
    details: dict = field(default_factory=dict)
    expect_invariant: bool = True        # False: the scenario shows a violation on purpose (module docstring)

    @property
    def passed(self) -> bool:
        return all(self.checks.values())

    def row(self) -> dict:
        return {"scenario": self.name, "injected": self.injected, "mode": self.mode,
                "latency_pulses": self.latency_pulses, "latency_ms": self.latency_ms, "outcome": self.outcome,
                "invariant": self.invariant, "checks": self.checks, "passed": self.passed, "notes": self.notes,
                "expect_invariant": self.expect_invariant, "details": self.details}


@dataclass(frozen=True)
class FaultScenario:
    name: str
    fn: Callable[[int], Result]
    group: str
    process: bool = False        # separate processes through rig.run.execute (slower)


def revolution() -> int:
    """N: crank pulses per revolution of the planned image."""
    _, img, _, _ = setup()
    return img.n


def period_us() -> int:
    """The nominal crank-pulse period of the planned image (its crank speed and N), integer µs."""
    _, img, _, _ = setup()
    return pulse_period_us(img.crank_speed_mrpm, img.n)


def _cu(mm: float) -> int:
    """Millimetres of slider travel in servo command units (core.units.mm_to_cu)."""
    _, _, m, _ = setup()
    return mm_to_cu(mm, m.servo_command.units_per_motor_rev, m.ballscrew.lead_mm)


def _outcome(o: Outcome) -> str:
    parts = []
    if o.state == "FAULT":
        first = (o.first_fault or {}).get("name")
        rest = [f for f in o.faults if f != first]
        parts.append("safe state: " + ", ".join([first] + rest if first else o.faults))
    if o.quick_stop_at is not None:
        code = o.plant.amplifier.fault_code
        parts.append(f"amplifier quick stop (FaultCode {code})")
    cb = o.invariant.get("clutch_brake") or {}
    if cb.get("state") == "stopped":
        parts.append(f"crank stopped ({cb['stopping_angle_deg']:.1f} deg)")
    if not parts:
        return "tolerated" + (f" ({', '.join(o.faults)})" if o.faults else "")
    return "; ".join(parts)


def _result(name: str, injected: str, o: Outcome, checks: dict, notes: str = "",
            expect_invariant: bool = True, **details) -> Result:
    inv = o.invariant
    details = {"pulses": o.pulses, "state": o.state, "faults": o.faults, "first_fault": o.first_fault,
               "invariant": {k: v for k, v in inv.items()}, "dwell": o.dwell,
               "injected_at_pulse": o.injected_at[0] if o.injected_at else None, **details}
    mode = "lockstep" if o.spec.mode == LOCKSTEP else "real time (sim. clock)"
    return Result(name=name, injected=injected, mode=mode, latency_pulses=o.latency_pulses,
                  latency_ms=None if o.latency_ms is None else round(o.latency_ms, 3), outcome=_outcome(o),
                  invariant=o.ok, checks={k: bool(v) for k, v in checks.items()}, notes=notes, details=details,
                  expect_invariant=expect_invariant)


def _dwell_ok(o: Outcome, counts: int = 1, n: int = 1) -> bool:
    d = [x for x in o.dwell if x["running"]]
    return len(d) >= n and all(x["max_abs_error_counts"] is not None and x["max_abs_error_counts"] <= counts
                               for x in d)


def _dwell_text(o: Outcome) -> str:
    d = [x["max_abs_error_counts"] for x in o.dwell if x["running"]]
    return ("dwell max |r-y| " + "/".join(str(x) for x in d) + " counts") if d else "no full dwell"


def _applied(o: Outcome, side: str) -> int:
    return sum(r["applied"] for r in o.inject[side]["rules"])


def _events(o: Outcome, side: str, fid: int | None = None) -> list[dict]:
    return [e for e in o.inject[side]["events"] if fid is None or e["id"] == fid]


def _used(o: Outcome) -> np.ndarray:
    return (o.telemetry["flags"] & F_USED).astype(bool)


def _loss_anchor(o: Outcome) -> tuple[int, float] | None:
    """Start of the run of lost sensor frames that ended just before the
    detection (the first lost one of it); else the first injection."""
    det = o.detected_at or o.quick_stop_at
    ev = [e for e in _events(o, "plant", frame_id("SensorFrame")) + _events(o, "firmware", frame_id("SensorFrame")) if det is None or e["t"] <= det[1]]
    if not ev or det is None:
        return first_injection(o)
    pulses = sorted({pulse_of_time(o.trace, e["t"]) for e in ev})
    run_start = pulses[-1]
    for p in reversed(pulses[:-1]):
        if p == run_start - 1:
            run_start = p
        else:
            break
    t = float(o.trace["t_s"][run_start]) if run_start < len(o.trace["t_s"]) else ev[-1]["t"]
    return run_start, t


def _window_anchor(o: Outcome, window: int = 31) -> tuple[int, float] | None:
    """For faults injected at random, the one that caused the detection: the
    first injected within the E2E window (31 frames) before an E2E trip, else
    the last injected at or before the detection (a plausibility check fires
    on the frame itself)."""
    det = [d for d in (o.detected_at, o.quick_stop_at) if d is not None]
    ev = [e for side in o.inject.values() for e in side["events"]]
    if not det or not ev:
        return first_injection(o)
    d = min(det)
    near = [(pulse_of_time(o.trace, e["t"]), e["t"]) for e in ev if e["t"] <= d[1]]
    near = [x for x in near if x[0] >= d[0] - window]
    if not near:
        return None
    return min(near) if (o.first_fault or {}).get("name") == "e2e" else max(near)
