"""The offline planner: via points to the firmware's table image (§2-3).

Steps, in the order ``plan`` runs them:
  1. Punch trajectory from the via points by the cubic spline (eqs. 1-7),
     the dwell straight (``punch.PunchPath``).
  2. Servo trajectory by inverse kinematics over the whole cycle (Fig. 4) and
     optimised (§3, Fig. 5): exact inverse kinematics inside the working
     window, near-uniform motion outside (``servo.SliderTrajectory``).
  3. Forward kinematics of the optimised slider: the punch path between
     points 3 and 6 is unchanged (Fig. 6).
  4. Discretise at the profile's grid (251 points); velocity, acceleration
     and jerk of the servo in time at the crank speed.
  5. Criterion box (Fig. 8) and revision of the violators: the paper's
     100-candidate method (Figs. 9-11, ``revision.method: paper``) or the
     jerk-aware optimal revision (``optimal``, the default), which also
     holds the table's spline on the dwell depth between the grid points
     (``dwell_hold``: the path is only C1 at a dwell's edges).
  6. Kineto-static servo torque (Fig. 7) with the profile's forming load,
     held down to and through the dwell and gone once the punch rises
     (planner/torque.py); on the grid (the paper's figure) and per crank
     pulse on the table's spline (the prediction a run is held to, and the
     torque check).
  6b. The machine checks (``Plan.checks``): slider soft limits, servo speed,
     acceleration, jerk, the punch reference on the dwell depth and torque,
     each with its margin; ``require_feasible``
     raises PlanInfeasible naming the points, angles and limit of every
     failing one (``press plan`` and ``press run`` exit 1 on it).
  7. Per crank pulse (10,000 per revolution): the slider by a periodic C2
     cubic through the revised points, the reference punch position r(k) by
     forward kinematics of it (so reference and feed-forward agree), the
     feed-forward u_c(k) and the local gain ds/dy.  Entry k is crank count
     k, i.e. pulse p = (k + index_offset) mod n after TDC.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

from firmware.table_image import TableImage
from plant.mechanism import Mechanism, nominal_mechanism
from core.config import file_sha256, load_machine, load_profile
from core.units import counts_from_mm, crank_count, cu_per_mm

from .criterion import BoxResult, DwellHold, Revision, RevisionError, criterion_box, revise, revise_optimal
from .errors import PlanInfeasible
from .punch import PunchPath
from .servo import RAD, SliderTrajectory, timing
from .torque import forming_force_n, rising_after_lowest, servo_torque


# The table's punch reference inside a dwell: the optimal revision holds it
# within DWELL_HOLD_COUNTS of the dwell depth at every crank pulse, and the
# check "punch reference on the dwell depth" refuses a plan outside
# DWELL_CHECK_COUNTS (half a count: beyond it the reference alone takes a
# dwell tick off the depth).
DWELL_HOLD_COUNTS = 0.25
DWELL_CHECK_COUNTS = 0.5


@dataclass
class Plan:
    machine: object
    profile: object
    mech: Mechanism
    punch: PunchPath
    slider: SliderTrajectory
    dt: float                      # s between discretised points
    grid_deg: np.ndarray           # 250 angles (the 251st is the first + 360)
    y_plan: np.ndarray             # planned punch at the grid
    s_ik: np.ndarray               # servo by IK over the whole cycle (Fig. 4)
    s_opt: np.ndarray              # optimised servo (Fig. 5)
    s_rev: np.ndarray              # after revision
    protected: np.ndarray          # dwell points (never revised)
    box_before: BoxResult
    box_after: BoxResult
    revisions: list[Revision]
    passes: int
    torque_nm: np.ndarray          # at the grid, after revision
    torque_before_nm: np.ndarray
    # Per crank pulse, indexed by pulse p after TDC: the torque of the table
    # the firmware plays (the spline's exact derivatives between the grid
    # points, where a three-point difference 1.44 deg wide misses short peaks).
    torque_pulse_nm: np.ndarray
    # Per crank pulse, indexed by pulse p after TDC (not crank count k).
    pulse_deg: np.ndarray
    s_pulse: np.ndarray
    y_ref_pulse: np.ndarray
    dy_ds_pulse: np.ndarray
    figures: dict = field(default_factory=dict)
    planning_time_s: float = 0.0
    rpm: float = 0.0               # the crank speed planned for (profile's or the run's override)
    checks: list = field(default_factory=list)

    @property
    def feasible(self) -> bool:
        return all(c["ok"] for c in self.checks)

    # -- per-pulse tables in crank-count order -------------------------
    def _by_count(self, arr: np.ndarray) -> np.ndarray:
        off = self.machine.crank_encoder.index_offset_pulses
        n = len(arr)
        k = np.arange(n)
        return arr[(k + off) % n]

    def count_of_pulse(self, p):
        ce = self.machine.crank_encoder
        return (np.asarray(p) - ce.index_offset_pulses) % ce.pulses_per_rev

    def table_arrays(self):
        """(r(k) counts, u_c(k) servo command units, g(k) Q16.16) by crank count.

        r(k) is the punch reference at pulse k (compared with the reading of
        pulse k); u_c(k) and g(k) belong to the pulse the command takes effect
        at, k + servo_command.lead_pulses."""
        m = self.machine
        le = m.linear_encoder
        lead = m.servo_command.lead_pulses
        units_per_mm = cu_per_mm(m.servo_command.units_per_motor_rev, m.ballscrew.lead_mm)
        r = counts_from_mm(self.y_ref_pulse, le.zero_position_mm, le.mm_per_count)
        uc = np.round(np.roll(self.s_pulse, -lead) * units_per_mm).astype(np.int64)
        g = np.round(np.roll(1.0 / self.dy_ds_pulse, -lead) * le.mm_per_count * units_per_mm * 65536.0)
        return self._by_count(r), self._by_count(uc), self._by_count(g.astype(np.int64))

    def image(self, profile_path, machine_path) -> TableImage:
        m = self.machine
        r, uc, g = self.table_arrays()
        units_per_mm = cu_per_mm(m.servo_command.units_per_motor_rev, m.ballscrew.lead_mm)
        n = m.crank_encoder.pulses_per_rev
        pulse = lambda deg: crank_count(deg, n) % n  # noqa: E731
        (d0, d1, _), = self.punch.dwell_ranges()[:1] or [(0.0, 0.0, 0.0)]
        return TableImage(
            n=n,
            index_offset_pulses=m.crank_encoder.index_offset_pulses,
            mm_per_count_nm=int(round(m.linear_encoder.mm_per_count * 1e6)),
            units_per_motor_rev=m.servo_command.units_per_motor_rev,
            lead_nm=int(round(m.ballscrew.lead_mm * 1e6)),
            crank_speed_mrpm=int(round(self.rpm * 1000)),
            slider_min_cu=int(math.ceil(m.servo_command.slider_min_mm * units_per_mm)),
            slider_max_cu=int(math.floor(m.servo_command.slider_max_mm * units_per_mm)),
            dwell_start_k=int(self.count_of_pulse(pulse(d0))),
            dwell_end_k=int(self.count_of_pulse(pulse(d1))),
            window_start_k=int(self.count_of_pulse(pulse(self.profile.window_deg.start))),
            window_end_k=int(self.count_of_pulse(pulse(self.profile.window_deg.end))),
            profile_sha256=bytes.fromhex(file_sha256(profile_path)),
            machine_sha256=bytes.fromhex(file_sha256(machine_path)),
            ref=tuple(int(v) for v in r),
            uc=tuple(int(v) for v in uc),
            gain=tuple(int(v) for v in g),
        )


def dwell_pulses(machine, punch: PunchPath) -> tuple[np.ndarray, np.ndarray]:
    """(mask of the crank pulses p after TDC inside a dwell, the dwell depth
    mm at each pulse, 0 outside)."""
    n = machine.crank_encoder.pulses_per_rev
    deg = np.arange(n) * (360.0 / n)
    inside = np.zeros(n, bool)
    depth = np.zeros(n)
    for d0, d1, y in punch.dwell_ranges():
        m = (deg >= d0 - 1e-9) & (deg <= d1 + 1e-9)
        inside |= m
        depth[m] = y
    return inside, depth


def dwell_hold(machine, mech: Mechanism, punch: PunchPath, tol_counts: float = DWELL_HOLD_COUNTS) -> DwellHold | None:
    """The dwell between the grid points as a constraint of the optimal
    revision (criterion.DwellHold): the slider of every dwell pulse by
    inverse kinematics, within tol_counts of punch."""
    inside, depth = dwell_pulses(machine, punch)
    if not inside.any():
        return None
    deg = np.flatnonzero(inside) * (360.0 / len(inside))
    y = depth[inside]
    s = mech.inverse(deg * RAD, y)
    _, dy_ds = mech.jacobian(deg * RAD, s)
    tol = tol_counts * machine.linear_encoder.mm_per_count / np.abs(dy_ds)
    return DwellHold(deg, s, tol, tol_counts)


def plan(machine, profile, mech: Mechanism | None = None, rpm: float | None = None) -> Plan:
    """Plan ``profile`` at ``rpm`` (default: the profile's crank_speed_rpm)."""
    t0 = time.perf_counter()
    mech = mech or nominal_mechanism(machine)
    lead = machine.ballscrew.lead_mm
    rpm = float(profile.crank_speed_rpm if rpm is None else rpm)
    deg_per_s = 6.0 * rpm

    # 1-2. Punch path, servo by IK everywhere and optimised.
    punch = PunchPath(profile)
    w = (profile.window_deg.start, profile.window_deg.end)
    slider = SliderTrajectory(mech, punch, w, profile.return_blend_deg)

    # 4. Discretise.
    nseg = profile.segments
    step = 360.0 / nseg
    grid = np.arange(nseg) * step
    dt = step / deg_per_s
    y_plan = punch(grid)
    s_ik = slider.ik_everywhere(grid)
    s_opt = slider(grid)

    # 5. Criterion box and revision; dwell points are protected.
    protected = np.zeros(nseg, bool)
    for d0, d1, _ in punch.dwell_ranges():
        protected |= (grid >= d0 - 1e-9) & (grid <= d1 + 1e-9)
    lim = profile.servo_limits
    box_before = criterion_box(s_opt, dt, lead, lim.max_accel_rad_s2, lim.max_jerk_rad_s3)
    revision_error = None
    if profile.revision.method == "paper":
        try:
            s_rev, revisions, passes = revise(
                s_opt, protected, dt, lead, lim.max_accel_rad_s2, lim.max_jerk_rad_s3,
                profile.revision.candidates, profile.revision.max_passes, grid,
            )
        except RevisionError as exc:
            if exc.partial is None:
                raise
            # the passes ran out: the plan is built on what they reached, and
            # its acceleration/jerk checks fail (require_feasible names them)
            s_rev, revisions, passes = exc.partial
            revision_error = str(exc)
    else:
        in_window = (grid >= w[0] - 1e-9) & (grid <= w[1] + 1e-9)
        s_rev, revisions, passes = revise_optimal(
            s_opt, protected, in_window, dt, lead, lim.max_accel_rad_s2, lim.max_jerk_rad_s3, grid,
            hold=dwell_hold(machine, mech, punch))
    box_after = criterion_box(s_rev, dt, lead, lim.max_accel_rad_s2, lim.max_jerk_rad_s3)

    # 6. Torque at the grid (before and after revision).
    fl = profile.forming_load
    depth = min(p.position_mm for p in profile.via_points)

    def torque(s):
        omega, alpha, _ = timing(s, dt, lead)
        y = mech.forward(grid * RAD, s)
        _, dy_ds = mech.jacobian(grid * RAD, s)
        f = forming_force_n(y, fl.onset_position_mm, depth, fl.peak_force_kn, rising_after_lowest(y))
        return servo_torque(machine, alpha, omega, dy_ds, f)[0]

    torque_before = torque(s_opt)
    torque_after = torque(s_rev)

    # 7. Per pulse.
    n = machine.crank_encoder.pulses_per_rev
    pulse_deg = np.arange(n) * (360.0 / n)
    spline = CubicSpline(np.append(grid, 360.0), np.append(s_rev, s_rev[0]), bc_type="periodic")
    s_pulse = spline(pulse_deg)
    y_ref = mech.forward(pulse_deg * RAD, s_pulse)
    _, dy_ds = mech.jacobian(pulse_deg * RAD, s_pulse)
    kr = 2.0 * math.pi / lead
    omega_p = spline(pulse_deg, 1) * deg_per_s * kr
    alpha_p = spline(pulse_deg, 2) * deg_per_s ** 2 * kr
    f_p = forming_force_n(y_ref, fl.onset_position_mm, depth, fl.peak_force_kn, rising_after_lowest(y_ref))
    torque_pulse = servo_torque(machine, alpha_p, omega_p, dy_ds, f_p)[0]

    out = Plan(
        machine=machine, profile=profile, mech=mech, punch=punch, slider=slider, dt=dt, grid_deg=grid,
        y_plan=y_plan, s_ik=s_ik, s_opt=s_opt, s_rev=s_rev, protected=protected, box_before=box_before,
        box_after=box_after, revisions=revisions, passes=passes, torque_nm=torque_after,
        torque_before_nm=torque_before, torque_pulse_nm=torque_pulse, pulse_deg=pulse_deg, s_pulse=s_pulse, y_ref_pulse=y_ref,
        dy_ds_pulse=dy_ds, rpm=rpm,
    )
    out.figures = _figures(out, spline)
    out.checks = _checks(out, spline)
    out.figures["checks"] = out.checks
    out.figures["feasible"] = out.feasible
    out.figures["revision_error"] = revision_error
    out.planning_time_s = time.perf_counter() - t0
    return out


def _where(idx, angles, limit: int = 8) -> list[dict]:
    """Points (1-based) and angles of the indices, at most ``limit`` of them."""
    return [{"point": int(i) + 1, "angle_deg": round(float(angles[i]), 3)} for i in list(idx)[:limit]]


def _check(name: str, value: float, limit: float, unit: str, where: list, lower: bool = False) -> dict:
    """One check: value against an upper limit (or a lower one), margin in
    the limit's unit (positive: inside) and in percent of the limit."""
    margin = (value - limit) if lower else (limit - value)
    return {"check": name, "value": float(value), "limit": float(limit), "unit": unit, "ok": bool(margin >= 0),
            "margin": float(margin), "margin_pct": float(margin / abs(limit) * 100.0) if limit else 0.0,
            "where": where}


def _checks(p: Plan, spline: CubicSpline) -> list[dict]:
    """What the machine can do, every check with its margin (module step 6b).
    Slider and speed per crank pulse (what the table commands), acceleration,
    jerk and torque on the grid (the criterion box's points)."""
    m, lim = p.machine, p.profile.servo_limits
    sc, lead = m.servo_command, m.ballscrew.lead_mm
    deg_per_s = 6.0 * p.rpm
    out = []
    s = p.s_pulse
    pulse_pts = lambda mask: [{"pulse": int(i), "angle_deg": round(float(p.pulse_deg[i]), 3)}  # noqa: E731
                              for i in np.flatnonzero(mask)[:: max(1, int(mask.sum()) // 6)][:8]]
    out.append(_check("slider above soft limit slider_min_mm", float(s.min()), sc.slider_min_mm, "mm",
                      pulse_pts(s < sc.slider_min_mm), lower=True))
    out.append(_check("slider below soft limit slider_max_mm", float(s.max()), sc.slider_max_mm, "mm",
                      pulse_pts(s > sc.slider_max_mm)))
    rpm_servo = np.abs(spline(p.pulse_deg, 1) * deg_per_s) / lead * 60.0
    vmax = min(lim.max_speed_rpm, m.servo.max_speed_rpm)
    out.append(_check("servo speed", float(rpm_servo.max()), vmax, "r/min", pulse_pts(rpm_servo > vmax)))
    box = p.box_after
    a, j = np.abs(box.accel), np.abs(box.jerk)
    out.append(_check("servo acceleration (criterion box)", float(a.max()), lim.max_accel_rad_s2, "rad/s^2",
                      _where(np.flatnonzero(box.accel_violators), p.grid_deg)))
    out.append(_check("servo jerk (criterion box)", float(j.max()), lim.max_jerk_rad_s3, "rad/s^3",
                      _where(np.flatnonzero(box.jerk_violators), p.grid_deg)))
    inside, depth = dwell_pulses(m, p.punch)
    off = np.where(inside, np.abs(p.y_ref_pulse - depth), 0.0) / m.linear_encoder.mm_per_count
    out.append(_check("punch reference on the dwell depth", float(off[inside].max()) if inside.any() else 0.0,
                      DWELL_CHECK_COUNTS, "counts", pulse_pts(off > DWELL_CHECK_COUNTS)))
    tq = np.abs(p.torque_pulse_nm)
    tmax = m.servo.max_torque_nm
    out.append(_check("servo torque (per pulse)", float(tq.max()), tmax, "N*m",
                      pulse_pts(tq > tmax)))
    return out


def infeasible_message(p: Plan) -> str:
    bad = [c for c in p.checks if not c["ok"]]
    parts = []
    for c in bad:
        where = ", ".join(
            (f"point {w['point']}" if "point" in w else f"pulse {w['pulse']}") + f" ({w['angle_deg']:.2f} deg)"
            for w in c["where"])
        parts.append(f"{c['check']}: {c['value']:.4g} {c['unit']} against the limit {c['limit']:g} "
                     f"{c['unit']}" + (f" at {where}" if where else ""))
    return (f"the plan at {p.rpm:g} r/min asks for more than the machine can do: " + "; ".join(parts))


def require_feasible(p: Plan) -> Plan:
    """The plan, or PlanInfeasible naming every failing check."""
    if not p.feasible:
        bad = [c for c in p.checks if not c["ok"]]
        pts = sorted({w["point"] for c in bad for w in c["where"] if "point" in w})
        raise PlanInfeasible(infeasible_message(p), pts)
    return p


def _figures(p: Plan, spline: CubicSpline) -> dict:
    m, prof = p.machine, p.profile
    lead = m.ballscrew.lead_mm
    deg_per_s = 6.0 * p.rpm
    v_pulse = spline(p.pulse_deg, 1) * deg_per_s            # mm/s of slider
    omega, alpha, jerk = timing(p.s_rev, p.dt, lead)
    rated = m.servo.rated_torque_nm
    vias = {v.point: v for v in prof.via_points}
    # Punch path unchanged between points 3 and 6 (Fig. 6), on the grid.
    a3, a6 = vias[3].angle_deg, vias[len(vias) - 2].angle_deg
    forming = (p.grid_deg >= a3) & (p.grid_deg <= a6)
    y_opt = p.mech.forward(p.grid_deg * RAD, p.s_opt)
    y_rev = p.mech.forward(p.grid_deg * RAD, p.s_rev)
    # Per pulse: the reference against the planned punch inside the window.
    win = p.slider.inside(p.pulse_deg)
    ref_dev = np.abs(p.y_ref_pulse - p.punch(p.pulse_deg))
    d0, d1, dwell_y = p.punch.dwell_ranges()[0] if p.punch.dwell_ranges() else (0, 0, 0)
    in_dwell = (p.pulse_deg >= d0) & (p.pulse_deg <= d1)
    return {
        "peak_slider_speed_mm_s": float(np.abs(v_pulse).max()),
        "peak_servo_speed_rpm": float(np.abs(v_pulse).max() / lead * 60.0),
        "peak_servo_accel_rad_s2": float(np.abs(alpha).max()),
        "peak_servo_jerk_rad_s3": float(np.abs(jerk).max()),
        "peak_torque_nm": float(np.abs(p.torque_pulse_nm).max()),
        "peak_torque_pct_rated": float(np.abs(p.torque_pulse_nm).max() / rated * 100.0),
        "peak_torque_grid_nm": float(np.abs(p.torque_nm).max()),
        "peak_torque_before_revision_nm": float(np.abs(p.torque_before_nm).max()),
        "max_torque_nm": m.servo.max_torque_nm,
        "torque_within_max": bool(np.abs(p.torque_pulse_nm).max() <= m.servo.max_torque_nm),
        "servo_speed_within_limit": bool(np.abs(v_pulse).max() / lead * 60.0 <= prof.servo_limits.max_speed_rpm),
        "slider_range_mm": [float(p.s_pulse.min()), float(p.s_pulse.max())],
        "slider_range_ik_everywhere_mm": [float(p.s_ik.min()), float(p.s_ik.max())],
        "slider_within_soft_limits": bool(
            p.s_pulse.min() >= m.servo_command.slider_min_mm and p.s_pulse.max() <= m.servo_command.slider_max_mm
        ),
        "punch_change_points_3_to_6_mm": float(np.abs(y_opt[forming] - p.y_plan[forming]).max()),
        "punch_change_points_3_to_6_after_revision_mm": float(np.abs(y_rev[forming] - p.y_plan[forming]).max()),
        "reference_vs_plan_in_window_mm": float(ref_dev[win].max()),
        "reference_vs_plan_in_dwell_mm": float(ref_dev[in_dwell].max()) if in_dwell.any() else 0.0,
        "dwell_slider_travel_mm": float(np.ptp(p.s_pulse[in_dwell])) if in_dwell.any() else 0.0,
        "violators_before": [int(i) + 1 for i in p.box_before.violators],
        "violators_after": [int(i) + 1 for i in p.box_after.violators],
        "revision_passes": p.passes,
        "revisions": [
            {"point": r.point, "angle_deg": round(r.angle_deg, 4), "before_mm": r.before_mm, "after_mm": r.after_mm,
             "feasible": r.feasible, "pass": r.pass_no}
            for r in p.revisions
        ],
        "return_velocity_mm_per_deg": float(p.slider.blend.vc),
        "crank_speed_rpm": p.rpm,
        "revision_method": prof.revision.method,
    }


def plan_files(machine_path: str | Path, profile_path: str | Path, rpm: float | None = None):
    machine = load_machine(machine_path)
    profile = load_profile(profile_path)
    return plan(machine, profile, rpm=rpm)
