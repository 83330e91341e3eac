"""Closed-loop lockstep across processes, beside the transport floor and the nodes' own work, in the same run.

Rows:
  * ``cross-process lockstep`` on ``press_ipc`` (the default bus: no broker,
    the firmware and the plant as two processes, rig/run.py without the
    rig's recorder), with the nodes' default bus poll (``--lockstep-poll-us``
    200, bus/waiting.py ``AdaptivePoll``): crank pulses per second from the
    firmware's receive stamps of the sensor frames over the steady part of
    the run (``--measure``).  Baseline: what a bare ping-pong on the same bus plus
    the plant's and the ISR's own time per pulse allows,
    ``1 / (round trip + plant step + ISR)``: the round trip from
    benchmarks/bench_ipc.py (two python-can processes on press_ipc), the
    plant step from benchmarks/bench_plant.py (in-process, the default
    plant), the ISR median from the same lockstep run's firmware timing;
    target: within 3x (ratio >= 0.33) and >= 10,000 pulses/s;
  * the same loop with both nodes blocking in ``recv`` (``--lockstep-poll-us
    0``), against the default loop of the same run: what the host's wake-up
    latency costs the loop;
  * the same loop over the hub, nodes blocking (three processes), once with python-can's
    stock ``socketcand`` client and once with ``press_socketcand``
    (bus/socketcand.py), each against a bare python-can ping-pong over the
    same hub and client (``python -m benchmarks.bench_loop ping|pong``): one
    8-byte frame out, one back, nothing else;
  * the loop's time per pulse beyond the floor as a note.

Each figure is measured alternately, twice; each keeps its best (other jobs
share this 2-core machine).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import can

from benchmarks.bench_ipc import ipc_round_trip
from benchmarks.bench_plant import _plant_rate, _tables
from rig.run import RunSpec, execute
from bus.transport import open_bus
from core.cliargs import DEFAULT_LOCKSTEP_POLL_US

REPO = Path(__file__).resolve().parent.parent
REAL_TIME_PULSES_S = 10000 * 20.0 / 60.0


class _Hub:
    def __init__(self):
        self.proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "hub", "--port", "0", "-q",
                                      "--stats-interval", "0"], cwd=REPO, stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL, text=True)
        line = self.proc.stdout.readline()
        self.port = int(line.split("listening on 127.0.0.1:")[1].split()[0])

    def close(self):
        self.proc.terminate()
        self.proc.communicate(timeout=20)


def _role(role: str, port: int, n: int, interface: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "benchmarks.bench_loop", role, "--port", str(port), "--count",
                             str(n), "--interface", interface], cwd=REPO, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)


def floor_rate(n: int, interface: str = "socketcand") -> float:
    """Round trips per second of a bare python-can ping-pong over a fresh hub."""
    hub = _Hub()
    try:
        pong = _role("pong", hub.port, n, interface)
        assert json.loads(pong.stdout.readline()) == {"ready": True}
        ping = _role("ping", hub.port, n, interface)
        assert json.loads(ping.stdout.readline()) == {"ready": True}
        time.sleep(0.3)                      # past the hub's settle delay
        ping.stdin.write("go\n")
        ping.stdin.flush()
        res = json.loads(ping.communicate(timeout=600)[0].strip().splitlines()[-1])
        pong.communicate(timeout=60)
    finally:
        hub.close()
    if res.get("lost"):
        raise RuntimeError(f"ping-pong lost frames: {res}")
    return res["rate"]


def lockstep_rate(cycles: float, interface: str = "socketcand", poll_us: float = 0.0) -> tuple[float, dict]:
    """Pulses per second of the cross-process lockstep loop (steady part);
    ``interface`` press_ipc: the run's own press_ipc channel, else the hub
    with that client; ``poll_us``: both nodes poll the bus that long before
    blocking (``--lockstep-poll-us``)."""

    with tempfile.TemporaryDirectory(prefix="bench-loop-") as tmp:
        spec = RunSpec(name="loop", runs_dir=Path(tmp), mode="lockstep", cycles=cycles, plots=False, progress=False,
                       record=False, firmware_args=["--measure"], hub=interface != "press_ipc",
                       lockstep_poll_us=poll_us,
                       hub_client=interface if interface != "press_ipc" else "socketcand")
        run_dir, s = execute(spec, log=lambda *a: None)
        if s.get("status") != "completed":
            raise RuntimeError(f"lockstep run {s.get('status')}: {s.get('reason')}")
        with np.load(run_dir / "firmware" / "timing.npz") as z:
            rx = z["rx_s"]
            isr = z["isr_ns"]
        lo, hi = len(rx) // 10, len(rx) - 1          # skip the start (connection, first frames)
        rate = (hi - lo) / (rx[hi] - rx[lo])
        return rate, {"missed": (s.get("plant") or {}).get("missed_deadlines"), "ticks": len(rx),
                      "isr_median_us": float(np.median(isr[lo:hi][isr[lo:hi] > 0])) / 1e3}


POLL_US = DEFAULT_LOCKSTEP_POLL_US   # the default row's --lockstep-poll-us
CLIENTS = (("socketcand", "python-can's socketcand client"), ("press_socketcand", "bus/socketcand.py client"))


def _ipc_floor(n: int) -> float:
    """Mean round trip (µs) of a bare python-can ping-pong on press_ipc (benchmarks/bench_ipc.py)."""
    rtts = ipc_round_trip(n)
    return sum(rtts) / len(rtts)


def _plant_step_us(n: int) -> float:
    machine, _, uc = _tables()
    return 1e6 / _plant_rate(machine, uc, n, True)


def run(quick: bool = False) -> list[dict]:
    n_floor, cycles, reps = (3000, 0.3, 1) if quick else (10000, 1.0, 2)
    rows = []
    # press_ipc: the loop against ping-pong + plant step + ISR, all from this run
    rtt = plant_us = None
    ipc = {"loop": 0.0, "info": {}}
    polled = {"loop": 0.0, "info": {}}
    for _ in range(reps):
        f = _ipc_floor(n_floor)
        rtt = f if rtt is None else min(rtt, f)
        pu = _plant_step_us(n_floor)
        plant_us = pu if plant_us is None else min(plant_us, pu)
        for best, poll in ((ipc, 0.0), (polled, POLL_US)):     # alternate: the load hits both alike
            r, info = lockstep_rate(cycles, "press_ipc", poll)
            if r > best["loop"]:
                best["loop"], best["info"] = r, info
    # the default (--lockstep-poll-us 200, the adaptive poll) against the
    # ping-pong + plant step + ISR bound, and the blocking loop beside it
    loop, isr_us = polled["loop"], polled["info"]["isr_median_us"]
    bound = 1e6 / (rtt + plant_us + isr_us)
    rows.append(
        {"benchmark": "cross-process lockstep",
         "figure": f"pulses/s on press_ipc (2 processes, no broker; default poll {POLL_US:g} us)",
         "value": loop, "unit": "pulses/s", "baseline": "1 / (bare press_ipc round trip + plant step + ISR)",
         "baseline_value": bound, "ratio": loop / bound,
         "note": f"{1e6 / loop:.0f} us per pulse vs {rtt:.0f} us round trip + {plant_us:.0f} us plant step + "
                 f"{isr_us:.0f} us ISR = {1e6 / bound:.0f} us (targets: >= 10,000 pulses/s, ratio >= 0.33); "
                 f"{loop / REAL_TIME_PULSES_S:.2f}x real time at 20 r/min; the bare round trip blocks, the "
                 f"loop's nodes poll (bus/waiting.py AdaptivePoll); plant missed {polled['info'].get('missed')}"})
    b_loop = ipc["loop"]
    rows.append(
        {"benchmark": "cross-process lockstep", "figure": "pulses/s on press_ipc, nodes blocking (poll 0)",
         "value": b_loop, "unit": "pulses/s", "baseline": "the default loop (row above)",
         "baseline_value": loop, "ratio": b_loop / loop,
         "note": f"--lockstep-poll-us 0 on both nodes: {1e6 / b_loop:.0f} us per pulse, each frame waking "
                 f"its receiver; plant missed {ipc['info'].get('missed')}"})
    best = {c: {"loop": 0.0, "floor": 0.0, "info": {}} for c, _ in CLIENTS}
    for _ in range(reps):
        for c, _ in CLIENTS:             # alternate: the machine's load hits all alike
            b = best[c]
            b["floor"] = max(b["floor"], floor_rate(n_floor, c))
            r, info = lockstep_rate(cycles, c)
            if r > b["loop"]:
                b["loop"], b["info"] = r, info
    for c, label in CLIENTS:
        b = best[c]
        loop, floor = b["loop"], b["floor"]
        extra_us = 1e6 / loop - 1e6 / floor
        rows.append(
            {"benchmark": "cross-process lockstep", "figure": f"pulses/s over the hub, {c}",
             "value": loop, "unit": "pulses/s", "baseline": f"bare ping-pong, same hub and client (floor)",
             "baseline_value": floor, "ratio": loop / floor,
             "note": f"{label}: {1e6 / loop:.0f} us per pulse vs {1e6 / floor:.0f} us per bare round trip, the nodes' "
                     f"own work adds {extra_us:.0f} us; "
                     f"{loop / REAL_TIME_PULSES_S:.2f}x real time at 20 r/min; plant missed {b['info'].get('missed')}"})
    return rows


# -- the two ends of the ping-pong (run as processes) ------------------------------

def _main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_loop")
    ap.add_argument("role", choices=("ping", "pong"))
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--count", type=int, default=10000)
    ap.add_argument("--interface", default="socketcand")
    args = ap.parse_args(argv)
    bus = open_bus(args.interface, port=args.port)
    try:
        print(json.dumps({"ready": True}), flush=True)
        if args.role == "pong":
            reply = can.Message(arbitration_id=0x020, is_extended_id=False, data=bytes(8))
            n = 0
            idle = time.monotonic() + 60
            while n < args.count and time.monotonic() < idle:
                m = bus.recv(0.5)
                if m is None:
                    continue
                if m.arbitration_id == 0x010:
                    reply.data = bytearray(m.data)
                    bus.send(reply)
                    n += 1
                    idle = time.monotonic() + 10
            print(json.dumps({"answered": n}), flush=True)
            return 0
        sys.stdin.readline()
        out = can.Message(arbitration_id=0x010, is_extended_id=False, data=bytes(8))
        lost = 0
        t0 = time.perf_counter()
        for k in range(args.count):
            out.data = bytearray(k.to_bytes(8, "little"))
            bus.send(out)
            while True:
                m = bus.recv(2.0)
                if m is None:
                    lost += 1
                    break
                if m.arbitration_id == 0x020:
                    break
        dt = time.perf_counter() - t0
        print(json.dumps({"rate": args.count / dt, "lost": lost}), flush=True)
        return 0
    finally:
        bus.shutdown()


if __name__ == "__main__":
    sys.exit(_main())
