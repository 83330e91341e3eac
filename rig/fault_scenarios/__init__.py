"""The fault scenarios of `press faults` and tests/*/test_faults_*.py, by group.

Each scenario runs the real nodes -- in process on the fault bench
(rig/bench.py, lockstep or simulated real time) or as separate processes
through ``rig.run.execute`` -- injects one kind of fault with bus.inject and
returns a ``Result`` (rig/fault_scenarios/common.py).  Groups: baseline,
loss, sequence, corruption, foreign, sensors, servo (spoofing, the servo,
the crank stop, the safe state), servo position, configuration, processes.  Why each
scenario exists and what it shows: docs/fault-scenarios.md.
"""

from __future__ import annotations

from .baseline import clean, clean_realtime
from .common import FaultScenario, Result
from .configuration import bad_configuration, bad_image
from .corruption import crc_miss_sensor, crc_miss_target, flips_command, flips_sensor, random_corruption
from .foreign import dlc_and_unknown, flood
from .loss import burst, drops
from ..bench import REALTIME
from .position import before_arming, while_running
from .processes import process_drops, process_spoof
from .sensors import crank_glitch, encoder_loss, linear_jump
from .sequence import duplicates, reorder
from .transfer import rearm_near_top
from .servo import heartbeat_loss, safe_state_design, servo_fault, spoof

__all__ = ["FaultScenario", "Result", "SCENARIOS", "BY_NAME"]

SCENARIOS: tuple[FaultScenario, ...] = (
    FaultScenario("clean", clean, "baseline"),
    FaultScenario("clean-realtime", clean_realtime, "baseline"),
    FaultScenario("drops-0.1", drops(0.001), "loss"),
    FaultScenario("drops-1", drops(0.01), "loss"),
    FaultScenario("drops-5", drops(0.05), "loss"),
    FaultScenario("drops-20", drops(0.2), "loss"),
    FaultScenario("burst-2", burst(2), "loss"),
    FaultScenario("burst-3", burst(3), "loss"),
    FaultScenario("burst-3-realtime", burst(3, REALTIME), "loss"),
    FaultScenario("duplicates", duplicates, "sequence"),
    FaultScenario("reorder", reorder, "sequence"),
    FaultScenario("flips-sensor", flips_sensor, "corruption"),
    FaultScenario("flips-command", flips_command, "corruption"),
    FaultScenario("random-corruption", random_corruption, "corruption"),
    FaultScenario("crc-miss-sensor", crc_miss_sensor, "corruption"),
    FaultScenario("crc-miss-target", crc_miss_target, "corruption"),
    FaultScenario("dlc-unknown", dlc_and_unknown, "foreign"),
    FaultScenario("flood", flood, "foreign"),
    FaultScenario("encoder-loss", encoder_loss, "sensors"),
    *(FaultScenario(f"jump{c:+d}", linear_jump(c), "sensors") for c in (1, 10, 25, 100, 1000, -1000)),
    FaultScenario("crank-glitch-reset", crank_glitch, "sensors"),
    FaultScenario("spoof-outside", spoof("outside"), "spoof"),
    FaultScenario("spoof-inside-early", spoof("inside", start_k=2000, at=1000), "spoof"),
    FaultScenario("spoof-inside-dwell", spoof("inside"), "spoof"),
    FaultScenario("heartbeat-loss", heartbeat_loss, "servo"),
    FaultScenario("servo-fault-early", servo_fault("early"), "servo"),
    FaultScenario("servo-fault-late", servo_fault("late"), "servo"),
    FaultScenario("servo-fault-late-request-only", servo_fault("late", alarm=False), "servo"),
    FaultScenario("servo-fault-late-no-crank-stop", servo_fault("late", alarm=False, request=False), "servo"),
    FaultScenario("position-garbage", before_arming("garbage"), "servo position"),
    FaultScenario("position-corrupt", before_arming("corrupt"), "servo position"),
    FaultScenario("position-garbage-running", while_running("garbage"), "servo position"),
    FaultScenario("position-disagree-running", while_running("disagree"), "servo position"),
    FaultScenario("rearm-near-top", rearm_near_top(), "safe state"),
    FaultScenario("safe-hold", safe_state_design("hold"), "safe state"),
    FaultScenario("safe-retract", safe_state_design("retract"), "safe state"),
    FaultScenario("bad-config", bad_configuration, "configuration"),
    FaultScenario("image-corrupted", bad_image("corrupted"), "configuration"),
    FaultScenario("image-mismatched", bad_image("mismatched"), "configuration"),
    FaultScenario("process-drops-1", process_drops, "processes", process=True),
    FaultScenario("process-spoof", process_spoof, "processes", process=True),
)

BY_NAME = {s.name: s for s in SCENARIOS}

BY_NAME = {s.name: s for s in SCENARIOS}
