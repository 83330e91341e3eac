"""Analysis of a run directory: the figures of `press run` and its plots.

Inputs (whatever of them exists: a crashed node leaves what it wrote):
``firmware/telemetry.npz`` (or the streamed ``telemetry.bin``),
``firmware/summary.json``, ``plant/trace.npz``, ``plant/summary.json``,
``bus.log`` and the plan.

Dwell accuracy, per cycle: max |r(k) - y(k)| in linear-encoder counts over
the ticks whose crank count lies in the dwell (the image's dwell_start_k ..
dwell_end_k), as the controller saw it (its telemetry), and the same for the
truth (the plant's true punch against the reference, in counts of 0.02 mm).
A cycle is one revolution counted from the index pulse (crank count 0).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import can
import numpy as np

from bus.busload import analyse_database
from bus.dbc import load_database
from firmware import telemetry as T
from firmware.summary import FirmwareSummary
from firmware.table_image import TableImage
from plant.summary import PlantSummary

STATE_RUNNING = 2


def load_telemetry(fw_dir: Path) -> np.ndarray | None:
    npz = fw_dir / "telemetry.npz"
    if npz.exists():
        with np.load(npz) as z:
            return z["records"]
    raw = fw_dir / "telemetry.bin"
    if raw.exists():
        data = raw.read_bytes()
        n = len(data) // T.SIZE
        return np.frombuffer(data[: n * T.SIZE], dtype=T.DTYPE)
    return None


def load_trace(plant_dir: Path) -> dict | None:
    p = plant_dir / "trace.npz"
    if not p.exists():
        return None
    with np.load(p) as z:
        return {k: z[k] for k in z.files}


def cycles_of(k: np.ndarray) -> np.ndarray:
    """Revolution number of each tick: +1 every time the crank count wraps."""
    if len(k) == 0:
        return np.zeros(0, int)
    wraps = np.concatenate([[0], (np.diff(k.astype(np.int64)) < 0).astype(int)])
    return np.cumsum(wraps)


def _bus_counts(log: Path) -> dict:
    if not log.exists():
        return {}
    ids: Counter = Counter()
    t0 = t1 = None
    try:
        for msg in can.LogReader(str(log)):
            ids[msg.arbitration_id] += 1
            t0 = msg.timestamp if t0 is None else t0
            t1 = msg.timestamp
    except Exception as exc:  # a log cut mid-line by a crash still counts up to there
        ids["error"] = str(exc)
    return {"frames_by_id": {f"0x{k:03X}" if isinstance(k, int) else k: v for k, v in sorted(ids.items(), key=str)},
            "frames": sum(v for k, v in ids.items() if isinstance(k, int)),
            "span_s": (t1 - t0) if t0 is not None else 0.0}


def analyse(run_dir: Path, plan) -> dict:
    out: dict = {}
    machine = plan.machine
    le = machine.linear_encoder
    img_files = sorted(run_dir.glob("*.img"))
    img = TableImage.load(img_files[0]) if img_files else None
    rec = load_telemetry(run_dir / "firmware")
    trace = load_trace(run_dir / "plant")
    fw_sum = FirmwareSummary.load(run_dir / "firmware" / "summary.json")
    pl_sum = PlantSummary.load(run_dir / "plant" / "summary.json")
    rated = machine.servo.rated_torque_nm

    if rec is not None and len(rec) and img is not None:
        k = rec["k"].astype(np.int64)
        cyc = cycles_of(k)
        in_dwell = (k >= img.dwell_start_k) & (k <= img.dwell_end_k)
        running = (rec["state"] & 0xF) == STATE_RUNNING
        per_cycle = []
        for c in np.unique(cyc):
            m = (cyc == c) & in_dwell
            if m.sum() < (img.dwell_end_k - img.dwell_start_k + 1):
                continue  # dwell not complete in this cycle
            e = rec["e"][m]
            half = len(e) // 2
            per_cycle.append({
                "cycle": int(c) + 1,
                "max_abs_error_counts": int(np.abs(e).max()),
                "mean_error_counts": float(e.mean()),
                "front_half_mean_error_counts": float(e[:half].mean()),
                "rear_half_mean_error_counts": float(e[half:].mean()),
                "rear_half_max_abs_error_counts": int(np.abs(e[half:]).max()),
                "running": bool(running[m].all()),
            })
        out["dwell"] = per_cycle
        out["ticks"] = int(len(rec))
        out["ticks_running"] = int(running.sum())
        isr = rec["isr_ns"][rec["isr_ns"] > 0]
        out["isr_time_us"] = (
            {"median": float(np.median(isr)) / 1e3, "p99": float(np.percentile(isr, 99)) / 1e3,
             "max": float(isr.max()) / 1e3} if len(isr) else None
        )
        out["following_error_max_counts"] = int(np.abs(rec["e"][running]).max()) if running.any() else None

    if trace is not None and len(trace.get("pulse", [])):
        # Peaks after the first 100 ms: at power-up the amplifier enables and
        # catches the slider (brake release), a transient of the start, not of
        # the press cycle; it is reported on its own.
        after = trace["t_s"] >= trace["t_s"][0] + 0.1
        out["servo_startup_peak_torque_nm"] = float(np.abs(trace["servo_torque_nm"][~after]).max()) if (~after).any() else 0.0
        out["servo_peak_speed_rpm"] = float(np.abs(trace["servo_rpm"][after]).max())
        tq = float(np.abs(trace["servo_torque_nm"][after]).max())
        out["servo_peak_torque_nm"] = tq
        out["servo_peak_torque_pct_rated"] = tq / rated * 100.0
        out["crank_rpm_min"] = float(trace["crank_rpm"].min())
        out["crank_rpm_max"] = float(trace["crank_rpm"].max())
        out["forming_force_peak_kn"] = float(trace["forming_force_n"].max()) / 1e3
        # Truth against the reference, per cycle, in counts of 0.02 mm.
        if img is not None:
            kk = trace["k"].astype(np.int64)
            ref_mm = np.array(img.ref, dtype=float)[kk] * le.mm_per_count + le.zero_position_mm
            err = (ref_mm - trace["punch_y_mm"]) / le.mm_per_count
            cyc = cycles_of(kk)
            dw = (kk >= img.dwell_start_k) & (kk <= img.dwell_end_k)
            truth = []
            for c in np.unique(cyc):
                m = (cyc == c) & dw
                if m.sum() < (img.dwell_end_k - img.dwell_start_k + 1):
                    continue
                truth.append({"cycle": int(c) + 1, "max_abs_error_counts": float(np.abs(err[m]).max())})
            out["dwell_truth"] = truth
    if pl_sum is not None:
        out["plant"] = {
            "pulses": pl_sum.pulses,
            "cycles": pl_sum.cycles,
            "missed_deadlines": pl_sum.missed_deadlines,
            "commands": pl_sum.commands.to_dict(),
            "flywheel_drop_percent": pl_sum.crank.flywheel_drop_percent,
            "stopped_by": pl_sum.meta.get("stopped_by"),
            "clutch_brake": pl_sum.clutch_brake,
        }
    if fw_sum is not None:
        out["firmware"] = {
            "state": fw_sum.state,
            "mode": fw_sum.mode,
            "faults": fw_sum.faults,
            "deadline_misses": fw_sum.deadline_misses,
            "ticks": fw_sum.ticks,
            "isr_time": fw_sum.isr_time.to_dict() if fw_sum.isr_time else None,
            "latency": fw_sum.latency.to_dict() if fw_sum.latency else None,
        }
    bus = _bus_counts(run_dir / "bus.log")
    out["bus_log"] = bus
    pulses = pl_sum.pulses if pl_sum is not None else None
    if bus.get("frames_by_id") and pulses:
        fb = bus["frames_by_id"]
        out["bus_log"]["sensor_frames_per_pulse"] = fb.get("0x010", 0) / pulses
        out["bus_log"]["command_frames_per_pulse"] = fb.get("0x020", 0) / pulses
    out["bus_load"] = _busload(machine, plan)
    return out


def _busload(machine, plan) -> dict | None:
    try:
        a = analyse_database(load_database(), bitrate=1_000_000, crank_speed_rpm=plan.profile.crank_speed_rpm,
                             pulses_per_rev=machine.crank_encoder.pulses_per_rev)
        return {"utilisation": float(a.utilisation), "bitrate": 1_000_000, "loop_ok": bool(a.loop_ok)}
    except Exception as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}


def print_table(s: dict, log=print) -> None:
    reason = (s.get("reason") or "").strip().splitlines()
    status = s.get("status", "?") + (f": {reason[0]}" if reason else "")
    if len(reason) > 1:
        status += " (the node's last lines: summary.json reason, <node>.stderr.log)"
    rows = [("run", s.get("run_dir")), ("status", status)]
    for d in s.get("dwell", []):
        rows.append((f"dwell accuracy, cycle {d['cycle']}",
                     f"max |r - y| = {d['max_abs_error_counts']} counts "
                     f"({d['max_abs_error_counts'] * 0.02:.2f} mm), rear half {d['rear_half_max_abs_error_counts']}"))
    for d in s.get("dwell_truth", []):
        rows.append((f"true punch vs reference, cycle {d['cycle']}", f"{d['max_abs_error_counts']:.2f} counts"))
    if "servo_peak_speed_rpm" in s:
        rows.append(("servo peak speed", f"{s['servo_peak_speed_rpm']:.0f} r/min"))
        rows.append(("servo peak torque", f"{s['servo_peak_torque_nm']:.1f} N*m = {s['servo_peak_torque_pct_rated']:.0f} % of rated"))
    pl = s.get("plant") or {}
    if pl.get("flywheel_drop_percent") is not None:
        rows.append(("flywheel speed drop", f"{pl['flywheel_drop_percent']:.2f} %"))
    cb = pl.get("clutch_brake") or {}
    if cb.get("stopped_pulse") is not None:
        rows.append(("crank stopped (clutch-brake)", f"{cb['reason']}: {cb['stopping_angle_deg']:.2f} deg, "
                     f"{cb['stopping_time_ms']:.1f} ms after the request"))
    bl = s.get("bus_load") or {}
    if "utilisation" in bl:
        rows.append(("bus load (analysis, 1 Mbit/s)", f"{bl['utilisation'] * 100:.1f} %"))
    bus = s.get("bus_log") or {}
    if bus.get("frames"):
        rows.append(("bus log", f"{bus['frames']} frames, {bus.get('sensor_frames_per_pulse', 0):.3f} sensor and "
                                f"{bus.get('command_frames_per_pulse', 0):.3f} command frames per pulse"))
    isr = s.get("isr_time_us")
    rows.append(("ISR time", f"median {isr['median']:.1f} us, worst {isr['max']:.1f} us" if isr else
                 "not measured (lockstep)"))
    fw = s.get("firmware") or {}
    late = [f"{who} {n}" for who, n in (("firmware", fw.get("deadline_misses")),
                                        ("plant missed", pl.get("missed_deadlines"))) if n is not None]
    rows.append(("late ticks", ", ".join(late) if late else "not known (no node summary)"))
    faults = (fw.get("faults") or {})
    active = faults.get("active") if isinstance(faults, dict) else faults
    rows.append(("faults", f"{active or 'none'} (state {fw.get('state')})" if fw else "not known (no firmware summary)"))
    w = max(len(r[0]) for r in rows)
    for a, b in rows:
        log(f"  {a.ljust(w)}  {b}")


def write_plots(run_dir: Path, plan) -> list[Path]:
    # matplotlib is heavy and only for the plots: imported here, not at the top
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = load_telemetry(run_dir / "firmware")
    trace = load_trace(run_dir / "plant")
    img_files = sorted(run_dir.glob("*.img"))
    if rec is None or not img_files:
        return []
    img = TableImage.load(img_files[0])
    paths = []
    k = rec["k"].astype(np.int64)
    cyc = cycles_of(k)
    lo, hi = img.dwell_start_k - 300, img.dwell_end_k + 300

    # Punch around BDC against the reference (paper Figs. 18-19).
    fig, ax = plt.subplots(figsize=(10, 5))
    near = (k >= lo) & (k <= hi)
    for c in np.unique(cyc):
        m = near & (cyc == c)
        if m.any():
            ax.plot(k[m], rec["y"][m], lw=1, label=f"y(k), cycle {c + 1}")
    kr = np.arange(lo, hi + 1)
    ax.plot(kr, np.array(img.ref)[kr % img.n], "k--", lw=1.5, label="r(k) reference")
    ax.axvspan(img.dwell_start_k, img.dwell_end_k, color="0.92")
    ax.set_xlabel("crank count k (pulses from the index)")
    ax.set_ylabel("punch, linear-encoder counts (0.02 mm)")
    ax.set_title("punch around BDC")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(run_dir / "punch_bdc.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # Tracking error over the run.
    fig, ax = plt.subplots(figsize=(10, 4))
    ax.plot(np.arange(len(rec)), rec["e"], lw=0.8)
    ax.set_xlabel("tick")
    ax.set_ylabel("e(k) = r - y (counts)")
    ax.set_title("tracking error")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(run_dir / "tracking_error.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # Servo torque and speed over the cycle (paper Fig. 20).
    if trace is not None and len(trace.get("pulse", [])):
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
        t = trace["t_s"]
        a1.plot(t, trace["servo_torque_nm"] / plan.machine.servo.rated_torque_nm * 100, lw=0.8)
        a1.set_ylabel("servo torque (% rated)")
        a1.grid(alpha=0.3)
        a2.plot(t, trace["servo_rpm"], lw=0.8)
        a2.set_ylabel("servo speed (r/min)")
        a2.set_xlabel("time (s)")
        a2.grid(alpha=0.3)
        fig.suptitle("servomotor torque and speed")
        fig.tight_layout()
        paths.append(run_dir / "servo_torque_speed.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths
