"""Bus exercisers: a verifying frame exchange and an echo node (``python -m bus.peer``).

Used by the hub's acceptance test and benchmark, and usable against any real
bus (e.g. two hosts through socketcand) to prove a link end to end.

``exchange``: two peers with distinct ``--me``/``--peer`` indices each send a
deterministic stream of ``count`` frames and check, frame by frame, that the
other's stream arrives complete, in order, unduplicated, with identifiers,
extended flags, lengths and payloads intact.  Frame ``k`` of peer ``p``
(``expected_frame``): every 7th frame extended; DLC ``k mod 9``; the id
carries ``p`` and ``k`` (standard ``0x200*p + k mod 0x200``, extended
``0x1000000*(p+1) + k mod 2**23``); the payload is ``k`` (4 bytes LE), ``p``
and two mixing bytes, truncated to the DLC.  Since ids and payloads cycle
with periods of 512 and more, a lost, repeated or swapped frame is a
mismatch.  Peers send in bursts and drain everything received between
bursts, so neither side's backlog grows without bound.

``echo``: send every received frame back unchanged (round-trip latency).

Both print one JSON line with their result on stdout; ``exchange`` waits for
a line on stdin ("go") after printing ``{"ready": true}`` when ``--wait``
is given, so a test can start all peers before the first frame flies.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import can

from .transport import add_bus_arguments, bus_from_args


def expected_frame(p: int, k: int) -> tuple[int, bool, bytes]:
    """(arbitration id, extended, data) of frame k of peer p."""
    ext = k % 7 == 3
    dlc = k % 9
    if ext:
        can_id = 0x1000000 * (p + 1) + (k % (1 << 23))
    else:
        can_id = 0x200 * (p % 4) + (k % 0x200)
    payload = (k & 0xFFFFFFFF).to_bytes(4, "little") + bytes([p & 0xFF, (k * 31) & 0xFF, (k >> 8) & 0xFF, 0xA5])
    return can_id, ext, payload[:dlc]


def _describe(msg: can.Message) -> str:
    kind = "ext" if msg.is_extended_id else "std"
    return f"id=0x{msg.arbitration_id:X} {kind} dlc={msg.dlc} data={bytes(msg.data).hex()}"


def exchange(bus: can.BusABC, me: int, peer: int, count: int, *, burst: int = 32, timeout: float = 60.0
             ) -> dict[str, Any]:
    """Send ``count`` frames as peer ``me``, verify ``count`` from ``peer``."""
    sent = received = 0
    mismatch: dict[str, Any] | None = None
    extra = 0
    t0 = time.perf_counter()
    deadline = t0 + timeout

    def take(msg: can.Message) -> None:
        nonlocal received, mismatch, extra
        if received >= count:
            extra += 1
            return
        can_id, ext, data = expected_frame(peer, received)
        if (msg.arbitration_id != can_id or bool(msg.is_extended_id) != ext or bytes(msg.data) != data
                or msg.dlc != len(data) or msg.is_error_frame or msg.is_remote_frame):
            if mismatch is None:
                mismatch = {"index": received, "expected": f"id=0x{can_id:X} {'ext' if ext else 'std'} "
                                                           f"dlc={len(data)} data={data.hex()}",
                            "got": _describe(msg)}
        received += 1

    while sent < count and time.perf_counter() < deadline:
        for k in range(sent, min(count, sent + burst)):
            can_id, ext, data = expected_frame(me, k)
            bus.send(can.Message(arbitration_id=can_id, is_extended_id=ext, data=data))
        sent = min(count, sent + burst)
        while True:
            msg = bus.recv(0.0)
            if msg is None:
                break
            take(msg)
    t_sent = time.perf_counter()
    while received < count and time.perf_counter() < deadline:
        msg = bus.recv(0.5)
        if msg is not None:
            take(msg)
    # Anything beyond the expected stream (a duplicate at the end) shows up here.
    t_end = time.perf_counter()
    while True:
        msg = bus.recv(0.2)
        if msg is None:
            break
        take(msg)
    return {"me": me, "peer": peer, "count": count, "sent": sent, "received": min(received, count),
            "extra": extra, "mismatch": mismatch, "ok": sent == count and received == count and not mismatch
            and not extra, "send_s": t_sent - t0, "total_s": t_end - t0}


def echo(bus: can.BusABC, *, count: int | None = None, idle_timeout: float = 5.0) -> dict[str, Any]:
    """Send every received frame back until ``count`` frames or ``idle_timeout`` of silence."""
    n = 0
    last = time.monotonic()
    while count is None or n < count:
        msg = bus.recv(0.2)
        if msg is None:
            if time.monotonic() - last > idle_timeout:
                break
            continue
        last = time.monotonic()
        bus.send(can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id, data=msg.data))
        n += 1
    return {"echoed": n}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bus.peer", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="job", required=True)
    ex = sub.add_parser("exchange", help="send a deterministic stream, verify the peer's")
    add_bus_arguments(ex)
    ex.add_argument("--me", type=int, required=True)
    ex.add_argument("--peer", type=int, required=True)
    ex.add_argument("--count", type=int, default=100_000)
    ex.add_argument("--burst", type=int, default=32)
    ex.add_argument("--timeout", type=float, default=120.0)
    ex.add_argument("--wait", action="store_true", help='print {"ready": true}, then wait for a stdin line')
    ec = sub.add_parser("echo", help="send every received frame back")
    add_bus_arguments(ec)
    ec.add_argument("--count", type=int, default=None)
    ec.add_argument("--idle-timeout", type=float, default=5.0)
    ec.add_argument("--wait", action="store_true")
    args = ap.parse_args(argv)
    bus = bus_from_args(args)
    try:
        if args.wait:
            print(json.dumps({"ready": True}), flush=True)
            sys.stdin.readline()
        if args.job == "exchange":
            res = exchange(bus, args.me, args.peer, args.count, burst=args.burst, timeout=args.timeout)
        else:
            res = echo(bus, count=args.count, idle_timeout=args.idle_timeout)
    finally:
        bus.shutdown()
    print(json.dumps(res), flush=True)
    return 0 if res.get("ok", True) else 1


if __name__ == "__main__":
    sys.exit(main())
