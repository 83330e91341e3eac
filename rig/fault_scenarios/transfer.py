"""Transfer moves near the soft limits: does the true slider stay inside?

The controller's fast moves are its transfers: the FAULT retract (to the
die-safe position at the slider rate limit) and, after a FaultReset, the
ARMED catch-up with the plan.  Every target they command is inside the soft
limits; the question is whether the servo, which trails its target and
stops only as fast as its amplifier decelerates, stays inside too.

``rearm_near_top``: an operator Stop while RUNNING and another while ARMED
(OperatorStop: the retract to 12.7 mm), then, the retract finished,
FaultReset timed so that the catch-up reaches the plan (about 54 mm) near
its top, 7 mm under the upper soft limit (62 mm).

``controller`` overrides ControllerParams: the tests run the scenarios
with the former settings (slider rate 1600 cu/tick, no approach limit) to
show the excursion the shipped ones remove (docs/command-invariant.md).
"""

from __future__ import annotations

from typing import Callable

import can

from bus import e2e
from bus.codec import Codec
from bus.dbc import load_database
from firmware.supervisor import CMD_RESET, CMD_STOP

from ..bench import BenchSpec, run_bench
from .common import Result, START_K, _result

#: operator Stop (RUNNING -> ARMED), Stop (ARMED -> FAULT: retract), FaultReset
#: (re-arm: catch-up with the plan, reaching it near its top)
STOP_AT, RESET_AT = 1520, 2250


def _operator_hook(times: dict[int, list[int]]):
    db = load_database()
    prot = e2e.protector_for(db, "OperatorCommand")
    op = Codec(db).packer("OperatorCommand")
    done: set[int] = set()

    def hook(b) -> None:
        p = b.plant.pulses_stepped
        if p in times and p not in done:
            done.add(p)
            for cmd in times[p]:
                b.pl_bus.send(can.Message(arbitration_id=op.frame_id, is_extended_id=False,
                                          data=prot.seal(op.pack(0, 0, cmd, 0))))
    return hook


def _slider(o) -> tuple[float, float]:
    s = o.invariant.get("slider_mm") or [float("nan"), float("nan")]
    return s[0], s[1]


def rearm_near_top(controller: dict | None = None, reset_at: int = RESET_AT) -> Callable[[int], Result]:
    def fn(seed: int) -> Result:
        o = run_bench(BenchSpec(name="rearm-near-top", start_k=START_K, seed=seed, pulses=reset_at + 900,
                                settle_pulses=None, controller=dict(controller or {}),
                                hook=_operator_hook({STOP_AT: [CMD_STOP, CMD_STOP], reset_at: [CMD_RESET]})))
        lo, hi = _slider(o)
        chk = o.invariant["checks"]
        checks = {"rearmed": o.state == "ARMED" and not o.faults,
                  "targets_inside": chk["controller_targets_in_soft_limits"] and chk["amplifier_targets_in_soft_limits"],
                  "true_slider_inside": chk["slider_in_soft_limits"], "invariant": o.ok}
        return _result("re-arm catch-up reaching the plan near its top",
                       f"operator Stop, Stop at pulse {STOP_AT} (retract), FaultReset at {reset_at}", o, checks,
                       notes=f"true slider {lo:.2f} .. {hi:.2f} mm, controller targets "
                             f"{o.invariant['controller_targets_cu']} cu")
    return fn
