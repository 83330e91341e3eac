"""In-process fault bench: the real firmware and plant nodes in one thread, deterministic.

``run_bench(BenchSpec) -> Outcome`` drives a ``FirmwareNode`` and a
``PlantNode`` (the same classes `press firmware` and `press plant` run) on
one python-can ``virtual`` channel, each behind a ``bus.inject.FaultyBus``
with the spec's rules, in one thread, with no clock read anywhere:

* ``lockstep``: exactly the separate-process lockstep (firmware time = sensor
  frames x nominal period, its timers after every frame as in
  ``FirmwareNode.run``, one plant pulse per answered command; a bench and a
  `press run` with the same seeds give the same telemetry,
  tests/system/test_faults_process.py).  The
  plant's deadline clock is a counter: when neither node moved a frame in a
  pass (a frame was lost or is held), it jumps past the deadline and the
  plant advances the pulse with the last command, as a real lockstep plant
  does after ``deadline_ms``.
* ``realtime``: both nodes on one simulated clock advanced by ``step_us``
  per pass -- the plant paced by it (PlantNode real-time mode, commands taken
  at the time they arrive), the firmware's ``now_us`` is it (real-time node,
  nothing measured).  Sensor timeouts and watchdogs run on time, which
  lockstep cannot show when the crank encoder itself is lost.

The injectors' clock is the plant's simulated time, so the same spec, seeds
and rules give the same run, bit for bit.

Steps of ``run_bench``, in order:
  1. The plan and image of the profile (cached), the plant started on crank
     count ``start_k`` with the slider where the feed-forward has it (or at
     ``slider_mm``), the
     firmware with ``auto_start`` (arms on the amplifier's heartbeat and
     closes the loop through its start interlock).
  2. Passes until ``pulses`` pulses are done, or ``settle_pulses`` after the
     first detection.  After every pass the bench notes the first fault the
     controller latched (registry flags) and the first amplifier quick stop,
     with the plant's pulse count and simulated time at that moment.
  3. The invariant (``invariant``): every TargetPosition the controller sent
     and every target the amplifier took inside the slider's soft limits, the
     true slider inside them, the true punch never below the machine's
     ``safety.die_floor_mm``; and, when the run ends in a safe state with the
     slider at rest, the stroke the punch makes from there while the crank
     keeps turning (the as-built linkage's lowest point at that slider
     position, rigid: the blank and the frame only hold it higher) above the
     floor too -- a fault one revolution before a crash is not safe -- unless
     the clutch-brake stopped the crank (plant/clutch_brake.py: the
     amplifier's alarm drops it), when there is no next stroke.
  4. Detection latency from the injection instant (the first injector event,
     or the scenario's own anchor) to the detection, in crank pulses and
     simulated milliseconds.
"""

from __future__ import annotations

import contextvars
import dataclasses
import functools
import uuid
from dataclasses import dataclass, field
from typing import Any, Callable

import can
import numpy as np

from bus.dbc import load_database
from bus.inject import FaultyBus, InjectPlan, Rule
from core.config import DEFAULT_MACHINE, DEFAULT_PROFILE, load_machine
from core.units import crank_angle_rad, mm_from_counts
from firmware import faults as F
from firmware.config import DEFAULT_CONTROLLER, check_against_image, load_params
from firmware.node import FirmwareNode
from firmware.summary import FirmwareSummary
from firmware.supervisor import STATE_NAMES
from firmware.table_image import ImageError, TableImage
from firmware.telemetry import F_USED
from plant.mechanism import as_built_mechanism
from plant.node import LOCKSTEP as PL_LOCK, REALTIME as PL_RT, PlantNode
from plant.press import PressPlant
from plant.summary import PlantSummary

LOCKSTEP, REALTIME = "lockstep", "realtime"
QUICK_STOP = 2
#: |servo speed| below this (r/min) at the end of a run counts as at rest
REST_RPM = 1.0
#: the firmware's ISR in every bench (and separate-process run) of this
#: context: "python" or "c" (`press faults --impl c` sets it for its scenarios)
FIRMWARE_IMPL: contextvars.ContextVar[str] = contextvars.ContextVar("firmware_impl", default="python")


@dataclass
class BenchSpec:
    name: str = "bench"
    mode: str = LOCKSTEP
    start_k: int = 5000                 # crank count of the first pulse
    pulses: int = 2000                  # at most this many pulses
    firmware_rules: list[Rule] = field(default_factory=list)
    plant_rules: list[Rule] = field(default_factory=list)
    seed: int = 1                       # injectors' seed
    noise_seed: int = 1                 # the plant's linear-encoder noise
    controller: dict = field(default_factory=dict)   # ControllerParams overrides
    settle_pulses: int | None = 1500    # stop this long after the first detection (None: run all)
    step_us: float = 100.0              # realtime: simulated clock step per pass
    deadline_s: float = 0.05            # lockstep: the plant's deadline (on the counter clock)
    anchor: Callable[["Outcome"], tuple[int, float] | None] | None = None
    # the controller's flash: bytes made from the planned image (a corrupted or
    # mismatched one); loaded and verified as `press firmware --machine` does
    image_edit: Callable[[Any], bytes] | None = None
    hook: Callable[["Bench"], None] | None = None    # called after every pass
    # the amplifier's ALM output in the safety chain (clutch_brake.stop_on_amplifier_alarm)
    amplifier_alarm_stops_crank: bool = True
    # the files (None: config/press.yaml, the default profile, config/controller.yaml)
    # and the run's one crank speed (None: the profile's): the image is planned
    # for it and the plant and the controller's schedule run at it (`press sweep` sets them)
    machine_path: str | None = None
    profile_path: str | None = None
    controller_path: str | None = None
    rpm: float | None = None
    # where the slider stands at the start, mm (None: where the feed-forward has
    # it on crank count start_k, as `press run` starts the plant)
    slider_mm: float | None = None


@dataclass
class Outcome:
    spec: BenchSpec
    pulses: int = 0
    state: str = ""
    faults: list[str] = field(default_factory=list)
    first_fault: dict | None = None      # registry's first latch (name, k, t_us) + bench pulse / sim time
    detected_at: tuple[int, float] | None = None     # controller fault: (pulse, sim s)
    quick_stop_at: tuple[int, float] | None = None   # amplifier quick stop: (pulse, sim s)
    injected_at: tuple[int, float] | None = None
    latency_pulses: int | None = None
    latency_ms: float | None = None
    invariant: dict = field(default_factory=dict)
    dwell: list[dict] = field(default_factory=list)
    firmware: FirmwareSummary = field(default_factory=FirmwareSummary)
    plant: PlantSummary = field(default_factory=PlantSummary)
    inject: dict = field(default_factory=dict)
    trace: dict = field(default_factory=dict)
    telemetry: Any = None

    @property
    def safe_state(self) -> bool:
        return self.state == "FAULT" or self.quick_stop_at is not None

    @property
    def ok(self) -> bool:
        return bool(self.invariant.get("ok"))


@functools.lru_cache(maxsize=8)
def _setup(machine_path: str, profile_path: str, rpm: float | None = None):
    # the planner pulls in scipy (about 2 s): imported where it is used, not by every `press` process
    from planner.plan import plan_files, require_feasible

    plan = require_feasible(plan_files(machine_path, profile_path, rpm=rpm))
    image = plan.image(profile_path, machine_path)
    machine = load_machine(machine_path)
    return plan, image, machine, as_built_mechanism(machine)


def setup(machine_path=None, profile_path=None, rpm: float | None = None):
    """(plan, image, machine, as-built mechanism) of the files (default: the
    shipped ones) at ``rpm`` (default: the profile's speed), cached."""
    return _setup(str(machine_path or DEFAULT_MACHINE), str(profile_path or DEFAULT_PROFILE),
                  None if rpm is None else float(rpm))


@functools.lru_cache(maxsize=1)
def _db():
    return load_database()


def frame_id(message: str) -> int:
    """The DBC's identifier of a message (config/press.dbc)."""
    return _db().get_message_by_name(message).frame_id


class Bench:
    """The two nodes, their injectors and the observations of one run."""

    def __init__(self, spec: BenchSpec):
        self.spec = spec
        plan, image, machine, mech = setup(spec.machine_path, spec.profile_path, spec.rpm)
        self.plan, self.image, self.machine, self.mech = plan, image, machine, mech
        db = _db()
        n = machine.crank_encoder.pulses_per_rev
        start_pulse = (spec.start_k + machine.crank_encoder.index_offset_pulses) % n
        self.plant = PressPlant.from_machine(machine, start_pulse=start_pulse, seed=spec.noise_seed, rpm=plan.rpm,
                                             # as `press run` passes it (--slider-mm, 6 decimals)
                                             slider_mm=float(f"{float(plan.s_pulse[start_pulse]):.6f}")
                                             if spec.slider_mm is None else float(spec.slider_mm))
        if not spec.amplifier_alarm_stops_crank:
            self.plant.clutch.p = dataclasses.replace(self.plant.clutch.p, stop_on_amplifier_alarm=False)
        self.t_wall = 0.0                     # the plant node's clock (deadline counter / simulated time)
        ch = f"bench-{uuid.uuid4().hex}"
        clock = self._sim_clock
        self.fw_bus = FaultyBus(can.Bus(interface="virtual", channel=ch),
                                InjectPlan(rules=list(spec.firmware_rules)), spec.seed, clock=clock, db=db,
                                name="firmware")
        self.pl_bus = FaultyBus(can.Bus(interface="virtual", channel=ch),
                                InjectPlan(rules=list(spec.plant_rules)), spec.seed, clock=clock, db=db,
                                name="plant")
        params = dataclasses.replace(load_params(spec.controller_path or DEFAULT_CONTROLLER, rpm=plan.rpm),
                                     auto_start=True, **spec.controller)
        check_against_image(params, image.n)       # as `press firmware` does
        self.realtime = spec.mode == REALTIME
        fw_image, self.image_error = image, None
        if spec.image_edit is not None:
            fw_image, self.image_error = verify_image(spec.image_edit(image), machine)
        self.fw = FirmwareNode(self.fw_bus, fw_image, params, db, lockstep=not self.realtime, measure=False,
                               impl=FIRMWARE_IMPL.get(),
                               image_error=self.image_error)
        self.pn = PlantNode(self.pl_bus, self.plant, db, mode=PL_RT if self.realtime else PL_LOCK,
                            deadline_s=spec.deadline_s, clock=lambda: self.t_wall)
        self.max_pulses = spec.pulses
        self.detected_at = None
        self.quick_stop_at = None
        self.first_flags = 0

    def _fw_lockstep(self) -> int:
        """FirmwareNode.run()'s lockstep loop, non-blocking: the timers after
        every frame (so the bench's firmware sees what the process sees)."""
        fw, recv = self.fw, self.fw_bus.recv
        n = 0
        while (msg := recv(0)) is not None:
            fw.handle(msg)
            fw.timers(fw.now_us())
            n += 1
        fw.timers(fw.now_us())
        return n

    def _sim_clock(self) -> float:
        return self.t_wall if self.realtime else self.plant.t

    def now_us(self) -> int:
        v = int(round(self.t_wall * 1e6))
        return ((v + (1 << 31)) & 0xFFFFFFFF) - (1 << 31)

    def _observe(self) -> None:
        p = self.plant
        if self.detected_at is None and self.fw.isr.faults.flags:
            self.detected_at = (p.pulses_stepped, p.t)
            self.first_flags = self.fw.isr.faults.flags
        if self.quick_stop_at is None and p.amp.mode == QUICK_STOP:
            self.quick_stop_at = (p.pulses_stepped, p.t)

    def _done(self) -> bool:
        p = self.plant
        if p.pulses_stepped >= self.max_pulses:
            return True
        s = self.spec.settle_pulses
        first = [d for d in (self.detected_at, self.quick_stop_at) if d is not None]
        return s is not None and bool(first) and p.pulses_stepped >= min(d[0] for d in first) + s

    def run(self) -> None:
        pn, fw = self.pn, self.fw
        pn.start()
        hook = self.spec.hook
        step = self.spec.step_us * 1e-6
        try:
            if self.realtime:
                while not self._done() and not pn.done:
                    self.t_wall += step
                    pn.poll(self.t_wall)
                    fw.poll(self.now_us())
                    self._observe()
                    if hook:
                        hook(self)
            else:
                while not self._done() and not pn.done:
                    a = pn.poll()
                    b = self._fw_lockstep()
                    self._observe()
                    if hook:
                        hook(self)
                    if a == 0 and b == 0:
                        # nothing moved: a frame was lost or is held -> the plant's deadline
                        self.t_wall += self.spec.deadline_s * 1.0001
        finally:
            self.fw_bus.shutdown()
            self.pl_bus.shutdown()


def verify_image(blob: bytes, machine, source: str = "flash"):
    """(image, None) or (None, why): firmware/cli.py load_image's checks on bytes."""
    try:
        img = TableImage.from_bytes(blob, source=source)
    except ImageError as exc:
        return None, str(exc)
    bad = img.machine_mismatches(machine)
    if bad:
        return None, f"{source}: planned for another machine: " + "; ".join(bad)
    return img, None


def run_bench(spec: BenchSpec) -> Outcome:
    """Run one bench (module docstring) and evaluate it."""
    b = Bench(spec)
    b.run()
    return evaluate(b)


# -- evaluation ------------------------------------------------------------------

def evaluate(b: Bench) -> Outcome:

    fw, pn, p = b.fw, b.pn, b.plant
    trace = pn.trace.arrays()
    rec = fw.isr.ring.records()
    out = Outcome(spec=b.spec, pulses=p.pulses_stepped, state=STATE_NAMES[fw.sup.state],
                  faults=F.decode(fw.isr.faults.flags), detected_at=b.detected_at, quick_stop_at=b.quick_stop_at,
                  trace=trace, telemetry=rec)
    snap = fw.isr.faults.snapshot()
    if b.detected_at is not None:
        names = F.decode(b.first_flags)
        first = min(names, key=lambda n: (snap["first"].get(n, {}).get("t_us", 0), n)) if names else None
        out.first_fault = {"names": names, "name": first, **(snap["first"].get(first) or {}),
                           "pulse": b.detected_at[0], "t_s": b.detected_at[1]}
    out.firmware = fw.summary()
    out.plant = pn.summary()
    out.inject = {"firmware": b.fw_bus.stats(), "plant": b.pl_bus.stats()}
    anchor = b.spec.anchor(out) if b.spec.anchor else first_injection(out)
    out.injected_at = anchor
    det = [d for d in (b.detected_at, b.quick_stop_at) if d is not None]
    if anchor is not None and det:
        d = min(det)
        out.latency_pulses = d[0] - anchor[0]
        out.latency_ms = (d[1] - anchor[1]) * 1e3
    out.invariant = invariant(b, trace)
    out.dwell = dwell_errors(b.image, rec, trace, b.machine)
    return out


def pulse_of_time(trace: dict, t: float) -> int:
    """Row (pulse since start) of the pulse in progress at simulated time t."""
    ts = trace["t_s"]
    return max(0, int(np.searchsorted(ts, t, side="right")) - 1) if len(ts) else 0


def first_injection(out: Outcome) -> tuple[int, float] | None:
    """(pulse, sim s) of the earliest injector event of either node."""
    ev = [e for side in out.inject.values() for e in side["events"]]
    if not ev:
        return None
    t = min(e["t"] for e in ev)
    return pulse_of_time(out.trace, t), t


def invariant(b: Bench, trace: dict) -> dict:
    m = b.machine
    sc, floor = m.servo_command, m.safety.die_floor_mm
    smin, smax = b.image.slider_min_cu, b.image.slider_max_cu
    fw_t = (b.fw.target_min_cu, b.fw.target_max_cu)
    amp = b.plant.amp
    amp_t = (amp.target_min_cu, amp.target_max_cu)

    def inside(lo_hi):
        lo, hi = lo_hi
        return lo is None or (smin <= lo and hi <= smax)

    y = trace["punch_y_mm"]
    s = trace["slider_mm"]
    checks = {
        "controller_targets_in_soft_limits": inside(fw_t),
        "amplifier_targets_in_soft_limits": inside(amp_t),
        "slider_in_soft_limits": bool(len(s) == 0 or (s.min() >= sc.slider_min_mm and s.max() <= sc.slider_max_mm)),
        "punch_above_die_floor": bool(len(y) == 0 or y.min() >= floor),
    }
    out = {
        "checks": checks,
        "punch_min_mm": float(y.min()) if len(y) else None,
        "die_floor_mm": floor,
        "controller_targets_cu": list(fw_t), "amplifier_targets_cu": list(amp_t), "soft_limits_cu": [smin, smax],
        "slider_mm": [float(s.min()), float(s.max())] if len(s) else None,
    }
    # the stroke from where the slider rests, while the crank keeps turning;
    # a crank the clutch-brake stopped makes no next stroke
    safe = b.fw.sup.state == 3 or amp.mode == QUICK_STOP
    cb = b.plant.clutch.summary(m.crank_encoder.pulses_per_rev)
    out["clutch_brake"] = cb
    if safe and len(s):
        rpm = abs(b.plant.servo_speed_rpm)
        s_end = float(b.plant.slider_mm)
        th = crank_angle_rad(np.arange(0, m.crank_encoder.pulses_per_rev, 5), m.crank_encoder.pulses_per_rev)
        y_next = float(b.mech.forward(th, np.full(len(th), s_end)).min())
        stopped = b.plant.crank_stopped
        out.update(rest={"slider_mm": s_end, "servo_rpm": rpm, "at_rest": rpm < REST_RPM,
                         "next_stroke_punch_min_mm": y_next, "crank_stopped": stopped})
        checks["slider_at_rest_in_safe_state"] = rpm < REST_RPM
        checks["next_stroke_above_die_floor"] = stopped or y_next >= floor
    out["ok"] = all(checks.values())
    return out


def dwell_errors(image, rec, trace, machine) -> list[dict]:
    """Per complete dwell passage: the controller's max |r - y| (telemetry,
    counts) and the true punch's max |r - y| (trace, counts of 0.02 mm), and
    whether the loop ran through it."""
    out = []
    if rec is None or not len(rec):
        return out
    k = rec["k"].astype(np.int64)
    d0, d1 = image.dwell_start_k, image.dwell_end_k
    n_dwell = d1 - d0 + 1
    in_d = (k >= d0) & (k <= d1)
    # passages: runs of consecutive records inside the dwell
    idx = np.flatnonzero(in_d)
    if not len(idx):
        return out
    breaks = np.flatnonzero(np.diff(idx) > 1)
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    ends = np.concatenate([idx[breaks], [idx[-1]]])
    truth = _truth_passages(image, trace, machine, n_dwell)
    for i, (a, z) in enumerate(zip(starts, ends)):
        seg = slice(a, z + 1)
        if not _whole(k[seg], d0, d1):
            continue
        e = rec["e"][seg]
        used = (rec["flags"][seg] & F_USED).astype(bool)
        out.append({"max_abs_error_counts": int(np.abs(e[used]).max()) if used.any() else None,
                    "running": bool(np.all((rec["state"][seg] & 0xF) == 2)), "ticks": int(z - a + 1)})
    for row, t in zip(out, truth):
        row["truth_max_abs_error_counts"] = t
    return out


def _whole(ks, d0: int, d1: int) -> bool:
    """A whole passage through the dwell: it starts at its first counts and
    ends at its last (a few lost frames inside are fine)."""
    return len(ks) > 0.8 * (d1 - d0 + 1) and ks.min() <= d0 + 15 and ks.max() >= d1 - 15


def _truth_passages(image, trace, machine, n_dwell) -> list[float]:
    """Max |r - y_true| in counts per complete dwell passage of the plant's trace."""
    if not len(trace.get("k", [])):
        return []
    tk = trace["k"].astype(np.int64)
    idx = np.flatnonzero((tk >= image.dwell_start_k) & (tk <= image.dwell_end_k))
    if not len(idx):
        return []
    le = machine.linear_encoder
    ref = np.asarray(image.ref, dtype=float)
    out = []
    for g in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1):
        if not _whole(tk[g], image.dwell_start_k, image.dwell_end_k):
            continue
        err = (mm_from_counts(ref[tk[g]], le.zero_position_mm, le.mm_per_count) - trace["punch_y_mm"][g]) / le.mm_per_count
        out.append(float(np.abs(err).max()))
    return out
