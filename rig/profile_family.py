"""A family of sheet-forging profiles inside the workspace, for control tests.

``family_profile(dwell_deg, depth_mm, base)`` is the shipped Table 3 profile
with its dwell (via points 4-5) centred on 180 deg, ``dwell_deg`` long, at
punch height ``depth_mm`` (within the blank: between the workpiece's top
surface -783.1 and its full depth -784.0, press.yaml); via points 3 and 6 keep
their angles and move with the depth so the approach and release keep their
shape.  ``write_family_profile`` writes it as YAML (the planner and the image
hash the file).  ``GRID`` is the family tests/system/test_control_family.py
runs: dwells 10-30 deg, depths across the blank, at 10, 20 and 30 r/min.
"""

from __future__ import annotations

import copy
from pathlib import Path

import yaml

from core.config import DEFAULT_PROFILE

DWELLS_DEG = (10.0, 20.0, 30.0)
DEPTHS_MM = (-783.4, -784.0)
RPMS = (10.0, 20.0, 30.0)
GRID = [(d, y, r) for d in DWELLS_DEG for y in DEPTHS_MM for r in RPMS]


def family_profile(dwell_deg: float, depth_mm: float, base: str | Path = DEFAULT_PROFILE) -> dict:
    raw = yaml.safe_load(Path(base).read_text())
    raw = copy.deepcopy(raw)
    if not 2.0 <= dwell_deg <= 34.0:
        raise ValueError(f"dwell {dwell_deg} deg outside 2 .. 34 (via points 3 and 6 are at 162.72 / 197.28)")
    vias = {v["point"]: v for v in raw["via_points"]}
    base_depth = vias[4]["position_mm"]
    d = depth_mm - base_depth
    vias[4]["angle_deg"] = 180.0 - dwell_deg / 2
    vias[5]["angle_deg"] = 180.0 + dwell_deg / 2
    for p in (3, 4, 5, 6):
        vias[p]["position_mm"] = round(vias[p]["position_mm"] + d, 6)
    raw["name"] = f"family_d{dwell_deg:g}_y{abs(depth_mm):g}"
    raw["description"] = f"family: dwell {dwell_deg:g} deg at {depth_mm:g} mm"
    raw["forming_load"]["onset_position_mm"] = vias[3]["position_mm"]
    return raw


def write_family_profile(dwell_deg: float, depth_mm: float, out_dir: str | Path) -> Path:
    raw = family_profile(dwell_deg, depth_mm)
    path = Path(out_dir) / f"{raw['name']}.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path
