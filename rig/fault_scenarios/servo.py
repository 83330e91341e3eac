"""Spoofed commands, the servo amplifier faulting, its heartbeat lost, the safe-state design; the crank stop."""

from __future__ import annotations

import math
from typing import Callable

from bus.inject import Rule
from firmware.config import load_params

from ..bench import BenchSpec, Outcome, run_bench, setup
from .common import AT_DWELL, Result, SETTLE, START_K, _cu, _result, period_us



def spoof(target: str, start_k: int = START_K, at: int = AT_DWELL) -> Callable[[int], Result]:
    """Another node sends ServoCommands with the controller's identifier,
    right after every SensorFrame, echoing its crank count, with the alive
    counter following the controller's (a smart spoofer)."""
    def fn(seed: int) -> Result:
        _, img, m, _ = setup()
        tgt = img.slider_max_cu + _cu(10.0) if target == "outside" else _cu(m.servo_command.slider_max_mm - 2.0)
        rule = Rule.make("spoof", ids=["SensorFrame"], message="ServoCommand",
                         signals={"Enable": 1, "TargetPosition": tgt}, copy={"CrankCountEcho": "SensorFrame.CrankCount"},
                         e2e="follow", to="both", start=at, count=400)
        o = run_bench(BenchSpec(name=f"spoof-{target}", start_k=start_k, seed=seed, pulses=at + SETTLE,
                                firmware_rules=[rule]))
        amp = o.plant.amplifier
        cmds = o.plant.commands
        checks = {"controller_detects": "command_spoof" in o.faults and o.latency_pulses == 0,
                  "safe_state": o.state == "FAULT"}
        if target == "outside":
            checks["no_spoofed_target_reaches_the_slider"] = amp.target_max_cu <= img.slider_max_cu
            checks["amplifier_refuses_them"] = cmds.rejected_range > 0
        else:
            # the amplifier stops itself on the conflicts: its alarm drops the
            # clutch-brake, or the frozen slider would meet the next stroke
            checks["amplifier_detects_conflicts"] = cmds.conflicts > 3 and amp.fault_code == 2
            checks.update(_crank_stop_checks(o))
        checks["invariant"] = o.ok
        return _result(f"spoofed ServoCommand, target {target} soft limits" + (
            "" if target == "outside" else (", in the dwell" if start_k + at >= 6100 else ", early")),
            f"valid-E2E commands from another node, target {tgt} cu, echo and counter copied", o, checks,
            notes=f"{cmds.rejected_range} refused by the stroke limits, {cmds.conflicts} counter conflicts, "
                  f"E2E rejects {cmds.rejected_e2e}; amplifier targets {amp.target_min_cu}..{amp.target_max_cu}"
                  f" cu (soft limits {img.slider_min_cu}..{img.slider_max_cu})" + _crank_stop_text(o))
    return fn


#: The clutch-brake's stop after the amplifier's alarm, at 20 r/min with
#: config/press.yaml (30 ms response, 1200 N m): about 7.3 degrees, 93 ms.
#: The checks allow twice that; tests/plant/test_plant_clutch_brake.py pins the
#: dynamics themselves.
MAX_STOP_DEG = 15.0
MAX_STOP_MS = 200.0


def _crank_stop_checks(o: Outcome) -> dict:
    cb = o.invariant.get("clutch_brake", {})
    return {"crank_stopped": cb.get("state") == "stopped",
            "stopped_within_bound": cb.get("stopping_angle_deg", math.inf) <= MAX_STOP_DEG
            and cb.get("stopping_time_ms", math.inf) <= MAX_STOP_MS}


def _crank_stop_text(o: Outcome) -> str:
    cb = o.invariant.get("clutch_brake", {})
    if cb.get("state") != "stopped":
        return f"; crank not stopped (clutch-brake {cb.get('state')})"
    asked = ", ".join(cb.get("requests") or [cb["reason"]])
    return (f"; clutch-brake (asked by: {asked}): crank stopped {cb['stopping_angle_deg']:.2f} deg, "
            f"{cb['stopping_time_ms']:.1f} ms after the first request")


def heartbeat_loss(seed: int) -> Result:
    hb_ms = load_params().servo_hb_timeout_us / 1000
    o = run_bench(BenchSpec(name="heartbeat-loss", start_k=START_K, seed=seed, pulses=4000,
                            firmware_rules=[Rule.make("silence", ids=["AmplifierHeartbeat"], start=3, count=1 << 40)]))
    checks = {"detected": (o.first_fault or {}).get("name") == "servo_heartbeat",
              # from the first missing heartbeat: the timeout runs from the last one seen, 100 ms earlier
              "within_timeout": o.latency_ms is not None and o.latency_ms <= hb_ms - 100 + 2 * period_us() / 1000,
              "safe_state": o.state == "FAULT", "invariant": o.ok,
              # a servo the controller cannot see may not obey the retract: the crank stops too
              "controller_requests_crank_stop": "controller CrankStopRequest" in
              (o.invariant["clutch_brake"].get("requests") or {}), **_crank_stop_checks(o)}
    return _result("servo heartbeat loss", "AmplifierHeartbeat silenced at the controller", o, checks,
                   notes=f"timeout {hb_ms:g} ms after the last heartbeat (they come every 100 ms); retracts and "
                         f"asks for the crank stop (supervisor.crank_stop_faults)" + _crank_stop_text(o))


def servo_fault(phase: str, alarm: bool = True, request: bool = True) -> Callable[[int], Result]:
    """The amplifier faults: its commands lost for 30 ms (100 pulses), its
    watchdog quick-stops it (CommandTimeout), ServoStatus reports the fault.
    ``late``: after the dwell, the slider at its lowest; the frozen slider
    would put the next stroke below the die floor, so the crank must stop.
    Two channels drop the clutch-brake: the amplifier's alarm wire
    (``alarm``) and the controller's CrankStopRequest on its servo_fault
    (``request``); either alone suffices, and without both the hazard shows."""
    start_k = {"early": 2500, "late": 6500}[phase]

    def fn(seed: int) -> Result:
        o = run_bench(BenchSpec(name=f"servo-fault-{phase}", start_k=start_k, seed=seed, pulses=500 + SETTLE,
                                plant_rules=[Rule.make("drop", ids=["ServoCommand"], start=500, count=100)],
                                amplifier_alarm_stops_crank=alarm,
                                controller={} if request else {"crank_stop_mask": 0}))
        checks = {"amplifier_quick_stop": o.quick_stop_at is not None and o.plant.amplifier.fault_code == 1,
                  "controller_safe_state": o.state == "FAULT" and "servo_fault" in o.faults}
        rest = o.invariant.get("rest", {})
        asked = o.invariant["clutch_brake"].get("requests") or {}
        if alarm or request:
            checks.update(_crank_stop_checks(o))
            checks["alarm_channel_asked"] = alarm == any(r.startswith("amplifier") for r in asked)
            checks["controller_channel_asked"] = request == ("controller CrankStopRequest" in asked)
            checks["invariant"] = o.ok
        else:
            checks["crank_runs_on"] = not rest.get("crank_stopped", True)
            checks["next_stroke_below_die_floor"] = o.invariant["checks"].get("next_stroke_above_die_floor") is False
        name = f"servo fault ({'before the stroke' if phase == 'early' else 'after the dwell'})"
        if not alarm:
            name += ", ALM not wired" + ("" if request else ", no CrankStopRequest")
        return _result(name, "ServoCommands lost for 30 ms: the amplifier's watchdog trips", o, checks,
                       expect_invariant=alarm or request,
                       notes=f"slider frozen at {rest.get('slider_mm', float('nan')):.2f} mm, a next stroke would go to "
                             f"{rest.get('next_stroke_punch_min_mm', float('nan')):.3f} mm "
                             f"(floor {o.invariant['die_floor_mm']:g})" + (
                                 _crank_stop_text(o) if alarm or request else
                                 "; the crank turns on -- why the press has two crank-stop channels"))
    return fn


def safe_state_design(state: str) -> Callable[[int], Result]:
    """Why retract is the default: an encoder jump on the return stroke (the
    slider low) with safe_state hold and with retract."""
    def fn(seed: int) -> Result:
        over = {"safe_retract": state == "retract"}
        o = run_bench(BenchSpec(name=f"safe-{state}", start_k=6500, seed=seed, pulses=500 + SETTLE, controller=over,
                                plant_rules=[Rule.make("offset", direction="tx", ids=["SensorFrame"],
                                                       signal="LinearCount", add=1000, start=500)]))
        rest = o.invariant.get("rest", {})
        nxt = o.invariant["checks"].get("next_stroke_above_die_floor")
        if state == "hold":
            checks = {"detected": "encoder_jump" in o.faults, "hold_is_unsafe_next_stroke": nxt is False}
        else:
            checks = {"detected": "encoder_jump" in o.faults, "invariant": o.ok}
        return _result(f"safe_state {state}, fault after the dwell", "LinearCount +1000 on the return stroke", o,
                       checks, expect_invariant=state != "hold", notes=f"slider rests at {rest.get('slider_mm', float('nan')):.2f} mm: next stroke to "
                                     f"{rest.get('next_stroke_punch_min_mm', float('nan')):.3f} mm (floor "
                                     f"{o.invariant['die_floor_mm']:g})" + (
                                         " -- why retract is the default" if state == "hold" else ""))
    return fn
