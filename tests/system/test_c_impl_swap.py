"""A firmware engineer's own C implementation through the same checks (FW_C_IMPL=DIR).

The repository's port is copied to a directory of its own twice: once as
is, once with one deliberate change (the PID's stored previous error off by
one).  ``FW_C_IMPL=DIR`` then builds that directory instead of
firmware/c (apart, under build/c-impl/) and runs the full-state lockstep
on the golden scenario: the copy passes, the changed one fails, naming the
first differing field.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SRC = ROOT / "firmware" / "c"


def _impl(tmp: Path, name: str, change: tuple[str, str] | None) -> Path:
    d = tmp / name
    d.mkdir()
    for f in list(SRC.glob("*.c")) + list(SRC.glob("*.h")):
        if f.name != "fw_run.c":            # the runner is the rig's, not the implementation's
            shutil.copy2(f, d / f.name)
    if change is not None:
        p = d / "fw_pid.c"
        text = p.read_text()
        assert change[0] in text, f"the change's site {change[0]!r} is no longer in fw_pid.c"
        p.write_text(text.replace(change[0], change[1], 1))
    return d


def _check(impl: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, FW_C_IMPL=str(impl))
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider",
                           str(ROOT / "tests" / "firmware" / "test_c_isr.py"), "-k", "golden_scenario_full_state"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)


def test_own_implementation_runs_the_same_checks(tmp_path):
    same = _check(_impl(tmp_path, "copy", None))
    assert same.returncode == 0 and "1 passed" in same.stdout, same.stdout[-3000:] + same.stderr[-2000:]
    changed = _check(_impl(tmp_path, "changed", ("pid->e1 = e;", "pid->e1 = e + 1;")))
    assert changed.returncode == 1, changed.stdout[-3000:] + changed.stderr[-2000:]
    assert "pid.e1" in changed.stdout, changed.stdout[-3000:]
    built = ROOT / "build" / "c-impl"
    assert any(built.glob(f"*{tmp_path.name}*changed*/host/libfw.so")), "not built apart from build/c"
