"""Planner (paper §2-3): spline, trajectories, criterion box, revision, image."""

import copy
import math

import numpy as np
import pytest
import yaml
from scipy.interpolate import CubicSpline

from firmware.table_image import FORMAT_VERSION, ImageError, TableImage
from planner.criterion import RevisionError, criterion_box, revise
from core.units import counts_from_mm
from planner.plan import infeasible_message, plan, require_feasible
from planner.punch import PunchPath
from planner.servo import RAD, timing
from planner.spline import CubicHermiteSpline, EndCondition
from core.config import DEFAULT_MACHINE, DEFAULT_PROFILE, load_machine, load_profile


@pytest.fixture(scope="module")
def machine():
    return load_machine()


@pytest.fixture(scope="module")
def profile():
    return load_profile()


@pytest.fixture(scope="module")
def the_plan(machine, profile):
    return plan(machine, profile)


X = np.array([0.0, 112.32, 162.72, 172.8])
Y = np.array([-705.46, -749.1, -783.1, -784.0])


@pytest.mark.parametrize(
    "start,end,bc",
    [
        (EndCondition.clamped(0.0), EndCondition.clamped(0.0), ((1, 0.0), (1, 0.0))),
        (EndCondition.natural(), EndCondition.natural(), ((2, 0.0), (2, 0.0))),
        (EndCondition.clamped(-0.2), EndCondition.natural(), ((1, -0.2), (2, 0.0))),
        (EndCondition("acceleration", 0.01), EndCondition.clamped(0.1), ((2, 0.01), (1, 0.1))),
    ],
)
def test_spline_equals_scipy(start, end, bc):
    ours = CubicHermiteSpline.fit(X, Y, start, end)
    ref = CubicSpline(X, Y, bc_type=bc)
    xq = np.linspace(X[0], X[-1], 2001)
    for nu in range(4):
        assert np.abs(ours(xq, nu) - ref(xq, nu)).max() < 1e-9 * max(1.0, np.abs(ref(xq, nu)).max())
    assert np.abs(ours(X) - Y).max() < 1e-12


def test_punch_path_hits_via_points_and_dwell_is_flat(profile):
    pp = PunchPath(profile)
    for v in profile.via_points:
        assert pp(v.angle_deg) == pytest.approx(v.position_mm, abs=1e-12)
    th = np.linspace(172.8, 187.2, 500)
    assert np.all(pp(th) == -784.0)
    assert np.all(pp(th, 1) == 0.0)
    # Clamped to zero velocity at the dwell ends and at TDC (Table 3).
    for a in (0.0, 172.8 - 1e-9, 187.2 + 1e-9, 360.0):
        assert abs(pp(a, 1)) < 1e-6


def test_optimised_servo_leaves_points_3_to_6_unchanged(the_plan):
    f = the_plan.figures
    assert f["punch_change_points_3_to_6_mm"] < 1e-9
    # Outside the window the punch does change (Fig. 6), and the slider moves
    # less than inverse kinematics over the whole cycle would ask.
    out = ~the_plan.slider.inside(the_plan.grid_deg)
    y_opt = the_plan.mech.forward(the_plan.grid_deg * RAD, the_plan.s_opt)
    assert np.abs(y_opt[out] - the_plan.y_plan[out]).max() > 1.0
    # Continuity of position, velocity and acceleration at the window edges.
    for edge in (160.0, 200.0):
        th = np.array([edge - 1e-4, edge + 1e-4])
        s = the_plan.slider(th)
        assert abs(s[1] - s[0]) < 1e-3   # 2e-4 deg apart at ~0.6 mm/deg
        v = (the_plan.slider(th + 1e-3) - the_plan.slider(th - 1e-3)) / 2e-3
        assert abs(v[1] - v[0]) < 1e-3


def test_default_profile_figures(the_plan, machine):
    f = the_plan.figures
    # docs/press-model.md: ~735 r/min at 20 rpm, 9.7 mm of slider travel in the dwell.
    assert 700 < f["peak_servo_speed_rpm"] < 760
    assert f["dwell_slider_travel_mm"] == pytest.approx(9.7, abs=0.1)
    assert f["torque_within_max"] and f["servo_speed_within_limit"] and f["slider_within_soft_limits"]
    assert f["violators_after"] == []
    lim = the_plan.profile.servo_limits
    box = criterion_box(the_plan.s_rev, the_plan.dt, machine.ballscrew.lead_mm, lim.max_accel_rad_s2,
                        lim.max_jerk_rad_s3)
    assert len(box.violators) == 0
    # The reference stays on the plan inside the window within a micrometre.
    assert f["reference_vs_plan_in_window_mm"] < 0.002


def _spiky(n=250):
    th = np.arange(n) * 360.0 / n
    s = 30 + 10 * np.sin(th * RAD)
    return th, s


def test_revision_repairs_an_acceleration_violator():
    th, s = _spiky()
    dt = 0.012
    s = s.copy()
    s[100] += 0.4                      # a kink the servo cannot follow
    protected = np.zeros(len(s), bool)
    protected[101:110] = True          # a dwell right after it
    box = criterion_box(s, dt, 10.0, 1500.0, 1e9)
    assert set(box.violators) >= {99, 100, 101}
    s2, revs, passes = revise(s, protected, dt, 10.0, 1500.0, 1e9, 100, 10, th)
    assert len(criterion_box(s2, dt, 10.0, 1500.0, 1e9).violators) == 0
    assert [r.point for r in revs] == [101]           # 1-based: the kink itself
    assert not protected[revs[0].index]
    lo, hi = revs[0].neighbours_mm
    assert min(lo, hi) <= revs[0].after_mm <= max(lo, hi)
    assert np.all(s2[protected] == s[protected])      # dwell points never move


def test_revision_fails_clearly_when_impossible():
    th, s = _spiky()
    s = s.copy()
    s[100] += 0.4
    protected = np.zeros(len(s), bool)
    protected[95:106] = True           # the kink is inside a protected span
    with pytest.raises(RevisionError) as exc:
        revise(s, protected, 0.012, 10.0, 2000.0, 1e9, 100, 5, th)
    assert exc.value.points and "cannot be made feasible" in str(exc.value) or "remain outside" in str(exc.value)


def test_tight_jerk_limit_names_the_points(machine, profile):
    raw = yaml.safe_load(open(DEFAULT_PROFILE))
    raw["servo_limits"]["max_jerk_rad_s3"] = 10000.0
    raw["revision"]["max_passes"] = 3
    raw["revision"]["method"] = "paper"
    tight = load_profile(DEFAULT_PROFILE, data=raw)
    with pytest.raises(RevisionError) as exc:
        require_feasible(plan(machine, tight))
    # The corners the clamped spline leaves at the dwell edges.
    assert {121, 131} & set(exc.value.points)


def test_image_round_trip_and_refusals(the_plan, tmp_path):
    img = the_plan.image(DEFAULT_PROFILE, DEFAULT_MACHINE)
    blob = img.to_bytes()
    back = TableImage.from_bytes(blob)
    assert back == img
    assert back.n == 10000 and len(back.ref) == 10000
    # Entry k is crank count k: pulse p = (k + offset) mod n after TDC.
    k = 6300
    p = (k + img.index_offset_pulses) % img.n
    le = the_plan.machine.linear_encoder
    assert back.ref[k] == counts_from_mm(the_plan.y_ref_pulse[p], le.zero_position_mm, le.mm_per_count)
    assert p * 0.036 == pytest.approx(180.0)
    lead = the_plan.machine.servo_command.lead_pulses
    assert back.uc[k] == round(the_plan.s_pulse[(p + lead) % img.n] * 131072 / 10.0)
    # Refusals: CRC, version, size, truncation.
    bad = bytearray(blob)
    bad[200] ^= 0x01
    with pytest.raises(ImageError, match="CRC"):
        TableImage.from_bytes(bytes(bad))
    import struct, zlib

    wrong = bytearray(blob[:-4])
    struct.pack_into("<H", wrong, 4, FORMAT_VERSION + 1)
    wrong += struct.pack("<I", zlib.crc32(bytes(wrong)))
    with pytest.raises(ImageError, match="version"):
        TableImage.from_bytes(bytes(wrong))
    short = bytearray(blob[:-8])
    short += struct.pack("<I", zlib.crc32(bytes(short)))
    with pytest.raises(ImageError, match="bytes"):
        TableImage.from_bytes(bytes(short))
    with pytest.raises(ImageError, match="cannot read"):
        TableImage.load(tmp_path / "missing.img")


def test_gain_table_is_ds_dy_in_command_units(the_plan):
    img = the_plan.image(DEFAULT_PROFILE, DEFAULT_MACHINE)
    p = (np.arange(img.n) + img.index_offset_pulses) % img.n
    g = np.array(img.gain) / 65536.0
    lead = the_plan.machine.servo_command.lead_pulses
    expect = (1.0 / the_plan.dy_ds_pulse[(p + lead) % img.n]) * 0.02 * (131072 / 10.0)
    assert np.abs(g - expect).max() <= 1.0 / 65536
    assert np.all(g < 0)   # slider down -> punch up everywhere


def test_plan_cli_writes_everything(tmp_path):
    from rig.cli import main

    assert main(["plan", "--out", str(tmp_path)]) == 0
    for name in ("sheet_forging.img", "summary.json", "trajectories.png", "window.png", "criterion_box.png",
                 "torque.png"):
        assert (tmp_path / name).stat().st_size > 0
    TableImage.load(tmp_path / "sheet_forging.img")


def test_every_check_is_reported_and_30_rpm_plans(machine, profile):
    p = plan(machine, profile, rpm=30.0)
    assert len(p.checks) == 7 and p.feasible
    assert p.rpm == 30.0 and p.image(DEFAULT_PROFILE, DEFAULT_MACHINE).crank_speed_mrpm == 30000
    box = criterion_box(p.s_rev, p.dt, machine.ballscrew.lead_mm, profile.servo_limits.max_accel_rad_s2,
                        profile.servo_limits.max_jerk_rad_s3)
    assert len(box.violators) == 0 and len(p.revisions) > 0
    assert np.all(p.s_rev[p.protected] == p.s_opt[p.protected])        # the dwell never moves


def _family(tmp_path, dwell, depth, method=None):
    import yaml
    from core.config import load_profile
    from rig.profile_family import family_profile
    raw = family_profile(dwell, depth)
    if method:
        raw["revision"]["method"] = method
    path = tmp_path / "member.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return load_profile(path)


def _dwell_offset_counts(p):
    (d0, d1, y), = p.punch.dwell_ranges()
    inside = (p.pulse_deg >= d0) & (p.pulse_deg <= d1)
    return np.abs(p.y_ref_pulse[inside] - y).max() / p.machine.linear_encoder.mm_per_count


def test_the_table_holds_the_dwell_between_the_grid_points(machine, tmp_path):
    # A 30 deg dwell at the blank's full depth, 10 r/min: the criterion box has
    # no violator, and the table's spline through the grid points left the
    # dwell depth by 2.4 counts next to the dwell's edges (a controller
    # tracking it perfectly still missed the dwell by 2 counts).  The optimal
    # revision holds every dwell pulse within DWELL_HOLD_COUNTS.
    from planner.plan import DWELL_HOLD_COUNTS
    p = plan(machine, _family(tmp_path, 30.0, -784.0), rpm=10.0)
    assert p.feasible
    assert _dwell_offset_counts(p) <= DWELL_HOLD_COUNTS + 1e-3
    assert np.all(p.s_rev[p.protected] == p.s_opt[p.protected])        # the dwell points never move
    assert len(p.revisions) > 0                                          # the points next to it did


def test_the_paper_method_is_refused_where_its_table_leaves_the_dwell(machine, tmp_path):
    p = plan(machine, _family(tmp_path, 30.0, -784.0, method="paper"), rpm=10.0)
    # (the acceleration-only method also leaves a jerk violator here)
    bad = {c["check"]: c for c in p.checks if not c["ok"]}
    dwell = bad["punch reference on the dwell depth"]
    assert dwell["value"] > 2.0 and dwell["where"]
    assert all(165.0 <= w["angle_deg"] <= 195.0 for w in dwell["where"])
    assert "punch reference on the dwell depth" in infeasible_message(p)


def test_soft_limit_refusal_names_where(machine, profile):
    p = plan(machine, profile, rpm=40.0)
    bad = [c for c in p.checks if not c["ok"]]
    assert [c["check"] for c in bad] == ["slider below soft limit slider_max_mm"]
    assert bad[0]["value"] > machine.servo_command.slider_max_mm and bad[0]["where"]
    with pytest.raises(RevisionError, match="slider_max_mm"):
        require_feasible(p)


def test_paper_revision_profile_acts_on_points_120_and_132(machine):
    from core.config import CONFIG_DIR
    p = plan(machine, load_profile(CONFIG_DIR / "profiles" / "paper_revision.yaml"))
    assert [r.point for r in p.revisions] == [120, 132]
    assert p.box_before.violators.size and not p.feasible       # acceleration-only: jerk stays
    assert abs(p.revisions[1].after_mm - 43.69) < 0.01           # the paper's 43.69 mm


def test_plan_cli_rpm_refusal_exit_1(tmp_path, capsys):
    from planner.cli import run
    import argparse
    args = argparse.Namespace(profile=str(DEFAULT_PROFILE), machine=str(DEFAULT_MACHINE), out=str(tmp_path),
                              no_plots=True, rpm=40.0)
    assert run(args) == 1
    out = capsys.readouterr()
    assert "FAIL slider below soft limit" in out.out and "pulse" in out.err
    assert not list(tmp_path.glob("*.img"))


def test_paper_revision_report_and_figs_8_to_11(tmp_path, capsys):
    """press plan on the paper's box: exit 1 (jerk stays), the report names
    both revisions, and the plots show the box before/after and each revision."""
    from core.config import CONFIG_DIR
    from rig.cli import main

    assert main(["plan", str(CONFIG_DIR / "profiles" / "paper_revision.yaml"), "--out", str(tmp_path)]) == 1
    text = capsys.readouterr().out
    assert "revised point 120 (171.36 deg)" in text and "revised point 132 (188.64 deg)" in text
    assert "criterion box before revision" in text and "criterion box after revision" in text
    for name in ("criterion_box.png", "revision.png", "window.png", "torque.png"):
        assert (tmp_path / name).stat().st_size > 0
    assert not list(tmp_path.glob("*.img"))


def test_forming_load_is_gone_once_the_punch_rises():
    from planner.torque import forming_force_n, rising_after_lowest

    y = np.array([-780.0, -783.5, -784.0, -784.0, -784.0, -783.5, -780.0])
    up = rising_after_lowest(y)
    assert up.tolist() == [False, False, False, False, False, True, True]
    f = forming_force_n(y, -783.1, -784.0, 40.0, up)
    assert f[2:5].tolist() == [40e3] * 3 and f[5] == 0.0
    assert f[1] == pytest.approx(40e3 * 0.4 / 0.9)                  # loading on the way down


def test_torque_estimate_sees_the_reversal_after_a_long_dwell(machine, tmp_path):
    """A 30 deg dwell at 10 r/min: the slider reverses as the punch leaves the
    blank; with the load gone the estimate's peak is the reversal's inertia
    (the bench measured -32.5 N*m there; the load-held estimate said 21.5)."""
    from rig.profile_family import write_family_profile

    p = plan(machine, load_profile(write_family_profile(30.0, -784.0, tmp_path)), rpm=10.0)
    after = (p.grid_deg > 195.0) & (p.grid_deg < 200.0)
    assert np.abs(p.torque_nm[after]).max() > 20.0
