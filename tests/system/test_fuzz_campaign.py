"""`python -m fuzz campaign`: child processes per segment, the summary, resuming, the coverage step."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from fuzz.campaign import code_version

REPO = Path(__file__).resolve().parents[2]


def _campaign(out: Path, inputs: int, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fuzz", "campaign", "hub", "inject_plan", "--inputs", str(inputs),
                           "--segment", "300", "--jobs", "2", "--engine", "atheris", "--engine-of", "hub=random",
                           "--nice", "0", "--out", str(out), *extra],
                          cwd=REPO, capture_output=True, text=True, timeout=600)


def test_a_campaign_counts_its_segments_and_resumes(tmp_path):
    out = tmp_path / "c"
    p = _campaign(out, 500)
    assert p.returncode == 0, p.stdout + p.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["all_done"] and s["violations"] == 0 and s["escaped"] == 0
    for name in ("hub", "inject_plan"):
        t = s["targets"][name]
        assert t["inputs"] == 500 and t["done"] and t["inputs_per_s"] > 0 and t["cpu_s"] >= 0
        # 300 + 200, each segment with its own recorded seed
        assert [g["inputs"] for g in t["segments"]] == [300, 200]
        assert [g["seed"] for g in t["segments"]] == [1000, 1001]
        # the code each segment ran is recorded (this checkout's commit)
        assert t["code"] == [code_version()] and all(g["code"] == code_version() for g in t["segments"])
    assert s["targets"]["hub"]["engine"] == "random" and s["targets"]["hub"]["coverage"]["libfuzzer_cov"] is None
    assert s["targets"]["inject_plan"]["coverage"]["libfuzzer_cov"] > 0      # the coverage-guided engine's counters
    assert any((out / "inject_plan" / "corpus").iterdir())

    # started again with a larger plan: only what is missing runs, in new segments
    p = _campaign(out, 700)
    assert p.returncode == 0, p.stdout + p.stderr
    s = json.loads((out / "summary.json").read_text())
    for name in ("hub", "inject_plan"):
        t = s["targets"][name]
        assert t["inputs"] == 700 and [g["inputs"] for g in t["segments"]] == [300, 200, 200]
    assert "500 done before" in p.stdout

    # resumed on one of its targets: the other stays in the summary as it is
    p = subprocess.run([sys.executable, "-m", "fuzz", "campaign", "hub", "--inputs", "800", "--segment", "300",
                        "--engine", "random", "--nice", "0", "--out", str(out)],
                       cwd=REPO, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["targets"]["hub"]["inputs"] == 800
    kept = s["targets"]["inject_plan"]
    assert kept["inputs"] == 700 and kept["engine"] == "atheris" and len(kept["segments"]) == 3
    assert s["all_done"]                # each to its own plan: inject_plan 700, hub 800

    # line coverage of the instrumented packages over the corpus and sampled inputs
    p = subprocess.run([sys.executable, "-m", "fuzz", "coverage", "inject_plan", "--out", str(out), "--random", "50"],
                       cwd=REPO, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    cov = json.loads((out / "summary.json").read_text())["targets"]["inject_plan"]["coverage"]
    assert 0 < cov["lines_percent"] <= 100 and "bus/inject/plan.py" in cov["files"]
