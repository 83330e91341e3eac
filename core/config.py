"""Schemas and loaders for the machine file and the motion profiles.

``load_machine(path)`` and ``load_profile(path)`` return read-only
``Section`` trees (attribute access) built from the validated YAML.  Each
schema field states its unit and allowed range; the ranges are physical
plausibility bounds for a press of this class, wide enough for variants of
the machine and narrow enough to catch a unit slip (metres for millimetres,
r/s for r/min).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, Iterator, Mapping

from .schema import Bool, Check, ConfigError, Int, List, Map, Num, Str, increasing, load

REPO_ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = REPO_ROOT / "config"
DEFAULT_MACHINE = CONFIG_DIR / "press.yaml"
DEFAULT_PROFILE = CONFIG_DIR / "profiles" / "sheet_forging.yaml"


class Section(Mapping[str, Any]):
    """A read-only view of a validated mapping with attribute access."""

    __slots__ = ("_d", "_name")

    def __init__(self, d: Mapping[str, Any], name: str = ""):
        object.__setattr__(self, "_d", {k: _wrap(v, f"{name}.{k}" if name else k) for k, v in d.items()})
        object.__setattr__(self, "_name", name)

    def __getattr__(self, key: str) -> Any:
        try:
            return self._d[key]
        except KeyError:
            raise AttributeError(f"{self._name or 'config'} has no key {key!r}") from None

    def __setattr__(self, key: str, value: Any) -> None:
        raise AttributeError("configuration sections are read-only")

    def __getitem__(self, key: str) -> Any:
        return self._d[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._d)

    def __len__(self) -> int:
        return len(self._d)

    def to_dict(self) -> dict[str, Any]:
        return {k: _unwrap(v) for k, v in self._d.items()}

    def __repr__(self) -> str:
        return f"Section({self.to_dict()!r})"


def _wrap(v: Any, name: str) -> Any:
    if isinstance(v, dict):
        return Section(v, name)
    if isinstance(v, list):
        return tuple(_wrap(x, f"{name}[{i}]") for i, x in enumerate(v))
    return v


def _unwrap(v: Any) -> Any:
    if isinstance(v, Section):
        return v.to_dict()
    if isinstance(v, tuple):
        return [_unwrap(x) for x in v]
    return v


# --------------------------------------------------------------------------
# Machine (config/press.yaml)
# --------------------------------------------------------------------------

_LENGTH = dict(unit="mm")
#: crank speed bounds: the machine's simulation speed, a profile's speed and ``--rpm``
CRANK_SPEED_RPM = Num(lo=1.0, hi=120.0, unit="r/min")


def _linkage_fields(dev: bool) -> dict[str, Num]:
    """Nominal geometry, or (dev=True) the as-built deviations from it."""
    if dev:
        span = dict(lo=-2.0, hi=2.0, unit="mm")
        return {
            "crank_radius_mm": Num(**span),
            "upper_link_mm": Num(**span),
            "middle_link_mm": Num(**span),
            "lower_link_mm": Num(**span),
            "slider_guide_x_mm": Num(**span),
            "slider_ref_y_mm": Num(**span),
            "punch_guide_x_mm": Num(**span),
            "crank_phase_deg": Num(lo=-1.0, hi=1.0, unit="deg"),
        }
    return {
        "crank_radius_mm": Num(lo=5.0, hi=500.0, **_LENGTH),
        "upper_link_mm": Num(lo=10.0, hi=3000.0, **_LENGTH),
        "middle_link_mm": Num(lo=10.0, hi=3000.0, **_LENGTH),
        "lower_link_mm": Num(lo=10.0, hi=3000.0, **_LENGTH),
        "slider_guide_x_mm": Num(lo=-3000.0, hi=3000.0, **_LENGTH),
        "slider_ref_y_mm": Num(lo=-3000.0, hi=3000.0, **_LENGTH),
        "slider_ref_s_mm": Num(lo=-500.0, hi=500.0, **_LENGTH),
        "punch_guide_x_mm": Num(lo=-3000.0, hi=3000.0, **_LENGTH),
        "crank_phase_deg": Num(lo=-360.0, hi=360.0, unit="deg"),
    }


def _servo_rule(s: dict) -> tuple[str, str] | None:
    if s["max_torque_nm"] < s["rated_torque_nm"]:
        return ("max_torque_nm", f"{s['max_torque_nm']} is below rated_torque_nm {s['rated_torque_nm']}")
    if s["max_speed_rpm"] < s["rated_speed_rpm"]:
        return ("max_speed_rpm", f"{s['max_speed_rpm']} is below rated_speed_rpm {s['rated_speed_rpm']}")
    return None


def _command_rule(s: dict) -> tuple[str, str] | None:
    if not s["slider_min_mm"] < s["slider_max_mm"]:
        return ("slider_max_mm", f"{s['slider_max_mm']} must be greater than slider_min_mm {s['slider_min_mm']}")
    return None


def _drive_rule(s: dict) -> tuple[str, str] | None:
    sync = 120.0 * s["supply_hz"] / s["motor_poles"]
    if not s["motor_rated_speed_rpm"] < sync:
        return (
            "motor_rated_speed_rpm",
            f"{s['motor_rated_speed_rpm']} r/min must be below the synchronous speed {sync:g} r/min "
            f"({s['motor_poles']} poles at {s['supply_hz']:g} Hz)",
        )
    return None


def _workpiece_rule(s: dict) -> tuple[str, str] | None:
    if not s["full_depth_mm"] < s["top_surface_mm"]:
        return (
            "full_depth_mm",
            f"{s['full_depth_mm']} mm must be below top_surface_mm {s['top_surface_mm']} mm (y is up)",
        )
    return None


MACHINE_SCHEMA = Map(
    fields={
        "linkage": Map(fields=_linkage_fields(dev=False)),
        "as_built": Map(fields=_linkage_fields(dev=True)),
        "servo": Check(
            inner=Map(
                fields={
                    "rated_power_kw": Num(lo=0.05, hi=200.0, unit="kW"),
                    "rated_torque_nm": Num(lo=0.1, hi=1000.0, unit="N*m"),
                    "max_torque_nm": Num(lo=0.1, hi=3000.0, unit="N*m"),
                    "rated_speed_rpm": Num(lo=100.0, hi=10000.0, unit="r/min"),
                    "max_speed_rpm": Num(lo=100.0, hi=10000.0, unit="r/min"),
                    "rotor_inertia_kgm2": Num(lo=1e-6, hi=1.0, unit="kg*m^2"),
                    "encoder_counts_per_rev": Int(lo=256, hi=1 << 24, unit="counts/rev"),
                }
            ),
            rule=_servo_rule,
        ),
        "ballscrew": Map(
            fields={
                "lead_mm": Num(lo=1.0, hi=100.0, unit="mm/rev"),
                "efficiency": Num(lo=0.3, hi=1.0),
                "screw_inertia_kgm2": Num(lo=0.0, hi=1.0, unit="kg*m^2"),
                "slider_mass_kg": Num(lo=0.1, hi=5000.0, unit="kg"),
                "backlash_mm": Num(lo=0.0, hi=0.5, unit="mm"),
                "guide_friction_n": Num(lo=0.0, hi=1e5, unit="N"),
            }
        ),
        "crank_drive": Check(
            inner=Map(
                fields={
                    "motor_rated_power_kw": Num(lo=0.1, hi=1000.0, unit="kW"),
                    "motor_poles": Int(lo=2, hi=16),
                    "supply_hz": Num(lo=40.0, hi=70.0, unit="Hz"),
                    "motor_rated_speed_rpm": Num(lo=100.0, hi=4000.0, unit="r/min"),
                    "belt_ratio": Num(lo=1.0, hi=20.0),
                    "flywheel_inertia_kgm2": Num(lo=0.01, hi=10000.0, unit="kg*m^2"),
                    "gear_ratio": Num(lo=1.0, hi=200.0),
                    "motor_rotor_inertia_kgm2": Num(lo=1e-5, hi=100.0, unit="kg*m^2"),
                    "crank_inertia_kgm2": Num(lo=0.0, hi=1e5, unit="kg*m^2"),
                    "drive_efficiency": Num(lo=0.5, hi=1.0),
                    "idle_loss_kw": Num(lo=0.0, hi=500.0, unit="kW"),
                }
            ),
            rule=_drive_rule,
        ),
        "clutch_brake": Map(
            fields={
                "response_ms": Num(lo=0.0, hi=1000.0, unit="ms"),
                "brake_torque_nm": Num(lo=1.0, hi=1e7, unit="N*m"),
                "stop_on_amplifier_alarm": Bool(),
                "record_after_stop_ms": Num(lo=0.0, hi=60000.0, unit="ms"),
            }
        ),
        "crank_encoder": Map(
            fields={
                "pulses_per_rev": Int(lo=100, hi=1 << 20, unit="pulses/rev"),
                "index_offset_pulses": Int(lo=0, hi=(1 << 20) - 1, unit="pulses"),
            }
        ),
        "linear_encoder": Map(
            fields={
                "mm_per_count": Num(lo=1e-4, hi=1.0, unit="mm/count"),
                "zero_position_mm": Num(lo=-3000.0, hi=3000.0, unit="mm"),
                "noise_rms_mm": Num(lo=0.0, hi=0.1, unit="mm"),
            }
        ),
        "servo_command": Check(
            inner=Map(
                fields={
                    "units_per_motor_rev": Int(lo=1, hi=1 << 24, unit="units/rev"),
                    "slider_min_mm": Num(lo=-500.0, hi=500.0, unit="mm"),
                    "slider_max_mm": Num(lo=-500.0, hi=500.0, unit="mm"),
                    "lead_pulses": Int(lo=0, hi=100, unit="pulses"),
                }
            ),
            rule=_command_rule,
        ),
        "safety": Map(
            fields={
                "die_floor_mm": Num(lo=-3000.0, hi=3000.0, unit="mm"),
            }
        ),
        # Plant dynamics (plant/): amplifier loops, frame, workpiece, start state.
        "amplifier": Map(
            fields={
                "sample_us": Num(lo=10.0, hi=1000.0, unit="us"),
                "position_gain_rad_s": Num(lo=1.0, hi=1000.0, unit="rad/s"),
                "feed_forward_gain": Num(lo=0.0, hi=1.0),
                "speed_gain_rad_s": Num(lo=10.0, hi=10000.0, unit="rad/s"),
                "speed_integral_ms": Num(lo=0.5, hi=1000.0, unit="ms"),
                "current_lag_ms": Num(lo=0.01, hi=10.0, unit="ms"),
                "command_latency_us": Num(lo=0.0, hi=10000.0, unit="us"),
                "command_timeout_ms": Num(lo=1.0, hi=10000.0, unit="ms"),
                "quick_stop_ms": Num(lo=1.0, hi=10000.0, unit="ms"),
                "following_error_limit_rev": Num(lo=0.01, hi=1000.0, unit="rev"),
                "brake_torque_nm": Num(lo=0.0, hi=3000.0, unit="N*m"),
                "command_conflict_window": Int(lo=1, hi=31, unit="commands"),
                "command_conflict_max": Int(lo=0, hi=30, unit="commands"),
            }
        ),
        "frame": Map(
            fields={
                "stiffness_kn_per_mm": Num(lo=1.0, hi=1e6, unit="kN/mm"),
                "ram_mass_kg": Num(lo=0.0, hi=1e5, unit="kg"),
            }
        ),
        "workpiece": Check(
            inner=Map(
                fields={
                    "top_surface_mm": Num(lo=-3000.0, hi=3000.0, unit="mm"),
                    "full_depth_mm": Num(lo=-3000.0, hi=3000.0, unit="mm"),
                    "peak_force_kn": Num(lo=0.0, hi=2500.0, unit="kN"),
                    "hardening_exponent": Num(lo=1.0, hi=4.0),
                    "elastic_stiffness_kn_per_mm": Num(lo=1.0, hi=1e6, unit="kN/mm"),
                }
            ),
            rule=_workpiece_rule,
        ),
        "simulation": Map(
            fields={
                "crank_speed_rpm": CRANK_SPEED_RPM,
                "start_crank_pulse": Int(lo=0, hi=(1 << 20) - 1, unit="pulses"),
                "start_slider_mm": Num(lo=-500.0, hi=500.0, unit="mm"),
                "noise_seed": Int(lo=0, hi=(1 << 63) - 1),
            }
        ),
    }
)


def _machine_rule(m: dict) -> tuple[str, str] | None:
    ce = m["crank_encoder"]
    if ce["index_offset_pulses"] >= ce["pulses_per_rev"]:
        return (
            "crank_encoder.index_offset_pulses",
            f"{ce['index_offset_pulses']} is out of range (allowed integer 0 .. {ce['pulses_per_rev'] - 1} pulses)",
        )
    floor, depth = m["safety"]["die_floor_mm"], m["workpiece"]["full_depth_mm"]
    if not floor < depth:
        return (
            "safety.die_floor_mm",
            f"{floor} mm must be below workpiece.full_depth_mm {depth} mm (the planned forming depth; y is up)",
        )
    start = m["simulation"]["start_crank_pulse"]
    if start >= ce["pulses_per_rev"]:
        return (
            "simulation.start_crank_pulse",
            f"{start} is out of range (allowed integer 0 .. {ce['pulses_per_rev'] - 1} pulses)",
        )
    return None


MACHINE_SCHEMA_CHECKED = Check(inner=MACHINE_SCHEMA, rule=_machine_rule)


def load_machine(path: str | Path = DEFAULT_MACHINE, *, data: Any = None) -> Section:
    """Load and validate the machine file.  ``data`` validates an already
    parsed mapping as if it came from ``path`` (used by tests)."""
    kw = {} if data is None else {"data": data}
    return Section(load(path, MACHINE_SCHEMA_CHECKED, **kw))


# --------------------------------------------------------------------------
# Motion profile (config/profiles/*.yaml)
# --------------------------------------------------------------------------

VIA_POINT = Map(
    fields={
        "point": Int(lo=1, hi=1000),
        "angle_deg": Num(lo=0.0, hi=360.0, unit="deg"),
        "position_mm": Num(lo=-3000.0, hi=3000.0, unit="mm"),
        "velocity_mm_s": Num(lo=-5000.0, hi=5000.0, unit="mm/s", optional=True),
        "acceleration_mm_s2": Num(lo=-1e6, hi=1e6, unit="mm/s^2", optional=True),
    }
)


def _profile_rule(p: dict) -> tuple[str, str] | None:
    vias = p["via_points"]
    angles = [v["angle_deg"] for v in vias]
    bad = increasing(angles)
    if bad is not None:
        return (
            f"via_points[{bad}].angle_deg",
            f"{angles[bad]} does not increase (previous point is at {angles[bad - 1]} deg; "
            "via points must be strictly increasing in crank angle)",
        )
    if angles[0] != 0.0 or angles[-1] != 360.0:
        return ("via_points", f"must start at 0 deg and end at 360 deg (got {angles[0]} .. {angles[-1]})")
    if abs(vias[0]["position_mm"] - vias[-1]["position_mm"]) > 1e-9:
        return (
            "via_points[-1].position_mm",
            f"{vias[-1]['position_mm']} must equal the first point's {vias[0]['position_mm']} (the cycle is closed)",
        )
    numbers = [v["point"] for v in vias]
    if numbers != list(range(1, len(vias) + 1)):
        return ("via_points", f"point numbers must run 1..{len(vias)} in order (got {numbers})")
    for i, v in enumerate(vias):
        if v["velocity_mm_s"] is not None and v["acceleration_mm_s2"] is not None:
            return (
                f"via_points[{i}]",
                "a cubic section end takes a velocity (clamped) or an acceleration (natural), not both",
            )
    dwell_points: set[int] = set()
    for j, d in enumerate(p["dwells"]):
        a, b = d["from_point"], d["to_point"]
        if not (1 <= a < b <= len(vias)) or b != a + 1:
            return (f"dwells[{j}]", f"from_point/to_point must be consecutive via points 1..{len(vias)} (got {a}..{b})")
        if vias[a - 1]["position_mm"] != vias[b - 1]["position_mm"]:
            return (f"dwells[{j}]", f"points {a} and {b} must have the same position to dwell")
        dwell_points.update((a, b))
    ends = {1, len(vias)} | dwell_points
    for i, v in enumerate(vias):
        if v["point"] not in ends and (v["velocity_mm_s"] is not None or v["acceleration_mm_s2"] is not None):
            return (
                f"via_points[{i}]",
                "only section ends (the cycle ends and the dwell ends) may carry a velocity or acceleration",
            )
    w = p["window_deg"]
    if not w["start"] < w["end"]:
        return ("window_deg.end", f"{w['end']} must be greater than start {w['start']}")
    return None


PROFILE_SCHEMA = Check(
    inner=Map(
        fields={
            "name": Str(),
            "description": Str(optional=True, default=""),
            "crank_speed_rpm": CRANK_SPEED_RPM,
            "segments": Int(lo=36, hi=3600),
            "window_deg": Map(
                fields={
                    "start": Num(lo=0.0, hi=360.0, unit="deg"),
                    "end": Num(lo=0.0, hi=360.0, unit="deg"),
                }
            ),
            "return_blend_deg": Num(lo=1.0, hi=170.0, unit="deg"),
            "via_points": List(item=VIA_POINT, min_len=3, max_len=1000),
            "dwells": List(
                item=Map(fields={"from_point": Int(lo=1, hi=1000), "to_point": Int(lo=1, hi=1000)}),
                max_len=100,
            ),
            "servo_limits": Map(
                fields={
                    "max_speed_rpm": Num(lo=10.0, hi=10000.0, unit="r/min"),
                    "max_accel_rad_s2": Num(lo=1.0, hi=1e6, unit="rad/s^2"),
                    "max_jerk_rad_s3": Num(lo=1.0, hi=1e9, unit="rad/s^3"),
                }
            ),
            "revision": Map(
                fields={
                    # paper: the 100-candidate, acceleration-only revision of
                    # the paper's Figs. 9-10; optimal: the smallest change of
                    # the window's non-dwell points inside the acceleration
                    # AND jerk box (planner/criterion.py revise_optimal)
                    "method": Str(choices=("optimal", "paper"), optional=True, default="optimal"),
                    "candidates": Int(lo=2, hi=100000),
                    "max_passes": Int(lo=1, hi=1000),
                }
            ),
            "forming_load": Map(
                fields={
                    "peak_force_kn": Num(lo=0.0, hi=2500.0, unit="kN"),
                    "onset_position_mm": Num(lo=-3000.0, hi=3000.0, unit="mm"),
                }
            ),
        }
    ),
    rule=_profile_rule,
)


def load_profile(path: str | Path = DEFAULT_PROFILE, *, data: Any = None) -> Section:
    kw = {} if data is None else {"data": data}
    return Section(load(path, PROFILE_SCHEMA, **kw))


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


__all__ = [
    "ConfigError",
    "Section",
    "load_machine",
    "load_profile",
    "MACHINE_SCHEMA",
    "PROFILE_SCHEMA",
    "DEFAULT_MACHINE",
    "DEFAULT_PROFILE",
    "REPO_ROOT",
    "CONFIG_DIR",
    "CRANK_SPEED_RPM",
    "file_sha256",
]
