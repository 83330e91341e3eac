"""Issue acceptance: two python-can socketcand clients in separate processes
exchange 100,000 frames each way through ``press hub`` (also a separate
process) with none lost, duplicated or reordered and identifiers, flags,
lengths and payloads intact, while a third client keeps sending random
bytes, malformed lines, overlong lines and half frames -- and is dropped
each time without disturbing them.

The peers are ``python -m bus.peer exchange`` (see bus/peer.py for the frame
stream each side checks); the garbage client runs in this process with a
printed seed.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
COUNT = int(os.environ.get("PRESS_HUB_ACCEPTANCE_COUNT", 100_000))  # frames each way
SEED = 20240611


def start_hub(*extra: str) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "hub", "--port", "0", "--stats-interval", "0",
                             *extra], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    assert "listening on 127.0.0.1:" in line, (line, proc.stderr.read() if proc.poll() is not None else "")
    port = int(line.split("listening on 127.0.0.1:")[1].split()[0])
    return proc, port


def stop_hub(proc: subprocess.Popen) -> str:
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    return err


def garbage_client(port: int, stop: threading.Event, rng: random.Random, tally: dict) -> None:
    """Misbehave in a different way every connection until told to stop."""
    kinds = ["random", "handshake-then-random", "overlong", "half-frame", "bad-send", "raw-then-garbage"]
    i = 0
    while not stop.is_set():
        kind = kinds[i % len(kinds)]
        i += 1
        try:
            s = socket.create_connection(("127.0.0.1", port), timeout=5)
        except OSError:
            continue
        try:
            s.settimeout(5)
            assert s.recv(16) == b"< hi >"
            if kind == "random":
                payload = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
                s.sendall(b"x" + payload)  # never a valid start
            elif kind == "handshake-then-random":
                s.sendall(b"< open can0 >")
                s.recv(16)
                s.sendall(bytes(rng.randrange(256) for _ in range(200)))
            elif kind == "overlong":
                s.sendall(b"< open can0 >")
                s.recv(16)
                s.sendall(b"< send 123 8 " + b"1 " * 2000)
            elif kind == "half-frame":
                s.sendall(b"< open can0 >")
                s.recv(16)
                s.sendall(b"< send 010 8 1 2 3")  # then disconnect mid-frame
            elif kind == "bad-send":
                s.sendall(b"< open can0 >")
                s.recv(16)
                s.sendall(rng.choice([b"< send 0x10 1 1 >", b"< send 010 9 1 2 3 4 5 6 7 8 9 >",
                                      b"< send 800 1 1 >", b"< send 010 2 1 >", b"< send 010 1 zz >",
                                      b"< send 1_0 1 1 >", b"< bogus >"]))
            else:  # a real raw-mode receiver (frames flow to it) that then talks nonsense
                s.sendall(b"< open can0 >")
                s.recv(16)
                s.sendall(b"< rawmode >")
                s.recv(16)
                time.sleep(0.2)
                s.sendall(b"<<>>" + bytes(rng.randrange(256) for _ in range(50)))
            # The hub must close on us (or we close for half-frame).
            if kind != "half-frame":
                deadline = time.monotonic() + 5
                while time.monotonic() < deadline:
                    try:
                        chunk = s.recv(65536)
                    except ConnectionResetError:
                        chunk = b""
                    if not chunk:
                        tally["closed_by_hub"] += 1
                        break
        except (OSError, AssertionError) as exc:
            tally["errors"].append(f"{kind}: {exc!r}")
        finally:
            s.close()
            tally["connections"] += 1
        stop.wait(0.02)


def start_peer(port: int, me: int, peer: int, count: int) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "bus.peer", "exchange", "-i", "socketcand", "-c", "can0",
                          "--bus-kwargs", f"port={port}", "--me", str(me), "--peer", str(peer), "--count",
                          str(count), "--wait", "--timeout", "240"],
                         cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ready = p.stdout.readline()
    assert json.loads(ready) == {"ready": True}, (ready, p.stderr.read() if p.poll() is not None else "")
    return p


@pytest.mark.slow
def test_100k_frames_each_way_through_press_hub_with_a_garbage_client(record_property):
    print(f"garbage client seed {SEED}")
    hub, port = start_hub()
    stop = threading.Event()
    tally = {"connections": 0, "closed_by_hub": 0, "errors": []}
    g = threading.Thread(target=garbage_client, args=(port, stop, random.Random(SEED), tally), daemon=True)
    try:
        a = start_peer(port, 0, 1, COUNT)
        b = start_peer(port, 1, 0, COUNT)
        g.start()
        time.sleep(0.3)  # both settled (0.1 s), the garbage client already at work
        t0 = time.perf_counter()
        for p in (a, b):
            p.stdin.write("go\n")
            p.stdin.flush()
        results = []
        for p in (a, b):
            out, err = p.communicate(timeout=300)
            assert p.returncode in (0, 1), err
            results.append(json.loads(out.strip().splitlines()[-1]))
        elapsed = time.perf_counter() - t0
    finally:
        stop.set()
        g.join(10)
        err = stop_hub(hub)
    print(f"exchange of {COUNT:,} frames each way: {elapsed:.1f} s; garbage connections {tally['connections']}")
    record_property("exchange_seconds", round(elapsed, 2))
    for r in results:
        assert r["mismatch"] is None, r
        assert r["sent"] == COUNT and r["received"] == COUNT and r["extra"] == 0, r
        assert r["ok"], r
    assert not tally["errors"], tally["errors"][:5]
    assert tally["connections"] >= 6 and tally["closed_by_hub"] >= 5, tally
    summary = [line for line in err.splitlines() if "stopped;" in line][-1]
    m = re.search(r"(\d+) dropped for protocol errors; frames in ([\d,]+), out ([\d,]+), dropped ([\d,]+)", summary)
    assert m, summary
    rejected, frames_in, _, dropped = (int(x.replace(",", "")) for x in m.groups())
    assert frames_in == 2 * COUNT  # garbage never became a frame
    assert dropped == 0  # no frame lost on a full queue
    assert rejected >= tally["closed_by_hub"] >= 5  # every misbehaving client was dropped
    # The port is free again: nobody listens, and a new hub can bind it.
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", port), timeout=2).close()
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("127.0.0.1", port))
    s.close()

