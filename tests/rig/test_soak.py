"""rig/soak.py in process: a short soak is reproducible from its seed and checks every cycle."""

from __future__ import annotations

from rig.soak import Soak, SoakSpec, format_report


def soak(seed: int, pulses: int) -> dict:
    s = Soak(SoakSpec(seed=seed, duration_s=1e9, pulses=pulses, quiet_pulses=(300, 1200),
                      episode_pulses=(30, 400), settle_pulses=400, rss_every_s=0.5, warmup_s=0.0))
    try:
        return s.run()
    finally:
        s.close()


def _same(r: dict) -> dict:
    keep = ("cycles", "episodes", "inject_applied", "operator_sent", "faults_detected", "faults_by_first",
            "recovered", "press_restarts", "violations")
    return {k: r[k] for k in keep} | {"inv": {k: v for k, v in r["invariants"].items()}}


def test_a_soak_is_reproducible_from_its_seed_and_reports_its_figures():
    a = soak(5, 6000)
    b = soak(5, 6000)
    assert _same(a) == _same(b)
    assert a["cycles"] >= 6000
    assert sum(a["episodes"].values()) >= 3
    assert a["invariants"]["commands"] >= a["cycles"]      # every cycle's command was checked
    assert a["exceptions"] == []
    assert len(a["rss_kib"]["samples"]) >= 2
    text = format_report(a)
    assert "seed 5" in text and "violations" in text


def test_memory_is_split_into_warm_up_and_steady_growth():
    s = Soak(SoakSpec(seed=1, duration_s=1e9, pulses=10))
    try:
        # a step early (warm-up), then 8 KiB over the second half (0.5 of the run after the base)
        s.rss = [(0.0, 1000), (10.0, 1000), (20.0, 3000), (30.0, 3000), (40.0, 3000), (50.0, 3004), (60.0, 3008)]
        m = s.memory_report(1)
    finally:
        s.close()
    assert m["quarters_kib"] == [2000, 0, 4, 4]
    assert m["second_half_kib"] == 8 and m["second_half_from_s"] == 40.0
    assert m["steady_projected_kib"] == 20          # 8 KiB in the last 20 s, over the 50 s after the base
