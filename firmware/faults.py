"""The fault registry: one sticky flag per fault, documented once, used everywhere.

Each fault is one bit of a uint32 flag word.  Bit i is the ControllerStatus
(0x181) signal starting at bit 16 + i, so the word goes into the status frame
unchanged, into every telemetry record, into the node's summary and into the
tests.  A flag latches when its detector fires and stays set until an explicit
FaultReset (``clear``); a fault in ARMED or RUNNING sends the controller to
FAULT and the configured safe state (supervisor.py).

``FAULTS`` below is the registry: bit, DBC signal, what detects it and with
which configuration key.  ``python -m firmware.faults`` prints it as a table.
"""

from __future__ import annotations

from dataclasses import dataclass

from .fixed import INT32_MAX


@dataclass(frozen=True)
class FaultInfo:
    bit: int
    name: str          # short name (summary JSON, telemetry decoding)
    signal: str        # ControllerStatus signal in config/press.dbc
    detects: str       # what sets it
    config: str        # the controller.yaml key(s) of its threshold


SENSOR_TIMEOUT = 0
E2E = 1
ENCODER_JUMP = 2
FOLLOWING_ERROR = 3
SOFT_LIMIT = 4
SERVO_HEARTBEAT = 5
SERVO_FAULT = 6
BAD_IMAGE = 7
COMMAND_SPOOF = 8
SENSOR_PLAUSIBILITY = 9
OPERATOR_STOP = 10

FAULTS: tuple[FaultInfo, ...] = (
    FaultInfo(SENSOR_TIMEOUT, "sensor_timeout", "FaultSensorTimeout",
              "no SensorFrame for more than `pulses` crank-pulse periods at the measured speed, "
              "or for more than `max_ms` (whichever is shorter), while ARMED or RUNNING",
              "supervisor.sensor_timeout.pulses, supervisor.sensor_timeout.max_ms"),
    FaultInfo(E2E, "e2e", "FaultE2E",
              "more than `max_errors` SensorFrames of the last `window` failed the E2E check "
              "(CRC, repeated or wrong-sequence alive counter)",
              "supervisor.e2e.window, supervisor.e2e.max_errors"),
    FaultInfo(ENCODER_JUMP, "encoder_jump", "FaultEncoderJump",
              "the linear-encoder count moved more than the physically possible `max_counts_per_tick` "
              "times the crank pulses elapsed since the previous valid frame",
              "supervisor.encoder_jump.max_counts_per_tick"),
    FaultInfo(FOLLOWING_ERROR, "following_error", "FaultFollowingError",
              "|e(k)| = |r(k) - y(k)| above `limit_counts` continuously for longer than `time_ms` "
              "while RUNNING",
              "supervisor.following_error.limit_counts, supervisor.following_error.time_ms"),
    FaultInfo(SOFT_LIMIT, "soft_limit", "FaultSoftLimit",
              "u_p(k) had to be clamped to the slider soft limits of the table image "
              "(slider_min_cu / slider_max_cu), in the tick or, for any enabled ServoCommand "
              "(hold, retract, frameless safe command), where it is built (Isr.command)",
              "table image header"),
    FaultInfo(SERVO_HEARTBEAT, "servo_heartbeat", "FaultServoHeartbeat",
              "no AmplifierHeartbeat (0x702) for more than `timeout_ms` after one was seen, "
              "or one reporting BootUp or Stopped (the amplifier rebooted or was stopped), while ARMED or RUNNING",
              "supervisor.servo_heartbeat_timeout_ms"),
    FaultInfo(SERVO_FAULT, "servo_fault", "FaultServoFault",
              "a valid ServoStatus (0x182) with Fault = 1 (its FaultCode goes to the summary), or, in ARMED or "
              "RUNNING after it reported Enabled, one with Enabled = 0 or QuickStopActive = 1 (the amplifier "
              "stopped under the controller)",
              "-"),
    FaultInfo(BAD_IMAGE, "bad_image", "FaultBadImage",
              "the table image failed to load or verify (table_image.py: CRC-32, magic, version, size, "
              "Q formats, index offset, soft limits); the controller stays in INIT and refuses to arm",
              "press firmware --image"),
    FaultInfo(COMMAND_SPOOF, "command_spoof", "FaultCommandSpoof",
              "a ServoCommand (0x020) arrived that this node did not send: a second "
              "controller or a babbling node is commanding the servo",
              "-"),
    FaultInfo(SENSOR_PLAUSIBILITY, "sensor_plausibility", "FaultSensorPlausibility",
              "the sensor node flags EncoderFault, or CrankCount is outside 0..n-1, or it does "
              "not advance by the number of frames the alive counter says were lost (the frame "
              "is not used; the crank is followed past it and 8 agreeing frames re-reference "
              "the count: isr.py crank_resync)",
              "-"),
    FaultInfo(OPERATOR_STOP, "operator_stop", "FaultOperatorStop",
              "Stop from the operator while ARMED: the press is to stop moving the slider, so the "
              "controller takes the safe state (a Stop while RUNNING only returns to ARMED)",
              "-"),
)

N_FAULTS = len(FAULTS)
NAMES = tuple(f.name for f in FAULTS)
assert all(f.bit == i for i, f in enumerate(FAULTS))


class FaultRegistry:
    """Sticky fault flags plus, per fault, the tick and time it first latched.

    ``flags`` is the uint32 word (bit i = FAULTS[i]); ``latch(bit, k, t_us)``
    sets a bit (recording the first k and time when it was clear); ``clear``
    is the FaultReset.  Preallocated, integer-only: the ISR latches through it.
    """

    __slots__ = ("flags", "first_k", "first_us", "count")

    def __init__(self) -> None:
        self.flags = 0
        self.first_k = [-1] * N_FAULTS
        self.first_us = [0] * N_FAULTS
        self.count = [0] * N_FAULTS   # latch events since start (not cleared)

    def latch(self, bit: int, k: int, t_us: int) -> None:
        m = 1 << bit
        if not self.flags & m:
            self.flags |= m
            self.first_k[bit] = k
            self.first_us[bit] = t_us
            if self.count[bit] < INT32_MAX:
                self.count[bit] += 1

    def active(self, bit: int) -> bool:
        return bool(self.flags & (1 << bit))

    def clear(self) -> None:
        self.flags = 0
        for i in range(N_FAULTS):
            self.first_k[i] = -1
            self.first_us[i] = 0

    def names(self) -> list[str]:
        return decode(self.flags)

    def snapshot(self) -> dict:
        """Plain-data view for logs and the summary JSON (not for the ISR)."""
        return {
            "flags": self.flags,
            "active": self.names(),
            "first": {f.name: {"k": self.first_k[f.bit], "t_us": self.first_us[f.bit]}
                      for f in FAULTS if self.flags & (1 << f.bit)},
            "latch_counts": {f.name: self.count[f.bit] for f in FAULTS if self.count[f.bit]},
        }


def decode(flags: int) -> list[str]:
    """Names of the faults set in a flag word."""
    return [f.name for f in FAULTS if flags & (1 << f.bit)]


def table() -> str:
    """The registry as a Markdown table (docs, `python -m firmware.faults`)."""
    rows = ["| bit | name | DBC signal | detected when | configuration |", "| --- | --- | --- | --- | --- |"]
    rows += [f"| {f.bit} | {f.name} | {f.signal} | {f.detects} | {f.config} |" for f in FAULTS]
    return "\n".join(rows)


if __name__ == "__main__":  # pragma: no cover
    print(table())
