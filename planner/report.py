"""Outputs of ``press plan``: text report, JSON summary, PNG plots, table image."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .criterion import three_accels
from .plan import Plan
from .servo import RAD, timing


def text_report(p: Plan) -> str:
    f = p.figures
    prof, m = p.profile, p.machine
    lim = prof.servo_limits
    lines = [
        f"profile {prof.name}: {prof.description}",
        f"crank {p.rpm:g} r/min" + ("" if p.rpm == prof.crank_speed_rpm else
                                    f" (the profile's {prof.crank_speed_rpm:g} overridden)")
        + f", {prof.segments} segments ({360 / prof.segments:g} deg, "
        f"{p.dt * 1e3:.1f} ms apart), window {prof.window_deg.start:g}..{prof.window_deg.end:g} deg",
        "",
        "via points            angle deg   punch mm   velocity mm/s",
    ]
    for v in prof.via_points:
        vel = "" if v.velocity_mm_s is None else f"{v.velocity_mm_s:g}"
        lines.append(f"  {v.point:>2}                 {v.angle_deg:9.2f}  {v.position_mm:9.3f}   {vel}")
    for d0, d1, y in p.punch.dwell_ranges():
        lines.append(f"  dwell {d0:g}..{d1:g} deg at {y:g} mm")
    lines += [
        "",
        f"peak slider speed      {f['peak_slider_speed_mm_s']:8.1f} mm/s",
        f"peak servo speed       {f['peak_servo_speed_rpm']:8.1f} r/min   (limit {lim.max_speed_rpm:g})",
        f"peak servo accel       {f['peak_servo_accel_rad_s2']:8.0f} rad/s^2 (limit {lim.max_accel_rad_s2:g})",
        f"peak servo jerk        {f['peak_servo_jerk_rad_s3']:8.0f} rad/s^3 (limit {lim.max_jerk_rad_s3:g})",
        f"peak servo torque      {f['peak_torque_nm']:8.1f} N*m = {f['peak_torque_pct_rated']:.0f} % of rated "
        f"(max {m.servo.max_torque_nm:g} N*m; {prof.forming_load.peak_force_kn:g} kN forming load)",
        f"slider range           {f['slider_range_mm'][0]:.2f} .. {f['slider_range_mm'][1]:.2f} mm "
        f"(IK over the whole cycle would need {f['slider_range_ik_everywhere_mm'][0]:.2f} .. "
        f"{f['slider_range_ik_everywhere_mm'][1]:.2f})",
        f"slider travel in dwell {f['dwell_slider_travel_mm']:8.2f} mm",
        f"punch change, points 3..6 after optimisation: {f['punch_change_points_3_to_6_mm']:.2e} mm",
        f"reference vs plan in the window (per pulse):  {f['reference_vs_plan_in_window_mm'] * 1e3:.2f} um",
        "",
        f"criterion box before revision: {len(f['violators_before'])} violators {f['violators_before']}",
    ]
    for i in f["violators_before"]:
        k = i - 1
        lines.append(
            f"  point {i:>3} ({p.grid_deg[k]:.2f} deg): a = {p.box_before.accel[k]:8.0f} rad/s^2, "
            f"j = {p.box_before.jerk[k]:9.0f} rad/s^3"
        )
    for r in p.revisions:
        lines.append(
            f"  revised point {r.point} ({r.angle_deg:.2f} deg): {r.before_mm:.3f} -> {r.after_mm:.3f} mm "
            f"(between {r.neighbours_mm[0]:.3f} and {r.neighbours_mm[1]:.3f}; pass {r.pass_no})"
        )
    lines.append(f"criterion box after revision:  {len(f['violators_after'])} violators ({p.passes} passes, "
                 f"method {prof.revision.method})")
    lines += ["", "machine checks                              value        limit       margin"]
    for c in p.checks:
        where = ""
        if c["where"]:
            where = "  at " + ", ".join(
                (f"point {w['point']}" if "point" in w else f"pulse {w['pulse']}") + f" ({w['angle_deg']:.2f} deg)"
                for w in c["where"])
        lines.append(f"  {'pass' if c['ok'] else 'FAIL'} {c['check']:<36} {c['value']:10.4g} {c['limit']:10.4g} "
                     f"{c['margin']:+10.4g} {c['unit']} ({c['margin_pct']:+.1f} %){where}")
    lines.append(f"planning time {p.planning_time_s * 1e3:.0f} ms")
    return "\n".join(lines)


def write_summary(p: Plan, path: Path, extra: dict) -> None:
    data = {"profile": p.profile.name, "planning_time_s": p.planning_time_s, **p.figures, **extra}
    path.write_text(json.dumps(data, indent=2))


def write_plots(p: Plan, out: Path) -> list[Path]:
    # matplotlib is heavy and only for the plots: imported here, not at the top
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    lead = p.machine.ballscrew.lead_mm
    y_opt = p.mech.forward(p.grid_deg * RAD, p.s_opt)
    # before/after revision: when nothing was revised the two curves are one, and the plots say so
    unrevised = not p.revisions
    note = "nothing revised: the optimised servo already met the criterion box"

    def say_unrevised(ax) -> None:
        if unrevised:
            ax.text(0.5, 0.03, note, transform=ax.transAxes, ha="center", va="bottom", fontsize=8,
                    bbox=dict(boxstyle="round", fc="lightyellow", ec="0.6"))

    # 1. Punch and servo over the cycle (Figs. 3-6).
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    ax1.plot(p.pulse_deg, p.punch(p.pulse_deg), label="planned punch (spline, Fig. 3)")
    ax1.plot(p.grid_deg, y_opt, "--", label="punch with optimised servo (Fig. 6)")
    ax1.plot([v.angle_deg for v in p.profile.via_points], [v.position_mm for v in p.profile.via_points], "ko",
             label="via points")
    ax1.set_ylabel("punch y (mm)")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.plot(p.grid_deg, p.s_ik, label="servo by IK everywhere (Fig. 4)")
    ax2.plot(p.pulse_deg, p.s_pulse, label="optimised + revised (Fig. 5)")
    ax2.axvspan(p.profile.window_deg.start, p.profile.window_deg.end, color="0.9", label="working window")
    ax2.set_xlabel("crank angle (deg)")
    ax2.set_ylabel("slider s (mm)")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    fig.suptitle(f"{p.profile.name}: punch and servo trajectories")
    fig.tight_layout()
    paths.append(out / "trajectories.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # 2. The window around BDC.
    w0, w1 = p.profile.window_deg.start, p.profile.window_deg.end
    m = (p.pulse_deg >= w0) & (p.pulse_deg <= w1)
    g = (p.grid_deg >= w0) & (p.grid_deg <= w1)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    ax1.plot(p.pulse_deg[m], p.punch(p.pulse_deg[m]), label="planned")
    ax1.plot(p.pulse_deg[m], p.y_ref_pulse[m], "--", label="reference r(k) (FK of the table)")
    ax1.set_ylabel("punch y (mm)")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.plot(p.grid_deg[g], p.s_opt[g], "o-", ms=3, label="before revision")
    ax2.plot(p.grid_deg[g], p.s_rev[g], "x-", ms=4, label="after revision")
    say_unrevised(ax2)
    ax2.set_xlabel("crank angle (deg)")
    ax2.set_ylabel("slider s (mm)")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    fig.suptitle("working window around BDC")
    fig.tight_layout()
    paths.append(out / "window.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # 3. Criterion box before and after (Figs. 8, 11).
    lim = p.profile.servo_limits
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharey=True)
    for ax, s, title in ((axes[0], p.s_opt, "before revision"), (axes[1], p.s_rev, "after revision")):
        _, a, j = timing(s, p.dt, lead)
        inside = (np.abs(a) <= lim.max_accel_rad_s2) & (np.abs(j) <= lim.max_jerk_rad_s3)
        ax.scatter(a[g & inside], j[g & inside], s=12, c="green", label="inside")
        ax.scatter(a[g & ~inside], j[g & ~inside], s=30, c="red", marker="*", label="outside")
        ax.add_patch(plt.Rectangle((-lim.max_accel_rad_s2, -lim.max_jerk_rad_s3), 2 * lim.max_accel_rad_s2,
                                   2 * lim.max_jerk_rad_s3, fill=False, ls="--"))
        ax.set_title(f"criterion box, {w0:g}..{w1:g} deg, {title}")
        say_unrevised(ax)
        ax.set_xlabel("servo acceleration (rad/s^2)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("servo jerk (rad/s^3)")
    fig.tight_layout()
    paths.append(out / "criterion_box.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # 3b. The paper's revision of each moved point (Figs. 9-10): the three
    # accelerations its position sets, over the candidates between its neighbours.
    if p.profile.revision.method == "paper" and p.revisions:
        revs = p.revisions[:4]
        k = 2.0 * np.pi / lead
        fig, axes = plt.subplots(1, len(revs), figsize=(5.2 * len(revs), 4.2), squeeze=False)
        for ax, r in zip(axes[0], revs):
            cand = np.linspace(r.neighbours_mm[0], r.neighbours_mm[1], p.profile.revision.candidates)
            acc = three_accels(p.s_rev, r.index, cand, p.dt, k)
            for col, lab in enumerate((f"point {r.point - 1}", f"point {r.point}", f"point {r.point + 1}")):
                ax.plot(cand, acc[:, col], ".-", ms=3, label=f"|a| {lab}")
            ax.axhline(lim.max_accel_rad_s2, color="r", ls="--", label="a_max")
            ax.axvline(r.before_mm, color="0.5", ls=":", label=f"before {r.before_mm:.3f} mm")
            ax.axvline(r.after_mm, color="k", ls="-", lw=1, label=f"after {r.after_mm:.3f} mm")
            ax.set_title(f"revision of point {r.point} ({r.angle_deg:.2f} deg)")
            ax.set_xlabel("candidate slider position (mm)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        axes[0][0].set_ylabel("servo acceleration (rad/s^2)")
        fig.tight_layout()
        paths.append(out / "revision.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)

    # 4. Torque (Fig. 7).
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot(p.grid_deg[g], p.torque_before_nm[g], "o-", ms=3, label="before revision")
    ax.plot(p.grid_deg[g], p.torque_nm[g], "x-", ms=4, label="after revision")
    sv = p.machine.servo
    ax.axhline(sv.max_torque_nm, color="r", ls="--",
               label=f"max torque {sv.max_torque_nm:g} N*m ({sv.max_torque_nm / sv.rated_torque_nm * 100:.0f} % rated)")
    ax.axhline(-sv.max_torque_nm, color="r", ls="--")
    ax.axhline(sv.rated_torque_nm, color="tab:orange", ls="-.", label=f"rated {sv.rated_torque_nm:g} N*m")
    ax.axhline(-sv.rated_torque_nm, color="tab:orange", ls="-.")
    say_unrevised(ax)
    ax.set_title(f"{p.profile.name}: servo torque in the working window {w0:g}..{w1:g} deg (cf. paper Fig. 7)")
    ax.set_xlabel("crank angle (deg)")
    ax.set_ylabel("servo torque (N*m)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(out / "torque.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths
