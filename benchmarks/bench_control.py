"""Servo effort and dwell accuracy of the controller, beside the paper's loop, in the same run.

Each case runs the in-process lockstep bench (rig/bench.py: the real
firmware and plant nodes, one seed) for ``cycles`` revolutions from crank
count 0 on a profile at a crank speed, once with the paper's loop as it ran
(config/controller_paper.yaml, the baseline: per-tick gains tuned at
20 r/min, no schedule, no smoothing, no amplifier-lag lead) and once with
the project's controller (config/controller.yaml), and reports from the
plant's truth trace (rig/control_figures.py):

  * chatter: rms of the tick-to-tick servo torque change inside the working
    window, N*m (target: falls >= 5x against the baseline);
  * pulses on the torque clamp (|T| >= 98 % of the maximum; target 0);
  * peak torque over the plan's kineto-static prediction, % of rated
    (target <= 50);
  * the dwell's max |r - y| per cycle, counts (target <= 1 in every cycle).

A baseline run that faults (the paper's loop trips following_error on some
profiles at 30 r/min) ran its window only until the fault: its case has no
chatter ratio target.  Exit status 1 when a case misses a target.

``run(quick)`` (``make bench``): the shipped profile at 10, 20 and 30 r/min
(quick: 20 r/min, 2 cycles).  ``python -m benchmarks.bench_control``
prints the per-case table; ``--family`` adds the profile family of
rig/profile_family.py (dwells 10-30 deg, depths within the blank, 10-30
r/min; members the planner refuses are listed with the failing check);
``--json FILE`` writes the cases.  Figures are simulated physics, not
timings: the load of the machine does not change them.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from core.config import CONFIG_DIR, DEFAULT_MACHINE, DEFAULT_PROFILE
from planner.errors import RevisionError
from planner.plan import plan_files
from rig.bench import BenchSpec, run_bench, setup
from rig.control_figures import torque_figures
from rig.profile_family import GRID, write_family_profile

PAPER = CONFIG_DIR / "controller_paper.yaml"
PROJECT = CONFIG_DIR / "controller.yaml"
RPMS = (10.0, 20.0, 30.0)
CHATTER_TARGET_RATIO = 5.0
PEAK_OVER_PLAN_TARGET_PCT = 50.0


def measure(profile: str | Path, rpm: float, controller: str | Path, cycles: int = 3) -> dict:
    """One bench run: servo effort and dwell accuracy (see the module docstring)."""
    plan, image, machine, _ = setup(None, str(profile), rpm)
    n = machine.crank_encoder.pulses_per_rev
    out = run_bench(BenchSpec(name="control", pulses=cycles * n, settle_pulses=None, start_k=0,
                              profile_path=str(profile), rpm=rpm, controller_path=str(controller)))
    tf = torque_figures(out.trace, image, machine, plan)
    dwell = [int(d["max_abs_error_counts"]) for d in out.dwell]
    return {
        "profile": str(profile), "rpm": rpm, "controller": Path(controller).name, "state": out.state,
        "faults": list(out.faults), "dwell_max_abs_counts": dwell,
        "peak_torque_nm": tf["peak_torque_nm"], "peak_torque_pct_rated": tf["peak_torque_pct_rated"],
        "plan_peak_torque_nm": tf["plan_peak_torque_nm"], "peak_over_plan_pct_rated": tf["peak_over_plan_pct_rated"],
        "clamp_pulses": tf["clamp_pulses"], "chatter_nm": tf["chatter_nm"],
        "targets_met": bool(out.state == "RUNNING" and not out.faults and dwell and max(dwell) <= 1
                            and tf["clamp_pulses"] == 0
                            and tf["peak_over_plan_pct_rated"] <= PEAK_OVER_PLAN_TARGET_PCT),
    }


def compare(profile: str | Path, rpm: float, cycles: int = 3) -> dict:
    """The baseline (paper's loop) and the project's controller on one case."""
    before = measure(profile, rpm, PAPER, cycles)
    after = measure(profile, rpm, PROJECT, cycles)
    ratio = before["chatter_nm"] / after["chatter_nm"] if after["chatter_nm"] else None
    # a baseline that faulted ran its window only until the fault: no ratio target
    baseline_ran = before["state"] == "RUNNING" and not before["faults"]
    return {"profile": Path(profile).stem, "rpm": rpm, "before": before, "after": after, "chatter_ratio": ratio,
            "chatter_target_met": (ratio is not None and ratio >= CHATTER_TARGET_RATIO) if baseline_ran else None}


def family_cases(cycles: int, out_dir: Path) -> list[dict]:
    rows = []
    for dwell, depth, rpm in GRID:
        path = write_family_profile(dwell, depth, out_dir)
        p = plan_files(DEFAULT_MACHINE, path, rpm=rpm)
        if not p.feasible:
            rows.append({"profile": path.stem, "rpm": rpm,
                         "refused": [c["check"] for c in p.checks if not c["ok"]]})
            continue
        rows.append(compare(path, rpm, cycles))
    return rows


def run(quick: bool = False) -> list[dict]:
    rows = []
    for rpm in ((20.0,) if quick else RPMS):
        c = compare(DEFAULT_PROFILE, rpm, cycles=2 if quick else 3)
        b, a = c["before"], c["after"]
        tag = f"control {Path(DEFAULT_PROFILE).stem} {rpm:g} r/min"
        rows.append({"benchmark": tag, "figure": "chatter: rms tick-to-tick torque change in the window",
                     "value": a["chatter_nm"], "unit": "N*m", "baseline": "paper's loop (controller_paper.yaml)",
                     "baseline_value": b["chatter_nm"], "ratio": c["chatter_ratio"],
                     "note": f"target ratio >= {CHATTER_TARGET_RATIO:g}"})
        rows.append({"benchmark": tag, "figure": "pulses on the torque clamp", "value": a["clamp_pulses"],
                     "unit": "pulses", "baseline": "paper's loop", "baseline_value": b["clamp_pulses"], "ratio": None})
        rows.append({"benchmark": tag, "figure": "peak torque over the plan's prediction", "unit": "% rated",
                     "value": a["peak_over_plan_pct_rated"], "baseline": "paper's loop",
                     "baseline_value": b["peak_over_plan_pct_rated"], "ratio": None})
        rows.append({"benchmark": tag, "figure": "dwell max |r - y|, worst cycle", "unit": "counts",
                     "value": max(a["dwell_max_abs_counts"]), "baseline": "paper's loop",
                     "baseline_value": max(b["dwell_max_abs_counts"]), "ratio": None})
    return rows


def format_cases(cases: list[dict]) -> str:
    head = ("profile", "r/min", "dwell |e| before", "dwell |e| after", "clamp before/after", "peak-plan %rated after",
            "chatter before", "chatter after", "ratio", "targets")
    lines = []
    for c in cases:
        if "refused" in c:
            lines.append((c["profile"], f"{c['rpm']:g}", "-", "-", "-", "-", "-", "-", "-",
                          "refused by the planner: " + ", ".join(c["refused"])))
            continue
        b, a = c["before"], c["after"]
        ok = a["targets_met"] and c["chatter_target_met"] is not False
        verdict = "met" if ok else "MISSED"
        if c["chatter_target_met"] is None:
            verdict += f" (baseline {b['state']} {','.join(b['faults'])}: no chatter ratio)"
        lines.append((c["profile"], f"{c['rpm']:g}", " ".join(map(str, b["dwell_max_abs_counts"])),
                      " ".join(map(str, a["dwell_max_abs_counts"])), f"{b['clamp_pulses']}/{a['clamp_pulses']}",
                      f"{a['peak_over_plan_pct_rated']:+.1f}", f"{b['chatter_nm']:.2f}", f"{a['chatter_nm']:.2f}",
                      f"{c['chatter_ratio']:.1f}x" if c["chatter_ratio"] else "-", verdict))
    w = [max(len(head[i]), *(len(x[i]) for x in lines)) for i in range(len(head))]
    out = ["  ".join(h.ljust(w[i]) for i, h in enumerate(head)), "  ".join("-" * x for x in w)]
    out += ["  ".join(v.ljust(w[i]) for i, v in enumerate(x)) for x in lines]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_control", description=__doc__.splitlines()[0])
    ap.add_argument("--rpm", type=float, action="append", help="crank speed(s) of the shipped profile "
                    "(default: 10, 20, 30)")
    ap.add_argument("--cycles", type=int, default=3, help="revolutions per run (default: %(default)s)")
    ap.add_argument("--family", action="store_true", help="also the profile family (rig/profile_family.py)")
    ap.add_argument("--json", metavar="FILE", help="write the cases as JSON")
    args = ap.parse_args(argv)
    if not 1 <= args.cycles <= 50:
        ap.error(f"--cycles: {args.cycles} is out of range (allowed 1 .. 50)")
    for r in args.rpm or ():
        if not 1.0 <= r <= 120.0:
            ap.error(f"--rpm: {r:g} is out of range (allowed 1 .. 120 r/min)")
    try:
        cases = [compare(DEFAULT_PROFILE, r, args.cycles) for r in (args.rpm or RPMS)]
    except RevisionError as exc:        # the planner refuses the shipped profile at that speed
        print(f"bench_control: {exc}", file=sys.stderr)
        return 1
    if args.family:
        with tempfile.TemporaryDirectory() as tmp:
            cases += family_cases(args.cycles, Path(tmp))
    print(format_cases(cases))
    if args.json:
        Path(args.json).write_text(json.dumps(cases, indent=2))
    measured = [c for c in cases if "refused" not in c]
    return 0 if all(c["after"]["targets_met"] and c["chatter_target_met"] is not False for c in measured) else 1


if __name__ == "__main__":
    sys.exit(main())
