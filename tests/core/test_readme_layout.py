"""README's layout table names every top-level folder, every subpackage and every docs/ page."""

from __future__ import annotations

import re

from core.config import REPO_ROOT

#: made by make, pip, pytest or a run; not part of the tree (.gitignore)
GENERATED = {".git", ".venv", ".pytest_cache", ".hypothesis", ".cache", "runs", "out", "build", "__pycache__"}


def layout() -> dict[str, str]:
    """README's layout table: path -> what it holds."""
    text = (REPO_ROOT / "README.md").read_text()
    head = text.index("| path | what it holds |")
    rows = {}
    for line in text[head:].splitlines()[2:]:
        if not line.startswith("|"):
            break
        path, what = (c.strip() for c in line.strip("|").split("|", 1))
        rows[path.strip("`")] = what
    return rows


def test_every_top_level_folder_has_a_row():
    folders = {p.name + "/" for p in REPO_ROOT.iterdir() if p.is_dir() and p.name not in GENERATED
               and not p.name.endswith(".egg-info") and (not p.name.startswith(".") or p.name == ".ci")}
    assert folders == set(layout())


def test_every_subpackage_and_config_folder_is_named_in_its_row():
    rows = layout()
    missing = []
    for top in ("core", "bus", "firmware", "plant", "planner", "rig", "config", "tests"):
        for sub in (REPO_ROOT / top).iterdir():
            if top == "tests" and (REPO_ROOT / sub.name / "__init__.py").exists():
                continue                    # tests/<package>/
            if sub.is_dir() and sub.name not in GENERATED and f"`{sub.name}/`" not in rows[f"{top}/"] \
                    and f"`{sub.name}/*" not in rows[f"{top}/"] and f"`tests/{sub.name}/`" not in rows[f"{top}/"]:
                missing.append(f"{top}/{sub.name}/")
    assert missing == []


def test_every_docs_page_is_named():
    pages = {p.name for p in (REPO_ROOT / "docs").glob("*.md")}
    named = set(re.findall(r"`([\w.-]+\.md)`", layout()["docs/"]))
    assert pages == named
