"""Recording a bus with python-can's writers, and decoding logs to CSV (``press record``, ``press decode``).

Recording (``BusLog``, ``record``):

* the writer is ``can.Logger(path)``: the format follows the suffix --
  candump ``.log`` (the default and the most crash-tolerant: one text line
  per frame), ``.asc``, ``.blf``, ``.csv``, ``.trc``, ``.txt``, and their
  ``.gz`` variants;
* the log is flushed to the OS at least every ``flush_interval`` seconds
  (default 0.5 s), by the recording loop when the bus is idle and by a timer
  otherwise, so a crash of anything -- the peers, the hub, even the recorder
  itself -- loses at most the last interval; text formats are flushed with
  ``file.flush()``, BLF by writing its pending container (python-can's
  ``BLFWriter._flush``: BLF buffers 128 KiB objects otherwise);
* it is closed exactly once: on normal exit, on Ctrl-C (``KeyboardInterrupt``),
  on SIGTERM/SIGHUP (turned into ``KeyboardInterrupt`` by ``stop_signals()``,
  or into a ``StopRequest`` that ``record`` polls: ``press record``), and at
  interpreter exit (``atexit``);
* ``record`` also stops when the bus connection is closed by the other side
  (a socketcand hub that died), instead of spinning on an empty socket;
* ``relative=True`` writes timestamps relative to the first frame (seconds
  from 0, in every format; the frames handed to other listeners keep theirs).

Decoding (``decode_log``): any format ``can.LogReader`` reads, decoded
with cantools against the DBC into one CSV row per frame:
``timestamp, channel, arbitration_id, extended, message, dlc, data, e2e, error``
followed by one column per ``Message.Signal`` of the DBC (empty where the
frame is another message).  ``e2e`` is the receiver-side E2E status
(bus.e2e ``Checker``, one per protected message, fed in log order) of
frames whose message has an ``E2EDataID``: OK, REPEATED, OK_SOME_LOST,
WRONG_SEQUENCE or CRC_ERROR.  Frames the DBC does not know keep their raw
data with an empty message column; error and remote frames are counted and
skipped.
"""

from __future__ import annotations

import atexit
import contextlib
import copy
import csv
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Iterator

import can
from cantools.database.can import Database

from .transport import peer_closed
from .dbc import e2e_data_id
from .e2e import checker_for

__all__ = ["BusLog", "RecordSummary", "record", "stop_signals", "StopRequest", "decode_log", "DecodeSummary", "default_log_path"]


def default_log_path(directory: str | Path = "runs") -> Path:
    """``runs/bus-YYYYmmdd-HHMMSS.log`` (candump format)."""
    return Path(directory) / time.strftime("bus-%Y%m%d-%H%M%S.log")


class BusLog(can.Listener):
    """A python-can writer that is flushed periodically and closed exactly once.

    Thread-safe: frames may come from a ``can.Notifier`` thread while the
    flush timer runs.  Usable as a context manager.
    """

    def __init__(self, path: str | Path, *, flush_interval: float = 0.5, relative: bool = False,
                 **writer_kwargs: Any):
        if not flush_interval > 0:
            raise ValueError(f"flush_interval {flush_interval!r} must be > 0 s")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_interval = flush_interval
        self.frames = 0
        self.relative = relative
        self._t0: float | None = None
        self._lock = threading.Lock()
        self._writer = can.Logger(str(self.path), **writer_kwargs)
        self._dirty = False
        self._closed = False
        self._last_flush = time.monotonic()
        self._stop = threading.Event()
        self._timer = threading.Thread(target=self._flush_periodically, name=f"buslog-flush:{self.path.name}",
                                       daemon=True)
        self._timer.start()
        atexit.register(self.close)

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            if self._closed:
                return
            if self.relative:
                if self._t0 is None:
                    self._t0 = msg.timestamp
                msg = copy.copy(msg)            # a Notifier hands the same object to every listener
                msg.timestamp -= self._t0
            self._writer.on_message_received(msg)
            self.frames += 1
            self._dirty = True
            if time.monotonic() - self._last_flush >= self.flush_interval:
                self._flush_locked()

    __call__ = on_message_received

    def flush(self) -> None:
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def _flush_locked(self) -> None:
        w = self._writer
        blf_flush = getattr(w, "_flush", None)  # BLFWriter keeps a container buffer
        if callable(blf_flush):
            blf_flush()
        f = getattr(w, "file", None)
        if f is not None and not f.closed:
            f.flush()
        self._dirty = False
        self._last_flush = time.monotonic()

    def _flush_periodically(self) -> None:
        while not self._stop.wait(self.flush_interval):
            if self._dirty:
                self.flush()

    def close(self) -> None:
        """Flush and close the file (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._stop.set()
            try:
                self._writer.stop()
            finally:
                atexit.unregister(self.close)

    stop = close

    def __enter__(self) -> "BusLog":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class StopRequest(threading.Event):
    """A stop asked for by a signal: set, with the reason (``interrupted (SIGTERM)``)."""

    reason: str | None = None


@contextlib.contextmanager
def stop_signals(request: StopRequest | None = None) -> Iterator[None]:
    """Within the block, SIGTERM and SIGHUP raise KeyboardInterrupt like
    Ctrl-C; with ``request``, these and Ctrl-C set it instead, and the loop
    that polls it (``record``) ends at its next turn: no exception is raised
    into whatever the main thread is doing (a writer holding its lock, a
    half-sent frame)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        name = signal.Signals(signum).name
        if request is None:
            raise KeyboardInterrupt(name)
        request.reason = f"interrupted ({name})"
        request.set()

    old = {}
    sigs = (signal.SIGTERM, getattr(signal, "SIGHUP", None)) + ((signal.SIGINT,) if request is not None else ())
    for sig in sigs:
        if sig is not None:
            old[sig] = signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


@dataclass
class RecordSummary:
    path: Path
    frames: int
    seconds: float
    reason: str


def record(bus: can.BusABC, path: str | Path, *, duration: float | None = None, max_frames: int | None = None,
           idle_timeout: float | None = None, flush_interval: float = 0.5,
           stop: threading.Event | None = None, relative: bool = False, **writer_kwargs: Any) -> RecordSummary:
    """Record ``bus`` into ``path`` until a limit, Ctrl-C/SIGTERM, ``stop`` or the peer closing.

    The log is flushed every ``flush_interval`` s and closed in all cases.
    """
    t0 = time.monotonic()
    last_rx = t0
    reason = "stopped"
    log = BusLog(path, flush_interval=flush_interval, relative=relative, **writer_kwargs)
    try:
        while True:
            now = time.monotonic()
            if duration is not None and now - t0 >= duration:
                reason = f"duration {duration:g} s reached"
                break
            if max_frames is not None and log.frames >= max_frames:
                reason = f"{max_frames} frames recorded"
                break
            if idle_timeout is not None and now - last_rx >= idle_timeout:
                reason = f"no frame for {idle_timeout:g} s"
                break
            if stop is not None and stop.is_set():
                reason = getattr(stop, "reason", None) or "stop requested"
                break
            wait = flush_interval
            if duration is not None:
                wait = min(wait, max(0.0, duration - (now - t0)))
            msg = bus.recv(timeout=wait)
            if msg is None:
                log.flush()
                if peer_closed(bus):
                    reason = "bus connection closed by the other side"
                    break
                continue
            last_rx = time.monotonic()
            log.on_message_received(msg)
    except KeyboardInterrupt as exc:
        reason = f"interrupted ({exc.args[0] if exc.args else 'SIGINT'})"
    except can.CanError as exc:
        reason = f"bus error: {exc}"
    finally:
        log.close()
    return RecordSummary(Path(path), log.frames, time.monotonic() - t0, reason)


# -- decoding ---------------------------------------------------------------

@dataclass
class DecodeSummary:
    frames: int = 0
    decoded: int = 0
    unknown: int = 0
    errors: int = 0
    skipped: int = 0  # error and remote frames

    def __str__(self) -> str:
        return (f"{self.frames} frames: {self.decoded} decoded, {self.unknown} unknown ids, "
                f"{self.errors} decode errors, {self.skipped} error/remote frames skipped")


BASE_COLUMNS = ["timestamp", "channel", "arbitration_id", "extended", "message", "dlc", "data", "e2e", "error"]


def signal_columns(db: Database) -> list[str]:
    return [f"{m.name}.{s.name}" for m in db.messages for s in m.signals]


def decode_log(log_path: str | Path, db: Database, out: IO[str], *, scaling: bool = True,
               decode_choices: bool = False, e2e_options: dict | None = None) -> DecodeSummary:
    """Write the CSV described in the module docstring; returns the counts.

    ``e2e_options``: keyword arguments of the E2E checkers (max_delta_counter,
    n_valid, m_errors, window), e.g. config/bus.yaml's ``e2e`` section.
    """

    checkers = {(m.frame_id, bool(m.is_extended_frame)): checker_for(m, **(e2e_options or {}))
                for m in db.messages if e2e_data_id(m) is not None}
    cols = BASE_COLUMNS + signal_columns(db)
    w = csv.writer(out, lineterminator="\n")
    w.writerow(cols)
    summary = DecodeSummary()
    by_id = {(m.frame_id, bool(m.is_extended_frame)): m for m in db.messages}
    for msg in can.LogReader(str(log_path)):
        summary.frames += 1
        if msg.is_error_frame or msg.is_remote_frame:
            summary.skipped += 1
            continue
        data = bytes(msg.data)
        row: dict[str, Any] = {
            "timestamp": f"{msg.timestamp:.6f}",
            "channel": "" if msg.channel is None else msg.channel,
            "arbitration_id": f"0x{msg.arbitration_id:08X}" if msg.is_extended_id else f"0x{msg.arbitration_id:03X}",
            "extended": int(bool(msg.is_extended_id)),
            "message": "",
            "dlc": msg.dlc,
            "data": data.hex().upper(),
            "e2e": "",
            "error": "",
        }
        key = (msg.arbitration_id, bool(msg.is_extended_id))
        m = by_id.get(key)
        chk = checkers.get(key)
        if chk is not None:
            row["e2e"] = chk.check(data).name
        if m is None:
            summary.unknown += 1
        else:
            row["message"] = m.name
            try:
                values = m.decode(data, decode_choices=decode_choices, scaling=scaling)
            except Exception as exc:  # cantools DecodeError and friends: keep the row, say why
                row["error"] = f"{type(exc).__name__}: {exc}"
                summary.errors += 1
            else:
                for k, v in values.items():
                    row[f"{m.name}.{k}"] = v
                summary.decoded += 1
        w.writerow([row.get(c, "") for c in cols])
    return summary
