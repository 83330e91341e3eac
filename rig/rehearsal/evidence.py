"""The recorded bus a rehearsal is judged on: SensorFrame, ControllerStatus and ServoStatus columns of bus.log.

``Evidence.read(log, db, end)`` reads the candump log up to frame ``end``
(the end-of-scenario mark); a frame whose length is not 8 or whose E2E CRC
does not match its DBC data id is skipped (what a monitor would not
trust).  Columns are numpy arrays indexed by frame, ``*_pos`` the frame's
index in the log, ``sensor_rev`` the unwrapped revolution number
(RevCounter steps).  Message ids, signal positions and the state codes come
from the DBC (bus/wiring.py), nothing is copied out of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from bus import e2e
from bus.dbc import e2e_data_id
from bus.wiring import Wiring


@dataclass
class Evidence:
    """The frames of bus.log the expectations read, up to the end mark."""

    sensor_pos: np.ndarray
    sensor_k: np.ndarray
    sensor_rev: np.ndarray       # unwrapped revolution number (RevCounter steps)
    sensor_y: np.ndarray
    sensor_t: np.ndarray
    status_pos: np.ndarray
    status_state: np.ndarray
    status_flags: np.ndarray
    status_misses: np.ndarray
    status_t: np.ndarray
    servo_pos: np.ndarray
    servo_torque_pct: np.ndarray
    servo_fault: np.ndarray
    servo_fault_code: np.ndarray
    frames: int
    state_names: dict[int, str] = field(default_factory=dict)    # ControllerStatus.State value table

    @property
    def running(self) -> int:
        return {v: k for k, v in self.state_names.items()}["RUNNING"]

    @classmethod
    def read(cls, log: Path, db, end: int | None = None) -> "Evidence":
        w = Wiring(db)
        sensor, status, servo = w.packer("SensorFrame"), w.packer("ControllerStatus"), w.packer("ServoStatus")
        sensor_id, status_id = sensor.frame_id, status.frame_id
        crc = {p.frame_id: e2e.frame_crc_function(e2e_data_id(p.message), 8) for p in (sensor, status, servo)}
        fault_sig = [status.index[s] for s in status.signals if s.startswith("Fault") and s != "FaultReserved"]
        si, sx, ti, tx, vi, vx = status.index["State"], status.index["DeadlineMisses"], servo.index["Torque"], \
            servo.index["Fault"], servo.index["FaultCode"], sensor.index
        S: list = []
        C: list = []
        V: list = []
        n = 0
        rev_last = None
        rev_total = 0
        for i, msg in enumerate(can.LogReader(str(log))):
            if end is not None and i >= end:
                break
            n = i + 1
            aid, d = msg.arbitration_id, bytes(msg.data)
            if aid not in crc or len(d) != 8 or crc[aid](d) != d[0]:
                continue
            if aid == sensor_id:
                v = sensor.unpack(d)
                rev = v[vx["RevCounter"]]
                if rev_last is not None:
                    rev_total += (rev - rev_last) % 4096
                rev_last = rev
                S.append((i, v[vx["CrankCount"]], rev_total, v[vx["LinearCount"]], msg.timestamp))
            elif aid == status_id:
                v = status.unpack(d)
                flags = 0
                for b, j in enumerate(fault_sig):
                    flags |= v[j] << b
                C.append((i, v[si], flags, v[sx], msg.timestamp))
            else:
                v = servo.unpack(d)
                V.append((i, v[ti] / 10.0, v[tx], v[vi]))

        def cols(rows, k):
            return [np.array([r[j] for r in rows]) for j in range(k)] if rows else [np.zeros(0)] * k

        s, st, sv = cols(S, 5), cols(C, 5), cols(V, 4)
        return cls(*s, *st, *sv, frames=n, state_names=w.names("ControllerStatus", "State"))

    def state_at(self, pos: np.ndarray) -> np.ndarray:
        """Controller state last reported before each log position (-1: none yet)."""
        j = np.searchsorted(self.status_pos, pos) - 1
        out = np.full(len(pos), -1)
        ok = j >= 0
        out[ok] = self.status_state[j[ok]]
        return out

    def k_at(self, pos) -> int | None:
        """Crank count of the last SensorFrame before log position ``pos``."""
        j = np.searchsorted(self.sensor_pos, pos) - 1
        return int(self.sensor_k[j]) if j >= 0 else None

    def time_at(self, pos) -> float:
        """Receive stamp of the first SensorFrame at or after log position ``pos``."""
        j = np.searchsorted(self.sensor_pos, pos)
        return float(self.sensor_t[min(j, len(self.sensor_t) - 1)]) if len(self.sensor_t) else 0.0

    def dwell_cycles(self, image) -> list[dict]:
        """Per revolution with a complete dwell: max |r - y| and whether the
        controller reported RUNNING through it."""
        k = self.sensor_k
        m = (k >= image.dwell_start_k) & (k <= image.dwell_end_k)
        if not m.any():
            return []
        ref = np.asarray(image.ref, dtype=np.int64)
        e = ref[k[m].astype(np.int64)] - self.sensor_y[m].astype(np.int64)
        revs = self.sensor_rev[m]
        pos = self.sensor_pos[m]
        state = self.state_at(pos)
        need = image.dwell_end_k - image.dwell_start_k + 1
        running = self.running
        out = []
        for r in np.unique(revs):
            sel = revs == r
            if sel.sum() < need:
                continue
            out.append({"revolution": int(r), "max_abs_error_counts": int(np.abs(e[sel]).max()),
                        "running": bool((state[sel] == running).all()),
                        "first_pos": int(pos[sel][0]), "last_pos": int(pos[sel][-1])})
        return out
