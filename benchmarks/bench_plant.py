"""Plant speed: crank pulses per second in-process, against real time at 20 r/min.

Rows:
  * ``PressPlant.step_pulse`` alone (the default plant, the planner's
    feed-forward answering every pulse, through the forming stroke) against
    real time (3,333 pulses/s at 20 r/min): the ratio is the real-time factor;
  * the same with the components' reference methods only (``fast = False``)
    as the baseline of the inlined fast path;
  * lockstep in one process: the plant node and the firmware node on a
    python-can ``virtual`` bus, one thread, codec and E2E included, against
    real time;
  * the same node code on ``bus.inproc.InProcBus`` (no deep copy, no queue
    locks): what the nodes themselves cost per pulse, i.e. what bounds the
    virtual-bus figure beyond python-can's transport.

The lockstep rows are the best of ``LOCKSTEP_REPEATS`` runs (as the
step_pulse row is the best of three): on a shared host a single run
measures the CPU share the other jobs leave as much as the code.
"""

from __future__ import annotations

import time
import uuid
import dataclasses

import can

from planner.plan import plan
from core.config import load_machine, load_profile, DEFAULT_MACHINE, DEFAULT_PROFILE
from plant.press import PressPlant
from bus.dbc import load_database
from firmware.config import DEFAULT_CONTROLLER, build_params, load_controller
from firmware.node import FirmwareNode
from plant.node import PlantNode
from bus.inproc import InProcBus

REAL_TIME_PULSES_S = 10000 * 20.0 / 60.0
LOCKSTEP_REPEATS = 3


def _tables():
    m = load_machine()
    p = plan(m, load_profile())
    _, uc, _ = p.table_arrays()
    return m, p, [int(v) for v in uc]


def _plant_rate(machine, uc, pulses: int, fast: bool) -> float:
    # start at 150 deg so the measured stretch includes the forming stroke
    p0 = 150 * 10000 // 360
    k0 = (p0 - machine.crank_encoder.index_offset_pulses) % 10000
    plant = PressPlant.from_machine(machine, start_pulse=p0, slider_mm=uc[k0] * 10 / 131072)
    plant.fast = fast
    rd = plant.reading
    step = plant.step_pulse
    t0 = time.perf_counter()
    for _ in range(pulses):
        rd = step(uc[rd.crank_count], True, False)
    return pulses / (time.perf_counter() - t0)


def _lockstep_rate(machine, plan_, pulses: int, transport: str = "virtual") -> tuple[float, dict]:
    img = plan_.image(DEFAULT_PROFILE, DEFAULT_MACHINE)
    params = dataclasses.replace(build_params(load_controller(DEFAULT_CONTROLLER), source=str(DEFAULT_CONTROLLER)),
                                 auto_start=True)
    db = load_database()
    ch = f"bench-plant-{uuid.uuid4().hex}"
    if transport == "inproc":
        b1, b2 = InProcBus(ch), InProcBus(ch)
    else:
        b1, b2 = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    k0 = (machine.simulation.start_crank_pulse - machine.crank_encoder.index_offset_pulses) % 10000
    plant = PressPlant.from_machine(machine, slider_mm=img.uc[k0] * 10 / 131072)
    try:
        pn = PlantNode(b1, plant, db, cycles=pulses / 10000)
        fw = FirmwareNode(b2, img, params, db, lockstep=True)
        t0 = time.perf_counter()
        while not pn.done:
            pn.poll()
            fw.poll()
        rate = plant.pulses_stepped / (time.perf_counter() - t0)
        s = pn.close()
        fw.close()
    finally:
        b1.shutdown()
        b2.shutdown()
    return rate, s


def run(quick: bool = False) -> list[dict]:
    machine, plan_, uc = _tables()
    n = 5000 if quick else 30000
    fast = max(_plant_rate(machine, uc, n, True) for _ in range(1 if quick else 3))
    slow = _plant_rate(machine, uc, n // 2, False)
    rows = [
        {"benchmark": "plant step_pulse", "figure": "crank pulses/s in-process (default plant)", "value": fast,
         "unit": "pulses/s", "baseline": "real time at 20 r/min", "baseline_value": REAL_TIME_PULSES_S,
         "ratio": fast / REAL_TIME_PULSES_S,
         "note": f"{1e6 / fast:.1f} us per pulse; 100 us amplifier samples (3 per pulse at 20 r/min)"},
        {"benchmark": "plant fast path", "figure": "crank pulses/s", "value": fast, "unit": "pulses/s",
         "baseline": "components' reference methods", "baseline_value": slow, "ratio": fast / slow,
         "note": "same results bit for bit (tests/plant/test_plant_press.py)"},
    ]
    reps = 1 if quick else LOCKSTEP_REPEATS
    try:
        rate, s = max((_lockstep_rate(machine, plan_, 3000 if quick else 20000) for _ in range(reps)),
                      key=lambda r: r[0])
    except ModuleNotFoundError as exc:        # firmware node not there
        rows.append({"benchmark": "plant + firmware lockstep", "figure": "skipped", "value": None, "unit": "",
                     "baseline": "", "baseline_value": None, "ratio": None, "note": str(exc)})
    else:
        rows.append({"benchmark": "plant + firmware lockstep", "figure": "crank pulses/s, one process, virtual bus",
                     "value": rate, "unit": "pulses/s", "baseline": "real time at 20 r/min",
                     "baseline_value": REAL_TIME_PULSES_S, "ratio": rate / REAL_TIME_PULSES_S,
                     "note": f"best of {reps}; missed deadlines {s.missed_deadlines}, rejected "
                             f"{s.commands.rejected_total}; "
                             "includes codec, E2E and python-can's virtual bus (a deepcopy per frame)"})
        rate2, s2 = max((_lockstep_rate(machine, plan_, 3000 if quick else 20000, transport="inproc")
                         for _ in range(reps)), key=lambda r: r[0])
        per_pulse = 1e6 / rate2
        rows.append({"benchmark": "plant + firmware lockstep", "figure": "crank pulses/s, one process, bus.inproc",
                     "value": rate2, "unit": "pulses/s", "baseline": "real time at 20 r/min",
                     "baseline_value": REAL_TIME_PULSES_S, "ratio": rate2 / REAL_TIME_PULSES_S,
                     "note": f"best of {reps}; the same node code without python-can's deepcopy/queue: "
                             f"{per_pulse:.0f} us per pulse, "
                             f"of which the plant's physics is {1e6 / fast:.0f} us (step_pulse row); virtual bus "
                             f"costs {1e6 / rate - per_pulse:.0f} us per pulse more; missed {s2.missed_deadlines}"})
    return rows
