"""The run plots read like the paper's Figs. 18-20: crank angle in degrees on every x axis, one line per
cycle with a legend, the punch in mm absolute with counts on a second axis, the dwell band labelled,
rated and 300 % torque lines and the plan's torque, events marked, titles naming run, controller and
figure.  Built from arrays (matplotlib Agg), no processes."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from core.config import DEFAULT_MACHINE, DEFAULT_PROFILE, load_machine, load_profile  # noqa: E402
from firmware import telemetry as T  # noqa: E402
from firmware.faults import ENCODER_JUMP  # noqa: E402
from firmware.table_image import TableImage  # noqa: E402
from planner.plan import plan  # noqa: E402
from rig.analysis import RunPlotData, punch_figure, servo_figure, tracking_figure, write_plots  # noqa: E402

N = 10_000


@pytest.fixture(scope="module")
def data():
    p = plan(load_machine(DEFAULT_MACHINE), load_profile(DEFAULT_PROFILE))
    img = TableImage.from_bytes(p.image(DEFAULT_PROFILE, DEFAULT_MACHINE).to_bytes())
    k = np.concatenate([np.arange(N), np.arange(N), np.arange(N // 2)])   # 2.5 cycles from the index
    rec = np.zeros(len(k), dtype=T.DTYPE)
    rec["k"] = k
    ref = np.asarray(img.ref)
    rec["r"] = ref[k]
    rec["y"] = ref[k] + (np.arange(len(k)) % 3 - 1)
    rec["e"] = rec["r"] - rec["y"]
    rec["state"][:] = 1
    rec["state"][50:] = 2                                  # ARMED -> RUNNING
    rec["faults"][22_000:] = 1 << ENCODER_JUMP            # a fault latched in cycle 3
    rng = np.random.default_rng(1)
    trace = {"pulse": np.arange(len(k)), "k": k, "t_s": np.arange(len(k)) * 3e-4,
             "servo_torque_nm": rng.normal(0, 5, len(k)), "servo_rpm": rng.normal(0, 100, len(k))}
    summary = {"controller_mode": "piecewise",
               "rehearsal": {"steps": [{"index": 2, "kind": "set_gain", "crank_count_at_action": 6300}]}}
    return RunPlotData(p, img, rec, trace, summary, name="demo")


def _legend(ax) -> list[str]:
    return [t.get_text() for t in ax.get_legend().get_texts()]


def test_punch_plot_in_mm_with_counts_and_cycles(data):
    fig = punch_figure(data)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "crank angle (deg from TDC)" and ax.get_ylabel() == "punch y (mm)"
    (sec,) = ax.child_axes
    assert "linear-encoder counts (0.02 mm" in sec.get_ylabel()
    labels = _legend(ax)
    assert {"y(k), cycle 1", "y(k), cycle 2", "r(k) reference (plan)"} <= set(labels)
    assert any(x.startswith("dwell 172.8..187.2 deg") for x in labels)
    assert "demo" in ax.get_title() and "piecewise" in ax.get_title() and "Fig. 19" in ax.get_title()
    lo, hi = ax.get_ylim()
    assert lo < -783.0 < hi and -790 < lo               # absolute mm, around the plan's -784 mm dwell
    assert any("step 2 set_gain" in t.get_text() for t in ax.texts)
    plt.close(fig)


def test_tracking_plot_on_crank_angle_one_line_per_cycle_with_events(data):
    fig = tracking_figure(data)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "crank angle (deg from TDC)" and ax.get_xlim() == (0.0, 360.0)
    assert "counts" in ax.get_ylabel() and ax.child_axes[0].get_ylabel() == "e(k) (mm)"
    labels = _legend(ax)
    assert {"cycle 1", "cycle 2", "cycle 3", "state", "fault", "step"} <= set(labels)
    texts = [t.get_text() for t in ax.texts]
    assert "RUNNING" in texts and "encoder_jump" in texts
    assert "tracking error" in ax.get_title()
    plt.close(fig)


def test_servo_plot_has_rated_300_percent_and_the_plan(data):
    fig = servo_figure(data)
    a1, a2 = fig.axes[:2]
    assert a2.get_xlabel() == "crank angle (deg from TDC)"
    assert a1.get_ylabel() == "servo torque (% of rated 16.7 N*m)" and a2.get_ylabel() == "servo speed (r/min)"
    labels = _legend(a1)
    assert "plan (predicted)" in labels and "rated (16.7 N*m)" in labels and "300 % rated (50.1 N*m)" in labels
    assert sorted({round(y, 6) for ln in a1.lines for y in ln.get_ydata()
                   if len(ln.get_ydata()) == 2 and ln.get_ydata()[0] == ln.get_ydata()[1]}) == \
        [-300.0, -100.0, 100.0, 300.0]
    assert "Fig. 20" in fig._suptitle.get_text()
    plt.close(fig)


def test_a_run_without_data_writes_no_plot(tmp_path, data):
    (tmp_path / "x.img").write_bytes(data.img.to_bytes())
    assert write_plots(tmp_path, data.plan) == []
    assert not list(tmp_path.glob("*.png"))
