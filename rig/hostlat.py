"""Host-latency attribution: was a missed pulse the host's stall or ours?

During a timing run the rig runs ``cyclictest`` (Debian ``rt-tests``) beside
the nodes: one measuring thread per CPU the nodes use (``-t N -a CPUS -d 0``),
each waking every ``interval_us`` at the nodes' scheduling policy (normal,
or SCHED_FIFO at their priority), printing every sample (``-v -u``: thread,
cycle count, wake-up latency in µs).  ``--secaligned`` starts the wake-ups at
a full second ``S`` of CLOCK_MONOTONIC (the clock of ``time.monotonic``;
``Probe.start`` spawns it in the first half of a second, so ``S`` is the
next one): the first sample is due at ``S + interval``, each next one an
interval after the last, except that cyclictest skips the intervals already
past when it wakes (``due_offsets_us`` replays that), so every sample's due
time is known on the nodes' clock from the latencies alone, no stamping.

A sample whose latency is at least ``threshold_us`` is a *host stall*: the
measuring thread, ready to run, did not run from its due time to its wake-up
(``[due, due + latency]``).  Overlapping stalls (across threads) merge into
one window.  An event of ours (a missed pulse: the window from the pulse's
due time to the next pulse's, in which its command had to come back) is
*attributed to the host* when a stall window overlaps it, otherwise it is
*ours*.  With ``interval_us`` below the threshold every stall at least one
interval long is seen; shorter ones between two wake-ups can be missed (then
they count as ours: the attribution errs against us).

``attribute`` and ``stall_windows`` are pure functions of arrays (tested on
synthetic timelines); ``Probe`` runs the real cyclictest (needs it installed:
``ensure_cyclictest`` installs ``rt-tests`` with apt-get as root, the way the
Makefile's ``vm-packages`` does, or exits with the command to run).
The probe costs the host ``1e6 / interval_us`` short wake-ups per second
and thread.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.schema import ConfigError

DEFAULT_INTERVAL_US = 200


class HostLatUnavailable(ConfigError):
    pass


def ensure_cyclictest(install: bool = True, log=print) -> str:
    """Path of cyclictest, installing Debian's rt-tests when missing (root only)."""
    path = shutil.which("cyclictest")
    if path:
        return path
    if not install or os.geteuid() != 0:
        raise HostLatUnavailable("--hostlat", "", "cyclictest is not installed; install it (as root) with: "
                                 "apt-get update && apt-get install -y rt-tests (or pass --no-hostlat)")
    log("press timing: installing rt-tests (cyclictest)")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    r = subprocess.run("apt-get update -q && apt-get install -y -q --no-install-recommends rt-tests",
                       shell=True, env=env, capture_output=True, text=True)
    path = shutil.which("cyclictest")
    if r.returncode != 0 or not path:
        raise HostLatUnavailable("--hostlat", "", f"installing rt-tests failed (apt-get exit {r.returncode}: "
                                 f"{(r.stderr or r.stdout).strip().splitlines()[-1:]}); pass --no-hostlat")
    return path


# -- the timeline ------------------------------------------------------------------

@dataclass
class Timeline:
    """Per-sample wake-ups of the probe: due time (monotonic s), latency (µs), thread."""

    due_s: np.ndarray
    lat_us: np.ndarray
    thread: np.ndarray
    cpus: list[int]
    interval_us: int
    start_s: float

    @classmethod
    def from_samples(cls, thread, count, lat_us, start_s: float, interval_us: int, cpus=()) -> "Timeline":
        thread = np.asarray(thread, np.int16)
        count = np.asarray(count, dtype=np.int64)
        lat = np.asarray(lat_us, dtype=np.int64)
        due = np.empty(len(lat))
        for t in np.unique(thread):
            sel = np.flatnonzero(thread == t)
            sel = sel[np.argsort(count[sel], kind="stable")]
            due[sel] = start_s + due_offsets_us(lat[sel], interval_us) * 1e-6
        return cls(due_s=due, lat_us=lat, thread=thread, cpus=list(cpus), interval_us=interval_us, start_s=start_s)

    def __len__(self) -> int:
        return len(self.due_s)

    def save(self, path: Path) -> None:
        np.savez(path, due_s=self.due_s, lat_us=self.lat_us, thread=self.thread, cpus=np.array(self.cpus),
                 interval_us=np.array(self.interval_us), start_s=np.array(self.start_s))


def due_offsets_us(lat_us: np.ndarray, interval_us: int) -> np.ndarray:
    """Due times (µs after the anchor) of one thread's consecutive samples.

    cyclictest's loop: the first wake-up is due one interval after the
    anchor; after each wake-up (due + latency) the next is due one interval
    later, and intervals already past at the wake-up are skipped (``while
    now > next: next += interval``), so a stall of several intervals yields
    one sample, not several: the next sample is due ``lat // interval + 1``
    intervals later.  ``-u`` prints the latency truncated to whole µs, so a
    printed exact multiple ``m * interval`` was really a little more: the
    wake-up was past the m-th due time, which was skipped too (taking it as
    not skipped loses an interval per such sample: 16 in 40 s at 200 µs on
    this host, 3.2 ms of drift against the nodes' clock)."""
    out = np.empty(len(lat_us), dtype=np.int64)
    d = interval_us
    for i, lat in enumerate(lat_us.tolist()):
        out[i] = d
        d += (max(lat, 0) // interval_us + 1) * interval_us
    return out


def parse_verbose(text: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """cyclictest -v lines ``thread: count: latency`` -> three int arrays (other lines skipped)."""
    th, ct, la = [], [], []
    for line in text.splitlines():
        parts = line.split(":")
        if len(parts) != 3:
            continue
        try:
            a, b, c = int(parts[0]), int(parts[1]), int(parts[2])
        except ValueError:
            continue
        th.append(a)
        ct.append(b)
        la.append(c)
    return np.array(th, np.int64), np.array(ct, np.int64), np.array(la, np.int64)


def stall_windows(tl: Timeline, threshold_us: float) -> np.ndarray:
    """Merged host-stall windows, an (n, 2) array of [start, end] (monotonic s), sorted and disjoint."""
    sel = tl.lat_us >= threshold_us
    if not sel.any():
        return np.zeros((0, 2))
    s = tl.due_s[sel]
    e = s + tl.lat_us[sel] * 1e-6
    order = np.argsort(s, kind="stable")
    s, e = s[order], e[order]
    out = [[s[0], e[0]]]
    for a, b in zip(s[1:], e[1:]):
        if a <= out[-1][1]:
            if b > out[-1][1]:
                out[-1][1] = b
        else:
            out.append([a, b])
    return np.array(out, dtype=float)


def attribute(t0, t1, windows: np.ndarray) -> np.ndarray:
    """True where the event interval [t0[i], t1[i]] overlaps one of the (sorted, disjoint) windows."""
    t0 = np.asarray(t0, dtype=float)
    t1 = np.asarray(t1, dtype=float)
    if len(windows) == 0 or len(t0) == 0:
        return np.zeros(len(t0), dtype=bool)
    idx = np.searchsorted(windows[:, 0], t1, side="right") - 1
    ok = idx >= 0
    out = np.zeros(len(t0), dtype=bool)
    out[ok] = windows[idx[ok], 1] >= t0[ok]
    return out


def attribution(miss_t0, miss_t1, tl: Timeline | None, threshold_us: float, covered=None) -> dict:
    """Per-miss attribution and counts.  ``covered``: (start, end) of the probe's
    run; misses outside it are ``unprobed`` (counted as ours)."""
    miss_t0 = np.asarray(miss_t0, dtype=float)
    miss_t1 = np.asarray(miss_t1, dtype=float)
    if tl is None or len(tl) == 0:
        return {"probe": False, "misses": int(len(miss_t0)), "host_stall": None, "ours": int(len(miss_t0))}
    w = stall_windows(tl, threshold_us)
    host = attribute(miss_t0, miss_t1, w)
    lo, hi = covered if covered is not None else (tl.due_s[0], tl.due_s[-1])
    unprobed = (miss_t1 < lo) | (miss_t0 > hi)
    return {"probe": True, "threshold_us": threshold_us, "misses": int(len(miss_t0)),
            "host_stall": int(host.sum()), "ours": int((~host).sum()), "unprobed": int(unprobed.sum()),
            "per_miss_host": host}


def stall_summary(tl: Timeline, threshold_us: float, t_ref: float, limit: int = 50) -> dict:
    """The stall timeline for the report: the windows (relative to ``t_ref``), longest first."""
    w = stall_windows(tl, threshold_us)
    span = float(tl.due_s[-1] - tl.due_s[0]) if len(tl) else 0.0
    d = (w[:, 1] - w[:, 0]) * 1e3 if len(w) else np.zeros(0)
    order = np.argsort(-d)[:limit]
    lat = tl.lat_us
    return {"samples": int(len(tl)), "span_s": span, "threshold_us": threshold_us, "windows": int(len(w)),
            "stalled_s": float(d.sum() / 1e3), "stalled_share": float(d.sum() / 1e3 / span) if span else None,
            "latency_us": {"median": float(np.median(lat)) if len(lat) else None,
                           "p99": float(np.percentile(lat, 99)) if len(lat) else None,
                           "max": int(lat.max()) if len(lat) else None},
            "longest": [{"at_s": round(float(w[i, 0] - t_ref), 6), "ms": round(float(d[i]), 3)} for i in order]}


# -- the real probe ------------------------------------------------------------------

class Probe:
    """cyclictest beside a run (see the module docstring)."""

    def __init__(self, out_dir: Path, cpus: list[int], interval_us: int = DEFAULT_INTERVAL_US,
                 fifo: int | None = None, exe: str | None = None) -> None:
        self.out_dir = Path(out_dir)
        self.cpus = list(cpus) or [0]
        self.interval_us = int(interval_us)
        self.fifo = fifo
        self.exe = exe or ensure_cyclictest()
        self.proc: subprocess.Popen | None = None
        self.start_s: float | None = None
        self.stopped_s: float | None = None
        self._out = None

    def argv(self) -> list[str]:
        a = [self.exe, "-v", "-u", "-t", str(len(self.cpus)), "-a", ",".join(map(str, self.cpus)), "-d", "0",
             "-i", str(self.interval_us), "--secaligned", "--default-system"]
        a += ["-p", str(self.fifo), "--policy=fifo"] if self.fifo else ["--policy=other"]
        return a

    def start(self, settle_s: float = 5.0) -> float:
        """Spawn in the first half of a second; return the anchor S (monotonic s)
        and wait (at most ``settle_s``) until the first samples are written."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        while math.modf(time.monotonic())[0] > 0.4:
            time.sleep(0.02)
        t = time.monotonic()
        self._out = open(self.out_dir / "cyclictest.txt", "wb")
        self.proc = subprocess.Popen(self.argv(), stdout=self._out, stderr=subprocess.STDOUT)
        self.start_s = float(math.floor(t) + 1)
        end = time.monotonic() + settle_s
        p = self.out_dir / "cyclictest.txt"
        while time.monotonic() < end and self.proc.poll() is None:
            if time.monotonic() > self.start_s and p.stat().st_size > 200:
                break
            time.sleep(0.02)
        return self.start_s

    def stop(self) -> Timeline:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.stopped_s = time.monotonic()
        if self._out is not None:
            self._out.close()
        text = (self.out_dir / "cyclictest.txt").read_text(errors="replace")
        th, ct, la = parse_verbose(text)
        cpus = [self.cpus[i] if 0 <= i < len(self.cpus) else -1 for i in range(len(self.cpus))]
        tl = Timeline.from_samples(th, ct, la, self.start_s or 0.0, self.interval_us, cpus)
        tl.save(self.out_dir / "hostlat.npz")
        return tl


def write_json(path: Path, doc: dict) -> None:
    path.write_text(json.dumps(doc, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
                    + "\n")
