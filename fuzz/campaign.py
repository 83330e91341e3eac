"""`python -m fuzz campaign`: every target to N inputs, in parallel child processes at low priority, resumable.

Each target runs as a sequence of *segments*: one ``python -m fuzz run``
child of at most ``segment`` inputs (the engine given, or ``--engine-of
TARGET=ENGINE``), started with ``nice`` (``--nice``), its
own seed (``seed * 1000 + segment index``, recorded) and directory
``<out>/<target>/seg-NNNN/`` (stats.json, crashes/, log.txt); the
coverage-guided engine's corpus is shared by the segments of a target
(``<out>/<target>/corpus``), so each starts where the last left off.  At
most ``jobs`` children run at once, never two of one target; the next
segment goes to the target nearest to its end at the rate it had so far
(one not run yet first), so as many targets as can finish early do.

Resuming: a campaign started again on the same ``--out`` counts the inputs
every segment's stats.json holds (a child writes it every 10 s and at its
end, so a killed one loses at most 10 s of counting) and goes on with new
segments until each target has ``inputs``.  Each segment records the
commit it ran (``code.json``: ``git describe --always --dirty`` of the
repository), and the summary lists the commits per target, so a campaign
resumed across a change says which inputs ran on which code.  A campaign
resumed on some of its targets keeps the others in the summary, read back
from their segments.

``<out>/summary.json`` (written at every segment's end and every 30 s):
per target the inputs, violations (failed checks), escaped exceptions,
findings by signature with an input that shows each, wall and CPU seconds,
inputs/s and inputs per CPU second, the largest RSS growth of a segment,
the coverage (libFuzzer's ``cov``/``ft`` counters of the target's
instrumented packages, read from the children's logs) and an estimated
finish time at the current rate.  Exit 0 when every target of this run
reached its inputs with no finding.
"""

from __future__ import annotations

import ctypes
import json
import os
import re
import signal
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from .engine import REPO
from .names import INSTRUMENT, TARGETS

COV = re.compile(rb"cov: (\d+) ft: (\d+)")


def _now() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


class TargetState:
    """What the segments of one target did so far (read back from their stats.json)."""

    def __init__(self, name: str, root: Path, planned: int) -> None:
        self.name, self.root, self.planned = name, root / name, planned
        self.root.mkdir(parents=True, exist_ok=True)

    def segments(self) -> list[Path]:
        return sorted(self.root.glob("seg-*"))

    def read(self) -> dict:
        inputs = violations = escaped = 0
        wall = cpu = 0.0
        findings: dict[str, int] = {}
        examples: dict[str, str] = {}
        rss_growth = None
        cov = None
        segs = []
        for seg in self.segments():
            st_path = seg / "stats.json"
            try:
                st = json.loads(st_path.read_text())
            except (OSError, ValueError):
                st = None
            if st is not None:
                inputs += st["inputs"]
                violations += st["violations"]
                escaped += st["escaped"]
                wall += st["seconds"]
                cpu += st.get("cpu_s") or 0.0
                for k, v in st["findings"].items():
                    findings[k] = findings.get(k, 0) + v
                for k, h in st.get("finding_inputs", {}).items():
                    examples.setdefault(k, str(seg / "crashes" / h))
                g = st["rss_kib"]["growth"]
                if g is not None:
                    rss_growth = g if rss_growth is None else max(rss_growth, g)
                code = _code_of(seg)
                segs.append({"dir": seg.name, "seed": st["seed"], "inputs": st["inputs"], "code": code,
                             "inputs_per_s": st["inputs_per_s"], "load_avg_start": st["load_avg_start"]})
            c = _last_cov(seg / "log.txt")
            if c is not None:
                cov = c if cov is None or c[1] >= cov[1] else cov
        return {"inputs": inputs, "inputs_planned": self.planned, "done": inputs >= self.planned,
                "violations": violations, "escaped": escaped,
                "memory_findings": findings.get("memory", 0),
                "findings": dict(sorted(findings.items())), "finding_inputs": examples,
                "seconds": round(wall, 1), "cpu_s": round(cpu, 3),
                "inputs_per_s": round(inputs / wall, 1) if wall > 0 else None,
                "inputs_per_cpu_s": round(inputs / cpu, 1) if cpu > 0 else None,
                "rss_growth_kib_max": rss_growth,
                "coverage": {"instrumented": list(INSTRUMENT[self.name]),
                             "libfuzzer_cov": cov[0] if cov else None, "libfuzzer_ft": cov[1] if cov else None,
                             **self._lines()},
                "code": sorted({s["code"] for s in segs if s["code"]}),
                "segments": segs}


    def _lines(self) -> dict:
        """The last line coverage ``python -m fuzz coverage`` measured (``<target>/line-coverage.json``)."""
        try:
            return json.loads((self.root / "line-coverage.json").read_text())
        except (OSError, ValueError):
            return {}


def code_version(repo: Path = REPO) -> str | None:
    """``git describe --always --dirty`` of the repository the children run from (None outside git)."""
    try:
        p = subprocess.run(["git", "-C", str(repo), "describe", "--always", "--dirty"], capture_output=True,
                           text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return p.stdout.strip() or None if p.returncode == 0 else None


def _code_of(seg: Path) -> str | None:
    try:
        return json.loads((seg / "code.json").read_text()).get("code")
    except (OSError, ValueError, AttributeError):
        return None


def _last_cov(log: Path) -> tuple[int, int] | None:
    """The last ``cov: N ft: M`` libFuzzer printed in a child's log (its tail is enough)."""
    try:
        with open(log, "rb") as f:
            f.seek(0, 2)
            size = f.tell()
            f.seek(max(0, size - 65536))
            tail = f.read()
    except OSError:
        return None
    found = COV.findall(tail)
    return (int(found[-1][0]), int(found[-1][1])) if found else None


class Runner:
    def __init__(self, targets: list[str], inputs: int, jobs: int, engine: str, seed: int, segment: int,
                 out: Path, nice: int, max_len: int, log=print, engine_of: dict[str, str] | None = None) -> None:
        self.targets, self.inputs, self.jobs, self.engine = targets, inputs, jobs, engine
        self.engine_of = {t: (engine_of or {}).get(t, engine) for t in targets}
        self.seed, self.segment, self.out, self.nice, self.max_len = seed, segment, out, nice, max_len
        self.log = log
        self.states = {t: TargetState(t, out, inputs) for t in targets}
        self.running: dict[str, tuple[subprocess.Popen, Path, float]] = {}
        self.failed: dict[str, list[str]] = {}      # segments that counted nothing (exit code, log tail)
        self.started = _now()
        self.t0 = time.monotonic()
        self.summary_path = out / "summary.json"
        prev = self._previous()
        self.first_started = prev.get("first_started", self.started) if prev else self.started
        # targets an earlier run of this campaign had that this one does not
        # run: still in the summary, read back from their segments on disk
        prev_targets = (prev or {}).get("targets") or {}
        self.others = {t: TargetState(t, out, int(r.get("inputs_planned") or inputs))
                       for t, r in prev_targets.items() if t not in self.states and (out / t).is_dir()}
        self.engine_of.update({t: prev_targets[t].get("engine") or engine for t in self.others})

    def _previous(self) -> dict | None:
        try:
            return json.loads(self.summary_path.read_text())
        except (OSError, ValueError):
            return None

    def _start(self, name: str, done: int) -> None:
        st = self.states[name]
        idx = len(st.segments())
        seg = st.root / f"seg-{idx:04d}"
        seg.mkdir()
        # the code on disk when this child starts (a tree updated under a running campaign shows)
        (seg / "code.json").write_text(json.dumps({"code": code_version()}) + "\n")
        n = min(self.segment, self.inputs - done)
        seed = self.seed * 1000 + idx
        cmd = [sys.executable, "-m", "fuzz", "run", name, "--inputs", str(n), "--engine", self.engine_of[name],
               "--seed", str(seed), "--max-len", str(self.max_len), "--dir", str(seg),
               "--corpus", str(st.root / "corpus")]
        logf = open(seg / "log.txt", "wb")
        nice = self.nice

        def child_setup() -> None:
            if nice:
                os.nice(nice)
            _die_with_parent()

        p = subprocess.Popen(cmd, cwd=REPO, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             preexec_fn=child_setup)
        logf.close()
        self.running[name] = (p, seg, time.monotonic())
        self.log(f"fuzz campaign: {name} segment {idx} ({n} inputs, {self.engine_of[name]}, seed {seed}) pid {p.pid}, "
                 f"{done} done before")

    def summary(self) -> dict:
        per = {t: s.read() for t, s in {**self.states, **self.others}.items()}
        for t, r in per.items():
            left = r["inputs_planned"] - r["inputs"]
            rate = r["inputs_per_s"]
            r["engine"] = self.engine_of[t]
            r["running_pid"] = self.running[t][0].pid if t in self.running else None
            r["failed_segments"] = self.failed.get(t, [])
            r["eta_s"] = 0 if left <= 0 else (round(left / rate) if rate else None)
        out = {"command": "python -m fuzz campaign", "engine": self.engine, "seed": self.seed,
               "inputs_per_target": self.inputs, "jobs": self.jobs, "nice": self.nice, "segment": self.segment,
               "first_started": self.first_started, "started": self.started, "updated": _now(),
               "campaign_pid": os.getpid(), "load_avg": list(os.getloadavg()),
               "all_done": all(r["done"] for r in per.values()),
               "violations": sum(r["violations"] for r in per.values()),
               "escaped": sum(r["escaped"] for r in per.values()),
               "memory_findings": sum(r["memory_findings"] for r in per.values()),
               "targets": per}
        tmp = self.summary_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(out, indent=1) + "\n")
        tmp.replace(self.summary_path)
        return out

    def run(self) -> int:
        self.out.mkdir(parents=True, exist_ok=True)
        # SIGTERM (and SIGINT, ignored in a job started in the background) stop the campaign the same
        # way: the children stopped, the summary written; started again, it resumes
        signal.signal(signal.SIGTERM, _interrupt)
        signal.signal(signal.SIGINT, _interrupt)
        last_summary = 0.0
        try:
            while True:
                for name, (p, seg, _t) in list(self.running.items()):
                    if p.poll() is not None:
                        del self.running[name]
                        self.log(f"fuzz campaign: {name} {seg.name} ended, exit {p.returncode}")
                        if not (seg / "stats.json").exists():
                            tail = (seg / "log.txt").read_bytes()[-400:].decode(errors="replace")
                            self.failed.setdefault(name, []).append(f"{seg.name}: exit {p.returncode}: {tail}")
                            self.log(f"fuzz campaign: {name} {seg.name} counted nothing: {tail.strip()}")
                        self.summary()
                read = {t: self.states[t].read() for t in self.targets
                        if t not in self.running} if len(self.running) < self.jobs else {}
                done = {t: r["inputs"] for t, r in read.items()}
                waiting = [t for t in self.targets if t in done and done[t] < self.inputs
                           and len(self.failed.get(t, ())) < 3]
                # the nearest to its end first (what is left at the rate measured so far; a target not
                # run yet first of all), in the order given on a tie: as many targets done as early as can be
                waiting.sort(key=lambda t: (self.inputs - done[t]) / read[t]["inputs_per_s"]
                             if read[t]["inputs_per_s"] else 0.0)
                for t in waiting[:self.jobs - len(self.running)]:
                    self._start(t, done[t])
                if not self.running:
                    break
                if time.monotonic() - last_summary > 30.0:
                    self.summary()
                    last_summary = time.monotonic()
                time.sleep(1.0)
        except KeyboardInterrupt:
            for p, _seg, _t in self.running.values():
                p.terminate()
            for p, _seg, _t in self.running.values():
                p.wait()
            self.running.clear()
            self.summary()
            self.log("fuzz campaign: interrupted; start it again with the same --out to resume")
            return 130
        s = self.summary()
        for t, r in s["targets"].items():
            self.log(f"fuzz campaign {t}: {r['inputs']} inputs, {r['violations']} violations, {r['escaped']} escaped "
                     f"exceptions, {r['memory_findings']} memory findings, {r['inputs_per_s']} inputs/s, "
                     f"cov {r['coverage']['libfuzzer_cov']}")
        self.log(f"fuzz campaign: {self.summary_path}")
        ran = [s["targets"][t] for t in self.states]        # the exit status: this run's targets
        bad = any(r["violations"] or r["escaped"] or r["memory_findings"] or not r["done"] for r in ran)
        return 1 if bad else 0


def _die_with_parent() -> None:
    """In a child (Linux): SIGTERM when the campaign dies, even by SIGKILL (no segment left running)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)      # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def run_campaign(targets, inputs: int, jobs: int, engine: str, seed: int, segment: int, out: Path, nice: int,
                 max_len: int, engine_of: dict[str, str] | None = None) -> int:
    names = list(TARGETS) if not targets or "all" in targets else list(targets)
    r = Runner(names, inputs, jobs, engine, seed, segment, out, nice, max_len,
               log=lambda s: print(s, flush=True), engine_of=engine_of)
    print(f"fuzz campaign: {len(names)} targets x {inputs} inputs, engine {engine} "
          f"({', '.join(f'{t} {e}' for t, e in r.engine_of.items() if t in r.states and e != engine) or 'every target'}), seed {seed}, {jobs} jobs, "
          f"nice {nice}, out {out} (pid {os.getpid()})", flush=True)
    return r.run()


def measure_coverage(out: Path, targets, sample: int, seed: int, log=print) -> int:
    """Line coverage (coverage.py) of each target's instrumented packages over what the
    campaign kept -- the coverage-guided corpus, the findings -- plus ``sample`` inputs
    of the random engine; written into ``<out>/summary.json`` (``coverage.lines_percent``,
    ``coverage.files``), ``<out>/<target>/line-coverage.json`` (which a running campaign's
    summary carries on) and coverage.py's own ``<out>/<target>/coverage.json``."""
    summary_path = out / "summary.json"
    s = json.loads(summary_path.read_text())
    names = list(s["targets"]) if not targets or "all" in targets else list(targets)
    for name in names:
        root = out / name
        files = [str(d) for d in [root / "corpus"] if d.is_dir() and any(d.iterdir())]
        files += [str(c) for c in sorted(root.glob("seg-*/crashes")) if any(c.iterdir())]
        data = root / ".coverage"
        data.unlink(missing_ok=True)
        src = ",".join(INSTRUMENT[name])        # packages and modules by name
        t0 = time.monotonic()
        with open(root / "coverage-replay.log", "wb") as logf:
            subprocess.run([sys.executable, "-m", "coverage", "run", f"--data-file={data}", f"--source={src}", "-m",
                            "fuzz", "replay", name, *files, "--random", str(sample), "--seed", str(seed)],
                           cwd=REPO, stdout=logf, stderr=subprocess.STDOUT, check=False)
        rep = root / "coverage.json"
        subprocess.run([sys.executable, "-m", "coverage", "json", f"--data-file={data}", "-o", str(rep), "-q"],
                       cwd=REPO, check=False, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            cj = json.loads(rep.read_text())
        except (OSError, ValueError):
            log(f"fuzz coverage {name}: no coverage data")
            continue
        per_file = {f: round(v["summary"]["percent_covered"], 1) for f, v in sorted(cj["files"].items())}
        cov = s["targets"][name]["coverage"]
        lines = {"lines_percent": round(cj["totals"]["percent_covered"], 1),
                 "lines": [cj["totals"]["covered_lines"], cj["totals"]["num_statements"]],
                 "lines_measured": _now(),
                 "replayed": {"kept_files_from": files, "random_inputs": sample, "seed": seed},
                 "files": per_file}
        cov.update(lines)
        # kept beside the segments: a running campaign's next summary carries it too
        (root / "line-coverage.json").write_text(json.dumps(lines, indent=1) + "\n")
        log(f"fuzz coverage {name}: {cov['lines_percent']} % of {cj['totals']['num_statements']} lines "
            f"({', '.join(INSTRUMENT[name])}) in {time.monotonic() - t0:.0f} s")
    tmp = summary_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(s, indent=1) + "\n")
    tmp.replace(summary_path)
    return 0
