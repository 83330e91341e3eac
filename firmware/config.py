"""Controller configuration (config/controller.yaml): schema, loader, and the
conversion of its real-valued settings into the firmware's integer parameters.

This is configuration-time code: it may use floats.  Everything the interrupt
path sees comes out of ``build_params`` as int32 values in named Q formats
(firmware/fixed.py); the conversion rounds half away from zero and refuses a
value that does not fit, naming the file and key.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from core.config import CONFIG_DIR, Section
from core.schema import Bool, Check, ConfigError, Int, List, Map, Num, Str, load

from . import faults as F
from .fixed import INT32_MAX, Q16
from .params import MODE_NAMES, MODES, ControllerParams, Gains  # noqa: F401 (re-exported for the loaders' users)

DEFAULT_CONTROLLER = CONFIG_DIR / "controller.yaml"
#: supervisor.servo_position defaults (a file without the section; see config/controller.yaml)
SERVO_POS_WINDOW_CU = 400000
SERVO_POS_MAX_AGE_MS = 50
SERVO_POS_STILL_CU = 13107


_GAINS = {
    "kp": Num(lo=0.0, hi=1000.0, doc="proportional gain, PID units per count of delta e"),
    "ki": Num(lo=0.0, hi=1000.0, doc="integral gain, PID units per count of e per tick"),
    "kd": Num(lo=0.0, hi=1000.0, doc="derivative gain, PID units per count of delta^2 e"),
    "epsilon_counts": Int(lo=1, hi=100000, unit="counts", doc="integral separation threshold"),
}


def _segments_rule(segs: list) -> tuple[str, str] | None:
    if segs[0]["from_count"] != 0:
        return ("[0].from_count", f"{segs[0]['from_count']} must be 0 (the first segment starts at the index)")
    for i in range(1, len(segs)):
        if not segs[i]["from_count"] > segs[i - 1]["from_count"]:
            return (f"[{i}].from_count", f"{segs[i]['from_count']} does not increase "
                    f"(previous segment starts at {segs[i - 1]['from_count']})")
    return None


def _pid_rule(p: dict) -> tuple[str, str] | None:
    # The PID output u is Q15.16 in PID units: |u| < 2**15 units.
    units = p["output_limit_counts"] * (1 << p["output_shift"])
    if units >= 1 << 15:
        return ("output_limit_counts", f"{p['output_limit_counts']} counts is {units} PID units at output_shift "
                f"{p['output_shift']}; the Q15.16 output holds < 32768 (allowed <= {((1 << 15) - 1) >> p['output_shift']} counts)")
    if p["rate_limit_counts_per_tick"] > p["output_limit_counts"]:
        return ("rate_limit_counts_per_tick", f"{p['rate_limit_counts_per_tick']} exceeds output_limit_counts "
                f"{p['output_limit_counts']}")
    return None


CONTROLLER_SCHEMA = Map(fields={
    "mode": Str(choices=tuple(MODES)),
    "auto_start": Bool(),
    "armed_output": Str(choices=("feedforward", "hold")),
    "safe_state": Str(choices=("retract", "hold", "quick_stop")),
    "pid": Check(inner=Map(fields={
        "output_shift": Int(lo=0, hi=12, doc="one PID unit = 2**-output_shift counts of punch correction"),
        "active": Str(choices=("window", "always")),
        "fixed": Map(fields=dict(_GAINS)),
        "segments": Check(
            inner=List(item=Map(fields={"from_count": Int(lo=0, hi=(1 << 20) - 1, unit="crank counts"), **_GAINS}),
                       min_len=1, max_len=32),
            rule=_segments_rule),
        "output_limit_counts": Num(lo=0.0, hi=32767.0, unit="counts"),
        "rate_limit_counts_per_tick": Num(lo=0.0, hi=32767.0, unit="counts/tick"),
        # Gain schedule over crank speed (build_params): the gains above are
        # per tick at reference_rpm (the paper's 20 r/min); at another speed
        # ki and the per-tick rate limits scale with the tick period
        # (reference_rpm / rpm), kd with its inverse, kp stays.
        "schedule": Map(optional=True, fields={
            "reference_rpm": Num(lo=1.0, hi=120.0, unit="r/min"),
        }),
        # Smooth engagement and output (firmware/isr.py step 3), physical units:
        "smoothing": Map(optional=True, fields={
            "engage_bleed_counts_per_s": Num(lo=0.0, hi=1e6, unit="counts/s",
                                             doc="the error found at engagement is removed at this rate"),
            "fade_counts_per_s": Num(lo=0.0, hi=1e6, unit="counts/s",
                                     doc="the correction leaves the window at this rate"),
            "correction_filter_ms": Num(lo=0.0, hi=1000.0, unit="ms",
                                        doc="time constant of each of the two correction filter stages"),
            "amplifier_lag_ms": Num(lo=0.0, hi=1000.0, unit="ms", optional=True, default=0.0,
                                    doc="(1 - FF) / Kp of the amplifier's position loop: the feed-forward "
                                        "leads by it"),
        }),
    }), rule=_pid_rule),
    "slider": Map(fields={
        "rate_limit_cu_per_tick": Int(lo=1, hi=1 << 24, unit="cu/tick"),
        # Catch-up (firmware/isr.py step 4) in time units: where the enabled
        # output starts away from the plan (arming, the re-arm after a
        # FaultReset from the retract position) the slider reaches the plan
        # at this acceleration and speed relative to it
        "catch_up": Map(optional=True, fields={
            "accel_cu_per_ms2": Num(lo=0.0, hi=400.0, unit="cu/ms^2",
                                    doc="acceleration of the slider relative to the plan while it catches up"),
            "speed_cu_per_ms": Num(lo=0.0, hi=1e4, unit="cu/ms", doc="its speed bound"),
        }),
        # Approach to the soft limits (isr.py Isr.approach): every step
        # towards a limit can still be braked at this deceleration (the
        # amplifier's quick stop) to stop_margin_cu inside it.  Absent: off.
        # hi: per tick^2 in Q16 int32 (< 32768 cu/tick^2) at the slowest crank
        # speed (1 r/min, a 6 ms tick); 22x the shipped amplifier's 4e7
        "stop_decel_cu_per_s2": Num(lo=0.0, hi=9e8, unit="cu/s^2", optional=True, default=0.0,
                                    doc="the servo's guaranteed stopping deceleration (its quick stop)"),
        "stop_margin_cu": Int(lo=0, hi=1 << 24, unit="cu", optional=True, default=0,
                              doc="kept between where the servo stops and the soft limit"),
    }),
    "supervisor": Map(fields={
        "sensor_timeout": Map(fields={
            "pulses": Int(lo=2, hi=100000, unit="pulse periods"),
            "max_ms": Int(lo=1, hi=10000, unit="ms"),
        }),
        "e2e": Check(inner=Map(fields={
            "window": Int(lo=1, hi=31, unit="frames"),
            "max_errors": Int(lo=0, hi=31, unit="frames"),
            "max_delta_counter": Int(lo=1, hi=14, unit="frames",
                                     doc="alive-counter jump still accepted as frames lost (bus.e2e)"),
        }), rule=lambda e: ("max_errors", f"{e['max_errors']} must be below window {e['window']}")
            if e["max_errors"] >= e["window"] else None),
        "encoder_jump": Map(fields={"max_counts_per_tick": Int(lo=1, hi=100000, unit="counts/tick")}),
        "following_error": Map(fields={
            "limit_counts": Int(lo=1, hi=32767, unit="counts"),
            "time_ms": Int(lo=0, hi=100000, unit="ms"),
        }),
        "servo_heartbeat_timeout_ms": Int(lo=10, hi=100000, unit="ms"),
        "servo_position": Map(optional=True, default={"window_cu": SERVO_POS_WINDOW_CU,
                                                       "still_cu": SERVO_POS_STILL_CU,
                                                       "max_age_ms": SERVO_POS_MAX_AGE_MS}, fields={
            "window_cu": Int(lo=1, hi=1 << 24, unit="cu", optional=True, default=SERVO_POS_WINDOW_CU,
                             doc="|ActualPosition - commanded target| accepted while the controller commands"),
            "still_cu": Int(lo=0, hi=1 << 24, unit="cu", optional=True, default=SERVO_POS_STILL_CU,
                            doc="|ActualPosition - the previous one| that confirms it while the servo is disabled"),
            "max_age_ms": Int(lo=1, hi=10000, unit="ms", optional=True, default=SERVO_POS_MAX_AGE_MS,
                              doc="arming needs an accepted ServoPosition at most this old"),
        }),
        "crank_stop_faults": List(item=Str(choices=F.NAMES), max_len=F.N_FAULTS),
    }),
    "node": Map(fields={
        "status_period_ms": Int(lo=1, hi=10000, unit="ms"),
        "timing_period_ms": Int(lo=1, hi=10000, unit="ms"),
        "heartbeat_period_ms": Int(lo=1, hi=10000, unit="ms"),
        "deadline_pulses": Int(lo=1, hi=100, unit="pulse periods"),
        "telemetry_ring_records": Int(lo=16, hi=1 << 24, unit="records"),
    }),
})


def load_controller(path: str | Path = DEFAULT_CONTROLLER, *, data: Any = None) -> Section:
    """Load and validate the controller file; ``data`` validates a parsed
    mapping as if it came from ``path`` (tests)."""
    kw = {} if data is None else {"data": data}
    return Section(load(path, CONTROLLER_SCHEMA, **kw))


def to_q(value: float, q: int, *, file: str = "", key: str = "", lo: int = -(1 << 31), hi: int = INT32_MAX) -> int:
    """Real value -> Qn int32, rounded half away from zero; out of lo..hi is a
    ConfigError naming file and key."""
    scaled = value * (1 << q)
    raw = int(math.floor(abs(scaled) + 0.5))
    raw = raw if scaled >= 0 else -raw
    if not lo <= raw <= hi:
        raise ConfigError(file, key, f"{value!r} does not fit Q{q} int32 (raw {raw}, allowed {lo} .. {hi})")
    return raw


def _gains(g: Any, frm: int, file: str, key: str, tick: float = 1.0) -> Gains:
    """One segment; ``tick`` = T / T_ref (the tick period against the
    reference speed's): ki x tick, kd / tick (module ``schedule``)."""
    return Gains(
        from_count=frm,
        kp=to_q(g.kp, Q16, file=file, key=f"{key}.kp"),
        ki=to_q(g.ki * tick, Q16, file=file, key=f"{key}.ki"),
        kd=to_q(g.kd / tick, Q16, file=file, key=f"{key}.kd"),
        eps=int(g.epsilon_counts),
    )


def build_params(cfg: Section, *, source: str | None = None, rpm: float | None = None) -> ControllerParams:
    """Convert a validated controller Section into integer parameters for a
    press at crank speed ``rpm`` (None: the schedule's reference speed).

    Schedule (``pid.schedule``): the gains are per tick at reference_rpm and
    a tick is one crank pulse, T = 60 / (rpm n).  The loop means the same in
    time at every speed when Kp (on the increment of e) stays, Ki (the
    error added per tick) scales with T and Kd (on the second difference)
    with 1/T: tick = T / T_ref = reference_rpm / rpm.  The per-tick rate
    limit of the output scales with T too.  Smoothing (``pid.smoothing``):
    rates in counts/s become Q16 counts (or PID units) per tick at this
    speed; the filter's time constant becomes a = 1 - exp(-T / tau), Q16.
    Catch-up (``slider.catch_up``): cu/ms^2 and cu/ms become Q8 cu per
    tick^2 and per tick.  Without the three sections the values are exactly
    the configured per-tick ones (the golden trace's controller)."""
    file = source or str(DEFAULT_CONTROLLER)
    pid, sup, node = cfg.pid, cfg.supervisor, cfg.node
    shift = pid.output_shift
    sched = pid.get("schedule") if hasattr(pid, "get") else getattr(pid, "schedule", None)
    ref_rpm = sched.reference_rpm if sched else None
    run_rpm = float(rpm) if (rpm and sched) else (ref_rpm or 0.0)
    tick = (ref_rpm / run_rpm) if sched else 1.0
    sm = pid.get("smoothing") if hasattr(pid, "get") else getattr(pid, "smoothing", None)
    t_s = 60.0 / (run_rpm * 10000) if run_rpm else 0.0   # crank pulse period (10,000 pulses/rev)
    bleed = fade = filt = lead = 0
    if sm:
        if not run_rpm:
            raise ConfigError(file, "pid.smoothing", "needs pid.schedule.reference_rpm (the rates are per second)")
        bleed = to_q(sm.engage_bleed_counts_per_s * t_s, Q16, file=file, key="pid.smoothing.engage_bleed_counts_per_s",
                     lo=0)
        fade = to_q(sm.fade_counts_per_s * t_s * (1 << shift), Q16, file=file, key="pid.smoothing.fade_counts_per_s",
                    lo=0)
        if sm.amplifier_lag_ms:
            lead = to_q(sm.amplifier_lag_ms * 1e-3 / t_s, Q16, file=file, key="pid.smoothing.amplifier_lag_ms", lo=0)
        if sm.correction_filter_ms > 0:
            filt = max(1, to_q(1.0 - math.exp(-t_s / (sm.correction_filter_ms * 1e-3)), Q16, file=file,
                               key="pid.smoothing.correction_filter_ms", lo=0))
    catch_accel = catch_speed = 0
    cu = cfg.slider.get("catch_up") if hasattr(cfg.slider, "get") else getattr(cfg.slider, "catch_up", None)
    if cu and cu.accel_cu_per_ms2 > 0:
        if not run_rpm:
            raise ConfigError(file, "slider.catch_up", "needs pid.schedule.reference_rpm (the rates are per ms)")
        t_ms = t_s * 1e3
        # Q8 per tick; the ISR's products stay in int64 for accel < 2**22, speed < 2**30 (Q8): at
        # 1 r/min (6 ms per tick) the schema's bounds give 3.7e6 and 1.5e7
        catch_accel = max(1, to_q(cu.accel_cu_per_ms2 * t_ms * t_ms, 8, file=file,
                                  key="slider.catch_up.accel_cu_per_ms2", lo=0, hi=(1 << 22) - 1))
        catch_speed = max(1, to_q(cu.speed_cu_per_ms * t_ms, 8, file=file, key="slider.catch_up.speed_cu_per_ms",
                                  lo=0, hi=(1 << 30) - 1))
    stop_decel = 0
    decel = cfg.slider.stop_decel_cu_per_s2
    if decel:
        if not run_rpm:
            raise ConfigError(file, "slider.stop_decel_cu_per_s2",
                              "needs pid.schedule.reference_rpm (the deceleration is per second squared)")
        # per tick^2 at this speed, Q16; at least 1 (a zero would switch the limit off)
        stop_decel = max(1, to_q(decel * t_s * t_s, Q16, file=file, key="slider.stop_decel_cu_per_s2", lo=0))
    margin = cfg.slider.stop_margin_cu
    return ControllerParams(
        catch_accel=catch_accel,
        catch_speed=catch_speed,
        stop_decel=stop_decel,
        stop_margin_cu=int(margin),
        engage_bleed=bleed,
        fade_limit=fade,
        corr_filter=filt,
        ff_lead=lead,
        rpm=run_rpm,
        mode=MODES[cfg.mode],
        auto_start=cfg.auto_start,
        armed_hold=cfg.armed_output == "hold",
        safe_quick_stop=cfg.safe_state == "quick_stop",
        safe_retract=cfg.safe_state == "retract",
        output_shift=shift,
        pid_always=pid.active == "always",
        fixed=_gains(pid.fixed, 0, file, "pid.fixed", tick),
        segments=tuple(_gains(s, s.from_count, file, f"pid.segments[{i}]", tick) for i, s in enumerate(pid.segments)),
        u_limit=to_q(pid.output_limit_counts * (1 << shift), Q16, file=file, key="pid.output_limit_counts", lo=0),
        du_limit=to_q(pid.rate_limit_counts_per_tick * tick * (1 << shift), Q16, file=file,
                      key="pid.rate_limit_counts_per_tick", lo=0),
        slider_rate_cu=cfg.slider.rate_limit_cu_per_tick,
        timeout_pulses=sup.sensor_timeout.pulses,
        timeout_max_us=sup.sensor_timeout.max_ms * 1000,
        e2e_window=sup.e2e.window,
        e2e_max_errors=sup.e2e.max_errors,
        e2e_max_delta=sup.e2e.max_delta_counter,
        jump_counts=sup.encoder_jump.max_counts_per_tick,
        ferr_limit=sup.following_error.limit_counts,
        ferr_time_us=sup.following_error.time_ms * 1000,
        servo_hb_timeout_us=sup.servo_heartbeat_timeout_ms * 1000,
        servo_pos_window_cu=sup.servo_position.window_cu,
        servo_pos_still_cu=sup.servo_position.still_cu,
        servo_pos_max_age_us=sup.servo_position.max_age_ms * 1000,
        crank_stop_mask=sum(1 << F.NAMES.index(n) for n in set(sup.crank_stop_faults)),
        status_period_us=node.status_period_ms * 1000,
        timing_period_us=node.timing_period_ms * 1000,
        heartbeat_period_us=node.heartbeat_period_ms * 1000,
        deadline_pulses=node.deadline_pulses,
        ring_records=node.telemetry_ring_records,
        source=file,
    )


def check_against_image(params: ControllerParams, n: int) -> None:
    """Late range checks that need the image's pulses per revolution."""
    for i, s in enumerate(params.segments):
        if s.from_count >= n:
            raise ConfigError(params.source, f"pid.segments[{i}].from_count",
                              f"{s.from_count} is out of range (allowed integer 0 .. {n - 1} crank counts "
                              f"for an image of {n} pulses per revolution)")


def load_params(path: str | Path = DEFAULT_CONTROLLER, rpm: float | None = None) -> ControllerParams:
    """Load, validate and convert a controller file in one step (for a press at ``rpm``)."""
    return build_params(load_controller(path), source=str(path), rpm=rpm)
