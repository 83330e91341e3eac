"""Processor in the loop: the C controller built for a Cortex-M4, run under QEMU on the vectors.

``python -m firmware.pil [--out DIR]`` (``make pil``), in this order:

1. Build ``build/c/arm/fw_run.elf`` (arm-none-eabi-gcc ``-mcpu=cortex-m4
   -mthumb -O2``, soft-float ABI, newlib nano + rdimon semihosting; a vector
   table at 0 and the board's memory map in firmware/c/pil/) and the host
   runner.
2. Write the vector sets as event files (firmware/sil.py): the fixed-point
   and PID vectors of ``press firmware-vectors``, the golden scenario
   (``press firmware-golden``) and a seeded generated sequence (the SIL
   tests' generator: bad frames of every kind, every supervisor state,
   servo positions, parameter swaps), with what the Python firmware answers.
3. Run each on ``qemu-system-arm -M mps2-an386 -icount shift=6`` (files over
   semihosting) and compare every output with the Python firmware's and the
   final state region with the host C build's: bit-exact or exit 1.
4. Measure: instructions per ISR call on the target from SysTick (processor
   clock) under ``-icount``, calibrated in the same run by a loop of a known
   instruction count (ticks per instruction, and the ticks of an empty
   measurement subtracted); instructions per call on the host build with
   valgrind's callgrind (one dump per call, ``--dump-after``); .text/.data/
   .bss of the firmware's own input sections (linker map, after
   --gc-sections) and of the whole ELF (arm-none-eabi-size); the worst
   stack depth from ``-fcallgraph-info=su`` (the deepest path's sum).
5. Check the target ELF has no soft-float helper (``__aeabi_d*``,
   ``__aeabi_f*``): the controller uses no floating point.
6. Print the report and write ``report.json`` and ``report.txt`` to DIR
   (default build/c/pil).

Why SysTick and not a TCG plugin: it needs nothing beyond Debian's
qemu-system-arm (no plugin build), measures exactly the ISR call inside the
running program, and its scale is checked by the calibration loop in the
same run.  With -icount shift=6 one instruction is 64 ns of virtual time
and SysTick runs at the board's 25 MHz, so 1.6 ticks per instruction:
below one-instruction resolution (shift=0 would give 1 tick per 40).
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

from core.config import DEFAULT_MACHINE, load_machine

from . import c_isr, golden, sil
from .config import build_params, load_controller
from .synthetic import synthetic_image
from .vectors import fixed_rows, pid_rows

ROOT = c_isr.ROOT
ARM = c_isr.BUILD / "arm"
ELF = ARM / "fw_run.elf"
HOST_RUN = c_isr.BUILD / "host" / "fw_run"
QEMU = ["qemu-system-arm", "-M", "mps2-an386", "-nographic", "-semihosting-config", "enable=on,target=native",
        "-icount", "shift=6"]
RUNNER_OBJECTS = ("fw_run.o", "startup.o")      # the vector runner and the board, not the firmware
CLOCK_HZ = 168_000_000
BUDGET_INSNS = 2000
SEQUENCE_SEED = 1                   # the generated sequence set (printed in the report)
PULSES_PER_REV = 10_000            # config/machine.yaml crank_encoder (press timing passes the machine's)


def build(targets=("host", "arm")) -> None:
    for target in targets:
        c_isr.make(target)


# -- vector sets ----------------------------------------------------------------

def golden_set() -> dict:
    """The golden scenario (``press firmware-golden``) as a vector set."""
    image, params, _ring, events = sil.golden_events()
    return {"name": "golden", "image": image, "params": params, "events": events, "controller": True,
            "expected": sil.expected_rows(image, params, events)}


def sequences_set(seed: int = SEQUENCE_SEED, n: int = 3000) -> dict:
    """A seeded generated sequence (firmware/sil.py random_actions /
    events_for: every E2E status, every supervisor state, bad frames, time
    wraps, parameter swaps, servo positions) as a vector set."""
    image = synthetic_image()
    params = sil.sequence_params(build_params(load_controller(golden.CONTROLLER), source=str(golden.CONTROLLER)))
    events = sil.events_for(sil.random_actions(seed, n, missed=False), image, params, image.window_start_k,
                            (1 << 31) - 1 - 30_000)
    return {"name": "sequences", "seed": seed, "image": image, "params": params, "events": events, "controller": True,
            "expected": sil.expected_rows(image, params, events)}


def vector_sets(seed: int = 1, count: int = 400) -> list[dict]:
    """[{name, image, params, events, expected}] (expected: the Python
    firmware's answer per event in fw_run's row format)."""

    ops = {"sat32": 0, "wrap32": 1, "add_sat": 2, "sub_sat": 3, "add_wrap": 4, "sub_wrap": 5, "neg_sat": 6,
           "abs_sat": 7, "shr_sat": 8, "shl_sat": 9, "mul_q": 10, "corr": 11}
    sets = [golden_set(), sequences_set()]
    params = sets[0]["params"]
    fev, fexp = [], []
    for op, a, b, s, want in fixed_rows(seed, count):
        fev.append(("fixed", ops[op], a, b, s))
        lo, hi = sil._lohi(want)
        fexp.append((11, 0, bytes(8), (lo, hi) + (0,) * 18))
    sets.append({"name": "fixed_ops", "image": None, "params": params, "events": fev, "expected": fexp})
    pev, pexp, case = [], [], None
    for (name, _step, kp, ki, kd, eps, lim, dlim, ext, e, p, i, d, du, u, flags) in pid_rows(seed):
        if name != case:
            case = name
            pev.append(("pid_start", lim, dlim, e))
            pexp.append((12, 0, bytes(8), (0,) * 20))
        pev.append(("pid_step", e, kp, ki, kd, eps, ext))
        pexp.append((13, u, bytes(8), (p, i, d, du, u, flags) + (0,) * 14))
    sets.append({"name": "pid_steps", "image": synthetic_image(), "params": params, "events": pev, "expected": pexp})
    return sets


# -- running ------------------------------------------------------------------------

def run_target(ev: Path, out: Path, timeout: float = 600) -> None:
    r = subprocess.run(QEMU + ["-kernel", str(ELF), "-append", f"{ev} {out}"], capture_output=True, text=True,
                       timeout=timeout)
    if r.returncode != 0:
        raise SystemExit(f"qemu-system-arm exited {r.returncode}: {r.stdout[-1000:]}{r.stderr[-1000:]}")


def host_region(vs: dict) -> bytes | None:
    """The host C build's state region after the same events (controller sets)."""
    if not vs.get("controller"):
        return None
    isr = c_isr.make_controller(vs["image"], vs["params"], sil.ports(None, vs["params"]), ring_records=8)
    for e in vs["events"]:
        sil.apply(isr, e)
    return sil.region_of(isr)


def compare(vs: dict, got: dict) -> list[str]:
    bad = []
    if got["init"] not in (0,) and vs["image"] is not None:
        bad.append(f"fw_init returned {got['init']}")
    for i, (g, w) in enumerate(zip(got["rows"], vs["expected"])):
        if tuple(g[:4]) != tuple(w):
            bad.append(f"event {i} {vs['events'][i][0]}: target {g[:4]} python {w}")
            if len(bad) > 5:
                break
    return bad


def insn_stats(rows, cal) -> dict:
    empty, l1, l2 = cal
    per_insn = (l2 - l1) / 2000.0                 # 1000 more iterations of 2 instructions
    calls = [(r[4] - empty) / per_insn for r in rows if r[0] == 1 and r[1] == 1]
    return {"calls": len(calls), "median": statistics.median(calls), "max": max(calls), "min": min(calls),
            "ticks_per_insn": per_insn, "empty_ticks": empty}


def callgrind(ev: Path, out: Path, workdir: Path) -> dict | None:
    if shutil.which("valgrind") is None:
        return None
    workdir.mkdir(parents=True, exist_ok=True)
    for f in workdir.glob("cg.out*"):
        f.unlink()
    r = subprocess.run(["valgrind", "--tool=callgrind", "--collect-atstart=no", "--toggle-collect=fw_on_sensor_frame",
                        "--dump-after=fw_on_sensor_frame", f"--callgrind-out-file={workdir / 'cg.out'}",
                        str(HOST_RUN), str(ev), str(out)], capture_output=True, text=True, timeout=900)
    if r.returncode != 0:
        raise SystemExit(f"valgrind failed: {r.stderr[-2000:]}")
    per = []
    for f in sorted(workdir.glob("cg.out.*"), key=lambda p: int(p.suffix[1:])):
        m = re.search(r"^summary:\s+(\d+)", f.read_text(), re.M)
        if m and int(m.group(1)) > 0:
            per.append(int(m.group(1)))
    return {"calls": len(per), "median": statistics.median(per), "max": max(per), "min": min(per)}


# -- sizes, stack, float check -------------------------------------------------------------

def sizes() -> dict:
    """Firmware input sections kept in the ELF (linker map), and the ELF."""
    text = data = bss = 0
    per: dict[str, int] = {}
    cur = None
    lines = (ARM / "fw_run.map").read_text().splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("Linker script and memory map"))
    for line in lines[start:]:                  # the kept sections (not "Discarded input sections")
        m = re.match(r"^ (\.\S+)\s*$", line)
        if m:
            cur = m.group(1)
            continue
        m = re.match(r"^ (\.\S+)?\s+0x([0-9a-f]+)\s+0x([0-9a-f]+)\s+(\S+\.o)\s*$", line)
        if not m:
            cur = None
            continue
        sec = m.group(1) or cur
        cur = None
        obj = m.group(4).rsplit("/", 1)[-1]
        if sec is None or obj in RUNNER_OBJECTS or not (ARM / obj).exists():
            continue
        n = int(m.group(3), 16)
        if sec.startswith((".text", ".rodata")):
            text += n
            per[obj] = per.get(obj, 0) + n
        elif sec.startswith(".data"):
            data += n
        elif sec.startswith((".bss", "COMMON")):
            bss += n
    r = subprocess.run(["arm-none-eabi-size", str(ELF)], capture_output=True, text=True, check=True)
    t, d, b = (int(x) for x in r.stdout.splitlines()[1].split()[:3])
    return {"firmware": {"text": text, "data": data, "bss": bss, "text_per_object": per},
            "elf": {"text": t, "data": d, "bss": b, "note": "runner + newlib + firmware + static buffers"},
            "state_bytes": _symbol_size("isr"), "arm_size_output": r.stdout.strip()}


def _symbol_size(name: str) -> int:
    """Size of a data symbol of the target ELF (the runner's static controller)."""
    r = subprocess.run(["arm-none-eabi-nm", "-S", str(ELF)], capture_output=True, text=True, check=True)
    for ln in r.stdout.splitlines():
        f = ln.split()
        if len(f) == 4 and f[3] == name:
            return int(f[1], 16)
    raise SystemExit(f"symbol {name} not in {ELF}")


def stack(obj_dir: Path = ARM) -> dict:
    """Deepest stack use from the -fcallgraph-info=su graphs (sum of the
    frames along the deepest path from each entry point)."""
    frames: dict[str, int] = {}
    edges: dict[str, set[str]] = {}
    for ci in obj_dir.glob("*.ci"):
        for line in ci.read_text().splitlines():
            m = re.match(r'node: \{ title: "([^"]+)" label: "([^"]*)"', line)
            if m:
                b = re.search(r"(\d+) bytes \((static|dynamic[^)]*)\)", m.group(2))
                if b:
                    if b.group(2) == "dynamic":          # alloca / VLA without a bound
                        raise SystemExit(f"{m.group(1)}: unbounded dynamic stack frame")
                    frames[m.group(1)] = int(b.group(1))
                continue
            m = re.match(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"', line)
            if m:
                edges.setdefault(m.group(1), set()).add(m.group(2))
    unknown: set[str] = set()

    def depth(f: str, seen=()) -> tuple[int, list[str]]:
        if f in seen:
            raise SystemExit(f"recursion through {f}: no bounded stack")
        if f not in frames:
            unknown.add(f)
            return 0, [f]
        best, path = 0, []
        for g in edges.get(f, ()):
            d, p = depth(g, seen + (f,))
            if d > best or not path:
                best, path = d, p
        return frames[f] + best, [f] + path

    out = {}
    for entry in ("fw_on_sensor_frame", "fw_safe_command", "fw_sup_poll", "fw_sup_on_operator", "fw_stage",
                  "fw_init"):
        d, p = depth(entry)
        out[entry] = {"bytes": d, "path": p}
    out["unknown_frames"] = sorted(unknown)
    return out


def float_helpers() -> list[str]:
    r = subprocess.run(["arm-none-eabi-nm", str(ELF)], capture_output=True, text=True, check=True)
    return sorted({ln.split()[-1] for ln in r.stdout.splitlines() if re.search(r"__aeabi_[df]|__(add|mul|div|sub)[sd]f3", ln)})


def budget(insns: float, rpms=(20, 60), pulses_per_rev: int = PULSES_PER_REV) -> dict:
    """The ISR's share of the crank-pulse period on a 168 MHz Cortex-M4,
    ASSUMING one instruction per cycle (no wait states or stalls counted)."""
    us = insns / CLOCK_HZ * 1e6
    out = {"insns": insns, "us_at_168MHz": us, "clock_hz": CLOCK_HZ, "pulses_per_rev": pulses_per_rev}
    for rpm in rpms:
        period = 60e6 / (rpm * pulses_per_rev)
        out[f"period_us_{rpm:g}rpm"] = period
        out[f"share_{rpm:g}rpm"] = us / period
    return out


def missing_tools() -> list[str]:
    """The target tools not on PATH (make pil installs their packages)."""
    return [t for t in ("arm-none-eabi-gcc", "arm-none-eabi-size", "qemu-system-arm") if shutil.which(t) is None]


def measure_target(out_dir: Path | None = None) -> dict:
    """Build the target ELF, run the golden scenario on QEMU and return the
    instructions per ISR call (``insn_stats``) with ``bit_exact`` (every
    output equal to the Python firmware's).  For ``press timing`` and
    ``make bench``; ``run`` is the full report."""
    build(("arm",))
    out_dir = out_dir or c_isr.BUILD / "pil"
    out_dir.mkdir(parents=True, exist_ok=True)
    vs = golden_set()
    ev = sil.write_events(out_dir / "golden.ev", vs["image"], vs["params"], vs["events"], ring_records=8)
    out = out_dir / "golden.target.out"
    run_target(ev, out)
    got = sil.read_outputs(out, len(vs["events"]))
    stats = insn_stats(got["rows"], got["calibration"])
    stats["bit_exact"] = not compare(vs, got)
    return stats


# -- the report -----------------------------------------------------------------------------

def run(out_dir: Path) -> int:
    build()
    out_dir.mkdir(parents=True, exist_ok=True)
    report: dict = {"sets": {}}
    ok = True
    golden_ev = None
    for vs in vector_sets():
        ev = sil.write_events(out_dir / f"{vs['name']}.ev", vs["image"], vs["params"], vs["events"], ring_records=8)
        out = out_dir / f"{vs['name']}.target.out"
        run_target(ev, out)
        got = sil.read_outputs(out, len(vs["events"]))
        bad = compare(vs, got)
        region = host_region(vs)
        if region is not None and got["region"] != region:
            bad.append("final state region differs from the host C build")
        entry = {"events": len(vs["events"]), "bit_exact": not bad, "differences": bad,
                 **({"seed": vs["seed"]} if "seed" in vs else {})}
        if vs.get("controller"):
            entry["target_insns"] = insn_stats(got["rows"], got["calibration"])
        if vs["name"] == "golden":
            golden_ev = ev
        report["sets"][vs["name"]] = entry
        ok &= not bad
    report["host_callgrind"] = callgrind(golden_ev, out_dir / "golden.host.out", out_dir / "callgrind")
    report["sizes"] = sizes()
    report["stack"] = stack()
    report["float_helpers"] = float_helpers()
    worst = max(s["target_insns"]["max"] for s in report["sets"].values() if "target_insns" in s)
    report["budget"] = budget(worst, pulses_per_rev=load_machine(DEFAULT_MACHINE).crank_encoder.pulses_per_rev)
    report["within_budget"] = worst <= BUDGET_INSNS
    ok &= not report["float_helpers"] and report["within_budget"]
    text = render(report)
    (out_dir / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (out_dir / "report.txt").write_text(text)
    print(text)
    return 0 if ok else 1


def render(r: dict) -> str:
    L = ["PIL: C controller on Cortex-M4 (qemu-system-arm -M mps2-an386 -icount shift=6)", ""]
    for name, s in r["sets"].items():
        seed = f" (seed {s['seed']})" if "seed" in s else ""
        L.append(f"  {name:<10} {s['events']:>6} events  {'bit-exact' if s['bit_exact'] else 'DIFFERS'}{seed}")
        L += [f"      {d}" for d in s["differences"]]
    L.append("")
    for name, s in r["sets"].items():
        if "target_insns" not in s:
            continue
        t = s["target_insns"]
        L.append(f"  instructions per ISR call, target ({name}, {t['calls']} calls): median {t['median']:.0f}, "
                 f"max {t['max']:.0f}, min {t['min']:.0f}  (SysTick {t['ticks_per_insn']:.3f} ticks/insn, "
                 f"empty measurement {t['empty_ticks']} ticks subtracted)")
    h = r["host_callgrind"]
    if h:
        L.append(f"  instructions per ISR call, host x86-64 -O2 (callgrind Ir, {h['calls']} calls): "
                 f"median {h['median']:.0f}, max {h['max']}, min {h['min']}")
    b = r["budget"]
    L.append(f"  worst case {b['insns']:.0f} instructions = {b['us_at_168MHz']:.2f} us at 168 MHz (ASSUMING 1 "
             f"instruction/cycle): {100 * b['share_20rpm']:.2f} % of the {b['period_us_20rpm']:.0f} us period at "
             f"20 r/min, {100 * b['share_60rpm']:.2f} % of {b['period_us_60rpm']:.0f} us at 60 r/min "
             f"(target <= {BUDGET_INSNS} instructions: {'met' if r['within_budget'] else 'MISSED'})")
    s = r["sizes"]
    f = s["firmware"]
    L.append(f"  firmware sections (the controller's objects + generated press.o, after --gc-sections): .text {f['text']} B, "
             f".data {f['data']} B, .bss {f['bss']} B (.text without fw_layout.o, the layout tables the runner "
             f"reads: {f['text'] - f['text_per_object'].get('fw_layout.o', 0)} B); controller state struct "
             f"fw_isr {s['state_bytes']} B (the caller's static)")
    L.append("      .text per object: " + ", ".join(f"{k} {v}" for k, v in sorted(f["text_per_object"].items()))
             + " (fw_layout.o: layout tables and the vector-test entry, not on the ISR path)")
    e = s["elf"]
    L.append(f"  whole fw_run.elf (runner, newlib, buffers): .text {e['text']} .data {e['data']} .bss {e['bss']}")
    st = r["stack"]
    for k in ("fw_on_sensor_frame", "fw_safe_command", "fw_sup_poll", "fw_init"):
        path = [f.rsplit("/", 1)[-1] for f in st[k]["path"]]      # static functions: file:name
        L.append(f"  worst stack {k}: {st[k]['bytes']} B via {' > '.join(path)}")
    if st["unknown_frames"]:
        L.append(f"  (no frame size for: {', '.join(st['unknown_frames'])} -- library or built-in, counted 0)")
    L.append(f"  soft-float helpers in the ELF: {', '.join(r['float_helpers']) or 'none'}")
    return "\n".join(L) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m firmware.pil", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(c_isr.BUILD / "pil"), help="report directory (default: %(default)s)")
    args = ap.parse_args(argv)
    missing = missing_tools()
    if missing:
        print(f"firmware.pil: {', '.join(missing)} not found (make pil installs gcc-arm-none-eabi, "
              "libnewlib-arm-none-eabi, qemu-system-arm, valgrind)", file=sys.stderr)
        return 2
    try:
        return run(Path(args.out))
    except c_isr.BuildError as exc:
        print(f"firmware.pil: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, c_isr.ImplError) else 1


if __name__ == "__main__":
    raise SystemExit(main())
