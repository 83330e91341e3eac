"""`press experiment`: the paper's §4.4 comparison on the same plant and seed.

Runs ``press run`` (lockstep, separate processes) four times with one plant,
one seed and one image, changing only the controller:

    open loop                      feed-forward only
    P   (Kp 3)                     paper Fig. 18
    PD  (Kp 3, Kd 1)               paper Fig. 18
    piecewise PID (paper's gains)  Kp 2, Ki 1, Kd 0.5, from count 6300 Kp 3, Ki 0.5, Kd 0.5 (Fig. 19)
    project's controller           config/controller.yaml: the piecewise PID with the gain schedule,
                                   smooth engagement, correction filter and amplifier-lag lead

The four paper rows run config/controller_paper.yaml (the paper's loop as it
ran, per-tick gains, nothing added) unless ``--controller-config`` names
another file; the last row runs ``--controller-config`` (default
config/controller.yaml).  Every row reports the servo effort too: peak
torque, pulses on the torque clamp, chatter (rig/control_figures.py).
``--profile`` and ``--rpm`` choose the motion and the speed as for `press run`.

and writes ``comparison.json``, ``comparison.txt`` (the table) and
``overlay_bdc.png`` (the punch around BDC in the last cycle, every
controller against the reference).  The paper expects the piecewise PID to
hold the punch within +-1 count through the dwell after the first cycle and
the others to let it leave BDC in the rear part of the dwell; the table says
what the emulator shows.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from core.config import CONFIG_DIR
from firmware.table_image import TableImage

from .analysis import cycles_of, load_telemetry
from .run import DEFAULT_CONTROLLER, RunSpec, add_run_arguments, execute, spec_from_args

PAPER_CONTROLLER = CONFIG_DIR / "controller_paper.yaml"
# (label, mode, fixed gains, run name, paper row)
CASES = (
    ("open loop", "open_loop", None, "open-loop", True),
    ("P", "p", {"kp": 3.0, "ki": 0.0, "kd": 0.0}, "p", True),
    ("PD", "pd", {"kp": 3.0, "ki": 0.0, "kd": 1.0}, "pd", True),
    ("piecewise PID", "piecewise", None, "piecewise", True),
    ("project (piecewise, smoothed)", "piecewise", None, "project", False),
)


def register(sub) -> None:
    p = sub.add_parser("experiment", help="paper §4.4: open loop, P, PD and piecewise PID on the same plant",
                       description=__doc__.splitlines()[0])
    add_run_arguments(p)
    p.set_defaults(func=cmd_experiment)


def _dwell_rows(summary: dict):
    d = summary.get("dwell", [])
    return ([x["max_abs_error_counts"] for x in d], [x["rear_half_max_abs_error_counts"] for x in d],
            [x["mean_error_counts"] for x in d], [x["front_half_mean_error_counts"] for x in d],
            [x["rear_half_mean_error_counts"] for x in d])


def run_experiment(base: RunSpec, log=print) -> tuple[Path, list[dict]]:
    root = base.runs_dir / (base.name or time.strftime("experiment-%Y%m%d-%H%M%S"))
    root.mkdir(parents=True, exist_ok=True)
    rows = []
    user_file = Path(base.controller) != Path(DEFAULT_CONTROLLER)
    for label, mode, gains, name, paper in CASES:
        controller = base.controller if (user_file or not paper) else PAPER_CONTROLLER
        spec = RunSpec(**{**base.__dict__, "name": name, "runs_dir": root, "controller_mode": mode,
                          "fixed_gains": gains, "plots": False, "controller": controller})
        log(f"--- {label}")
        run_dir, s = execute(spec, log=log)
        worst, rear, mean, front_mean, rear_mean = _dwell_rows(s)
        rows.append({
            "controller": label, "mode": mode, "gains": gains, "run_dir": str(run_dir), "status": s.get("status"),
            "dwell_max_abs_counts": worst, "dwell_rear_half_max_abs_counts": rear, "dwell_mean_counts": mean,
            "dwell_front_half_mean_counts": front_mean, "dwell_rear_half_mean_counts": rear_mean,
            "after_first_cycle_max_abs_counts": max(worst[1:]) if len(worst) > 1 else None,
            "servo_peak_torque_pct_rated": s.get("servo_peak_torque_pct_rated"),
            "servo_peak_speed_rpm": s.get("servo_peak_speed_rpm"),
            "controller_file": str(controller),
            "servo_effort": s.get("servo_effort"),
            "faults": ((s.get("firmware") or {}).get("faults") or {}).get("active"),
        })
    (root / "comparison.json").write_text(json.dumps(rows, indent=2))
    text = format_table(rows)
    (root / "comparison.txt").write_text(text + "\n")     # printed once, by the caller (press experiment)
    try:
        _overlay(root, rows)
    except Exception as exc:  # the table matters more than the picture
        log(f"overlay plot failed: {type(exc).__name__}: {exc}")
    return root, rows


def format_table(rows: list[dict]) -> str:
    head = ("controller", "dwell max |r-y| per cycle (counts)", "mean r-y front/rear half (last cycle)",
            "after cycle 1", "within +-1?", "peak torque %", "clamp pulses", "chatter N*m", "faults")
    lines = []
    for r in rows:
        after = r["after_first_cycle_max_abs_counts"]
        lines.append((
            r["controller"], " ".join(str(x) for x in r["dwell_max_abs_counts"]),
            (f"{r['dwell_front_half_mean_counts'][-1]:+.1f} / {r['dwell_rear_half_mean_counts'][-1]:+.1f}"
             if r["dwell_front_half_mean_counts"] else "-"),
            "-" if after is None else str(after),
            "-" if after is None else ("yes" if after <= 1 else "no"),
            "-" if r["servo_peak_torque_pct_rated"] is None else f"{r['servo_peak_torque_pct_rated']:.0f}",
            "-" if not r.get("servo_effort") else str(r["servo_effort"]["clamp_pulses"]),
            "-" if not r.get("servo_effort") else f"{r['servo_effort']['chatter_nm']:.2f}",
            ",".join(r["faults"] or []) or "none",
        ))
    w = [max(len(head[i]), *(len(x[i]) for x in lines)) for i in range(len(head))]
    out = ["  ".join(h.ljust(w[i]) for i, h in enumerate(head)), "  ".join("-" * x for x in w)]
    out += ["  ".join(c.ljust(w[i]) for i, c in enumerate(x)) for x in lines]
    return "\n".join(out)


def _overlay(root: Path, rows: list[dict]) -> None:
    # matplotlib is heavy and only for the plot: imported here, not at the top
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 5.5))
    img = None
    for r in rows:
        rd = Path(r["run_dir"])
        rec = load_telemetry(rd / "firmware")
        imgs = sorted(rd.glob("*.img"))
        if rec is None or not imgs:
            continue
        img = img or TableImage.load(imgs[0])
        k = rec["k"].astype(np.int64)
        cyc = cycles_of(k)
        last = cyc == cyc.max()
        lo, hi = img.dwell_start_k - 250, img.dwell_end_k + 250
        m = last & (k >= lo) & (k <= hi)
        ax.plot(k[m], rec["y"][m], lw=1.2, label=r["controller"])
    if img is not None:
        kr = np.arange(img.dwell_start_k - 250, img.dwell_end_k + 251)
        ax.plot(kr, np.array(img.ref)[kr % img.n], "k--", lw=1.5, label="reference r(k)")
        ax.axvspan(img.dwell_start_k, img.dwell_end_k, color="0.93")
    ax.set_xlabel("crank count k (encoder pulses from the index)")
    ax.set_ylabel("punch, linear-encoder counts (0.02 mm)")
    ax.set_title("punch around BDC, last cycle (paper Figs. 18-19)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(root / "overlay_bdc.png", dpi=110)
    plt.close(fig)


def cmd_experiment(args) -> int:
    base = spec_from_args(args)
    root, rows = run_experiment(base, log=lambda s: print(s, file=sys.stderr, flush=True))
    print(format_table(rows))
    print(f"wrote {root / 'comparison.txt'}, {root / 'comparison.json'}, {root / 'overlay_bdc.png'}")
    return 0 if all(r["status"] == "completed" for r in rows) else 1
