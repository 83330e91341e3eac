"""ServoPosition (0x282) wrong: garbage with a valid CRC, far from the command, or corrupted.

ServoPosition seeds the slider target (INIT holds it, the first enabled
command ramps from it), so the controller checks it: E2E, inside the soft
limits, within ``servo_pos_window_cu`` of the commanded target while it
commands, and arming needs an accepted one at most ``servo_pos_max_age_us``
old (docs/command-invariant.md).  The amplifier's own frames are altered on
the controller's receive side by bus.inject ``offset`` (the signal moved and
the CRC resealed: a value the E2E check cannot catch) or ``corrupt`` (bits
flipped, no reseal).
"""

from __future__ import annotations

from typing import Callable

from bus.inject import Rule
from firmware.summary import ServoPositionInfo
from firmware.telemetry import F_ENABLE

from ..bench import BenchSpec, run_bench
from .common import DWELL_END, Result, START_K, _applied, _dwell_text, _result

#: the first random feed's ActualPosition (cu): a garbage value far outside the soft limits
GARBAGE_ADD_CU = -1_506_598_614
#: moves a position in the dwell (about 400,000..700,000 cu) out of the
#: agreement window (400,000 cu) but mostly not out of the soft limits
DISAGREE_ADD_CU = -450_000
#: the first altered ServoPosition while RUNNING (pulses after the start; one every ~33)
RUNNING_AT = 300


def _pos(o) -> ServoPositionInfo:
    return o.firmware.servo_position


def before_arming(kind: str) -> Callable[[int], Result]:
    """Every ServoPosition the controller receives is wrong from the start:
    ``garbage`` (ActualPosition moved far outside the soft limits, CRC
    resealed) or ``corrupt`` (3 bits flipped, CRC not fixed).  The
    controller must not arm: it stays in INIT, sends Enable 0 only, and the
    summary names the servo position as what blocks arming."""
    def fn(seed: int) -> Result:
        if kind == "garbage":
            rule = Rule.make("offset", ids=["ServoPosition"], signal="ActualPosition", add=GARBAGE_ADD_CU)
            injected = f"every ServoPosition's ActualPosition {GARBAGE_ADD_CU:+,} cu, CRC resealed"
        else:
            rule = Rule.make("corrupt", ids=["ServoPosition"], bits=3)
            injected = "every ServoPosition with 3 bits flipped (CRC not fixed)"
        o = run_bench(BenchSpec(name=f"position-{kind}", start_k=START_K, seed=seed, pulses=600, settle_pulses=None,
                                firmware_rules=[rule]))
        n = _applied(o, "firmware")
        rej = _pos(o).rejected
        # a corrupted frame the CRC misses (3 bits: about 1 in 256) is inside
        # the soft limits and used, but not confirmed by the next (rejected) one
        counted = rej["range"] if kind == "garbage" else rej["e2e"] + _pos(o).unconfirmed
        checks = {"altered_frames_seen": n > 10, "every_one_rejected_or_unconfirmed": counted == n,
                  "never_armed": o.state == "INIT" and o.pulses == 600 and not o.faults,
                  "enable_0_throughout": len(o.telemetry) >= 600 and not (o.telemetry["flags"] & F_ENABLE).any(),
                  "reason_in_summary": o.firmware.arm_blocker == "servo_position",
                  "invariant": o.ok}
        return _result(f"ServoPosition {kind} before arming", injected, o, checks,
                       notes=f"{n} altered, rejected {rej}, unconfirmed {_pos(o).unconfirmed}; arming blocked by {o.firmware.arm_blocker}; "
                             f"controller targets {o.firmware.command_target_cu.min}.."
                             f"{o.firmware.command_target_cu.max} cu, Enable 0 throughout")
    return fn


def while_running(kind: str) -> Callable[[int], Result]:
    """Twenty ServoPositions in a row wrong while RUNNING (resealed, so E2E
    passes): ``garbage`` outside the soft limits, ``disagree`` inside them
    but far from the commanded target.  Each is rejected and counted; the
    loop runs on (the servo position seeds no target while the controller
    commands: the commanded one is where the next starts)."""
    def fn(seed: int) -> Result:
        add = GARBAGE_ADD_CU if kind == "garbage" else DISAGREE_ADD_CU
        rule = Rule.make("offset", ids=["ServoPosition"], signal="ActualPosition", add=add,
                         start=RUNNING_AT // 33, count=20)
        o = run_bench(BenchSpec(name=f"position-{kind}-running", start_k=START_K, seed=seed, pulses=DWELL_END + 100,
                                settle_pulses=None, firmware_rules=[rule]))
        n = _applied(o, "firmware")
        rej = _pos(o).rejected
        checks = {"all_applied": n == 20, "every_one_rejected": rej["range"] + rej["disagree"] == n,
                  "no_trip": o.state == "RUNNING" and not o.faults, "invariant": o.ok}
        if kind == "disagree":
            checks["rejected_as_disagreeing"] = rej["disagree"] > 0
        return _result(f"ServoPosition {kind} while running", f"20 ServoPositions {add:+,} cu, CRC resealed", o,
                       checks, notes=f"rejected {rej} (window {_pos(o).window_cu} cu, largest deviation "
                                     f"{_pos(o).max_deviation_cu} cu); {_dwell_text(o)}")
    return fn
