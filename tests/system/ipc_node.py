"""A press_ipc node run as its own process by tests/system/test_ipc_processes.py.

``fanout CHANNEL IDX NODES K``: wait for the other NODES-1 nodes, print
``{"ready": true}``, wait for a stdin line, send K frames (standard id
0x100*IDX + k % 256, data IDX and k as u32 LE), receive until K from every
other node; print what arrived per sender and whether each stream was
complete and in order, and how many of our own came back.

``lazy CHANNEL``: print ``{"ready": true, "name": ...}``, never read the bus
until a stdin line ``drain N``; then receive N frames and print their k
values, then one more frame (the marker) and print it with the counters.
"""

from __future__ import annotations

import json
import sys
import time

import can


def _wait_peers(bus, n: int, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while bus.stats["peers"] < n:
        if time.monotonic() > deadline:
            raise SystemExit(f"only {bus.stats['peers']} of {n} peers joined")
        time.sleep(0.005)


def fanout(channel: str, idx: int, nodes: int, k_total: int) -> dict:
    with can.Bus(interface="press_ipc", channel=channel) as bus:
        _wait_peers(bus, nodes - 1)
        print(json.dumps({"ready": True}), flush=True)
        sys.stdin.readline()
        got: dict[int, list[int]] = {}
        own = 0

        def take(m: can.Message) -> None:
            nonlocal own
            sender = m.data[0]
            if sender == idx:
                own += 1
            got.setdefault(sender, []).append(int.from_bytes(m.data[1:5], "little"))

        for k in range(k_total):
            bus.send(can.Message(arbitration_id=0x100 * idx + k % 256, is_extended_id=False,
                                 data=bytes([idx]) + k.to_bytes(4, "little")))
            while (m := bus.recv(0)) is not None:
                take(m)
        deadline = time.monotonic() + 30
        while sum(len(v) for v in got.values()) < k_total * (nodes - 1) and time.monotonic() < deadline:
            if (m := bus.recv(0.5)) is not None:
                take(m)
        while (m := bus.recv(0.2)) is not None:       # anything extra (a duplicate) shows here
            take(m)
        return {"idx": idx, "own": own, "complete": {str(s): v == list(range(k_total)) for s, v in got.items()},
                "counts": {str(s): len(v) for s, v in got.items()}, "stats": bus.stats}


def lazy(channel: str) -> dict:
    with can.Bus(interface="press_ipc", channel=channel) as bus:
        print(json.dumps({"ready": True, "name": bus.node_name}), flush=True)
        line = sys.stdin.readline().split()
        n = int(line[1])
        ks = []
        deadline = time.monotonic() + 20
        while len(ks) < n and time.monotonic() < deadline:
            if (m := bus.recv(0.5)) is not None:
                ks.append(int.from_bytes(m.data[:4], "little"))
        print(json.dumps({"got": ks}), flush=True)
        marker = bus.recv(20)
        return {"marker": None if marker is None else marker.arbitration_id, "stats": bus.stats}


if __name__ == "__main__":
    role, *args = sys.argv[1:]
    if role == "fanout":
        res = fanout(args[0], int(args[1]), int(args[2]), int(args[3]))
    else:
        res = lazy(args[0])
    print(json.dumps(res), flush=True)
