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

import json
from collections import Counter
from pathlib import Path

import can
import numpy as np

from bus.busload import analyse_database
from bus.dbc import load_database
from core.units import crank_angle_deg, mm_from_counts
from firmware import telemetry as T
from firmware.faults import decode as fault_names
from firmware.supervisor import STATE_NAMES
from firmware.summary import FirmwareSummary
from firmware.table_image import TableImage
from plant.summary import PlantSummary

from .control_figures import torque_figures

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
        if img is not None:
            out["servo_effort"] = torque_figures(trace, img, machine, plan)
        out["crank_rpm_min"] = float(trace["crank_rpm"].min())
        out["crank_rpm_max"] = float(trace["crank_rpm"].max())
        out["forming_force_peak_kn"] = float(trace["forming_force_n"].max()) / 1e3
        # Truth against the reference, per cycle, in counts of 0.02 mm.
        if img is not None:
            kk = trace["k"].astype(np.int64)
            ref_mm = mm_from_counts(np.array(img.ref, dtype=float)[kk], le.zero_position_mm, le.mm_per_count)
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
        fb, db = bus["frames_by_id"], load_database()
        hex_id = {n: f"0x{db.get_message_by_name(n).frame_id:03X}" for n in ("SensorFrame", "ServoCommand")}
        out["bus_log"]["sensor_frames_per_pulse"] = fb.get(hex_id["SensorFrame"], 0) / pulses
        out["bus_log"]["command_frames_per_pulse"] = fb.get(hex_id["ServoCommand"], 0) / pulses
    out["bus_load"] = _busload(machine, plan)
    return out


def _busload(machine, plan) -> dict | None:
    try:
        a = analyse_database(load_database(), bitrate=1_000_000, crank_speed_rpm=plan.rpm,
                             pulses_per_rev=machine.crank_encoder.pulses_per_rev)
        return {"utilisation": float(a.utilisation), "bitrate": 1_000_000, "loop_ok": bool(a.loop_ok),
                "crank_speed_rpm": plan.rpm}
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
        se = s.get("servo_effort") or {}
        if se:
            rows.append(("servo on torque clamp", f"{se['clamp_pulses']} pulses (|T| >= {se['clamp_threshold_nm']:.1f} N*m); "
                         f"plan predicts {se.get('plan_peak_torque_nm', float('nan')):.1f} N*m"))
            rows.append(("torque chatter in window", f"{se['chatter_nm']:.2f} N*m rms tick to tick"))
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


# -- plots -------------------------------------------------------------------------
#
# One function per figure (``punch_figure``, ``tracking_figure``, ``servo_figure``),
# each taking the run's arrays and returning a matplotlib Figure, so a test can
# read the axes and a change to one figure stays in one function.  Every x axis
# is the crank angle in degrees from TDC (the plan's angle: pulse = crank count +
# the index offset), one line per cycle (a cycle runs index to index, numbered as
# in summary.json's dwell rows), events marked (controller state changes, faults
# latched, rehearsal steps).  ``write_plots`` writes only the figures that have
# data: a run that failed before its nodes ran writes none.

PAPER_FIGURE = {"open_loop": "Fig. 18", "p": "Fig. 18", "pd": "Fig. 18", "pid": "Fig. 19", "piecewise": "Fig. 19"}


class RunPlotData:
    """What the plots need from a run directory (or, in tests, from arrays)."""

    def __init__(self, plan, img: TableImage, rec: np.ndarray | None, trace: dict | None,
                 summary: dict | None = None, name: str = "run"):
        self.plan, self.img, self.rec, self.trace = plan, img, rec, trace
        self.summary = summary or {}
        self.name = name
        m = plan.machine
        self.n = int(m.crank_encoder.pulses_per_rev)
        self.offset = int(m.crank_encoder.index_offset_pulses)
        self.mm_per_count = float(m.linear_encoder.mm_per_count)
        self.zero_mm = float(m.linear_encoder.zero_position_mm)
        self.rated = float(m.servo.rated_torque_nm)

    @classmethod
    def load(cls, run_dir: Path, plan) -> "RunPlotData | None":
        img_files = sorted(run_dir.glob("*.img"))
        if not img_files:
            return None
        summary = None
        try:
            summary = json.loads((run_dir / "summary.json").read_text())
        except (OSError, ValueError):
            pass
        return cls(plan, TableImage.load(img_files[0]), load_telemetry(run_dir / "firmware"),
                   load_trace(run_dir / "plant"), summary, run_dir.name)

    def angle(self, k) -> np.ndarray:
        """Crank angle in degrees from TDC of crank counts (from the index)."""
        return crank_angle_deg((np.asarray(k, dtype=np.int64) + self.offset) % self.n, self.n)

    def mm(self, counts):
        return mm_from_counts(np.asarray(counts, dtype=float), self.zero_mm, self.mm_per_count)

    def counts(self, mm):        # the secondary axis' inverse: continuous, not rounded to whole counts
        return (np.asarray(mm, dtype=float) - self.zero_mm) / self.mm_per_count

    @property
    def controller(self) -> str:
        fw = self.summary.get("firmware") or {}
        return str(self.summary.get("controller_mode") or fw.get("mode") or "controller file's mode").lower()

    def title(self, what: str, figure: str) -> str:
        return f"{self.name}: {what} -- controller {self.controller} (cf. paper {figure})"

    @property
    def dwell_deg(self) -> tuple[float, float]:
        return float(self.angle(self.img.dwell_start_k)), float(self.angle(self.img.dwell_end_k))

    def events(self) -> list[tuple[int, str, str]]:
        """(crank count, kind, label): state changes and faults from the telemetry, rehearsal steps."""
        out: list[tuple[int, str, str]] = []
        rec = self.rec
        if rec is not None and len(rec):
            k = rec["k"].astype(np.int64)
            st = rec["state"] & 0xF
            for i in np.flatnonzero(np.diff(st)) + 1:
                name = STATE_NAMES[st[i]] if 0 <= st[i] < len(STATE_NAMES) else str(st[i])
                out.append((int(k[i]), "state", name))
            f = rec["faults"].astype(np.int64) & 0xFFFFFFFF
            for i in np.flatnonzero(np.diff(f)) + 1:
                new = int(f[i]) & ~int(f[i - 1])
                if new:
                    out.append((int(k[i]), "fault", ", ".join(fault_names(new))))
        for step in (self.summary.get("rehearsal") or {}).get("steps", []):
            kk = step.get("crank_count_at_action")
            if kk is not None:
                out.append((int(kk), "step", f"step {step.get('index')} {step.get('kind')}"))
        return out


_EVENT_STYLE = {"state": dict(color="tab:green", ls=":"), "fault": dict(color="tab:red", ls="-"),
                "step": dict(color="tab:purple", ls="-.")}


def _by_cycle(k: np.ndarray):
    """(cycle number as in summary.json, index mask) per cycle present."""
    cyc = cycles_of(k)
    for c in np.unique(cyc):
        yield int(c) + 1, cyc == c


def _line(ax, x: np.ndarray, y: np.ndarray, **kw):
    """Plot with a break where the angle wraps at TDC (a cycle runs index to index)."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    cut = np.flatnonzero(np.diff(x) < 0) + 1
    return ax.plot(np.insert(x, cut, np.nan), np.insert(y, cut, np.nan), **kw)


def _mark_events(ax, d: RunPlotData, lo: float = 0.0, hi: float = 360.0) -> None:
    """A line per event, one label per angle (events within 0.5 deg share it: steps at a cycle's start)."""
    seen = set()
    labels: dict[float, list[tuple[str, str]]] = {}
    for k, kind, label in d.events():
        a = float(d.angle(k))
        if not lo <= a <= hi:
            continue
        ax.axvline(a, lw=1, alpha=0.8, label=kind if kind not in seen else None, **_EVENT_STYLE[kind])
        seen.add(kind)
        key = next((x for x in labels if abs(x - a) < 0.5), a)
        if label not in [t for t, _ in labels.setdefault(key, [])]:
            labels[key].append((label, kind))
    for a, items in labels.items():
        ax.annotate("; ".join(t for t, _ in items), (a, 1.0), xycoords=("data", "axes fraction"), rotation=90,
                    fontsize=7, va="top", ha="right", color=_EVENT_STYLE[items[0][1]]["color"])


def _dwell(ax, d: RunPlotData) -> None:
    a0, a1 = d.dwell_deg
    ax.axvspan(a0, a1, color="0.9", zorder=0, label=f"dwell {a0:.1f}..{a1:.1f} deg (plan)")


def punch_figure(d: RunPlotData):
    """Punch around BDC, mm absolute (counts on the right axis), one line per cycle, the reference."""
    # matplotlib is heavy and only for the plots: imported here, not at the top
    import matplotlib.pyplot as plt

    rec, img = d.rec, d.img
    k = rec["k"].astype(np.int64)
    a0, a1 = d.dwell_deg
    lo, hi = a0 - 12.0, a1 + 12.0
    fig, ax = plt.subplots(figsize=(10, 5))
    ang = d.angle(k)
    for c, m in _by_cycle(k):
        m = m & (ang >= lo) & (ang <= hi)
        if m.any():
            order = np.argsort(ang[m], kind="stable")
            ax.plot(ang[m][order], d.mm(rec["y"][m][order]), lw=1, label=f"y(k), cycle {c}")
    kr = np.arange(d.n)
    ar = d.angle(kr)
    sel = (ar >= lo) & (ar <= hi)
    order = np.argsort(ar[sel])
    ax.plot(ar[sel][order], d.mm(np.array(img.ref)[kr[sel]][order]), "k--", lw=1.5, label="r(k) reference (plan)")
    _dwell(ax, d)
    _mark_events(ax, d, lo, hi)
    ax.set_xlim(lo, hi)
    ax.set_xlabel("crank angle (deg from TDC)")
    ax.set_ylabel("punch y (mm)")
    sec = ax.secondary_yaxis("right", functions=(d.counts, d.mm))
    sec.set_ylabel(f"linear-encoder counts ({d.mm_per_count:g} mm, zero at the encoder index)")
    ax.set_title(d.title("punch around BDC", PAPER_FIGURE.get(d.controller, "Figs. 18-19")))
    ax.legend(fontsize=8, loc="lower left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def tracking_figure(d: RunPlotData):
    """e(k) = r - y over the crank angle, one line per cycle, counts (mm on the right axis)."""
    # matplotlib is heavy and only for the plots: imported here, not at the top
    import matplotlib.pyplot as plt

    rec = d.rec
    k = rec["k"].astype(np.int64)
    fig, ax = plt.subplots(figsize=(10, 4.5))
    ang = d.angle(k)
    for c, m in _by_cycle(k):
        _line(ax, ang[m], rec["e"][m], lw=0.8, label=f"cycle {c}")
    _dwell(ax, d)
    w0, w1 = d.plan.profile.window_deg.start, d.plan.profile.window_deg.end
    ax.axvline(w0, color="0.5", lw=0.8, ls="--", label=f"working window {w0:g}..{w1:g} deg")
    ax.axvline(w1, color="0.5", lw=0.8, ls="--")
    _mark_events(ax, d)
    ax.set_xlim(0, 360)
    ax.set_xlabel("crank angle (deg from TDC)")
    ax.set_ylabel("e(k) = r(k) - y(k) (linear-encoder counts)")
    mpc = d.mm_per_count
    sec = ax.secondary_yaxis("right", functions=(lambda c: c * mpc, lambda mm: mm / mpc))
    sec.set_ylabel("e(k) (mm)")
    ax.set_title(d.title("tracking error", PAPER_FIGURE.get(d.controller, "Figs. 18-19")))
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def servo_figure(d: RunPlotData):
    """Servo torque (% rated, rated and 300 % lines, the plan's predicted torque) and speed over the crank
    angle, one line per cycle (paper Fig. 20)."""
    # matplotlib is heavy and only for the plots: imported here, not at the top
    import matplotlib.pyplot as plt

    tr = d.trace
    k = tr["k"].astype(np.int64)
    ang = d.angle(k)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
    for c, m in _by_cycle(k):
        _line(a1, ang[m], tr["servo_torque_nm"][m] / d.rated * 100.0, lw=0.8, label=f"cycle {c}")
        _line(a2, ang[m], tr["servo_rpm"][m], lw=0.8, label=f"cycle {c}")
    p = d.plan
    # the plan's kineto-static prediction at the run's speed, per crank pulse from TDC
    a1.plot(p.pulse_deg, np.asarray(p.torque_pulse_nm) / d.rated * 100.0, "k--", lw=1.2, label="plan (predicted)")
    for level, style, label in ((100.0, dict(color="tab:orange", ls="-."), "rated"),
                                (300.0, dict(color="tab:red", ls="--"), "300 % rated")):
        a1.axhline(level, lw=1, label=f"{label} ({level * d.rated / 100:.1f} N*m)", **style)
        a1.axhline(-level, lw=1, **style)
    for ax in (a1, a2):
        _dwell(ax, d)
    _mark_events(a1, d)
    a1.set_ylabel(f"servo torque (% of rated {d.rated:g} N*m)")
    a1.legend(fontsize=7, loc="upper left", ncol=2)
    a1.grid(alpha=0.3)
    a2.set_ylabel("servo speed (r/min)")
    a2.set_xlabel("crank angle (deg from TDC)")
    a2.set_xlim(0, 360)
    a2.legend(fontsize=7, loc="upper left")
    a2.grid(alpha=0.3)
    fig.suptitle(d.title("servomotor torque and speed", "Fig. 20"))
    fig.tight_layout()
    return fig


def write_plots(run_dir: Path, plan) -> list[Path]:
    """punch_bdc.png, tracking_error.png (telemetry), servo_torque_speed.png (truth trace): those with data."""
    # matplotlib is heavy and only for the plots: imported here, not at the top
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = RunPlotData.load(run_dir, plan)
    if d is None:
        return []
    jobs = []
    if d.rec is not None and len(d.rec):
        jobs += [("punch_bdc.png", punch_figure), ("tracking_error.png", tracking_figure)]
    if d.trace is not None and len(d.trace.get("pulse", [])):
        jobs.append(("servo_torque_speed.png", servo_figure))
    paths = []
    for name, make in jobs:
        fig = make(d)
        paths.append(run_dir / name)
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths
