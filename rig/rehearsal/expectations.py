"""A rehearsal's expectations, judged on the recorded bus (``Evidence``) after the steps.

``evaluate(sc, rh, ev, analysis)`` returns one JUnit case per expectation
of the scenario, in order: ``dwell_accuracy`` (max |r - y| over the complete
dwells with the controller RUNNING, in a step or in every run step, after
``skip_cycles``), ``no_fault`` (no fault flag in any ControllerStatus, no
amplifier fault in any ServoStatus), ``fault`` (the named fault reported
after a step, within ``within_ms``: crank pulses times the nominal period in
lockstep, receive stamps in real time), ``crank_stop`` (the SensorFrames end
within ``within_deg`` of crank angle after a step), ``servo_peak_torque``
(the plant's truth trace when the plant is emulated, else ServoStatus),
``servo_torque`` (the same sources against the plan: peak <= its per-pulse
prediction + a margin in % of rated, no pulse on the torque clamp) and
``deadline_misses`` (in real time with cyclictest beside the run: the
misses not inside a host stall; those inside one are reported).  An evaluation that raises is a failed expectation
with the exception as its message, never a crash of the rehearsal.
"""

from __future__ import annotations

import time

import numpy as np

from core.units import crank_angle_deg
from firmware.faults import NAMES, decode

from .. import junit
from ..control_figures import CLAMP_FRACTION
from ..hostlat import attribution
from ..scenario import Expectation, RehearsalScenario
from ..timing import miss_windows
from .evidence import Evidence
from .steps import Rehearsal


def slug(s: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in s).strip("_").lower() or "scenario"


def evaluate(sc: RehearsalScenario, rh: Rehearsal, ev: Evidence, analysis: dict) -> list[junit.Case]:
    cases = []
    period_s = 60.0 / (rh.rpm * rh.image.n)
    by_name = {r.step.name: r for r in rh.results}
    cycles = ev.dwell_cycles(rh.image)
    for e in sc.expect:
        t0 = time.monotonic()
        try:
            ok, msg = _EXPECT[e.kind](e, e.options, rh, ev, analysis, cycles, by_name, period_s)
        except Exception as exc:  # an evaluation bug must show as a failed expectation, not a crash
            ok, msg = False, f"could not evaluate: {type(exc).__name__}: {exc}"
        cases.append(junit.Case(classname=f"rehearse.{slug(sc.name)}.expect", name=expect_title(e),
                                status=junit.PASSED if ok else junit.FAILED, message=msg, detail=msg,
                                time_s=time.monotonic() - t0))
    return cases


def not_evaluated(sc: RehearsalScenario, why: str) -> list[junit.Case]:
    return [junit.Case(classname=f"rehearse.{slug(sc.name)}.expect", name=expect_title(e), status=junit.SKIPPED,
                       message=f"not evaluated: {why}") for e in sc.expect]


def expect_title(e: Expectation) -> str:
    opts = ", ".join(f"{k} {v}" for k, v in e.options.items() if v is not None and v != 0)
    return f"{e.index} {e.kind}" + (f" ({opts})" if opts else "")


def _x_dwell(e, o, rh, ev, analysis, cycles, by_name, period_s):
    if o["step"]:
        r = by_name[o["step"]]
        scope = [c for c in cycles if c["first_pos"] >= r.pos_action and c["last_pos"] < r.pos_end]
        where = f"in step '{o['step']}'"
    else:
        runs = [r for r in rh.results if r.step.kind == "run"]
        scope = [c for c in cycles if any(c["first_pos"] >= r.pos_action and c["last_pos"] < r.pos_end
                                          for r in runs)]
        where = "in the run steps"
    running = [c for c in scope if c["running"]][o["skip_cycles"]:]
    if not running:
        return False, (f"no complete dwell with the controller RUNNING {where} "
                       f"(after skipping {o['skip_cycles']}): {len(scope)} dwell(s) seen")
    worst = max(c["max_abs_error_counts"] for c in running)
    per = " ".join(str(c["max_abs_error_counts"]) for c in running)
    verdict = "<=" if worst <= o["max_counts"] else ">"
    return worst <= o["max_counts"], (f"max |r - y| through the dwell {worst} counts {verdict} {o['max_counts']} "
                                      f"over {len(running)} cycle(s) {where} (per cycle: {per})")


def _x_no_fault(e, o, rh, ev, analysis, cycles, by_name, period_s):
    bad = np.nonzero(ev.status_flags != 0)[0]
    if len(bad):
        i = bad[0]
        k = ev.k_at(ev.status_pos[i])
        state = int(ev.status_state[i])
        return False, (f"controller fault {', '.join(decode(int(ev.status_flags[i])))} reported at log frame "
                       f"{int(ev.status_pos[i])} (crank count {k}, state {ev.state_names.get(state, state)})")
    sf = np.nonzero(ev.servo_fault != 0)[0]
    if len(sf):
        i = sf[0]
        return False, f"amplifier fault code {int(ev.servo_fault_code[i])} at log frame {int(ev.servo_pos[i])}"
    return True, f"no fault in {len(ev.status_pos)} ControllerStatus and {len(ev.servo_pos)} ServoStatus frames"


def _x_fault(e, o, rh, ev, analysis, cycles, by_name, period_s):
    bit = 1 << NAMES.index(o["name"])
    r = by_name[o["after"]]
    if r.status != junit.PASSED:
        return False, f"step '{o['after']}' did not pass ({r.status}): nothing to time the fault from"
    t_pos = r.pos_action
    before = ev.status_pos < t_pos
    if before.any() and ev.status_flags[before][-1] & bit:
        return False, f"{o['name']} was already set before step '{o['after']}'"
    hits = np.nonzero((ev.status_pos >= t_pos) & ((ev.status_flags & bit) != 0))[0]
    if not len(hits):
        return False, f"{o['name']} never reported after step '{o['after']}'"
    pos = ev.status_pos[hits[0]]
    if rh.mode == "lockstep":
        pulses = int(((ev.sensor_pos >= t_pos) & (ev.sensor_pos < pos)).sum())
        dt_ms = pulses * period_s * 1e3
        how = f"{pulses} crank pulses x {period_s * 1e6:.0f} us"
    else:
        t0 = ev.time_at(t_pos)
        dt_ms = (ev.status_t[hits[0]] - t0) * 1e3
        how = "wall clock"
    ok = dt_ms <= o["within_ms"]
    return ok, (f"{o['name']} reported {dt_ms:.1f} ms after step '{o['after']}' ({how}; ControllerStatus every "
                f"10 ms) {'<=' if ok else '>'} {o['within_ms']:g} ms")


def _x_crank_stop(e, o, rh, ev, analysis, cycles, by_name, period_s):
    r = by_name[o["after"]]
    if r.status != junit.PASSED:
        return False, f"step '{o['after']}' did not pass ({r.status}): nothing to measure the stop from"
    stood = next((x for x in rh.results if x.step.kind == "wait_crank_stop"), None)
    if stood is None or stood.status != junit.PASSED:
        return False, "the crank was not seen to stand (wait_crank_stop did not pass)"
    pulses = int((ev.sensor_pos >= r.pos_action).sum())
    deg = crank_angle_deg(pulses, rh.image.n)
    ok = deg <= o["within_deg"]
    cb = (analysis.get("plant") or {}).get("clutch_brake") or {} if "plant" in rh.emulates else {}
    by = f"; the plant's clutch-brake, asked by {', '.join(cb['requests'])}" if cb.get("requests") else ""
    return ok, (f"the crank pulses ended {pulses} pulses = {deg:.2f} deg after step '{o['after']}' "
                f"{'<=' if ok else '>'} {o['within_deg']:g} deg{by}")


def _x_torque(e, o, rh, ev, analysis, cycles, by_name, period_s):
    bound = o["max_percent_rated"]
    if "plant" in rh.emulates and analysis.get("rehearsal_servo_peak_torque_pct") is not None:
        peak = analysis["rehearsal_servo_peak_torque_pct"]
        src = "plant truth trace, every crank pulse"
    elif len(ev.servo_torque_pct):
        peak = float(np.abs(ev.servo_torque_pct).max())
        src = f"ServoStatus.Torque, {len(ev.servo_torque_pct)} frames"
    else:
        return False, "no servo torque seen (no ServoStatus frame, no plant trace)"
    ok = peak <= bound
    return ok, f"servo peak torque {peak:.1f} % of rated {'<=' if ok else '>'} {bound:g} % ({src})"


def _x_servo_torque(e, o, rh, ev, analysis, cycles, by_name, period_s):
    """The whole rehearsal's servo torque against the plan: peak <= the
    plan's per-pulse kineto-static prediction + over_plan_percent_rated, and
    at most clamp_pulses_max pulses on the clamp (|T| >= 98 % of the
    maximum).  The plant's truth trace (every pulse) when the plant is
    emulated, else ServoStatus.Torque (every 10 ms: a coarser look)."""
    sv = rh.plan.machine.servo
    rated, clamp = sv.rated_torque_nm, CLAMP_FRACTION * sv.max_torque_nm / sv.rated_torque_nm * 100
    plan_pct = float(np.abs(rh.plan.torque_pulse_nm).max()) / rated * 100
    if "plant" in rh.emulates and analysis.get("rehearsal_servo_peak_torque_pct") is not None:
        peak, on_clamp = analysis["rehearsal_servo_peak_torque_pct"], analysis["rehearsal_servo_clamp_pulses"]
        src, unit = "plant truth trace, every crank pulse", "pulses"
    elif len(ev.servo_torque_pct):
        a = np.abs(ev.servo_torque_pct)
        peak, on_clamp = float(a.max()), int((a >= clamp).sum())
        src, unit = f"ServoStatus.Torque, {len(a)} frames", "frames"
    else:
        return False, "no servo torque seen (no ServoStatus frame, no plant trace)"
    bound = plan_pct + o["over_plan_percent_rated"]
    ok = peak <= bound and on_clamp <= o["clamp_pulses_max"]
    return ok, (f"servo peak torque {peak:.1f} % of rated {'<=' if peak <= bound else '>'} the plan's "
                f"{plan_pct:.1f} % + {o['over_plan_percent_rated']:g} %; {on_clamp} {unit} on the clamp (>= "
                f"{clamp:.0f} %) {'<=' if on_clamp <= o['clamp_pulses_max'] else '>'} {o['clamp_pulses_max']} ({src})")


def _x_misses(e, o, rh, ev, analysis, cycles, by_name, period_s):
    """Real time with the host probe (rig/hostlat.py cyclictest beside the
    rehearsal): a miss inside a host stall is reported, not counted; the
    rest, and every miss without a probe, count against ``max``."""
    fw = int(ev.status_misses.max()) if len(ev.status_misses) else 0
    plant = (analysis.get("plant") or {}).get("missed_deadlines") if "plant" in rh.emulates else None
    split = _host_split(rh, period_s, fw, plant)
    if split is None:
        total = fw + (plant or 0)
        ok = total <= o["max"]
        return ok, (f"{total} deadline miss(es) {'<=' if ok else '>'} {o['max']}: controller DeadlineMisses {fw}"
                    + (f", plant missed pulses {plant}" if plant is not None else ""))
    fw_host, plant_host = split
    total = fw - fw_host + (plant or 0) - plant_host
    ok = total <= o["max"]
    return ok, (f"{total} deadline miss(es) not in a host stall {'<=' if ok else '>'} {o['max']}: controller "
                f"DeadlineMisses {fw} ({fw_host} in host stalls)"
                + (f", plant missed pulses {plant} ({plant_host} in host stalls)" if plant is not None else "")
                + f"; cyclictest beside the run ({rh.run_dir / 'hostlat'})")


def _host_split(rh, period_s, fw: int, plant: int | None) -> tuple[int, int] | None:
    """(controller misses, plant missed pulses) that overlap a host stall
    window (threshold half the period), or None without a probe.  The
    plant's misses: the pulse's due time to the next one's (rig.timing
    miss_windows); the controller's: its ``fw`` latest ticks (receive stamp
    to send, firmware/timing.npz, wall clock put on the plant's monotonic
    clock)."""
    tl = getattr(rh, "hostlat", None)
    if tl is None or not len(tl):
        return None
    thr = 0.5 * period_s * 1e6
    plant_host = 0
    if plant:
        _, t0, t1 = miss_windows(rh.run_dir, period_s * 1e6)
        plant_host = int(attribution(t0, t1, tl, thr)["host_stall"] or 0)
    fw_host = 0
    if fw:
        try:
            with np.load(rh.run_dir / "firmware" / "timing.npz") as z, \
                    np.load(rh.run_dir / "plant" / "timing.npz") as p:
                rx, tx, off = z["rx_s"], z["tx_s"], float(p["wall_minus_clock"])
        except (OSError, KeyError, ValueError):
            return None
        worst = np.argsort(tx - rx)[-fw:]
        fw_host = int(attribution(rx[worst] - off, tx[worst] - off, tl, thr)["host_stall"] or 0)
    return fw_host, plant_host


_EXPECT = {"dwell_accuracy": _x_dwell, "no_fault": _x_no_fault, "fault": _x_fault,
           "servo_peak_torque": _x_torque, "servo_torque": _x_servo_torque, "deadline_misses": _x_misses,
           "crank_stop": _x_crank_stop}
