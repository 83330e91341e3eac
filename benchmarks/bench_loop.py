"""Closed-loop lockstep across processes over the hub, beside the transport floor, in the same run.

Rows:
  * ``cross-process lockstep``: ``press run``'s lockstep loop -- the hub,
    the firmware and the plant as three processes (rig/run.py, without the
    rig's recorder) -- crank pulses per second, from the firmware's receive
    stamps of the sensor frames over the steady part of the run
    (``--measure``);
  * baseline, the transport floor: a bare python-can ping-pong over the same
    hub (``python -m benchmarks.bench_loop ping|pong``, two processes with
    the same python-can client as the loop): one 8-byte frame out, one back,
    nothing else -- the most lockstep round trips per second this transport
    allows.  The ratio says how close the loop comes to it (target: within
    1.5x, ratio >= 0.67);
  * both once with python-can's stock ``socketcand`` client and once with
    ``press_socketcand`` (bus/socketcand.py);
  * the loop's time per pulse beyond the floor (the nodes' own work: ISR,
    physics, codec, E2E, status frames) as a note.

The two are run alternately, twice each; each keeps its best (other jobs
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

from rig.run import RunSpec, execute
from bus.transport import open_bus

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


def lockstep_rate(cycles: float, interface: str = "socketcand") -> tuple[float, dict]:
    """Pulses per second of the cross-process lockstep loop (steady part)."""

    with tempfile.TemporaryDirectory(prefix="bench-loop-") as tmp:
        spec = RunSpec(name="loop", runs_dir=Path(tmp), mode="lockstep", cycles=cycles, plots=False, progress=False,
                       record=False, firmware_args=["--measure"], hub_client=interface)
        run_dir, s = execute(spec, log=lambda *a: None)
        if s.get("status") != "completed":
            raise RuntimeError(f"lockstep run {s.get('status')}: {s.get('reason')}")
        with np.load(run_dir / "firmware" / "timing.npz") as z:
            rx = z["rx_s"]
        lo, hi = len(rx) // 10, len(rx) - 1          # skip the start (connection, first frames)
        rate = (hi - lo) / (rx[hi] - rx[lo])
        return rate, {"missed": (s.get("plant") or {}).get("missed_deadlines"), "ticks": len(rx)}


CLIENTS = (("socketcand", "python-can's socketcand client"), ("press_socketcand", "bus/socketcand.py client"))


def run(quick: bool = False) -> list[dict]:
    n_floor, cycles, reps = (3000, 0.3, 1) if quick else (10000, 1.0, 2)
    best = {c: {"loop": 0.0, "floor": 0.0, "info": {}} for c, _ in CLIENTS}
    for _ in range(reps):
        for c, _ in CLIENTS:             # alternate: the machine's load hits all alike
            b = best[c]
            b["floor"] = max(b["floor"], floor_rate(n_floor, c))
            r, info = lockstep_rate(cycles, c)
            if r > b["loop"]:
                b["loop"], b["info"] = r, info
    rows = []
    for c, label in CLIENTS:
        b = best[c]
        loop, floor = b["loop"], b["floor"]
        extra_us = 1e6 / loop - 1e6 / floor
        rows.append(
            {"benchmark": "cross-process lockstep", "figure": f"pulses/s over the hub, {c}",
             "value": loop, "unit": "pulses/s", "baseline": f"bare ping-pong, same hub and client (floor)",
             "baseline_value": floor, "ratio": loop / floor,
             "note": f"{label}: {1e6 / loop:.0f} us per pulse vs {1e6 / floor:.0f} us per bare round trip, the nodes' "
                     f"own work adds {extra_us:.0f} us (target: ratio >= 0.67, within 1.5x of the floor); "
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
