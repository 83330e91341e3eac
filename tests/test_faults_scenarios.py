"""The fault scenarios of `press faults` (rig/fault_cases.py), in process on the
fault bench, with their assertions: each scenario's own checks (detection,
latency bounds in crank pulses, counters, dwell accuracy where the fault is to
be tolerated) and the invariant (commands and slider inside the soft limits,
punch above the die-protection floor, also on the stroke from where the slider
comes to rest).

Scenarios showing a residual hazard of the machine model (the amplifier
itself stopped while nothing stops the crank) assert their detection here and
carry their invariant as a strict xfail: adding a crank clutch/brake to the
plant will turn them into passes and this file must then be updated.
"""

import pytest

from rig.fault_cases import SCENARIOS

IN_PROCESS = [s for s in SCENARIOS if not s.process]
_cache = {}


def result(s):
    if s.name not in _cache:
        _cache[s.name] = s.fn(1)
    return _cache[s.name]


@pytest.mark.parametrize("scenario", IN_PROCESS, ids=lambda s: s.name)
def test_scenario_meets_its_checks(scenario):
    r = result(scenario)
    failed = [k for k, v in r.checks.items() if not v]
    assert not failed, f"{r.name}: failed {failed}; {r.outcome}; {r.notes}"
    if not r.residual and r.expect_invariant and r.invariant is not None:
        assert r.invariant, f"{r.name}: invariant {r.details.get('invariant')}"


RESIDUAL = ["spoof-inside-dwell", "servo-fault-late"]


@pytest.mark.parametrize("name", RESIDUAL)
@pytest.mark.xfail(strict=True, reason="residual hazard: a stopped amplifier freezes the slider low and nothing "
                                       "stops the crank (no clutch/brake in the plant model)")
def test_residual_hazard_invariant(name):
    r = result(next(s for s in SCENARIOS if s.name == name))
    assert r.residual
    assert r.invariant


def test_detection_latency_figures():
    by = {s.name: result(s) for s in IN_PROCESS}
    assert by["burst-3"].latency_pulses <= 4 and by["burst-3-realtime"].latency_pulses <= 4
    assert by["spoof-outside"].latency_pulses == 0
    assert all(by[f"jump{c:+d}"].latency_pulses == 0 for c in (25, 100, 1000, -1000))
    # crank-encoder loss: min(30 pulse periods, 50 ms) = 9 ms at 20 r/min, plus one bench step
    assert 25 <= by["encoder-loss"].latency_pulses <= 31 and by["encoder-loss"].latency_ms <= 9.4
    # the amplifier's own watchdog: 20 ms (press.yaml amplifier.command_timeout_ms)
    assert 19.0 <= by["flips-command"].latency_ms <= 21.0
