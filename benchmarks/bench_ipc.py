"""press_ipc round trip between two processes, beside the bare AF_UNIX floor and the hub, in the same run.

Rows (median and p99 of the round trip, microseconds):
  * ``ipc round trip``: this process sends an 8-byte frame on a press_ipc
    bus (bus/ipc.py, python-can ``Message`` objects both ways),
    ``python -m benchmarks.bench_ipc echo`` (another process, the same
    interface) sends it back; time from ``send`` to ``recv`` returning;
  * baseline, the floor: a bare AF_UNIX SOCK_DGRAM ping-pong of 16-byte
    payloads between two processes (``python -m benchmarks.bench_ipc
    dgram-echo``): no python-can, no framing, one ``send`` and one ``recv``
    per side;
  * second baseline, today's transport: ``press hub`` with python-can's
    socketcand client and ``python -m bus.peer echo``
    (benchmarks/bench_hub.py's ``round_trip``).

Each figure is the best median of two alternating runs (other jobs share
this 2-core machine); its p99 comes with it.  The real-time loop at
20 r/min has 300 us per crank pulse for a sensor frame and a command.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can

from benchmarks.bench_hub import _Server, round_trip

REPO = Path(__file__).resolve().parent.parent
WARMUP = 200


def _summary(rtts: list[float]) -> tuple[float, float]:
    rtts = sorted(rtts)
    return statistics.median(rtts), rtts[int(0.99 * (len(rtts) - 1))]


def _child(*args: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "benchmarks.bench_ipc", *args], cwd=REPO, stdout=subprocess.PIPE,
                         text=True)
    line = p.stdout.readline()
    if json.loads(line or "{}") != {"ready": True}:
        p.kill()
        raise RuntimeError(f"bench_ipc {args[0]} did not start: {line!r}")
    return p


def ipc_round_trip(n: int) -> list[float]:
    channel = f"bench-{uuid.uuid4().hex[:10]}"
    echo = _child("echo", channel, str(n + WARMUP))
    bus = can.Bus(interface="press_ipc", channel=channel)
    try:
        deadline = time.monotonic() + 10
        while bus.stats["peers"] < 1:
            if time.monotonic() > deadline:
                raise RuntimeError("the echo node never joined")
            time.sleep(0.01)
        out = can.Message(arbitration_id=0x010, is_extended_id=False, data=bytes(8))
        rtts = []
        for k in range(n + WARMUP):
            out.data = bytearray(k.to_bytes(8, "little"))
            t0 = time.perf_counter()
            bus.send(out)
            r = bus.recv(2.0)
            dt = time.perf_counter() - t0
            if r is None or int.from_bytes(r.data, "little") != k:
                raise RuntimeError(f"press_ipc echo lost frame {k}")
            if k >= WARMUP:
                rtts.append(dt * 1e6)
    finally:
        bus.shutdown()
        echo.communicate(timeout=30)
    return rtts


def dgram_round_trip(n: int) -> list[float]:
    base = Path("/dev/shm" if os.path.isdir("/dev/shm") else "/tmp")
    tag = uuid.uuid4().hex[:10]
    there, here = str(base / f"bench-ipc-{tag}-b"), str(base / f"bench-ipc-{tag}-a")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(here)
    echo = _child("dgram-echo", there, here, str(n + WARMUP))
    try:
        s.connect(there)
        payload = bytes(16)
        send, recv = s.send, s.recv
        perf = time.perf_counter
        rtts = []
        for k in range(n + WARMUP):
            t0 = perf()
            send(payload)
            recv(64)
            dt = perf() - t0
            if k >= WARMUP:
                rtts.append(dt * 1e6)
    finally:
        s.close()
        os.unlink(here)
        echo.communicate(timeout=30)
    return rtts


def hub_round_trip(n: int) -> list[float]:
    srv = _Server("press hub")
    try:
        return round_trip(srv.port, n)
    finally:
        srv.close()


def run(quick: bool = False) -> list[dict]:
    n, reps = (2000, 1) if quick else (10000, 2)
    n_hub = 300 if quick else 3000
    best: dict[str, tuple[float, float]] = {}
    for _ in range(reps):
        for name, fn, count in (("ipc", ipc_round_trip, n), ("dgram", dgram_round_trip, n),
                                ("hub", hub_round_trip, n_hub)):
            med, p99 = _summary(fn(count))
            if med < best.get(name, (float("inf"), 0))[0]:
                best[name] = (med, p99)
    rows = []
    for i, fig in enumerate(("median", "p99")):
        ours, floor, hub = best["ipc"][i], best["dgram"][i], best["hub"][i]
        rows.append({"benchmark": "ipc round trip", "figure": f"{fig} (python-can, 2 processes)", "value": ours,
                     "unit": "us", "baseline": "bare AF_UNIX dgram ping-pong, 16 B (floor)",
                     "baseline_value": floor, "ratio": floor / ours,
                     "note": f"{n:,} round trips; floor/ours, 1 = at the floor" if i == 0 else ""})
        rows.append({"benchmark": "ipc round trip", "figure": f"{fig} (python-can, 2 processes)", "value": ours,
                     "unit": "us", "baseline": "press hub + python-can socketcand client",
                     "baseline_value": hub, "ratio": hub / ours,
                     "note": f"{n_hub:,} hub round trips (bench_hub.round_trip)" if i == 0 else ""})
    return rows


# -- the far ends (run as processes) ------------------------------------------------

def _main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_ipc")
    sub = ap.add_subparsers(dest="role", required=True)
    e = sub.add_parser("echo", help="press_ipc: send every frame back")
    e.add_argument("channel")
    e.add_argument("count", type=int)
    d = sub.add_parser("dgram-echo", help="bare AF_UNIX datagram echo")
    d.add_argument("path")
    d.add_argument("peer")
    d.add_argument("count", type=int)
    args = ap.parse_args(argv)
    if args.role == "dgram-echo":
        s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        s.bind(args.path)
        s.connect(args.peer)
        try:
            print(json.dumps({"ready": True}), flush=True)
            send, recv = s.send, s.recv
            for _ in range(args.count):
                send(recv(64))
        finally:
            s.close()
            os.unlink(args.path)
        return 0

    with can.Bus(interface="press_ipc", channel=args.channel) as bus:
        print(json.dumps({"ready": True}), flush=True)
        reply = can.Message(arbitration_id=0x020, is_extended_id=False, data=bytes(8))
        n = 0
        while n < args.count:
            m = bus.recv(5.0)
            if m is None:
                break
            reply.data = m.data
            bus.send(reply)
            n += 1
    return 0


if __name__ == "__main__":
    sys.exit(_main())
