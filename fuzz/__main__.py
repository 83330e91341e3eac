"""`python -m fuzz`: list | run TARGET... | replay TARGET FILE... | campaign | summary (fuzz/engine.py,
fuzz/campaign.py)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .campaign import measure_coverage, run_campaign
from .engine import REPO, random_inputs, replay, run, summary_line
from .names import TARGETS


def _count(text: str) -> int:
    v = int(float(text))
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an input count >= 1")
    return v


def _target(text: str) -> str:
    # (argparse's choices refuse an empty list for nargs="*")
    if text not in TARGETS and text != "all":
        raise argparse.ArgumentTypeError(f"{text!r}: no such target (allowed: {', '.join(TARGETS)}, all)")
    return text


def _engine_of(text: str) -> tuple[str, str]:
    name, _, engine = text.partition("=")
    if name not in TARGETS or engine not in ("atheris", "random"):
        raise argparse.ArgumentTypeError(f"{text!r}: expected TARGET=ENGINE (targets: {', '.join(TARGETS)}; "
                                         "engines: atheris, random)")
    return name, engine


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m fuzz", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("list", help="the targets")
    r = sub.add_parser("run", help="fuzz targets, one after the other in this process (atheris: one target)")
    r.add_argument("targets", nargs="+", choices=list(TARGETS) + ["all"])
    r.add_argument("--inputs", type=_count, default=1_000_000, help="inputs per target (default 1e6)")
    r.add_argument("--engine", choices=("atheris", "random"), default="atheris")
    r.add_argument("--seed", type=int, default=1)
    r.add_argument("--max-len", type=int, default=1024, help="longest input, bytes (default 1024)")
    r.add_argument("--rss-limit-mib", type=int, default=64, help="RSS growth that is a finding (default 64 MiB)")
    r.add_argument("--out", type=Path, default=REPO / "runs" / "fuzz")
    r.add_argument("--max-seconds", type=float, default=None, help="stop a target after this long (default: none)")
    r.add_argument("--dir", type=Path, default=None,
                   help="the target's directory (default <out>/<target>; one target only)")
    r.add_argument("--corpus", type=Path, default=None, help="the coverage-guided corpus (default <dir>/corpus)")
    rp = sub.add_parser("replay", help="run files through a target; exit 1 on any failure")
    rp.add_argument("target", choices=list(TARGETS))
    rp.add_argument("files", nargs="*", type=Path)
    rp.add_argument("--random", type=_count, default=None, metavar="N",
                    help="also the first N inputs of the random engine (with --seed)")
    rp.add_argument("--seed", type=int, default=1)
    c = sub.add_parser("campaign", help="every target (or those given) to --inputs each, in parallel niced "
                                        "child processes, resumable; <out>/summary.json")
    c.add_argument("targets", nargs="*", type=_target, default=[], help="targets (default: all)")
    c.add_argument("--inputs", type=_count, default=1_000_000, help="inputs per target (default 1e6)")
    c.add_argument("--jobs", type=_count, default=2, help="children at once (default 2)")
    c.add_argument("--engine", choices=("atheris", "random"), default="atheris")
    c.add_argument("--engine-of", action="append", default=[], type=_engine_of, metavar="TARGET=ENGINE",
                   help="another engine for one target (repeatable), e.g. firmware=random")
    c.add_argument("--seed", type=int, default=1, help="segment k of a target runs seed*1000+k (default 1)")
    c.add_argument("--segment", type=_count, default=100_000, help="inputs per child process (default 1e5)")
    c.add_argument("--nice", type=int, default=19, help="the children's nice increment (default 19)")
    c.add_argument("--max-len", type=int, default=1024, help="longest input, bytes (default 1024)")
    c.add_argument("--out", type=Path, default=REPO / "runs" / "fuzz-campaign")
    cv = sub.add_parser("coverage", help="line coverage of each target of a campaign over its corpus and findings "
                                         "plus N random-engine inputs, into <out>/summary.json")
    cv.add_argument("targets", nargs="*", type=_target, default=[], help="targets (default: all)")
    cv.add_argument("--out", type=Path, default=REPO / "runs" / "fuzz-campaign")
    cv.add_argument("--random", type=_count, default=2000, help="random-engine inputs replayed too (default 2000)")
    cv.add_argument("--seed", type=int, default=1)
    s = sub.add_parser("summary", help="one line per target from <out>/<target>/stats.json")
    s.add_argument("--out", type=Path, default=REPO / "runs" / "fuzz")
    a = p.parse_args(argv)
    if a.cmd == "list":
        for name in TARGETS:
            print(name)
        return 0
    if a.cmd == "summary":
        for st in sorted(a.out.glob("*/stats.json")):
            print(summary_line(json.loads(st.read_text())))
        return 0
    if a.cmd == "replay":
        files = [f for d in a.files for f in (sorted(x for x in d.iterdir() if x.suffix != ".txt")
                                               if d.is_dir() else [d])]
        extra = list(random_inputs(a.target, a.seed, a.random)) if a.random else []
        bad = replay(a.target, files, extra)
        for f, sig in bad:
            print(f"{f}: {sig}")
        print(f"replay {a.target}: {len(files) + len(extra)} inputs, {len(bad)} failing")
        return 1 if bad else 0
    if a.cmd == "coverage":
        return measure_coverage(a.out, a.targets, a.random, a.seed)
    if a.cmd == "campaign":
        return run_campaign(a.targets, a.inputs, a.jobs, a.engine, a.seed, a.segment, a.out, a.nice, a.max_len,
                            dict(a.engine_of))
    names = list(TARGETS) if "all" in a.targets else a.targets
    if (a.dir or a.corpus) and len(names) > 1:
        p.error("--dir and --corpus take one target")
    if a.engine == "atheris" and len(names) > 1:
        p.error("atheris runs one target per process (libFuzzer ends it): give one target")
    rc = 0
    for name in names:
        rc |= run(name, a.inputs, a.engine, a.seed, a.out, a.max_len, a.rss_limit_mib, a.max_seconds, a.dir,
                  a.corpus)
    return rc


if __name__ == "__main__":
    sys.exit(main())
