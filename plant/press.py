"""The press as the controller sees it: ``PressPlant``, a pure simulation object.

No clock is read and nothing is random except the seeded encoder noise: the
same parameters, seed and command sequence give the same readings, bit for
bit.  Two time grids, both from integer counters:

* the crank pulse grid: the crank angle lives on the integer pulse index p
  (pulse p after TDC is exactly 2 pi p / N); one ``step_pulse`` advances p by
  one, the crank drive's exact solution giving the time the next boundary is
  reached (plant/crank_drive.py), so the pulse grid cannot drift however many
  revolutions run;
* the amplifier's sample grid t_n = n h (h = ``amplifier.sample_us``, 100 us:
  3 samples per crank pulse at 20 rpm, 300 us); the servo's state lives here.

``step_pulse(target_cu, enable, quick_stop)`` -- the command answering the
current pulse k (None: none arrived, a missed deadline; the amplifier keeps
the last target) -- runs, in order:
  1. Post the command to the amplifier, arriving at t_k + command_latency
     (the two CAN frames and the controller's ISR; the ideal plant: 0).
  2. Crank: first the safety relay (the amplifier's alarm drops the
     clutch-brake, plant/clutch_brake.py); the load torque at pulse k
     (forming force and ram weight through dy/dtheta1, plant/frame.py), held
     over the pulse; advance the crank drive one pulse exactly -> t_(k+1),
     crank speed -- or, with the clutch open, the braked crank side, which
     may stand before the next edge (``advance`` returns None, and
     ``stand(dt)`` moves the servo on in time from then on).
  3. Servo samples t_n <= t_(k+1): at each, the rigid punch height from the
     linkage linearised at pulse k (y_k + dy/dtheta1 w_k (t_n - t_k) +
     dy/ds (s_n - s_k); over one pulse the second-order terms are below
     0.1 um), the forming force (plant/forming.py, which flows the blank),
     the slider force (plant/frame.py), the amplifier's sample
     (plant/amplifier.py) and one exact step of motor, screw and slider
     (plant/ballscrew.py, plant/servo_motor.py).
  4. The final partial step from the last sample to t_(k+1), evaluated
     without changing the state (the servo stays on its grid): slider s,
     motor angle, speed, torque at the pulse.
  5. Exact kinematics at (theta1_(k+1), s) (plant/mechanism.py: the
     as-built linkage), the forming force there, the punch y = y_rigid +
     F / k_f (frame elasticity), and the sensor reading (plant/sensors.py).
     At TDC a new blank is laid.

Start: the crank on ``simulation.start_crank_pulse`` at its idle speed, the
slider at rest at ``start_slider_mm`` on the flank its weight presses it to,
the servo disabled with the brake on.  The first command with Enable = 1
releases the brake; the amplifier then moves to the target within its speed
and torque limits, as a real one would (the rig starts the slider where the
feed-forward begins to avoid the jump).

Timing convention: the target answering pulse k is taken by the amplifier
at t_k + latency and reached along a ramp of one command period, i.e. about
one pulse later: the target for pulse k is the slider position wanted at
pulse k + 1 (plus the latency).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from .amplifier import DISABLED, ENABLED, QUICK_STOP, Amplifier, AmplifierParams
from .ballscrew import ScrewParams, ScrewSlider
from .clutch_brake import ENGAGED, RESPONDING, STOPPED, ClutchBrake, ClutchBrakeParams
from .crank_drive import CrankDrive, CrankDriveParams
from .forming import Workpiece, WorkpieceParams
from .frame import FrameParams, crank_load_torque, slider_force
from .mechanism import Mechanism, as_built_mechanism, nominal_mechanism, scalar_kernel
from .press_fast import FastConstants, samples_fast
from .sensors import REV_COUNTER_MODULO, CrankEncoder, LinearEncoder, SensorReading

TWO_PI = 2.0 * math.pi
INF = math.inf
_new_tuple = tuple.__new__
#: Punch heights more than this above the blank cannot touch it within one
#: crank pulse (plant/press.py skips the force there; it is exactly zero).
CONTACT_GUARD_MM = 1.0


@dataclass(frozen=True)
class PlantParams:
    """Everything the plant needs, in SI units and derived from the machine file."""

    mechanism: Mechanism
    crank: CrankDriveParams
    clutch: ClutchBrakeParams
    amplifier: AmplifierParams
    screw: ScrewParams
    frame: FrameParams
    workpiece: WorkpieceParams
    pulses_per_rev: int
    index_offset: int
    mm_per_count: float
    zero_position_mm: float
    noise_rms_mm: float
    command_latency_s: float
    idle_rpm: float
    start_pulse: int
    start_slider_mm: float
    seed: int
    ideal_servo: bool = False

    @classmethod
    def from_machine(cls, machine, *, rpm: float | None = None, start_pulse: int | None = None,
                     slider_mm: float | None = None, seed: int | None = None) -> "PlantParams":
        sim = machine.simulation
        rpm = sim.crank_speed_rpm if rpm is None else float(rpm)
        screw = ScrewParams.from_machine(machine)
        ce, le = machine.crank_encoder, machine.linear_encoder
        start = sim.start_crank_pulse if start_pulse is None else int(start_pulse)
        crank = CrankDriveParams.from_machine(machine, nominal_crank_rad_s=sim.crank_speed_rpm * TWO_PI / 60.0)
        if not 0 <= start < ce.pulses_per_rev:
            raise ValueError(f"start pulse {start} outside 0 .. {ce.pulses_per_rev - 1}")
        return cls(
            mechanism=as_built_mechanism(machine),
            crank=crank,
            clutch=ClutchBrakeParams.from_machine(machine, crank.loss_nms),
            amplifier=AmplifierParams.from_machine(machine, screw.contact_inertia),
            screw=screw,
            frame=FrameParams.from_machine(machine),
            workpiece=WorkpieceParams.from_machine(machine),
            pulses_per_rev=ce.pulses_per_rev,
            index_offset=ce.index_offset_pulses,
            mm_per_count=le.mm_per_count,
            zero_position_mm=le.zero_position_mm,
            noise_rms_mm=le.noise_rms_mm,
            command_latency_s=machine.amplifier.command_latency_us * 1e-6,
            idle_rpm=rpm,
            start_pulse=start,
            start_slider_mm=sim.start_slider_mm if slider_mm is None else float(slider_mm),
            seed=sim.noise_seed if seed is None else int(seed),
        )

    @classmethod
    def ideal_from_machine(cls, machine, **kw) -> "PlantParams":
        """The ideal plant: nominal linkage (the planner's), rigid frame, no
        backlash, an ideal servo (the slider is exactly on the amplifier's
        interpolated reference), no command latency, no sensor noise."""
        p = cls.from_machine(machine, **kw)
        return replace(
            p,
            mechanism=nominal_mechanism(machine),
            screw=replace(p.screw, half_backlash_mm=0.0),
            workpiece=WorkpieceParams.from_machine(machine, frame_stiffness_n_per_mm=math.inf),
            noise_rms_mm=0.0,
            command_latency_s=0.0,
            ideal_servo=True,
        )


class PressPlant:
    """The simulated press: crank drive, linkage, servo, frame, workpiece, sensors."""

    def __init__(self, params: PlantParams):
        self.params = params
        P = params
        self.N = P.pulses_per_rev
        self.dtheta = TWO_PI / self.N
        self.h = P.amplifier.sample_s
        self.crank = CrankDrive(P.crank, P.idle_rpm * TWO_PI / 60.0)
        self.clutch = ClutchBrake(P.clutch)
        self.amp = Amplifier(P.amplifier)
        self.screw = ScrewSlider(P.screw, P.start_slider_mm, self.h)
        self.work = Workpiece(P.workpiece)
        self.crank_enc = CrankEncoder(self.N, P.index_offset, P.start_pulse)
        self.lin_enc = LinearEncoder(P.mm_per_count, P.zero_position_mm, P.noise_rms_mm, P.seed)
        self.mech = P.mechanism
        self._fj = scalar_kernel(P.mechanism)
        self._index_offset = P.index_offset
        self._revs_before = self.crank_enc.index_pulses_before
        #: Above this rigid punch height no contact is possible within one
        #: pulse (the punch moves < 0.1 mm per pulse): the force is exactly 0
        #: and is not evaluated.
        self._contact_above = P.workpiece.y_top_mm + CONTACT_GUARD_MM
        self.kf = P.workpiece.frame_stiffness_n_per_mm
        self.r_mm = P.screw.r_mm
        self.rad_per_cu = P.amplifier.rad_per_cu
        self._latency = P.command_latency_s
        # pulse grid
        self.pulse = P.start_pulse          # pulses after TDC since TDC of revolution 0
        self.pulses_stepped = 0
        self.t = 0.0                        # time of the current pulse, s
        # sample grid
        self.n = 0
        self._u: float | None = None        # torque command of sample n, once taken
        self._fs = 0.0                      # slider force of sample n
        self._brake = True
        # the servo at the pulse (step 4) and the punch (step 5)
        self.x_rad = self.screw.x
        self.servo_speed_rad_s = 0.0
        self.servo_torque_nm = 0.0
        self.slider_mm = self.screw.s
        self.missed_commands = 0
        self.last_target_cu: int | None = None
        #: Inline the common case of step 3 (``_samples_fast``); False runs
        #: the components' reference methods only (same results, slower).
        self.fast = True
        self._fast_constants = FastConstants.of(self)
        self._pulse_state()

    @classmethod
    def from_machine(cls, machine, *, ideal: bool = False, **kw) -> "PressPlant":
        mk = PlantParams.ideal_from_machine if ideal else PlantParams.from_machine
        return cls(mk(machine, **kw))

    # -- the pulse -----------------------------------------------------------
    def _pulse_state(self) -> None:
        """Step 5: kinematics, force, punch and reading at the current pulse."""
        p = self.pulse
        y_r, jt, js = self._fj((p % self.N) * self.dtheta, self.slider_mm)
        self.y_rigid, self.dy_dtheta, self.dy_ds = y_r, jt, js
        f = self.work.force(y_r, commit=False) if y_r < self._contact_above else 0.0
        self.forming_force_n = f
        y = self.punch_y = y_r + f / self.kf
        q = p - self._index_offset
        revs = q // self.N - self._revs_before
        self.reading = _new_tuple(SensorReading, (q % self.N, revs % REV_COUNTER_MODULO, 1 if revs > 0 else 0, 0,
                                                   self.lin_enc.count(y)))

    def step_pulse(self, target_cu: int | None = None, enable: bool = True, quick_stop: bool = False) -> SensorReading:
        """Answer the current pulse with a command (None: none arrived, a
        missed deadline: the amplifier keeps the last target) and advance to
        the next crank pulse; return its sensor reading."""
        if target_cu is None:
            self.missed_commands += 1
        else:
            self.last_target_cu = target_cu
            self.amp.pending.append((self.t + self._latency, target_cu, enable, quick_stop))
        return self.advance()

    def command(self, target_cu: int, enable: bool, quick_stop: bool, arrival_s: float | None = None) -> None:
        """Post a command that reaches the amplifier at ``arrival_s``
        (simulated time, not before the current pulse; default: the current
        pulse plus the command latency).  Real-time mode posts each command
        at the simulated time it arrived; lockstep uses ``step_pulse``."""
        t_a = self.t + self._latency if arrival_s is None else max(float(arrival_s), self.t)
        self.last_target_cu = int(target_cu)
        self.amp.pending.append((t_a, int(target_cu), bool(enable), bool(quick_stop)))

    def advance(self) -> SensorReading | None:
        """Advance to the next crank pulse with the commands posted so far.
        Returns its reading, or None when the clutch-brake stopped the crank
        before the next pulse edge (no edge, no reading: ``crank_stopped``;
        from then on ``stand(dt)`` moves time)."""
        P = self.params
        cb = self.clutch
        state = cb.state
        t0, w0 = self.t, self.crank.omega
        if state == STOPPED:
            return None
        # 2. first the safety relay: the amplifier's alarm drops the clutch-brake
        # (recorded as a channel that asked also when the stop is under way)
        amp = self.amp
        if (amp.fault or amp.mode == QUICK_STOP) and cb.p.stop_on_amplifier_alarm:
            cb.request(t0, self.pulse, self.crank_speed_rpm,
                       f"amplifier alarm (FaultCode {amp.fault})" if amp.fault else "amplifier quick stop")
            state = cb.state
        # 2. crank
        tl = crank_load_torque(P.frame, self.forming_force_n, self.dy_dtheta)
        stand = None
        if state == ENGAGED or (state == RESPONDING and not cb.release_due(t0)):
            t1 = t0 + self.crank.advance_angle(self.dtheta, tl)
        else:
            cp = cb.p
            dt, stand = self.crank.advance_angle_braked(self.dtheta, tl, cp.inertia_kgm2, cp.brake_torque_nm,
                                                        cp.loss_nms)
            t1 = t0 + dt
        # 3-4. servo samples up to t1, partial step to the pulse
        if P.ideal_servo:
            self._ideal_samples(t1, t0, self.y_rigid, self.slider_mm, self.dy_dtheta * w0, self.dy_ds)
        elif self.fast:
            self._samples_fast(t1, t0, self.y_rigid, self.slider_mm, self.dy_dtheta * w0, self.dy_ds)
        else:
            self._samples(t1, t0, self.y_rigid, self.slider_mm, self.dy_dtheta * w0, self.dy_ds)
        self.t = t1
        if stand is not None:
            # the crank stands a fraction of a pulse past this edge: the
            # linkage is taken at the edge (a fraction of 0.036 deg)
            cb.stand(t1, self.pulse, stand)
            self._pulse_state()
            return None
        # 5. the new pulse
        self.pulse += 1
        self.pulses_stepped += 1
        if self.pulse % self.N == 0:
            self.work.new_blank()
        self._pulse_state()
        return self.reading

    def _servo_to(self, t1: float, t0: float, jt_w: float) -> None:
        if self.params.ideal_servo:
            self._ideal_samples(t1, t0, self.y_rigid, self.slider_mm, jt_w, self.dy_ds)
        elif self.fast:
            self._samples_fast(t1, t0, self.y_rigid, self.slider_mm, jt_w, self.dy_ds)
        else:
            self._samples(t1, t0, self.y_rigid, self.slider_mm, jt_w, self.dy_ds)

    @property
    def crank_stopped(self) -> bool:
        """The clutch-brake has stopped the crank (no more pulse edges)."""
        return self.clutch.stopped

    def reengage(self) -> float:
        """The operator's run command on a stopped crank (plant/clutch_brake.py,
        engage): the clutch locks the crank side up with the flywheel; the
        next ``advance`` runs a whole pulse from the edge where the crank
        stood.  Everything else -- amplifier, slider, encoders, the blank --
        runs on.  Returns the crank speed after the lock-up (rad/s)."""
        if not self.clutch.stopped:
            raise RuntimeError("reengage() while the crank turns (allowed: crank_stopped)")
        self.clutch.engage(self.N)
        return self.crank.lock_up(self.clutch.p.inertia_kgm2)

    def stand(self, dt: float) -> SensorReading:
        """The crank stands (``crank_stopped``): run the servo, the slider and
        the punch on for ``dt`` s of time with the commands posted so far;
        return the reading there (the same CrankCount, no edge)."""
        if not self.clutch.stopped:
            raise RuntimeError("stand() while the crank turns: use advance()")
        t0 = self.t
        self._servo_to(t0 + dt, t0, 0.0)
        self.t = t0 + dt
        self._pulse_state()
        return self.reading

    def _sample(self, tn: float, t0: float, y0: float, s0: float, jt_w: float, js: float) -> None:
        """The amplifier's sample at tn: forming force, slider force, torque command."""
        fp = self.params.frame
        sc = self.screw
        f = self.work.force(y0 + jt_w * (tn - t0) + js * (sc.s - s0)) if y0 < self._contact_above else 0.0
        self._fs = slider_force(fp, f, js)
        self._u = self.amp.sample(tn, sc.x, sc.w)
        self._brake = self.amp.mode == DISABLED

    def _peek(self, t1: float) -> None:
        sc = self.screw
        dt = t1 - self.n * self.h
        if dt > 0.0:
            x, w, T, s = sc.peek(self._u, self._fs, self._brake, dt)
        else:
            x, w, T, s = sc.x, sc.w, sc.T, sc.s
        self.x_rad, self.servo_speed_rad_s, self.servo_torque_nm, self.slider_mm = x, w, T, s

    def _samples(self, t1, t0, y0, s0, jt_w, js) -> None:
        """Step 3 with the components' own methods (the reference path)."""
        h = self.h
        while True:
            if self._u is None:
                self._sample(self.n * h, t0, y0, s0, jt_w, js)
            if (self.n + 1) * h > t1:
                break
            self.screw.step(self._u, self._fs, self._brake)
            self.n += 1
            self._u = None
        self._peek(t1)

    #: Step 3 with the common case inlined (plant/press_fast.py).
    _samples_fast = samples_fast

    # -- ideal servo -----------------------------------------------------------
    def _ideal_samples(self, t1, t0, y0, s0, jt_w, js) -> None:
        """Step 3 for the ideal servo: the slider is on the amplifier's
        interpolated reference at every instant (no dynamics, no play)."""
        h = self.h
        amp, sc = self.amp, self.screw
        while True:
            if self._u is None:
                tn = self.n * h
                if y0 < self._contact_above:
                    self.work.force(y0 + jt_w * (tn - t0) + js * (sc.s - s0))
                amp.sample(tn, sc.x, sc.w)
                self._u = 0.0
                sc.x = self._ideal_ref(tn)
                sc.w = self._ideal_speed(tn)
                sc.s = sc.x * self.r_mm
            if (self.n + 1) * h > t1:
                break
            self.n += 1
            self._u = None
        x = self._ideal_ref(t1)
        self.x_rad, self.servo_speed_rad_s, self.servo_torque_nm = x, self._ideal_speed(t1), 0.0
        self.slider_mm = x * self.r_mm

    def _ideal_ref(self, t: float) -> float:
        a = self.amp
        if a.mode != ENABLED:
            return self.screw.x
        dt = t - a.ref_t0
        if dt >= a.ref_T:
            return a.ref_to
        return a.ref_from + (a.ref_to - a.ref_from) * dt / a.ref_T

    def _ideal_speed(self, t: float) -> float:
        a = self.amp
        if a.mode == ENABLED and t - a.ref_t0 < a.ref_T:
            return (a.ref_to - a.ref_from) / a.ref_T
        return 0.0

    # -- truth accessors ---------------------------------------------------------
    @property
    def crank_count(self) -> int:
        return self.reading.crank_count

    @property
    def crank_speed_rad_s(self) -> float:
        return self.crank.omega

    @property
    def crank_speed_rpm(self) -> float:
        return self.crank.omega * 60.0 / TWO_PI

    @property
    def servo_speed_rpm(self) -> float:
        return self.servo_speed_rad_s * 60.0 / TWO_PI

    @property
    def servo_position_cu(self) -> int:
        """The motor encoder's position in servo command units (ServoPosition.ActualPosition)."""
        return math.floor(self.x_rad / self.rad_per_cu + 0.5)

    @property
    def position_error_cu(self) -> int:
        """The amplifier's droop at its last sample, servo command units."""
        a = self.amp
        if a.mode != ENABLED:
            return 0
        return math.floor((a.x_ref - self.screw.x) / self.rad_per_cu + 0.5)

    @property
    def time_s(self) -> float:
        return self.t
