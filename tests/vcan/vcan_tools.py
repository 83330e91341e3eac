"""Helpers of the vcan suite: the SocketCAN interface, can-utils, the two logs.

* ``vcan_status(channel)``: whether this host can run the suite (AF_CAN, the
  interface present, up and of type CAN), and why not.
* ``Candump``: ``candump -L`` recording the bus into a file beside the
  project's own logger, started only once the kernel lists its receiver
  (``/proc/net/can/rcvlist_all``), stopped with SIGINT (it flushes).  ``-d``
  makes it report frames the kernel dropped for its socket.
* ``read_log(path)``: a candump ``-L`` / python-can canutils log as exact
  records, parsed field by field (can.LogReader reads error frames only of
  class CAN_ERR_BUSERROR and drops their data, so the comparison of the two
  logs does not go through it).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from bus.transport import af_can_available

CHANNEL = os.environ.get("VCAN_CHANNEL", "vcan0")
CAN_UTILS = ("candump", "cansend", "cangen")
ARPHRD_CAN = 280
CAN_ERR_FLAG = 0x20000000


def vcan_status(channel: str = CHANNEL) -> tuple[bool, str]:
    ok, why = af_can_available()
    if not ok:
        return False, why
    dev = Path("/sys/class/net") / channel
    if not dev.exists():
        return False, (f"no {channel} here (as root: modprobe vcan && ip link add dev {channel} type vcan && "
                       f"ip link set up {channel}; or `make test-vcan` boots a VM that has one)")
    if int((dev / "type").read_text()) != ARPHRD_CAN:
        return False, f"{channel} is not a CAN interface"
    if not int((dev / "flags").read_text(), 16) & 1:
        return False, f"{channel} is down (ip link set up {channel})"
    return True, ""


def missing_can_utils() -> list[str]:
    return [t for t in CAN_UTILS if shutil.which(t) is None]


def bus_args(channel: str = CHANNEL) -> list[str]:
    return ["-i", "socketcan", "-c", channel]


def _receivers(channel: str) -> int:
    try:
        text = Path("/proc/net/can/rcvlist_all").read_text()
    except OSError:
        return -1
    return sum(1 for line in text.splitlines() if line.split()[:1] == [channel])


class Candump:
    """``candump -L -d CHANNEL,0:0,#FFFFFFFF`` (every frame, error frames too) into ``path``."""

    QUIET_S = 1.0       # stop once the log has not grown for this long ...
    DRAIN_S = 30.0      # ... or after this long at most

    def __init__(self, path: Path, channel: str = CHANNEL):
        self.path = Path(path)
        self.channel = channel
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> "Candump":
        before = _receivers(self.channel)
        self._out = open(self.path, "wb")
        self.proc = subprocess.Popen(["candump", "-L", "-d", f"{self.channel},0:0,#FFFFFFFF"],
                                     stdout=self._out, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"candump exited at start: {self.proc.stderr.read().decode(errors='replace')}")
            if before < 0:          # no /proc/net/can: give it a moment
                time.sleep(1.0)
                break
            if _receivers(self.channel) > before:
                break
            time.sleep(0.05)
        else:
            raise RuntimeError("candump's receiver did not appear in /proc/net/can/rcvlist_all within 30 s")
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            # the last frames: candump still reads what its socket queued (on
            # a slowed guest, seconds of it; a SIGINT drops the rest), so wait
            # until its log has stopped growing for QUIET_S, at most DRAIN_S
            t_end = time.monotonic() + self.DRAIN_S
            size, since = -1, time.monotonic()
            while time.monotonic() < t_end:
                now_size = self.path.stat().st_size
                if now_size != size:
                    size, since = now_size, time.monotonic()
                elif time.monotonic() - since >= self.QUIET_S:
                    break
                time.sleep(0.05)
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if not self._out.closed:
            self._out.close()


@dataclass(frozen=True)
class Rec:
    """One logged frame, exactly as the log line has it."""
    ts_us: int          # timestamp, µs
    can_id: int         # with CAN_ERR_FLAG for error frames
    extended: bool      # 8 hex digits
    data: bytes

    @property
    def is_error(self) -> bool:
        return bool(self.can_id & CAN_ERR_FLAG) and self.extended

    @property
    def key(self) -> tuple:
        """What both logs must agree on, the timestamp aside."""
        return (self.can_id, self.extended, self.data)


_LINE = re.compile(r"^\((\d+)\.(\d{6})\)\s+(\S+)\s+([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})#([0-9A-Fa-f]*)(?:\s+[TR])?\s*$")


def read_log(path: Path) -> tuple[list[Rec], list[str]]:
    """(frames, other lines) of a candump -L / python-can .log file."""
    recs, other = [], []
    for line in Path(path).read_text(errors="replace").splitlines():
        m = _LINE.match(line)
        if not m:
            if line.strip():
                other.append(line)
            continue
        sec, usec, _chan, cid, data = m.groups()
        recs.append(Rec(int(sec) * 1_000_000 + int(usec), int(cid, 16), len(cid) == 8, bytes.fromhex(data)))
    return recs, other


def compare_logs(a: list[Rec], b: list[Rec], tolerance_us: int = 1) -> list[str]:
    """Differences between two logs of the same bus: the same frames (id,
    format, data), each with the same kernel timestamp within tolerance_us.
    Frames are matched per identical frame content in time order; the order
    *across* senders is not compared (with more than one CPU the kernel may
    hand two frames sent at the same moment to two sockets in either order)."""
    def groups(recs):
        g: dict[tuple, list[int]] = {}
        for r in recs:
            g.setdefault(r.key, []).append(r.ts_us)
        return g

    ga, gb = groups(a), groups(b)
    problems = []
    for key in sorted(set(ga) | set(gb), key=repr):
        ta, tb = sorted(ga.get(key, [])), sorted(gb.get(key, []))
        if len(ta) != len(tb):
            problems.append(f"{key[0]:X} {key[2].hex()}: {len(ta)} frames against {len(tb)}")
            continue
        worst = max((abs(x - y) for x, y in zip(ta, tb)), default=0)
        if worst > tolerance_us:
            problems.append(f"{key[0]:X} {key[2].hex()}: timestamps differ by up to {worst} us")
    return problems


def not_in(a: list[Rec], b: list[Rec]) -> list[Rec]:
    """The frames of b that a does not hold (as a multiset of frame contents)."""
    left: dict[tuple, int] = {}
    for r in a:
        left[r.key] = left.get(r.key, 0) + 1
    out = []
    for r in b:
        if left.get(r.key, 0) > 0:
            left[r.key] -= 1
        else:
            out.append(r)
    return out


def run_tool(*argv: str, timeout: float = 60.0) -> None:
    r = subprocess.run(list(argv), capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed ({r.returncode}): {r.stderr.strip()}")
