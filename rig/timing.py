"""`press timing` (`make timing`): real-time timing of the loop over a sweep of crank speeds.

Steps, in the order ``run_timing`` runs them:

1. Conditions: CPUs, load average, kernel, Python, the bus (loopback hub,
   the hub emulating a wire at ``--wire-bitrate``, or ``-i/-c``), and the
   process set-up asked of the nodes (rig/rtsetup.py: garbage collector
   frozen and disabled in the loop, timer slack, CPU affinity, optionally
   SCHED_FIFO); each node records what it actually got.
2. Per crank speed (default 10, 20, 30, 40, 60 r/min; the interrupt period
   is ``60 / (rpm * 10,000)`` s, 300 µs at 20 r/min): one ``press run
   --mode realtime`` of ``--cycles`` revolutions, the firmware and the plant
   as separate processes (rig/run.py), without the rig's own bus recorder
   unless ``--record`` (it would be one more receiver of every frame).  The
   motion is ``--profile``, by default config/profiles/timing.yaml, which
   the planner accepts at every speed of the default sweep (sheet_forging's
   BDC dwell is refused above 30-35 r/min): a speed measures whether the
   loop keeps up, not whether that one motion can be planned there.
3. Per tick, from the nodes' ``timing.npz`` and telemetry:
   * firmware latency: the sensor frame's receive stamp (the transport's:
     the hub's, or the end of the frame on the emulated wire) to the
     command's send;
   * ISR execution time;
   * sensor inter-arrival jitter: |difference of consecutive receive stamps
     - the nominal period| (includes the flywheel's speed variation, <= 1 %);
   * the plant's command lateness: when the command answering a pulse was
     handled, relative to the next pulse's due time (> 0 is a deadline
     miss; a pulse never answered counts as a miss);
   * frame response times as the analysis defines them: SensorFrame from
     the pulse's due time to its receive stamp at the firmware; ServoCommand
     from its send to its receive stamp at the plant; the loop chain from the
     pulse to the command's receive stamp;
   * misses as counts and rates: the plant's missed pulses (its own counter)
     and the firmware's late ticks (its deadline monitor);
   * bus load: frames per second on the hub x worst-case frame length
     against the bit rate (and, with wire emulation, the wire's busy share),
     beside the analysis' utilisation;
   * dwell accuracy per cycle (rig/analysis.py).
4. The C port's budget on the target: the golden scenario on the Cortex-M4
   build under QEMU (firmware/pil.py: instructions per ISR call, median and
   worst), as time on a 168 MHz Cortex-M4 (one instruction per cycle
   assumed) and as a share of each speed's period; skipped with a note when
   arm-none-eabi-gcc or qemu-system-arm is missing (``make pil``).
   ``--impl c`` runs the sweep itself with the C ISR in the firmware node.
5. Beside the measured response times: ``press busload``'s analysis
   (bus/busload.py) at the same speed and bit rate, with the measured worst
   ISR time as the loop chain's ISR time.
6. Two verdicts per speed (``verdicts``), reported apart: *timing* (no
   unattributed miss: every missed pulse of the plant inside a host stall,
   and the plant ran at least ``FULL_RUN_SHARE`` of its pulses) and
   *control* (the run completed with no fault, every cycle's dwell within
   ``DWELL_HELD_COUNTS``); the highest speed of each per bus, beside the
   older "zero misses at all" one.
7. Write ``runs/<name>/timing.json`` (everything, for tooling),
   ``timing.txt`` (a table per speed: median, p99, p99.9, max; misses as a
   count and a rate; the response-time comparison; the verdicts and the
   highest speeds) and histograms ``hist_*.png``.

No timed assertion anywhere: this is a measurement, and the report says
under which load it was taken.
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bus.busload import BusloadError, analyse_database, frame_bits
from bus.dbc import load_database
from bus.transport import interface_name
from core.cliargs import existing_file, number
from core.config import CONFIG_DIR, DEFAULT_MACHINE, load_machine, load_profile
from core.schema import ConfigError
from firmware import pil
from firmware.summary import FirmwareSummary
from planner.errors import RevisionError
from plant.summary import PlantSummary

from .analysis import load_telemetry
from .hostlat import Probe, attribution, ensure_cyclictest, stall_summary, write_json
from .run import DEFAULT_CONTROLLER, RunSpec, check_bus, cycles_arg, execute, seed_arg
from .session import affinity_plan, resolve_fifo

DEFAULT_RPMS = (10.0, 20.0, 30.0, 40.0, 60.0)
TIMING_PROFILE = CONFIG_DIR / "profiles" / "timing.yaml"   # plans at 10-60 r/min
DWELL_HELD_COUNTS = 1           # control verdict: every cycle's dwell within +-1 count
FULL_RUN_SHARE = 0.99           # timing verdict: the plant ran at least this share of its pulses
FIGURES = (
    ("latency", "firmware latency, sensor rx -> command sent", "us"),
    ("isr", "firmware ISR execution time", "us"),
    ("jitter", "sensor inter-arrival |jitter|", "us"),
    ("lateness", "plant command lateness vs next pulse (>0 miss)", "us"),
    ("round_trip", "plant pulse sent -> command handled", "us"),
)


@dataclass
class TimingSpec:
    name: str | None = None
    runs_dir: Path = Path("runs")
    rpms: tuple[float, ...] = DEFAULT_RPMS
    cycles: float = 10.0
    wire_bitrate: int | None = None       # hub emulates the wire at this bit rate
    bus_args: list[str] = field(default_factory=list)   # -i/-c/... instead of the default buses
    buses: tuple[str, ...] = ("press_ipc", "hub")       # without -i/-c: each speed on each of these
    hostlat: bool = True                  # cyclictest beside every run (rig/hostlat.py)
    hostlat_interval_us: int = 200
    stall_us: float | None = None         # host-stall threshold (default: half the period)
    fw_spin: bool = True                  # the firmware polls for the expected frame (press firmware --rt-spin)
    gc: str = "freeze"
    timer_slack_ns: int | None = 1
    affinity: str = "auto"                # none | auto | "firmware=1,plant=0,hub=0"
    fifo: int | None = None
    record: bool = False
    client: str = "socketcand"            # the nodes' python-can interface on the hub (or press_socketcand)
    plots: bool = True
    profile: Path = TIMING_PROFILE
    machine: Path = DEFAULT_MACHINE
    controller: Path = DEFAULT_CONTROLLER
    seed: int | None = None
    analysis_bitrate: int = 1_000_000
    impl: str = "python"                  # the firmware node's ISR: python or c
    target: bool = True                   # measure the C ISR on the Cortex-M4 build (QEMU)


# -- step 1: conditions ----------------------------------------------------------

def _node_args(spec: TimingSpec, who: str, plan: dict[str, str]) -> list[str]:
    a = ["--rt-gc", spec.gc]
    if who == "firmware" and spec.fw_spin:
        a += ["--rt-spin"]
    if spec.timer_slack_ns is not None:
        a += ["--rt-timer-slack-ns", str(spec.timer_slack_ns)]
    if who in plan:
        a += ["--rt-cpus", plan[who]]
    if spec.fifo:
        a += ["--rt-fifo", str(spec.fifo)]
    return a


def conditions() -> dict:
    try:
        la = os.getloadavg()
    except OSError:
        la = None
    return {"time": time.strftime("%Y-%m-%d %H:%M:%S"), "loadavg": la, "cpus": os.cpu_count(),
            "affinity_available": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "kernel": platform.release(), "python": platform.python_version()}


# -- step 3: per-tick figures ----------------------------------------------------

def stats(a: np.ndarray) -> dict | None:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    if len(a) == 0:
        return None
    p = np.percentile(a, [50, 99, 99.9])
    return {"n": int(len(a)), "median": float(p[0]), "p99": float(p[1]), "p999": float(p[2]), "max": float(a.max())}


def _load(p: Path) -> dict | None:
    if not p.exists():
        return None
    with np.load(p) as z:
        return {k: z[k] for k in z.files}


def tick_figures(run_dir: Path, period_us: float) -> tuple[dict[str, np.ndarray], dict]:
    """Per-tick arrays (µs) and joined facts of one run (step 3)."""
    fw = _load(run_dir / "firmware" / "timing.npz")
    pl = _load(run_dir / "plant" / "timing.npz")
    out: dict[str, np.ndarray] = {}
    facts: dict = {}
    if fw is not None and len(fw["rx_s"]):
        out["latency"] = (fw["tx_s"] - fw["rx_s"]) * 1e6
        out["isr"] = fw["isr_ns"] / 1e3
        out["jitter"] = np.abs(np.diff(fw["rx_s"]) * 1e6 - period_us)
        facts["firmware_ticks"] = int(len(fw["rx_s"]))
        facts["stamp_fallbacks"] = int(fw["stamp_fallbacks"])
    if pl is not None and len(pl["k"]):
        nxt = np.append(pl["due_s"][1:], np.nan)
        late = (pl["cmd_s"] - nxt) * 1e6
        late = late[:-1]                                   # the last pulse has no next one
        answered = np.isfinite(late)
        out["lateness"] = late[answered]
        out["round_trip"] = ((pl["cmd_s"] - pl["sent_s"]) * 1e6)[np.isfinite(pl["cmd_s"])]
        facts["plant_pulses"] = int(len(late))
        facts["plant_unanswered"] = int((~answered).sum())
        facts["plant_late_by_timing"] = int((late[answered] > 0).sum()) + int((~answered).sum())
        facts["plant_send_lag"] = stats((pl["sent_s"] - pl["due_s"]) * 1e6)
        off = float(pl["wall_minus_clock"])
        # response times on the wall clock (same machine: the stamps are comparable)
        cmd_r = (pl["cmd_stamp_s"] - (pl["due_s"] + off)) * 1e6
        facts["_chain"] = cmd_r[np.isfinite(cmd_r)]
        if fw is not None and len(fw["rx_s"]):
            n = min(len(fw["rx_s"]), len(pl["k"]))
            rec = _telemetry_k(run_dir)
            aligned = rec is not None and len(rec) >= n and np.array_equal(rec[:n], pl["k"][:n])
            facts["joined_ticks"] = n if aligned else 0
            if aligned:
                facts["_sensor_r"] = (fw["rx_s"][:n] - (pl["due_s"][:n] + off)) * 1e6
                # the command of tick i, sent at fw tx_s[i], received at the plant (its stamp)
                cr = (pl["cmd_stamp_s"][:n] - fw["tx_s"][:n]) * 1e6
                facts["_command_r"] = cr[np.isfinite(cr)]
    return out, facts


def _telemetry_k(run_dir: Path) -> np.ndarray | None:

    rec = load_telemetry(run_dir / "firmware")
    return None if rec is None else rec["k"].astype(np.int64)


# -- step 4: the analysis beside the measurement ------------------------------------

def analysis_rows(rpm: float, bitrate: int, ppr: int, isr_us: float) -> dict:

    try:
        a = analyse_database(load_database(), bitrate=bitrate, crank_speed_rpm=rpm, pulses_per_rev=ppr,
                             isr_us=min(max(isr_us, 0.0), 1e6))
    except BusloadError as exc:
        return {"error": str(exc)}
    us = (lambda x: None if x is None else float(x) * 1e6)
    loop = {f.spec.name: {"R_us": us(f.response_s), "deadline_us": us(f.spec.deadline_s), "C_us": us(f.c_s)}
            for f in a.loop_frames}
    return {"bitrate": bitrate, "utilisation": a.utilisation, "loop_ok": a.loop_ok, "frames": loop,
            "chain_us": us(a.loop_chain_s), "isr_us": isr_us}


def measured_bus_load(run_dir: Path, bitrate: int, span_s: float) -> dict | None:

    hub = _read_json(run_dir / "hub.json")
    if not hub or not span_s:
        return None
    # every loop and status frame of the DBC is 8 bytes or less; take the worst case of 8 (standard ids)
    fps = hub["frames_in"] / span_s
    out = {"frames_per_s": fps, "utilisation_worst_case": fps * frame_bits(8) / bitrate}
    wires = (hub.get("wire") or {}).values()
    for w in wires:
        out["wire_utilisation"] = w.get("utilisation")
        out["wire_response"] = w.get("response")
        out["wire_lag"] = w.get("lag")
    return out


def _read_json(p: Path) -> dict | None:
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def target_budget(rpms, ppr: int) -> dict:
    """The C ISR's instructions per call on the Cortex-M4 build (QEMU) and
    their share of each speed's period at 168 MHz (firmware/pil.py)."""
    missing = pil.missing_tools()
    if missing:
        return {"skipped": f"{', '.join(missing)} missing (make pil installs them)"}
    t = pil.measure_target()
    return {"insns": t, "worst": pil.budget(t["max"], rpms, ppr), "median": pil.budget(t["median"], rpms, ppr)}


def format_budget(b: dict, rpms) -> list[str]:
    if "skipped" in b:
        return [f"C ISR on a 168 MHz Cortex-M4: not measured ({b['skipped']})"]
    t, w, m = b["insns"], b["worst"], b["median"]
    rows = [f"C ISR on a 168 MHz Cortex-M4 (qemu mps2-an386 -icount, golden scenario, {t['calls']} calls, "
            f"{'bit-exact' if t['bit_exact'] else 'NOT bit-exact'}; 1 instruction/cycle assumed): "
            f"median {t['median']:.0f} instructions = {m['us_at_168MHz']:.2f} us, worst {t['max']:.0f} = "
            f"{w['us_at_168MHz']:.2f} us (target <= {pil.BUDGET_INSNS} instructions)",
            f"{'r/min':>6} {'period us':>9} {'median share':>12} {'worst share':>11}"]
    for rpm in rpms:
        rows.append(f"{rpm:>6g} {w[f'period_us_{rpm:g}rpm']:>9.1f} {100 * m[f'share_{rpm:g}rpm']:>11.2f}% "
                    f"{100 * w[f'share_{rpm:g}rpm']:>10.2f}%")
    return rows


# -- the sweep ------------------------------------------------------------------

def _bus_list(spec: TimingSpec) -> list[tuple[str, list[str] | None]]:
    """(label, node bus args) per bus of the sweep; None: the rig starts a hub."""
    if spec.bus_args:
        return [(" ".join(spec.bus_args), list(spec.bus_args))]
    out = []
    for b in spec.buses:
        if b == "hub":
            out.append(("hub", None))
        elif b == "press_ipc":
            out.append(("press_ipc", ["-i", "press_ipc", "-c", f"timing-{os.getpid()}"]))
        else:
            raise ConfigError("--buses", "", f"{b!r}: allowed press_ipc, hub (or -i/-c for any python-can bus)")
    return out


def run_timing(spec: TimingSpec, log=print) -> tuple[Path, dict]:
    root = spec.runs_dir / (spec.name or time.strftime("timing-%Y%m%d-%H%M%S"))
    if root.exists() and any(root.iterdir()):
        raise ConfigError("--name", "", f"timing directory {root} already exists and is not empty")
    buses = _bus_list(spec)
    ct = None
    if spec.hostlat:
        ct = ensure_cyclictest(log=log)
    root.mkdir(parents=True, exist_ok=True)
    machine = load_machine(spec.machine)
    ppr = machine.crank_encoder.pulses_per_rev
    ncpu = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    plan = affinity_plan(spec.affinity, ncpu)
    hub_args = _node_args(spec, "hub", plan)             # press hub takes the same set-up options
    if spec.wire_bitrate:
        hub_args += ["--bitrate", str(spec.wire_bitrate)]
    label = ", ".join(f"hub (clients: {spec.client})" if a is None else n for n, a in buses) + (
        f", wire emulation {spec.wire_bitrate:,} bit/s" if spec.wire_bitrate else "")
    probe_cpus = sorted({int(c) for v in plan.values() for c in v.split(",")}) or sorted(os.sched_getaffinity(0))
    settings = {"profile": str(spec.profile), "bus": label, "buses": [n for n, _ in buses], "cycles": spec.cycles, "rpms": list(spec.rpms),
                "gc": spec.gc, "timer_slack_ns": spec.timer_slack_ns, "affinity": spec.affinity,
                "affinity_plan": plan, "fifo": spec.fifo, "recorder": spec.record,
                "analysis_bitrate": spec.analysis_bitrate, "firmware_spin": spec.fw_spin, "impl": spec.impl,
                "hostlat": {"probe": "cyclictest" if ct else None, "interval_us": spec.hostlat_interval_us,
                            "cpus": probe_cpus, "threshold_us": spec.stall_us or "half the period"},
                "latency_from": "the transport's receive stamp of the sensor frame (press_ipc: its pick-up)",
                "logging": "no per-frame logging in the nodes; python-can's socketcand logger at ERROR"}
    doc = {"settings": settings, "conditions_start": conditions(), "speeds": [],
           "target_budget": target_budget(spec.rpms, ppr) if spec.target else {"skipped": "--no-target"}}
    log(f"press timing: {root} ({label}; profile {Path(spec.profile).name}; {spec.cycles:g} cycles per speed; "
        f"gc {spec.gc}, timer slack "
        f"{spec.timer_slack_ns} ns, affinity {plan or 'none'}, load {doc['conditions_start']['loadavg']})")
    for line in format_budget(doc["target_budget"], spec.rpms):
        log(line)
    arrays: dict[str, dict[str, np.ndarray]] = {}
    for rpm in spec.rpms:
        for bus_name, bus_args in buses:
            period_us = 60e6 / (rpm * ppr)
            cond = conditions()
            tag = bus_name.replace(" ", "_").replace("/", "_")[:40]
            name = f"rpm{rpm:g}" if len(buses) == 1 else f"{tag}-rpm{rpm:g}"
            rs = RunSpec(name=name, runs_dir=root, profile=spec.profile, machine=spec.machine,
                         controller=spec.controller, mode="realtime", cycles=spec.cycles, rpm=rpm, seed=spec.seed,
                         bus_args=list(bus_args or []), hub=bus_args is None, rt_setup=False, plots=False, progress=False,
                         firmware_args=_node_args(spec, "firmware", plan),
                         plant_args=_node_args(spec, "plant", plan),
                         hub_args=hub_args, record=spec.record, hub_client=spec.client, impl=spec.impl)
            if bus_args and bus_args[:2] == ["-i", "press_ipc"]:
                rs.bus_args[3] = f"timing-{os.getpid()}-{tag}-{rpm:g}"
            log(f"--- {rpm:g} r/min (period {period_us:.1f} us) on {bus_name}, load {cond['loadavg']}")
            probe = None
            if ct:
                probe = Probe(root / "hostlat" / name, probe_cpus, spec.hostlat_interval_us, spec.fifo, exe=ct)
                probe.start()
            try:
                run_dir, summ = execute(rs, log=lambda s: None)
            except RevisionError as exc:
                # the profile cannot be planned at this speed (the run refuses it)
                doc.setdefault("not_plannable", []).append({"rpm": rpm, "reason": str(exc)})
                log(f"    not plannable at {rpm:g} r/min: {exc}")
                continue
            finally:
                tl = probe.stop() if probe is not None else None
            arr, facts = tick_figures(run_dir, period_us)
            arrays[f"{bus_name} {rpm:g} r/min"] = arr
            entry = _speed_entry(rpm, period_us, run_dir, summ, arr, facts, spec, ppr, cond)
            entry["bus"] = bus_name
            entry["attribution"], entry["host_stalls"] = _attribution(run_dir, tl, spec, period_us, probe)
            entry["clean_attributed"] = (entry["status"] == "completed" and entry["pulses"] > 0
                                         and entry["attribution"]["ours"] == 0)
            entry.update(verdicts(entry, spec.cycles * ppr))
            doc["speeds"].append(entry)
            log(format_speed(entry))
    doc.update(highest_speeds(doc["speeds"], [n for n, _ in buses]))
    doc["conditions_end"] = conditions()
    (root / "timing.json").write_text(json.dumps(doc, indent=2, default=_jd) + "\n")
    text = format_report(doc)
    (root / "timing.txt").write_text(text + "\n")
    if spec.plots:
        try:
            doc["plots"] = [str(p) for p in write_histograms(root, arrays)]
        except Exception as exc:  # plots must never cost the report
            doc["plot_error"] = f"{type(exc).__name__}: {exc}"
        (root / "timing.json").write_text(json.dumps(doc, indent=2, default=_jd) + "\n")
    log("")
    log(format_summary(doc))
    return root, doc


def verdicts(entry: dict, expected_pulses: float) -> dict:
    """The two verdicts of one speed (module step 6), each with its reason.

    ``timing_ok``: the plant ran (at least ``FULL_RUN_SHARE`` of
    ``expected_pulses``; a run the clutch-brake stopped early did not) and
    no missed pulse of it falls outside a host stall (``attribution.ours``
    0; without the probe every miss counts as ours).  ``control_ok``: the
    run completed with no fault and every cycle's dwell error is at most
    ``DWELL_HELD_COUNTS``.  A control fault does not hide the timing verdict
    and a host stall does not excuse a control fault."""
    pulses = entry.get("pulses") or 0
    at = entry.get("attribution") or {}
    missed = (entry.get("misses") or {}).get("plant_missed")
    ours = at.get("ours") if at.get("ours") is not None else missed
    if pulses < FULL_RUN_SHARE * expected_pulses:
        t_ok, t_why = False, f"ran {pulses} of {expected_pulses:.0f} pulses"
    elif ours is None:
        t_ok, t_why = False, "no miss count"
    elif ours:
        t_ok, t_why = False, f"{ours} missed pulses not in a host stall"
    else:
        t_ok, t_why = True, f"{missed or 0} missed pulses, all in host stalls" if missed else "no miss"
    dwell = entry.get("dwell_max_abs_error_counts") or []
    if entry.get("status") != "completed":
        c_ok, c_why = False, f"{entry.get('status')}: {entry.get('reason') or entry.get('faults') or ''}".rstrip(": ")
    elif not dwell:
        c_ok, c_why = False, "no complete dwell"
    elif max(dwell) > DWELL_HELD_COUNTS:
        c_ok, c_why = False, f"dwell {max(dwell)} counts (allowed {DWELL_HELD_COUNTS})"
    else:
        c_ok, c_why = True, f"dwell max {max(dwell)} count{'s' if max(dwell) != 1 else ''}, no fault"
    return {"timing_ok": t_ok, "timing_reason": t_why, "control_ok": c_ok, "control_reason": c_why}


def highest_speeds(speeds: list[dict], buses: list[str]) -> dict:
    """Per bus: the highest speed with zero misses at all (``clean``), with
    no miss outside a host stall and a completed run (``clean_attributed``),
    with the timing verdict, and with the control verdict (``verdicts``)."""
    out: dict[str, dict] = {"highest_clean_rpm": {}, "highest_clean_rpm_attributed": {}, "highest_timing_rpm": {},
                            "highest_control_rpm": {}}
    keys = (("highest_clean_rpm", "clean"), ("highest_clean_rpm_attributed", "clean_attributed"),
            ("highest_timing_rpm", "timing_ok"), ("highest_control_rpm", "control_ok"))
    for b in buses:
        es = [e for e in speeds if e.get("bus") == b]
        for doc_key, key in keys:
            ok = [e["rpm"] for e in es if e.get(key)]
            out[doc_key][b] = max(ok) if ok else None
    return out


def miss_windows(run_dir: Path, period_us: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The plant's missed pulses (trace ``command`` none, published rows) as
    (index, window start, window end) on CLOCK_MONOTONIC: from the pulse's due
    time to the next pulse's, the time its command had to come back in."""
    pl = _load(run_dir / "plant" / "timing.npz")
    tr = _load(run_dir / "plant" / "trace.npz")
    if pl is None or tr is None or not len(pl["k"]):
        return np.zeros(0, int), np.zeros(0), np.zeros(0)
    due = pl["due_s"]
    n = min(len(due), len(tr["command"]))
    cmd = tr["command"][:n]
    nxt = np.append(due[1:n], due[n - 1] + period_us * 1e-6) if n else due[:0]
    idx = np.flatnonzero(cmd == 0)
    return idx, due[idx], nxt[idx]


def _attribution(run_dir: Path, tl, spec: TimingSpec, period_us: float, probe) -> tuple[dict, dict | None]:
    thr = spec.stall_us if spec.stall_us is not None else 0.5 * period_us
    idx, t0, t1 = miss_windows(run_dir, period_us)
    covered = (probe.start_s, probe.stopped_s) if probe is not None and probe.start_s else None
    a = attribution(t0, t1, tl, thr, covered=covered)
    host = a.pop("per_miss_host", None)
    pl = _load(run_dir / "plant" / "timing.npz")
    t_ref = float(pl["due_s"][0]) if pl is not None and len(pl["due_s"]) else (tl.start_s if tl is not None else 0.0)
    a["per_miss"] = [{"pulse": int(i), "at_s": round(float(s - t_ref), 6), "host_stall": bool(h)}
                     for i, s, h in zip(idx[:500], t0[:500], host[:500] if host is not None else [False] * len(idx))]
    a["per_miss_truncated"] = max(0, len(idx) - 500)
    stalls = stall_summary(tl, thr, t_ref) if tl is not None and len(tl) else None
    write_json(run_dir / "hostlat.json", {"attribution": a, "stalls": stalls})
    return a, stalls


def _jd(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


def _speed_entry(rpm, period_us, run_dir, summ, arr, facts, spec, ppr, cond) -> dict:
    fw = summ.get("firmware") or {}
    pl = summ.get("plant") or {}
    ticks = fw.get("ticks") or facts.get("firmware_ticks") or 0
    pulses = pl.get("pulses") or facts.get("plant_pulses") or 0
    fw_late = fw.get("deadline_misses")
    pl_missed = pl.get("missed_deadlines")
    figs = {k: stats(v) for k, v in arr.items()}
    isr_max = (figs.get("isr") or {}).get("max", 0.0)
    analysis = analysis_rows(rpm, spec.analysis_bitrate, ppr, isr_max)
    lat_med = (figs.get("latency") or {}).get("median")
    if lat_med is not None and "chain_us" in analysis:   # the chain with the typical controller time instead
        analysis["chain_typical_us"] = analysis_rows(rpm, spec.analysis_bitrate, ppr, lat_med).get("chain_us")
        analysis["typical_controller_us"] = lat_med
    span = pulses * period_us / 1e6
    response = {"SensorFrame": stats(facts.get("_sensor_r", [])), "ServoCommand": stats(facts.get("_command_r", [])),
                "loop chain": stats(facts.get("_chain", []))}
    dwell = [d["max_abs_error_counts"] for d in summ.get("dwell", [])]
    truth = [d["max_abs_error_counts"] for d in summ.get("dwell_truth", [])]
    fw_sum = FirmwareSummary.load(run_dir / "firmware" / "summary.json")
    pl_sum = PlantSummary.load(run_dir / "plant" / "summary.json")
    setups = {who: s.meta.get("timing_setup") if s is not None else None
              for who, s in (("firmware", fw_sum), ("plant", pl_sum))}
    cb = (pl_sum.clutch_brake if pl_sum is not None else None) or {}
    stopped = cb.get("state") == "stopped"
    clean = (summ.get("status") == "completed" and fw_late == 0 and pl_missed == 0 and pulses > 0 and not stopped)
    return {
        "rpm": rpm, "period_us": period_us, "run_dir": str(run_dir), "status": summ.get("status"),
        "reason": summ.get("reason"), "conditions": cond, "ticks": ticks, "pulses": pulses,
        "figures": figs,
        "misses": {"plant_missed": pl_missed, "plant_missed_rate": (pl_missed / pulses) if pulses and pl_missed
                   is not None else None, "firmware_late": fw_late,
                   "firmware_late_rate": (fw_late / ticks) if ticks and fw_late is not None else None,
                   "plant_late_by_timing": facts.get("plant_late_by_timing"),
                   "plant_missed_while_catching_up": pl_sum.missed_while_catching_up if pl_sum is not None else None,
                   "plant_commands_late": (pl.get("commands") or {}).get("late")},
        "plant_send_lag": facts.get("plant_send_lag"), "joined_ticks": facts.get("joined_ticks"),
        "stamp_fallbacks": facts.get("stamp_fallbacks"),
        "faults": (fw.get("faults") or {}).get("active") if isinstance(fw.get("faults"), dict) else fw.get("faults"),
        "state": fw.get("state"),
        "response_measured": response, "analysis": analysis,
        "bus_load": measured_bus_load(run_dir, spec.wire_bitrate or spec.analysis_bitrate, span),
        "dwell_max_abs_error_counts": dwell, "dwell_truth_max_abs_error_counts": truth,
        "timing_setup": setups, "clean": clean,
        # the loop fell so far behind that the amplifier's watchdog (or the
        # controller) stopped the press: the run ended early, the crank braked
        "crank_stopped": {k: cb.get(k) for k in ("requests", "stopped_pulse", "stopping_angle_deg",
                                                 "stopping_time_ms")} if stopped else None,
    }


# -- step 5: the report ---------------------------------------------------------------

def _f(x, nd=1) -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and not math.isfinite(x):
        return "inf"
    return f"{x:,.{nd}f}"


def _yn(v) -> str:
    return "-" if v is None else ("yes" if v else "no")


def _rate(r) -> str:
    return "-" if r is None else f"{100 * r:.3f} %"


def format_speed(e: dict) -> str:
    lines = [f"{e.get('bus', '')} {e['rpm']:g} r/min, period {e['period_us']:.1f} us: {e['pulses']} pulses, {e['ticks']} ticks, "
             f"status {e['status']}, state {e['state']}, faults {e['faults'] or 'none'}; "
             f"load {tuple(round(x, 2) for x in (e['conditions']['loadavg'] or ()))}"]
    hdr = f"  {'figure':<48} {'median':>9} {'p99':>9} {'p99.9':>9} {'max':>10} {'n':>7}"
    lines += [hdr, "  " + "-" * (len(hdr) - 2)]
    for key, label, unit in FIGURES:
        s = e["figures"].get(key)
        if s:
            lines.append(f"  {label + ' (' + unit + ')':<48} {_f(s['median']):>9} {_f(s['p99']):>9} "
                         f"{_f(s['p999']):>9} {_f(s['max']):>10} {s['n']:>7}")
    m = e["misses"]
    lines.append(f"  misses: plant missed pulses {m['plant_missed']} ({_rate(m['plant_missed_rate'])}), firmware "
                 f"late ticks {m['firmware_late']} ({_rate(m['firmware_late_rate'])}); of the plant's, sent late by "
                 f"the press itself (catching up) {m['plant_missed_while_catching_up']}; commands late "
                 f"{m['plant_commands_late']}; pulses whose command came after the next pulse's due time (not its "
                 f"actual send) {m['plant_late_by_timing']}")
    cs = e.get("crank_stopped")
    if cs:
        lines.append(f"  ended early: the clutch-brake stopped the crank after {e['pulses']} pulses (asked by "
                     f"{', '.join(cs.get('requests') or {})}; {_f(cs.get('stopping_angle_deg'), 2)} deg, "
                     f"{_f(cs.get('stopping_time_ms'))} ms): the loop fell behind the amplifier's watchdog")
    at = e.get("attribution")
    if at:
        hs = e.get("host_stalls") or {}
        lines.append(f"  attribution (threshold {_f(at.get('threshold_us'))} us): {at['misses']} missed pulses, "
                     f"{at.get('host_stall', '-')} during a host stall, {at.get('ours')} ours; host: "
                     f"{hs.get('windows', '-')} stall windows, {_f(hs.get('stalled_s', 0) * 1e3)} ms stalled of "
                     f"{_f(hs.get('span_s'))} s, probe latency median {_f((hs.get('latency_us') or {}).get('median'))} "
                     f"max {_f((hs.get('latency_us') or {}).get('max'), 0)} us; longest "
                     f"{', '.join(str(w['ms']) + ' ms at ' + str(w['at_s']) + ' s' for w in (hs.get('longest') or [])[:5])}")
    lag = e.get("plant_send_lag")
    if lag:
        lines.append(f"  plant: pulse due -> SensorFrame sent (us): median {_f(lag['median'])}, p99 {_f(lag['p99'])}, "
                     f"max {_f(lag['max'])}")
    bl, an = e.get("bus_load") or {}, e.get("analysis") or {}
    load = f"  bus load: {_f(bl.get('frames_per_s'), 0)} frames/s = {_f(100 * bl['utilisation_worst_case'])} % " \
           f"of {an.get('bitrate', 0):,} bit/s at worst-case length" if bl else "  bus load: -"
    if bl.get("wire_utilisation") is not None:
        load += f"; emulated wire busy {_f(100 * bl['wire_utilisation'])} %"
    if "utilisation" in an:
        load += f"; analysis {_f(100 * an['utilisation'])} %"
    lines.append(load)
    d, t = e["dwell_max_abs_error_counts"], e["dwell_truth_max_abs_error_counts"]
    lines.append(f"  dwell accuracy (max |r - y| per cycle, counts of 0.02 mm): controller "
                 f"{d if len(d) <= 10 else str(d[:10])[:-1] + ', ...]'}; true punch max "
                 f"{_f(max(t), 2) if t else '-'}")
    lines.append(f"  response times (us)           {'measured median':>15} {'p99.9':>9} {'max':>10}   "
                 f"{'analysis R':>10} {'deadline':>9}")
    frames = an.get("frames") or {}
    wresp = (bl.get("wire_response") or {})
    db = load_database()
    ids = {n: f"0x{db.get_message_by_name(n).frame_id:03X}" for n in ("SensorFrame", "ServoCommand")}
    for name in ("SensorFrame", "ServoCommand", "loop chain"):
        s = e["response_measured"].get(name)
        if name == "loop chain":
            r, dl = an.get("chain_us"), e["period_us"]
        else:
            r, dl = (frames.get(name) or {}).get("R_us"), (frames.get(name) or {}).get("deadline_us")
        lines.append(f"    {name:<27} {_f((s or {}).get('median')):>15} {_f((s or {}).get('p999')):>9} "
                     f"{_f((s or {}).get('max')):>10}   {_f(r):>10} {_f(dl):>9}")
        w = wresp.get(ids.get(name, ""))
        if w and w.get("n"):
            lines.append(f"      on the emulated wire      {_f(w['median_us']):>15} {_f(w['p999_us']):>9} "
                         f"{_f(w['max_us']):>10}   (release at the hub -> end of transmission)")
    lag = bl.get("wire_lag")
    if lag and lag.get("n"):
        lines.append(f"    wire wake-up lag (hub)      {_f(lag['median_us']):>15} {_f(lag['p999_us']):>9} "
                     f"{_f(lag['max_us']):>10}")
    if an.get("chain_typical_us") is not None:
        lines.append(f"    loop chain, analysis with the median controller latency ({_f(an['typical_controller_us'])} us) "
                     f"as the ISR time: {_f(an['chain_typical_us'])} us")
    if an.get("chain_us") is not None:
        lines.append(f"    (analysis: {an.get('bitrate', 0):,} bit/s, worst-case stuffing, ISR {an['isr_us']:.1f} us "
                     f"= the measured max; measured: pulse due -> firmware rx stamp, firmware send -> plant rx "
                     f"stamp, pulse due -> plant rx stamp)")
    return "\n".join(lines)


def format_summary(doc: dict) -> str:
    s = doc["settings"]
    rows = [f"bus {s['bus']}; {s['cycles']:g} cycles per speed; gc {s['gc']}, timer slack {s['timer_slack_ns']} ns, "
            f"affinity {s['affinity_plan'] or 'none'}, SCHED_FIFO {s['fifo'] or 'off'}, recorder "
            f"{'on' if s['recorder'] else 'off'}, firmware ISR {s.get('impl', 'python')}",
            f"load average at start {doc['conditions_start']['loadavg']}, at end {doc['conditions_end']['loadavg']} "
            f"({doc['conditions_start']['cpus']} CPUs)",
            f"{'bus':<10} {'r/min':>6} {'period us':>9} {'plant missed':>12} {'rate':>9} {'host':>6} {'ours':>6} "
            f"{'fw late':>7} {'lat med':>8} {'lat p99':>8} {'pub p99':>8} {'dwell':>5} {'timing':>6} {'control':>7}"
            f"  status"]
    for e in doc["speeds"]:
        m = e["misses"]
        lat = e["figures"].get("latency") or {}
        pub = e.get("plant_send_lag") or {}
        d = e["dwell_max_abs_error_counts"]
        at = e.get("attribution") or {}
        host = at.get("host_stall")
        rows.append(f"{e.get('bus', '-'):<10.10} {e['rpm']:>6g} {e['period_us']:>9.1f} {_f(m['plant_missed'], 0):>12} "
                    f"{_rate(m['plant_missed_rate']):>9} {'-' if host is None else host:>6} {at.get('ours', '-'):>6} "
                    f"{_f(m['firmware_late'], 0):>7} {_f(lat.get('median')):>8} {_f(lat.get('p99')):>8} "
                    f"{_f(pub.get('p99')):>8} {max(d) if d else '-':>5} {_yn(e.get('timing_ok')):>6} "
                    f"{_yn(e.get('control_ok')):>7}  {e['status']}"
                    f"{' clean' if e['clean'] else (' clean (misses all host stalls)' if e.get('clean_attributed') else '')}")
    hc, ha = doc.get("highest_clean_rpm") or {}, doc.get("highest_clean_rpm_attributed") or {}
    ht, hk = doc.get("highest_timing_rpm") or {}, doc.get("highest_control_rpm") or {}
    if not isinstance(hc, dict):
        hc, ha = {"-": hc}, {}
    rpm = (lambda x: f"{x:g} r/min" if x is not None else "none")  # noqa: E731
    for b in hc:
        rows.append(f"{b}: highest speed with no unattributed miss (timing) {rpm(ht.get(b))}; with the control "
                    f"held (dwell +-{DWELL_HELD_COUNTS}, no fault) {rpm(hk.get(b))}; with zero misses and no fault "
                    f"{rpm(hc.get(b))}; completed with no unattributed miss {rpm(ha.get(b))}")
    for e in doc["speeds"]:
        if not (e.get("timing_ok") and e.get("control_ok")) and "timing_reason" in e:
            rows.append(f"  {e.get('bus', '-')} {e['rpm']:g} r/min: timing {_yn(e['timing_ok'])} "
                        f"({e['timing_reason']}); control {_yn(e['control_ok'])} ({e['control_reason']})")
    rows.append("(host/ours: the plant's missed pulses overlapping a cyclictest stall window, rig/hostlat.py, or not; "
                "lat: firmware latency, us; pub: plant pulse due -> SensorFrame sent, us; timing: no miss outside "
                "a host stall over the whole run; control: completed, no fault, every dwell within "
                f"+-{DWELL_HELD_COUNTS} count; profile {Path(s.get('profile', '-')).name})")
    if doc.get("target_budget") is not None:
        rows += format_budget(doc["target_budget"], s["rpms"])
    return "\n".join(rows)


def format_report(doc: dict) -> str:
    parts = ["press timing: real-time loop, firmware and plant as separate processes", "",
             format_summary(doc), ""]
    parts += [format_speed(e) + "\n" for e in doc["speeds"]]
    return "\n".join(parts)


def write_histograms(root: Path, arrays: dict[float, dict[str, np.ndarray]]) -> list[Path]:
    # matplotlib is heavy and only for the plots: imported here, not at the top
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for key, label, unit in FIGURES:
        data = {rpm: a[key] for rpm, a in arrays.items() if key in a and len(a[key])}
        if not data:
            continue
        fig, ax = plt.subplots(figsize=(9, 4.5))
        if key == "lateness":          # signed: linear, around the deadline (the rest in the end bins)
            lo = min(float(np.percentile(v, 0.1)) for v in data.values())
            hi = float(np.median([np.percentile(v, 99) for v in data.values()]))
            hi = max(hi, 0.2 * abs(lo), 1.0)
            bins = np.linspace(lo, hi, 150)
            where = f"beyond {lo:.0f} .. {hi:.0f} in the end bins"
        else:                          # positive, long tails: logarithmic
            lo = max(0.5, min(float(np.percentile(v, 0.01)) for v in data.values()))
            hi = max(float(np.max(v)) for v in data.values())
            bins = np.geomspace(lo, hi if hi > lo else lo * 2, 150)
            ax.set_xscale("log")
            where = "log scale"
        for rpm, v in data.items():
            ax.hist(np.clip(v, lo, hi), bins=bins, histtype="step", lw=1.2, label=rpm if isinstance(rpm, str) else f"{rpm:g} r/min")
        ax.set_yscale("log")
        ax.set_xlabel(f"{label} ({unit}); {where}")
        ax.set_ylabel("ticks")
        ax.set_title(label)
        if key == "lateness":
            ax.axvline(0, color="k", lw=0.8, ls="--")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        p = root / f"hist_{key}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)
    return paths


# -- command line -------------------------------------------------------------------

def _rpm_list(text: str) -> tuple[float, ...]:
    try:
        out = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ConfigError("--rpms", "", f"{text!r}: expected a list like 10,20,30") from None
    for r in out:
        if not 1.0 <= r <= 120.0:
            raise ConfigError("--rpms", "", f"{r:g} is out of range (allowed 1 .. 120 r/min)")
    return out


def register(sub) -> None:
    p = sub.add_parser("timing", help="real-time timing over a sweep of crank speeds (tables, histograms, JSON)",
                       description=__doc__.splitlines()[0])
    p.add_argument("--rpms", default=",".join(f"{r:g}" for r in DEFAULT_RPMS),
                   help="crank speeds, r/min (default: %(default)s)")
    p.add_argument("--cycles", type=cycles_arg, default=10.0, help="press cycles per speed (default 10)")
    p.add_argument("--wire-bitrate", type=number(1000, 1_000_000, "bit/s", integer=True), default=None,
                   metavar="BIT/S",
                   help="the hub emulates a CAN wire at this bit rate (press hub --bitrate)")
    # the nodes' own spelling (press firmware/plant/hub --rt-*); the old --gc/--affinity/--fifo are aliases
    g = p.add_argument_group("timing set-up of the nodes (the same options as press firmware/plant/hub)")
    g.add_argument("--rt-gc", "--gc", dest="gc", choices=("freeze", "off", "on"), default="freeze",
                   help="garbage collector in the nodes' loops (default: freeze = collect, freeze, disable)")
    g.add_argument("--rt-timer-slack-ns", "--timer-slack-ns", dest="timer_slack_ns", type=number(0, integer=True),
                   default=1, metavar="NS", help="nodes' timer slack (default 1 ns; Linux: 50000)")
    g.add_argument("--rt-cpus", "--affinity", dest="affinity", default="auto", metavar="PLAN",
                   help="CPU affinity per node: none, auto (plant and firmware on CPUs of their own where there "
                        "are enough) or e.g. firmware=1,plant=0,hub=0 (default: auto)")
    g.add_argument("--rt-fifo", "--fifo", dest="fifo", type=number(0, 99, integer=True), default=None,
                   metavar="PRIO", help="run the nodes (and cyclictest) SCHED_FIFO at PRIO (1..99); 0: normal "
                                        "scheduling (default: 80 where permitted, i.e. as root or with "
                                        "RLIMIT_RTPRIO, else 0)")
    p.add_argument("--record", action="store_true", help="also record the bus (bus.log) from the rig")
    p.add_argument("--client", choices=("socketcand", "press_socketcand"), default="socketcand",
                   help="the nodes' socketcand client on the hub: python-can's (default) or bus/socketcand.py's")
    p.add_argument("--name", default=None, help="directory under --runs-dir (default: timing-<timestamp>)")
    p.add_argument("--runs-dir", default="runs", help="parent of the timing directory (default: %(default)s)")
    p.add_argument("--seed", type=seed_arg, default=None, help="plant noise seed (default: the machine file's)")
    p.add_argument("--profile", type=existing_file, default=str(TIMING_PROFILE),
                   help="motion profile planned at each speed (default: %(default)s, which plans at 10-60 r/min; "
                        "a speed the profile cannot be planned at is reported as not plannable)")
    p.add_argument("--no-plots", action="store_true", help="skip the histograms (PNG)")
    p.add_argument("--buses", default=None,
                   help="without -i/-c: the buses each speed runs on, of press_ipc and hub (default: "
                        "press_ipc,hub; hub alone with --wire-bitrate)")
    p.add_argument("--no-hostlat", action="store_true",
                   help="no cyclictest beside the runs (no host-stall attribution)")
    p.add_argument("--stall-us", type=number(0, 1e6, "us", lo_open=True), default=None, metavar="US",
                   help="a probe wake-up at least this late is a host stall (default: half the period)")
    p.add_argument("--hostlat-interval-us", type=number(20, 100_000, "us", integer=True), default=200, metavar="US",
                   help="cyclictest interval (default 200)")
    p.add_argument("--no-fw-spin", action="store_true",
                   help="the firmware blocks in the bus between frames instead of polling for the expected one")
    p.add_argument("--impl", choices=("python", "c"), default="python",
                   help="the firmware node's ISR: Python or its C port (default %(default)s)")
    p.add_argument("--no-target", action="store_true",
                   help="skip the C ISR's Cortex-M4 budget (the QEMU run of firmware/pil.py)")
    p.add_argument("-i", "--interface", type=interface_name, default=None, metavar="INTERFACE",
                   help="python-can interface instead of the default buses (any python-can knows)")
    p.add_argument("-c", "--channel", default=None, help="python-can channel (e.g. vcan0)")
    p.add_argument("--bus-kwargs", nargs="+", default=None, metavar="KEY=VALUE",
                   help="extra bus arguments, e.g. host=127.0.0.1 port=29536")
    p.set_defaults(func=cmd_timing)


def cmd_timing(args) -> int:
    bus_args: list[str] = []
    if args.interface:
        bus_args += ["-i", args.interface]
    if args.channel:
        bus_args += ["-c", args.channel]
    if args.bus_kwargs:
        bus_args += ["--bus-kwargs", *args.bus_kwargs]
    if args.wire_bitrate and bus_args:
        raise ConfigError("--wire-bitrate", "", "wire emulation is the hub's: do not combine it with -i/-c")
    check_bus(bus_args)
    if args.buses is not None:
        buses = tuple(b.strip() for b in args.buses.split(",") if b.strip())
        for b in buses:
            if b not in ("press_ipc", "hub"):
                raise ConfigError("--buses", "", f"{b!r}: allowed press_ipc, hub (or -i/-c for any python-can bus)")
        if not buses:
            raise ConfigError("--buses", "", f"{args.buses!r}: name at least one of press_ipc, hub")
        if bus_args:
            raise ConfigError("--buses", "", "give either --buses or -i/-c")
    else:
        buses = ("hub",) if args.wire_bitrate else ("press_ipc", "hub")
    if args.wire_bitrate and "press_ipc" in buses:
        raise ConfigError("--wire-bitrate", "", "wire emulation is the hub's: use --buses hub")
    spec = TimingSpec(name=args.name, runs_dir=Path(args.runs_dir), rpms=_rpm_list(args.rpms), cycles=args.cycles,
                      wire_bitrate=args.wire_bitrate, bus_args=bus_args, gc=args.gc,
                      timer_slack_ns=args.timer_slack_ns, affinity=args.affinity, fifo=resolve_fifo(args.fifo),
                      record=args.record, plots=not args.no_plots, seed=args.seed, client=args.client,
                      buses=buses, hostlat=not args.no_hostlat, stall_us=args.stall_us,
                      hostlat_interval_us=args.hostlat_interval_us, fw_spin=not args.no_fw_spin,
                      impl=args.impl, target=not args.no_target, profile=Path(args.profile))
    affinity_plan(spec.affinity, 2)   # validate early
    load_profile(spec.profile)        # a bad profile: exit 2 before anything starts (ConfigError)
    root, doc = run_timing(spec, log=lambda s: print(s, file=sys.stderr, flush=True))
    print(f"press timing: wrote {root / 'timing.txt'}, {root / 'timing.json'}", file=sys.stderr)
    return 0 if all(e["status"] == "completed" for e in doc["speeds"]) else 1
