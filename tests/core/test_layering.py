"""The packages form layers: each imports only the ones below it.

core <- bus <- firmware, plant <- planner <- rig <- benchmarks, fuzz.  Every
import statement counts, function-level ones included (the walk is over the
whole syntax tree).  firmware and plant share a layer and do not import each
other: they are separate processes that meet only on the bus.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from core.config import REPO_ROOT

RANK = {"core": 0, "bus": 1, "firmware": 2, "plant": 2, "planner": 3, "rig": 4, "benchmarks": 5, "fuzz": 5}


def imports(pkg: str):
    for f in sorted((REPO_ROOT / pkg).rglob("*.py")):
        tree = ast.parse(f.read_text(), filename=str(f))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                yield f.relative_to(REPO_ROOT), node.lineno, name


def upward(pkg: str) -> list[str]:
    out = []
    for path, line, name in imports(pkg):
        top = name.split(".")[0]
        if top in RANK and top != pkg and RANK[top] >= RANK[pkg]:
            out.append(f"{path}:{line}: {pkg} imports {name}")
    return out


@pytest.mark.parametrize("pkg", list(RANK))
def test_no_upward_or_sideways_import(pkg):
    assert upward(pkg) == []


def test_the_walk_sees_function_level_imports(tmp_path, monkeypatch):
    # the checker itself must catch an import hidden inside a function
    (tmp_path / "core").mkdir()
    (tmp_path / "core" / "x.py").write_text("def f():\n    from rig import cli\n")
    monkeypatch.setattr(sys.modules[__name__], "REPO_ROOT", tmp_path)
    assert upward("core") == ["core/x.py:2: core imports rig"]


@pytest.mark.slow
def test_importing_the_isr_pulls_in_no_yaml_and_no_bus():
    code = ("import sys, firmware.isr; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'yaml', 'core', 'bus', 'rig', 'can', 'cantools'}))")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "[]"
