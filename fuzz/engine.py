"""Running a target: the coverage-guided engine (atheris / libFuzzer) or a seeded random one.

``run(target_name, inputs, engine, seed, out)``:

1. builds the target (fuzz/targets.py) and, for a target with
   ``self_check``, runs that many seeded inputs twice each and compares
   what they did (``Target.digest``): the per-input reset must be exact;
2. fuzzes ``inputs`` inputs: ``atheris`` instruments the packages of the
   code under test (fuzz/names.py ``INSTRUMENT``) as they are imported
   (``atheris.instrument_imports``: the targets are imported only then) and
   lets libFuzzer mutate towards new
   coverage (``-runs``, ``-seed``, ``-max_len``; the inputs that added
   coverage are kept in ``<out>/<target>/corpus``); ``random`` draws
   lengths and bytes from ``random.Random(seed)`` (no extra dependency);
3. on every input: an exception escaping the target (a ``Finding`` or any
   other) is caught, its input written to ``<out>/<target>/crashes/<sha1>``
   with the traceback beside it (``.txt``), and counted by signature
   (exception type and innermost frame in the project); the campaign goes on.
   Every ``RSS_EVERY`` inputs and every 10 s the process's RSS is sampled;
   growth past ``rss_limit_mib`` over the first sample after the warm-up
   (4096 inputs or 30 s) is a finding (``memory``);
4. writes ``<out>/<target>/stats.json`` (inputs, seconds, inputs/s, CPU
   seconds and inputs per CPU second -- the rate that does not depend on
   the machine's load --, load average before and after, findings, RSS,
   the target's own counters) at the end, every ``STATS_EVERY`` inputs and
   every 10 s (libFuzzer ends the process itself after ``-runs``; at
   ``max_seconds`` the engine writes the stats and ends it).

``replay(target_name, paths)`` runs files (a regression corpus) through a
target and returns the failures.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import re
import sys
import time
import traceback
from pathlib import Path

from .names import INSTRUMENT

RSS_EVERY = 4096
STATS_EVERY = 1 << 15
MAX_SIGNATURES = 20
REPO = Path(__file__).resolve().parent.parent


def rss_kib() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * (os.sysconf("SC_PAGE_SIZE") // 1024)


def signature(exc: BaseException) -> str:
    tb = traceback.extract_tb(exc.__traceback__)
    ours = [f for f in tb if str(REPO) in f.filename and "/fuzz/" not in f.filename] or tb[-1:]
    f = ours[-1] if ours else None
    where = f"{Path(f.filename).relative_to(REPO) if str(REPO) in f.filename else f.filename}:{f.lineno}" if f else "?"
    head = re.sub(r"-?\b(0x)?[0-9a-f]*\d[0-9a-f]*\b", "N", str(exc).split("\n")[0].split(";")[0])[:100]
    kind = type(exc).__name__
    return f"{kind} at {where}" + (f": {head}" if kind == "Finding" else "")


class Campaign:
    def __init__(self, name: str, inputs: int, engine: str, seed: int, out: Path, max_len: int,
                 rss_limit_mib: int, target_dir: Path | None = None, corpus: Path | None = None) -> None:
        self.name, self.inputs, self.engine, self.seed = name, inputs, engine, seed
        self.dir = target_dir or out / name
        self.crashes = self.dir / "crashes"
        self.corpus = corpus or self.dir / "corpus"
        for d in (self.crashes, self.corpus):
            d.mkdir(parents=True, exist_ok=True)
        self.max_len = max_len
        self.rss_limit = rss_limit_mib * 1024
        if engine == "atheris":
            # the coverage-guided engine: only `make fuzz` needs it (pyproject extra "fuzz")
            import atheris

            # instrument the code under test only (imported here, first): libraries (numpy,
            # yaml, cantools) would cost minutes to instrument and slow every input, and
            # the harness's own branches are no coverage of the target (fuzz/names.py)
            with atheris.instrument_imports(include=list(INSTRUMENT[name])):
                # heavy: the code under test, imported under the instrumentation
                from .targets import make
        else:
            # heavy: the code under test (not imported by `list` or `summary`)
            from .targets import make
        self.target = make(name)
        self.done = 0
        self.findings: dict[str, int] = {}
        self.examples: dict[str, str] = {}
        self.rss: list[tuple[int, int]] = []
        self.rss_base: int | None = None
        self.memory_finding = False
        self.load0 = os.getloadavg()
        self.t0 = time.monotonic()
        self.cpu0 = time.process_time()
        self.self_check: dict | None = None
        self._written = self.t0
        self.max_seconds: float | None = None

    # -- the reset self-check ---------------------------------------------------
    def check_reset(self) -> bool:
        n = self.target.self_check
        if not n:
            return True
        rng = random.Random(f"self-check:{self.seed}")
        bad = 0
        for _ in range(n):
            data = rng.randbytes(rng.randint(0, min(self.max_len, 600)))
            out = []
            for _ in range(2):
                try:
                    self.target(data)
                    out.append(self.target.digest())
                except Exception as exc:   # noqa: BLE001 -- compared like any outcome
                    out.append(("exception", signature(exc)))
            if out[0] != out[1]:
                bad += 1
        self.self_check = {"inputs": n, "differing": bad}
        return bad == 0

    # -- one input --------------------------------------------------------------------
    def one(self, data: bytes) -> None:
        try:
            self.target(data)
        except Exception as exc:   # noqa: BLE001 -- every escaped exception is a finding
            self._record(exc, data)
        self.done += 1
        d = self.done
        if d % RSS_EVERY == 0:
            self._memory(d)
        if d % STATS_EVERY == 0 or d == self.inputs:
            self.write_stats()
        elif d % 256 == 0 and time.monotonic() - self._written > 10.0:
            self._memory(d)
            self.write_stats()

    def _record(self, exc: BaseException, data: bytes) -> None:
        sig = signature(exc)
        first = sig not in self.findings
        self.findings[sig] = self.findings.get(sig, 0) + 1
        if first and len(self.findings) <= MAX_SIGNATURES:
            h = hashlib.sha1(data).hexdigest()
            (self.crashes / h).write_bytes(data)
            (self.crashes / f"{h}.txt").write_text(sig + "\n\n" + "".join(traceback.format_exception(exc)))
            self.examples[sig] = h
            print(f"fuzz {self.name}: finding after {self.done} inputs: {sig} (input {self.crashes / h})",
                  file=sys.stderr, flush=True)

    def _memory(self, d: int) -> None:
        v = rss_kib()
        self.rss.append((d, v))
        if self.rss_base is None and (d >= RSS_EVERY or time.monotonic() - self.t0 >= 30.0):
            self.rss_base = v           # after the warm-up: 4096 inputs or 30 s, whichever first
        if self.rss_base is not None and v - self.rss_base > self.rss_limit and not self.memory_finding:
            self.memory_finding = True
            self.findings["memory"] = 1
            print(f"fuzz {self.name}: RSS grew {v - self.rss_base} KiB after {d} inputs", file=sys.stderr)

    def write_stats(self) -> dict:
        dt = time.monotonic() - self.t0
        cpu = time.process_time() - self.cpu0
        base = self.rss_base
        last = self.rss[-1][1] if self.rss else rss_kib()
        st = {
            "target": self.name, "engine": self.engine, "seed": self.seed, "inputs": self.done,
            "inputs_planned": self.inputs, "seconds": round(dt, 3),
            "inputs_per_s": round(self.done / dt, 1) if dt > 0 else None,
            "cpu_s": round(cpu, 3), "inputs_per_cpu_s": round(self.done / cpu, 1) if cpu > 0 else None,
            "load_avg_start": list(self.load0), "load_avg_now": list(os.getloadavg()),
            "findings": dict(sorted(self.findings.items())), "finding_inputs": self.examples,
            "escaped": sum(v for k, v in self.findings.items() if not k.startswith("Finding") and k != "memory"),
            "violations": sum(v for k, v in self.findings.items() if k.startswith("Finding")),
            "rss_kib": {"base": base, "last": last, "growth": (last - base) if base is not None else None,
                        "limit_kib": self.rss_limit, "samples": len(self.rss)},
            "self_check": self.self_check, "max_seconds": self.max_seconds,
            "target_stats": self.target.stats(),
            "nice": os.nice(0),
        }
        tmp = self.dir / "stats.json.tmp"
        tmp.write_text(json.dumps(st, indent=1, default=str) + "\n")
        tmp.replace(self.dir / "stats.json")
        self._written = time.monotonic()
        return st

    # -- the engines -----------------------------------------------------------------------
    def run_random(self) -> dict:
        end = None if self.max_seconds is None else self.t0 + self.max_seconds
        for data in random_inputs(self.name, self.seed, self.inputs, self.max_len):
            self.one(data)
            if end is not None and self.done % 256 == 0 and time.monotonic() > end:
                break
        st = self.write_stats()
        close = getattr(self.target, "close", None)
        if close:
            close()
        return st

    def run_atheris(self) -> None:
        # the coverage-guided engine (pyproject extra "fuzz")
        import atheris

        args = [sys.argv[0], f"-runs={self.inputs}", f"-seed={self.seed or 1}", f"-max_len={self.max_len}",
                "-rss_limit_mb=4096", "-print_final_stats=1", "-reload=0", "-len_control=0",
                f"-artifact_prefix={self.crashes}/", str(self.corpus)]
        done = self.inputs
        end = [float("inf")]

        def one(data: bytes) -> None:
            self.one(data)
            if self.done >= done:
                self.write_stats()
            elif self.done % 256 == 0 and time.monotonic() > end[0]:
                # the time limit: the last stats first (libFuzzer's -max_total_time would exit without them);
                # the corpus is on disk already (libFuzzer writes each new input as it finds it)
                st = self.write_stats()
                print(summary_line(st), flush=True)
                sys.stderr.flush()
                os._exit(0)

        atheris.Setup(args, one)
        self.t0 = self._written = time.monotonic()      # the rate counts fuzzing, not instrumenting
        self.cpu0 = time.process_time()
        if self.max_seconds is not None:
            end[0] = self.t0 + self.max_seconds
        atheris.Fuzz()


def run(name: str, inputs: int, engine: str = "atheris", seed: int = 1, out: Path | None = None,
        max_len: int = 1024, rss_limit_mib: int = 64, max_seconds: float | None = None,
        target_dir: Path | None = None, corpus: Path | None = None) -> int:
    out = out or REPO / "runs" / "fuzz"
    c = Campaign(name, inputs, engine, seed, out, max_len, rss_limit_mib, target_dir, corpus)
    c.max_seconds = max_seconds
    print(f"fuzz {name}: {inputs} inputs, engine {engine}, seed {seed}, out {c.dir}", flush=True)
    if not c.check_reset():
        c.write_stats()
        print(f"fuzz {name}: the per-input reset is not exact ({c.self_check})", file=sys.stderr)
        return 1
    if engine == "atheris":
        c.run_atheris()         # does not return: libFuzzer exits after -runs
        return 0
    st = c.run_random()
    print(summary_line(st))
    return 1 if st["findings"] else 0


def summary_line(st: dict) -> str:
    return (f"fuzz {st['target']}: {st['inputs']} inputs in {st['seconds']} s = {st['inputs_per_s']} inputs/s, "
            f"{st['violations']} violations, {st['escaped']} escaped exceptions, "
            f"RSS growth {st['rss_kib']['growth']} KiB, findings {st['findings'] or 'none'}")


def random_inputs(name: str, seed: int, n: int, max_len: int = 1024):
    """The first ``n`` inputs the random engine draws for ``name`` and ``seed``."""
    rng = random.Random(f"fuzz:{name}:{seed}")
    for _ in range(n):
        yield rng.randbytes(rng.randint(0, max_len))


def replay(name: str, paths, extra=()) -> list[tuple[str, str]]:
    """Run every file (then every byte string of ``extra``) through target ``name``:
    [(file or "input N", signature)] of the failures."""
    # heavy: the code under test
    from .targets import make

    t = make(name)
    bad = []
    items = [(str(p), Path(p).read_bytes) for p in paths]
    for i, data in enumerate(extra):
        items.append((f"input {i}", lambda d=data: d))
    for label, get in items:
        try:
            t(get())
        except Exception as exc:   # noqa: BLE001 -- reported to the caller
            bad.append((label, signature(exc)))
    close = getattr(t, "close", None)
    if close:
        close()
    return bad
