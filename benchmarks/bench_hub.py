"""Hub latency and throughput for python-can clients, beside a naive hub, in the same run.

Our hub runs as ``press hub`` (its own process, as in production); the
baseline is ``NaiveHub`` below, the straightforward design: one thread per
client, blocking sockets, a regex per line, one ``sendall`` per frame and
receiver under a global lock.  Both speak the same protocol to the same
unmodified python-can ``socketcand`` clients.

Rows:
* ``hub round trip`` median / p99: a python-can client in this process
  sends a frame, ``python -m bus.peer echo`` (another process) sends it
  back; time from ``send`` to ``recv`` returning (two hub traversals);
* ``hub throughput``: two ``bus.peer exchange`` processes, N frames each
  way, every frame verified (order, id, payload); delivered frames/s;
* ``hub capacity``: raw-socket clients (no python-can parsing) blasting
  pre-formatted ``send`` lines, frames/s delivered to one receiver -- what
  the hub itself sustains.

Each figure is the better of two alternating runs per hub (other engineers'
jobs share this 2-core machine); the p99 comes with the better median.

The closed loop needs 6,667 frames/s (a sensor frame and a command per
300 us at 20 rpm, N = 1).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import re
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import can

from bus.transport import open_bus

REPO = Path(__file__).resolve().parent.parent
LOOP_RATE = 2 * 20 * 10000 / 60  # frames/s at 20 rpm, N = 1


# -- the baseline -------------------------------------------------------------

_SEND = re.compile(rb"<\s*send\s+([0-9A-Fa-f]+)\s+([0-9A-Fa-f]+)((?:\s+[0-9A-Fa-f]{1,2})*)\s*>")


def _naive_client(conn: socket.socket, clients: list, lock: threading.Lock) -> None:
    conn.sendall(b"< hi >")
    buf = b""
    raw = False
    try:
        while True:
            chunk = conn.recv(4096)
            if not chunk:
                return
            buf += chunk
            while b">" in buf:
                line, buf = buf.split(b">", 1)
                line += b">"
                if b"open" in line or b"rawmode" in line:
                    if b"rawmode" in line:
                        raw = True
                        with lock:
                            clients.append(conn)
                    conn.sendall(b"< ok >")
                    continue
                m = _SEND.search(line)
                if not m:
                    continue
                idt = m.group(1)
                data = bytes(int(t, 16) for t in m.group(3).split())
                can_id = int(idt, 16)
                ts = time.time()
                fmt = "%08X" if len(idt) == 8 else "%03X"
                out = f"< frame {fmt % can_id} {ts:.6f} {data.hex().upper()} >".encode()
                with lock:
                    for c in clients:
                        if c is not conn:
                            try:
                                c.sendall(out)
                            except OSError:
                                pass
    finally:
        if raw:
            with lock:
                if conn in clients:
                    clients.remove(conn)
        conn.close()


def _naive_hub_main(port_q) -> None:
    ls = socket.socket()
    ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    ls.bind(("127.0.0.1", 0))
    ls.listen(16)
    port_q.put(ls.getsockname()[1])
    clients: list = []
    lock = threading.Lock()
    while True:
        conn, _ = ls.accept()
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        threading.Thread(target=_naive_client, args=(conn, clients, lock), daemon=True).start()


class _Server:
    def __init__(self, kind: str):
        self.kind = kind
        if kind == "press hub":
            self.proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "hub", "--port", "0", "-q",
                                          "--stats-interval", "0"], cwd=REPO, stdout=subprocess.PIPE,
                                         stderr=subprocess.PIPE, text=True)
            line = self.proc.stdout.readline()
            self.port = int(line.split("listening on 127.0.0.1:")[1].split()[0])
        else:
            ctx = mp.get_context("fork")
            q = ctx.Queue()
            self.proc = ctx.Process(target=_naive_hub_main, args=(q,), daemon=True)
            self.proc.start()
            self.port = q.get(timeout=10)

    def close(self) -> None:
        if self.kind == "press hub":
            self.proc.terminate()
            self.proc.communicate(timeout=20)
        else:
            self.proc.terminate()
            self.proc.join(10)


def _peer(port: int, *args: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "bus.peer", *args[:1], "-i", "socketcand", "--bus-kwargs",
                          f"port={port}", "--wait", *args[1:]], cwd=REPO, stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert json.loads(p.stdout.readline()) == {"ready": True}
    return p


def _go(*procs: subprocess.Popen) -> None:
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.flush()


def round_trip(port: int, n: int) -> list[float]:
    echo = _peer(port, "echo", "--idle-timeout", "3")
    bus = open_bus("socketcand", port=port)
    try:
        time.sleep(0.3)
        _go(echo)
        time.sleep(0.2)
        rtts = []
        for k in range(n + 100):
            m = can.Message(arbitration_id=0x010, data=k.to_bytes(8, "little"), is_extended_id=False)
            t0 = time.perf_counter()
            bus.send(m)
            r = bus.recv(2.0)
            dt = time.perf_counter() - t0
            if r is None or int.from_bytes(r.data, "little") != k:
                raise RuntimeError(f"echo lost frame {k}")
            if k >= 100:  # warm-up excluded
                rtts.append(dt * 1e6)
    finally:
        bus.shutdown()
        echo.communicate(timeout=30)
    return rtts


def throughput(port: int, n: int) -> float:
    a = _peer(port, "exchange", "--me", "0", "--peer", "1", "--count", str(n))
    b = _peer(port, "exchange", "--me", "1", "--peer", "0", "--count", str(n))
    time.sleep(0.3)
    _go(a, b)
    res = [json.loads(p.communicate(timeout=600)[0].strip().splitlines()[-1]) for p in (a, b)]
    if not all(r["ok"] for r in res):
        raise RuntimeError(f"exchange failed: {res}")
    return 2 * n / max(r["total_s"] - 0.2 for r in res)  # minus the final 0.2 s quiet check


def capacity(port: int, n: int) -> float:
    def handshake(s: socket.socket, raw: bool) -> None:
        s.recv(64)
        s.sendall(b"< open can0 >")
        s.recv(64)
        if raw:
            s.sendall(b"< rawmode >")
            s.recv(64)

    rx = socket.create_connection(("127.0.0.1", port))
    handshake(rx, True)
    tx = socket.create_connection(("127.0.0.1", port))
    handshake(tx, False)
    time.sleep(0.3)
    line = b"< send 010 8 1 2 3 4 5 6 7 8 >"
    done = threading.Event()
    t_end = [0.0]

    def reader():
        got = 0
        while got < n // 256 * 256:
            chunk = rx.recv(1 << 18)
            if not chunk:
                break
            got += chunk.count(b">")
        t_end[0] = time.perf_counter()
        done.set()

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    t0 = time.perf_counter()
    burst = line * 256
    for _ in range(n // 256):
        tx.sendall(burst)
    done.wait(120)
    rx.close()
    tx.close()
    return (n // 256 * 256) / (t_end[0] - t0)


def run(quick: bool = False) -> list[dict]:
    n_rtt, n_x, n_cap = (300, 20_000, 50_000) if quick else (3_000, 100_000, 400_000)
    kinds = ("press hub", "naive hub")
    servers = {k: _Server(k) for k in kinds}  # both up; the idle one sleeps in accept/select
    figures: dict[str, dict[str, float]] = {k: {} for k in kinds}
    try:
        for rep in range(1 if quick else 2):  # alternate, keep each hub's best (others share the machine)
            for kind in kinds:
                port = servers[kind].port
                f = figures[kind]
                rtts = sorted(round_trip(port, n_rtt))
                med, p99 = statistics.median(rtts), rtts[int(0.99 * (len(rtts) - 1))]
                if med < f.get("median", float("inf")):
                    f["median"], f["p99"] = med, p99
                f["throughput"] = max(f.get("throughput", 0.0), throughput(port, n_x))
                f["capacity"] = max(f.get("capacity", 0.0), capacity(port, n_cap))
    finally:
        for srv in servers.values():
            srv.close()
    ours, base = figures["press hub"], figures["naive hub"]
    base_name = "naive hub (thread per client)"
    return [
        {"benchmark": "hub round trip", "figure": "median (python-can, echo)", "value": ours["median"], "unit": "us",
         "baseline": base_name, "baseline_value": base["median"], "ratio": base["median"] / ours["median"],
         "note": f"{n_rtt} round trips, two hub traversals each"},
        {"benchmark": "hub round trip", "figure": "p99 (python-can, echo)", "value": ours["p99"], "unit": "us",
         "baseline": base_name, "baseline_value": base["p99"], "ratio": base["p99"] / ours["p99"], "note": ""},
        {"benchmark": "hub throughput", "figure": "python-can exchange, verified", "value": ours["throughput"],
         "unit": "frames/s", "baseline": base_name, "baseline_value": base["throughput"],
         "ratio": ours["throughput"] / base["throughput"],
         "note": f"{n_x:,} frames each way; closed loop needs {LOOP_RATE:,.0f} frames/s"},
        {"benchmark": "hub capacity", "figure": "raw-socket clients", "value": ours["capacity"], "unit": "frames/s",
         "baseline": base_name, "baseline_value": base["capacity"], "ratio": ours["capacity"] / base["capacity"],
         "note": f"{n_cap:,} frames one way, no python-can parsing"},
    ]
