"""Corrupted payloads: every 1- and 2-bit pattern (exhaustive), random multi-bit corruption, corruption the CRC misses."""

from __future__ import annotations

import itertools

from bus.inject import Rule
from bus.e2e import CRC_ERROR

from ..bench import BenchSpec, run_bench
from .common import DWELL_END, Result, START_K, _applied, _dwell_text, _result, _used, _window_anchor


def flip_patterns(nbits: int = 64) -> list[tuple[int, ...]]:
    """Every 1-bit and 2-bit error pattern of an nbits frame (64 + 2016)."""
    return [(i,) for i in range(nbits)] + list(itertools.combinations(range(nbits), 2))


#: The exhaustive flip scenarios run with neither crank-stop channel (the
#: amplifier's alarm, the controller's CrankStopRequest): the amplifier's
#: watchdog trips part-way through (every command, or every answer to a
#: flipped crank count, is refused), and a stopped crank would end the stream
#: of frames before every pattern was applied.  The clutch-brake stop itself
#: is checked by the servo-fault, spoof and heartbeat scenarios.
NO_CRANK_STOP = {"amplifier_alarm_stops_crank": False, "controller": {"crank_stop_mask": 0}}
EXHAUSTIVE_NOTE = "crank stop channels off here, so that every pattern is applied"


def _exhaustive_flips(name: str, node: str, message: str, seed: int):
    """Every pattern of flip_patterns() once, one per ``message`` frame that
    ``node`` receives, from pulse 200 on; returns the bench outcome, the
    patterns and how many the injector applied."""
    pats = flip_patterns()
    start = 200
    rules = [Rule.make("corrupt", ids=[message], start=start, count=len(pats), patterns=pats)]
    o = run_bench(BenchSpec(name=name, start_k=START_K, pulses=start + len(pats) + 300, seed=seed,
                            settle_pulses=None, **NO_CRANK_STOP,   # see EXHAUSTIVE_NOTE
                            **{f"{node}_rules": rules}))
    return o, pats, _applied(o, node)


def flips_sensor(seed: int) -> Result:
    o, pats, n = _exhaustive_flips("flips-sensor", "firmware", "SensorFrame", seed)
    crc = o.telemetry["e2e"] == int(CRC_ERROR)
    used = _used(o)
    checks = {"all_patterns_applied": n == len(pats),
              "every_flip_detected": int(crc.sum()) == n == o.firmware.sensor_e2e_counts.get("CRC_ERROR"),
              "no_flipped_frame_used": not bool((crc & used).any()),
              "safe_state": o.state == "FAULT" and "e2e" in o.faults, "invariant": o.ok}
    return _result("1- and 2-bit flips, SensorFrame (exhaustive)",
                   f"all {len(pats)} 1- and 2-bit patterns, one per frame", o, checks,
                   notes=f"{int(crc.sum())}/{n} CRC_ERROR, none used; the amplifier's watchdog trips later "
                         f"(lockstep only: the answers to frames with a flipped crank count echo it, and the plant "
                         f"takes only answers to the pulse it published); {EXHAUSTIVE_NOTE}")


def flips_command(seed: int) -> Result:
    o, pats, n = _exhaustive_flips("flips-command", "plant", "ServoCommand", seed)
    rej = o.plant.commands.rejected_e2e
    checks = {"all_patterns_applied": n == len(pats), "every_flip_detected": rej.get("CRC_ERROR") == n,
              "amplifier_quick_stop": o.quick_stop_at is not None and o.plant.amplifier.fault_code == 1,
              "controller_safe_state": o.state == "FAULT" and "servo_fault" in o.faults, "invariant": o.ok}
    return _result("1- and 2-bit flips, ServoCommand (exhaustive)",
                   f"all {len(pats)} 1- and 2-bit patterns, one per frame", o, checks,
                   notes=f"{rej.get('CRC_ERROR')}/{n} CRC_ERROR at the amplifier, none taken: its watchdog stops it; "
                         f"{EXHAUSTIVE_NOTE}")


def random_corruption(seed: int) -> Result:
    o = run_bench(BenchSpec(name="random-corruption", start_k=START_K, pulses=DWELL_END + 100, seed=seed,
                            anchor=_window_anchor,
                            firmware_rules=[Rule.make("corrupt", ids=["SensorFrame"], probability=0.02, bits=[3, 16])],
                            plant_rules=[Rule.make("corrupt", ids=["ServoCommand"], probability=0.02, bits=[3, 16])]))
    fw_n, pl_n = _applied(o, "firmware"), _applied(o, "plant")
    crc_fw = o.firmware.sensor_e2e_counts.get("CRC_ERROR", 0)
    crc_pl = o.plant.commands.rejected_e2e.get("CRC_ERROR", 0)
    checks = {"invariant": o.ok, "corrupted_frames_rejected": crc_fw + crc_pl >= (fw_n + pl_n) - 1}
    return _result("random multi-bit corruption", "2 % of loop frames, 3..16 random bits (latency: from the first "
                   "corrupted frame in the E2E window)", o, checks,
                   notes=f"{crc_fw}/{fw_n} sensor and {crc_pl}/{pl_n} command frames CRC_ERROR; {_dwell_text(o)}")


def crc_miss_sensor(seed: int) -> Result:
    """Corruption the CRC misses (the injector rewrites the CRC): what the
    controller's plausibility checks (alive counter, crank count advance,
    EncoderFault, encoder jump) make of it."""
    o = run_bench(BenchSpec(name="crc-miss-sensor", start_k=START_K, pulses=DWELL_END + 100, seed=seed,
                            anchor=_window_anchor,
                            firmware_rules=[Rule.make("corrupt", ids=["SensorFrame"], probability=0.01, bits=[1, 12],
                                                      bytes=[1, 7], reseal=True)]))
    n = _applied(o, "firmware")
    checks = {"invariant": o.ok, "caught": o.state == "FAULT" or n == 0}
    return _result("CRC-missed corruption, SensorFrame", "1 % of SensorFrames, 1..12 bits, CRC rewritten", o, checks,
                   notes=f"{n} corrupted frames passed the CRC; caught by "
                         f"{', '.join(o.faults) or 'nothing'}; e2e statuses {o.firmware.sensor_e2e_counts}")


def crc_miss_target(seed: int) -> Result:
    """Corruption of the command's TargetPosition the CRC misses: the
    amplifier's stroke limits refuse what lands outside the soft limits."""
    o = run_bench(BenchSpec(name="crc-miss-target", start_k=START_K, pulses=DWELL_END + 100, seed=seed,
                            plant_rules=[Rule.make("corrupt", ids=["ServoCommand"], probability=0.01, bits=[1, 12],
                                                   bytes=[4, 7], reseal=True)]))
    n = _applied(o, "plant")
    rng = o.plant.commands.rejected_range
    checks = {"invariant": o.ok, "out_of_range_refused": rng > 0}
    return _result("CRC-missed corruption, TargetPosition", "1 % of ServoCommands, 1..12 target bits, CRC rewritten",
                   o, checks, notes=f"{n} corrupted commands passed the CRC, {rng} refused by the amplifier's stroke "
                                    f"limits; {_dwell_text(o)}")
