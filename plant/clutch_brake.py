"""The press's clutch-brake and the safety relay that drops it.

A mechanical press stops its crank with a combination clutch-brake on the
flywheel shaft: air holds the clutch engaged and the brake released; when the
safety relay drops the valve, the air exhausts, the clutch opens (the
flywheel and the motor spin on, uncoupled) and the spring-applied brake stops
the crank side.  On a hybrid press this is the only thing that can stop the
punch when the slider's servo cannot move any more: with the amplifier
stopped the slider is frozen, and a crank that keeps turning carries the punch
through the next stroke from wherever the slider stands.

What requests the stop (``PressPlant.advance`` checks it at every crank
pulse, so a request is seen at most one pulse after it happened):

* the amplifier's alarm: a fault (FaultCode != 0) or a quick stop.  Its ALM
  output is wired into the safety chain (``stop_on_amplifier_alarm``); an
  amplifier that loses power opens the same contact.
* the controller's ControllerStatus.CrankStopRequest (plant/node.py): in
  FAULT with a fault of ``supervisor.crank_stop_faults`` -- a second,
  independent channel.
* ``request(t, reason)`` from anywhere else (a test, another stop input).

States and the crank's equation in each (plant/crank_drive.py):

    ENGAGED ──request──▶ RESPONDING ──response_ms──▶ BRAKING ──w = 0──▶ STOPPED
    drive equation         drive equation          J_b w' = -T_b - c w - T_L   held
       ▲                                                                        │
       └──────────────────────── engage (the operator's run command) ───────────┘

* RESPONDING: the relay and the valve's exhaust time, ``response_ms``; the
  clutch still transmits.  The switch to BRAKING is taken at the first pulse
  boundary at or after ``t_request + response`` (one pulse is 0.3 ms at
  20 r/min, against a response of tens of ms).
* BRAKING: the crank side alone (``crank_drive.crank_inertia_kgm2``: crank,
  bull gear and pinion shaft) against the brake's dynamic torque ``T_b``
  (``brake_torque_nm``, at the crank), the drive's viscous losses ``c`` and
  the linkage's load torque ``T_L``; exact per pulse for T_L held over it.
* STOPPED: the crank stands between two pulse edges (the fraction of a
  pulse turned is kept in ``stop_fraction``); the static brake holds it
  (its torque is well above any load torque the linkage reflects at rest:
  ram weight and a pressed blank give a few hundred N m at most).  The
  flywheel keeps turning.
* engage: the operator's run command (``PressPlant.reengage``): the valve
  closes the clutch on the standing crank side, an instantaneous lock-up
  with the flywheel side (``CrankDrive.lock_up``); the next pulse edge is a
  whole pulse from the edge where the crank stood (the fraction turned past
  it, under 0.036 deg, is dropped).  With the amplifier's alarm still
  standing the safety relay drops the valve again at the first pulse: the
  relay decides, not the run command.  Each engagement after a stop is
  counted (``engagements``) and the stop it ends is kept in ``stops`` (the
  last ``STOPS_KEPT``: a soak re-engages thousands of times).

Figures (`press faults`, 20 r/min, as shipped): a request is followed by a
stop within about ten degrees of crank; the `crank-stop` tests carry the
measured numbers.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

from core.units import crank_angle_deg

ENGAGED, RESPONDING, BRAKING, STOPPED = 0, 1, 2, 3
STOPS_KEPT = 16
STATE_NAMES = ("engaged", "responding", "braking", "stopped")


@dataclass(frozen=True)
class ClutchBrakeParams:
    response_s: float               # request -> clutch open, brake applied
    brake_torque_nm: float          # T_b, dynamic, at the crank
    inertia_kgm2: float             # J_b, the crank side of the clutch, at the crank
    loss_nms: float                 # c, viscous losses at the crank
    stop_on_amplifier_alarm: bool
    record_after_stop_s: float      # the plant runs the servo this long after the crank stood

    @classmethod
    def from_machine(cls, machine, loss_nms: float) -> "ClutchBrakeParams":
        cb = machine.clutch_brake
        return cls(response_s=cb.response_ms * 1e-3, brake_torque_nm=cb.brake_torque_nm,
                   inertia_kgm2=machine.crank_drive.crank_inertia_kgm2, loss_nms=loss_nms,
                   stop_on_amplifier_alarm=bool(cb.stop_on_amplifier_alarm),
                   record_after_stop_s=cb.record_after_stop_ms * 1e-3)


class ClutchBrake:
    """State of the clutch-brake and the record of one stop (module docstring)."""

    def __init__(self, params: ClutchBrakeParams):
        self.p = params
        self.state = ENGAGED
        self.reason = ""
        self.requested_at_s: float | None = None
        self.requested_pulse: int | None = None
        self.requested_rpm: float | None = None
        self.released_at_s: float | None = None
        self.stopped_at_s: float | None = None
        self.stopped_pulse: int | None = None
        self.stop_fraction = 0.0          # of a pulse, turned after the last edge
        self.requests: dict[str, float] = {}   # every channel that asked, at its first request (s)
        self.engagements = 0              # run commands after a stop
        self.stops: collections.deque[dict] = collections.deque(maxlen=STOPS_KEPT)   # the last ones ended

    @property
    def coupled(self) -> bool:
        """Whether the drive still turns the crank (ENGAGED or RESPONDING)."""
        return self.state <= RESPONDING

    @property
    def stopped(self) -> bool:
        return self.state == STOPPED

    def request(self, t_s: float, pulse: int, crank_rpm: float, reason: str) -> bool:
        """Drop the valve at ``t_s`` (the first request counts; later ones
        are recorded in ``requests`` and change nothing).  Returns whether
        this call started the stop."""
        self.requests.setdefault(reason, t_s)
        if self.state != ENGAGED:
            return False
        self.state = RESPONDING
        self.reason = reason
        self.requested_at_s = t_s
        self.requested_pulse = pulse
        self.requested_rpm = crank_rpm
        return True

    def release_due(self, t_s: float) -> bool:
        """RESPONDING and the response time is over at ``t_s``: open the clutch."""
        if self.state == RESPONDING and t_s >= self.requested_at_s + self.p.response_s:
            self.state = BRAKING
            self.released_at_s = t_s
            return True
        return False

    def stand(self, t_s: float, pulse: int, fraction: float) -> None:
        self.state = STOPPED
        self.stopped_at_s = t_s
        self.stopped_pulse = pulse
        self.stop_fraction = fraction

    def engage(self, pulses_per_rev: int) -> None:
        """STOPPED -> ENGAGED (the run command); the stop is kept in ``stops``
        and the record starts again for the next one."""
        if self.state != STOPPED:
            raise RuntimeError(f"engage() in state {STATE_NAMES[self.state]} (allowed: stopped)")
        self.stops.append(self.summary(pulses_per_rev))
        self.state = ENGAGED
        self.reason = ""
        self.requested_at_s = self.requested_pulse = self.requested_rpm = None
        self.released_at_s = self.stopped_at_s = self.stopped_pulse = None
        self.stop_fraction = 0.0
        self.requests = {}
        self.engagements += 1

    def summary(self, pulses_per_rev: int) -> dict:
        s = {"state": STATE_NAMES[self.state], "reason": self.reason or None,
             "response_ms": self.p.response_s * 1e3, "brake_torque_nm": self.p.brake_torque_nm,
             "stop_on_amplifier_alarm": self.p.stop_on_amplifier_alarm}
        if self.engagements:
            s["engagements"] = self.engagements
        if self.requested_at_s is not None:
            s.update(requests=dict(self.requests), requested_at_s=self.requested_at_s, requested_pulse=self.requested_pulse,
                     requested_crank_rpm=self.requested_rpm, released_at_s=self.released_at_s)
        if self.stopped_at_s is not None:
            turned = self.stopped_pulse - self.requested_pulse + self.stop_fraction
            s.update(stopped_at_s=self.stopped_at_s, stopped_pulse=self.stopped_pulse,
                     stopping_time_ms=(self.stopped_at_s - self.requested_at_s) * 1e3,
                     stopping_angle_deg=crank_angle_deg(turned, pulses_per_rev))
        return s
