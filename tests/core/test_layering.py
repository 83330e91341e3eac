"""The packages form layers: each imports only the ones below it.

core <- bus <- firmware, plant <- planner <- rig <- benchmarks, fuzz.  Every
import statement counts, function-level ones included (the walk is over the
whole syntax tree).  firmware and plant share a layer and do not import each
other: they are separate processes that meet only on the bus.  Imports sit at
module top; inside a function only a heavy optional dependency (matplotlib,
the planner that pulls in scipy), under a comment that says why.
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


#: what may be imported inside a function (heavy, and off the common path)
HEAVY = ("matplotlib", "planner.plan", "planner.criterion", "planner.report", "dask", "distributed", "pyarrow",
         "atheris", "fuzz.targets")


def function_level(pkg: str) -> list[str]:
    """Function-level imports of a package that are not a commented heavy one."""
    out = []
    for f in sorted((REPO_ROOT / pkg).rglob("*.py")):
        lines = f.read_text().splitlines()
        tree = ast.parse("\n".join(lines), filename=str(f))
        for fn in ast.walk(tree):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                continue
            for node in ast.walk(fn):
                if node is fn or not isinstance(node, (ast.Import, ast.ImportFrom)):
                    continue
                if isinstance(node, ast.Import):
                    name = node.names[0].name
                else:
                    here = ".".join(f.relative_to(REPO_ROOT).with_suffix("").parts[:-node.level]) if node.level else ""
                    name = ".".join(x for x in (here, node.module) if x)
                i = node.lineno - 2          # the comment: above the run of imports it belongs to
                while i >= 0 and (lines[i].lstrip().startswith(("import ", "from ", "matplotlib.use"))
                                  or not lines[i].strip()):
                    i -= 1
                commented = i >= 0 and lines[i].lstrip().startswith("#")
                if not (name.startswith(HEAVY) and commented):
                    out.append(f"{f.relative_to(REPO_ROOT)}:{node.lineno}: {name}")
    return sorted(set(out))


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


@pytest.mark.parametrize("pkg", list(RANK))
def test_imports_at_module_top_but_heavy_optional_ones(pkg):
    assert function_level(pkg) == []


def test_a_function_level_import_needs_a_heavy_module_and_a_comment(tmp_path, monkeypatch):
    (tmp_path / "rig").mkdir()
    (tmp_path / "rig" / "x.py").write_text(
        "def f():\n    import json\n\n\ndef g():\n    import matplotlib\n\n\n"
        "def h():\n    # heavy: only for the plots\n    import matplotlib\n\n    matplotlib.use('Agg')\n"
        "    import matplotlib.pyplot as plt\n")
    monkeypatch.setattr(sys.modules[__name__], "REPO_ROOT", tmp_path)
    assert function_level("rig") == ["rig/x.py:2: json", "rig/x.py:6: matplotlib"]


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
