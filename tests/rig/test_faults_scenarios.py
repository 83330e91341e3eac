"""The fault scenarios of `press faults` (rig/fault_scenarios/), in process on the
fault bench, with their assertions: each scenario's own checks (detection,
latency bounds in crank pulses, counters, dwell accuracy where the fault is to
be tolerated) and the invariant (commands and slider inside the soft limits,
punch above the die-protection floor, also on the stroke from where the slider
comes to rest).

Where the amplifier itself stops (its watchdog, command conflicts), its alarm
drops the clutch-brake and the scenario checks that the crank stood within
the bound; scenarios that show a hazard on purpose (``expect_invariant``
False: safe_state hold, the alarm not wired) assert that they show it.
"""

import pytest

from rig.fault_scenarios import SCENARIOS

#: The longest in-process scenarios (a generated configuration campaign, a
#: full-bus flood under tracemalloc, a revolution and more with random drops)
#: run in the slow tier: tests/system/test_faults_scenarios_long.py.
LONG = ("bad-config", "flood", "drops-0.1", "drops-1")
IN_PROCESS = [s for s in SCENARIOS if not s.process and s.name not in LONG]
_cache = {}


def result(s):
    if s.name not in _cache:
        _cache[s.name] = s.fn(1)
    return _cache[s.name]


def check_scenario(r) -> None:
    failed = [k for k, v in r.checks.items() if not v]
    assert not failed, f"{r.name}: failed {failed}; {r.outcome}; {r.notes}"
    if r.expect_invariant and r.invariant is not None:
        assert r.invariant, f"{r.name}: invariant {r.details.get('invariant')}"


@pytest.mark.parametrize("scenario", IN_PROCESS, ids=lambda s: s.name)
def test_scenario_meets_its_checks(scenario):
    check_scenario(result(scenario))


@pytest.mark.parametrize("name", ["spoof-inside-dwell", "servo-fault-late"])
def test_amplifier_alarm_stops_the_crank(name):
    """The hazards of a frozen slider: the amplifier stopped itself with the
    slider low; its alarm stops the crank before the next stroke."""
    r = result(next(s for s in SCENARIOS if s.name == name))
    assert r.invariant and r.checks["crank_stopped"] and r.checks["stopped_within_bound"], r.notes
    cb = r.details["invariant"]["clutch_brake"]
    # both channels asked: the amplifier's alarm wire and the controller
    assert any(k.startswith("amplifier") for k in cb["requests"]) and "controller CrankStopRequest" in cb["requests"]
    assert r.details["invariant"]["rest"]["next_stroke_punch_min_mm"] < r.details["invariant"]["die_floor_mm"] \
        or name == "spoof-inside-dwell"


def test_the_controllers_request_alone_stops_the_crank():
    r = result(next(s for s in SCENARIOS if s.name == "servo-fault-late-request-only"))
    assert r.passed and r.invariant
    assert list(r.details["invariant"]["clutch_brake"]["requests"]) == ["controller CrankStopRequest"]


def test_without_either_crank_stop_channel_the_next_stroke_crashes():
    r = result(next(s for s in SCENARIOS if s.name == "servo-fault-late-no-crank-stop"))
    assert r.passed and r.invariant is False and not r.expect_invariant
    assert r.details["invariant"]["rest"]["next_stroke_punch_min_mm"] < -790.0


def test_detection_latency_figures():
    by = {s.name: result(s) for s in IN_PROCESS}
    assert by["burst-3"].latency_pulses <= 4 and by["burst-3-realtime"].latency_pulses <= 4
    assert by["spoof-outside"].latency_pulses == 0
    assert all(by[f"jump{c:+d}"].latency_pulses == 0 for c in (25, 100, 1000, -1000))
    # crank-encoder loss: min(30 pulse periods, 50 ms) = 9 ms at 20 r/min, plus one bench step
    assert 25 <= by["encoder-loss"].latency_pulses <= 31 and by["encoder-loss"].latency_ms <= 9.4
    # the amplifier's own watchdog: 20 ms (press.yaml amplifier.command_timeout_ms)
    assert 19.0 <= by["flips-command"].latency_ms <= 21.0
