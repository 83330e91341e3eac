"""The firmware table image: the planned trajectory as the controller's flash.

The planner (offline) writes it; the controller loads it once at start-up,
verifies it and refuses to arm on a bad one.  Layout, all little endian:

    offset  size  field
    0       4     magic b"HPTI"
    4       2     format version (FORMAT_VERSION)
    6       2     header size in bytes (HEADER_SIZE)
    8       4     n: entries = crank pulses per revolution
    12      4     index_offset_pulses: crank pulses from TDC to the encoder index
    16      4     mm_per_count_nm: linear-encoder resolution, nanometres per count
    20      4     units_per_motor_rev: servo command units per motor revolution
    24      4     lead_nm: ballscrew lead, nanometres per motor revolution
    28      4     crank_speed_mrpm: the crank speed the plan was made and checked for, 1/1000 r/min
    32      4     slider_min_cu: slider soft limit, servo command units (int32)
    36      4     slider_max_cu
    40      4     dwell_start_k, crank count of the first dwell entry
    44      4     dwell_end_k, crank count of the last dwell entry
    48      4     window_start_k, crank count where the working window opens
    52      4     window_end_k
    56      1     q_ref   (Q format of r(k): Q0, linear-encoder counts)
    57      1     q_uc    (Q format of u_c(k): Q0, servo command units)
    58      1     q_gain  (Q format of g(k): Q16 -> Q16.16)
    59      1     reserved (0)
    60      32    SHA-256 of the source profile file
    92      32    SHA-256 of the machine file
    124     4     reserved (0)
    128     4n    r(k)   int32, reference punch position, linear-encoder counts
    ...     4n    u_c(k) int32, feed-forward slider target, servo command units
    ...     4n    g(k)   int32 Q16.16, slider-per-punch gain ds/dy expressed in
                         servo command units per linear-encoder count:
                         g = ds/dy * mm_per_count * units_per_mm
    end-4   4     CRC-32 (zlib/IEEE 802.3) of every preceding byte

Entry k belongs to crank count k (counted from the index pulse), i.e. crank
pulse p = (k + index_offset_pulses) mod n after TDC.  r(k) is the reference
for the reading of pulse k; u_c(k) and g(k) are planned for the pulse the
command sent at k takes effect at (k + the machine's servo_command.lead_pulses,
one pulse by default), since the command acts over the next pulse period.  The CRC, the version
and the size are checked on load; any mismatch raises ImageError.

``machine_mismatches(image, machine)`` checks an image that loaded against
the machine it is to run on (``press firmware --machine``): pulses per
revolution, index offset, linear-encoder resolution, servo units per
revolution, ballscrew lead and the slider soft limits of the header must be
the machine file's.  An image planned for another machine has a valid CRC
but would command the slider by the wrong map; the firmware refuses it like
a corrupt one (BadImage, stays in INIT).  ``speed_mismatch(image, rpm)``
does the same for the crank speed: the press's speed reaches the firmware
as run configuration (``press firmware --rpm``, which ``press run`` and
``press rehearse`` pass with the plant's ``--rpm``), and an image planned at
another speed is refused the same way.  (The measured pulse period cannot
do this job at arming: the crank may be standing or accelerating then.)
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
import math

import numpy as np

from core.units import cu_per_mm

MAGIC = b"HPTI"
FORMAT_VERSION = 1
HEADER_SIZE = 128
Q_REF, Q_UC, Q_GAIN = 0, 0, 16
_HEADER = struct.Struct("<4sHHIIIIIIiiIIIIBBBB32s32sI")
assert _HEADER.size == HEADER_SIZE

INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1


class ImageError(ValueError):
    """A table image is corrupt, truncated, of another version or inconsistent."""


@dataclass(frozen=True)
class TableImage:
    n: int
    index_offset_pulses: int
    mm_per_count_nm: int
    units_per_motor_rev: int
    lead_nm: int
    crank_speed_mrpm: int
    slider_min_cu: int
    slider_max_cu: int
    dwell_start_k: int
    dwell_end_k: int
    window_start_k: int
    window_end_k: int
    profile_sha256: bytes
    machine_sha256: bytes
    ref: tuple[int, ...]     # r(k), counts
    uc: tuple[int, ...]      # u_c(k), servo command units
    gain: tuple[int, ...]    # g(k), Q16.16 cu per count

    # -- writing ---------------------------------------------------------
    def to_bytes(self) -> bytes:
        n = self.n
        for name in ("ref", "uc", "gain"):
            arr = getattr(self, name)
            if len(arr) != n:
                raise ImageError(f"table {name} has {len(arr)} entries, header says {n}")
            if min(arr) < INT32_MIN or max(arr) > INT32_MAX:
                raise ImageError(f"table {name} does not fit int32")
        head = _HEADER.pack(
            MAGIC, FORMAT_VERSION, HEADER_SIZE, n, self.index_offset_pulses, self.mm_per_count_nm,
            self.units_per_motor_rev, self.lead_nm, self.crank_speed_mrpm, self.slider_min_cu,
            self.slider_max_cu, self.dwell_start_k, self.dwell_end_k, self.window_start_k,
            self.window_end_k, Q_REF, Q_UC, Q_GAIN, 0, self.profile_sha256, self.machine_sha256, 0,
        )
        body = b"".join(np.asarray(getattr(self, k), dtype="<i4").tobytes() for k in ("ref", "uc", "gain"))
        blob = head + body
        return blob + struct.pack("<I", zlib.crc32(blob))

    def write(self, path: str | Path) -> None:
        Path(path).write_bytes(self.to_bytes())

    # -- reading ---------------------------------------------------------
    @classmethod
    def from_bytes(cls, blob: bytes, *, source: str = "image") -> "TableImage":
        if len(blob) < HEADER_SIZE + 4:
            raise ImageError(f"{source}: {len(blob)} bytes is too short for a table image")
        (crc,) = struct.unpack_from("<I", blob, len(blob) - 4)
        if zlib.crc32(blob[:-4]) != crc:
            raise ImageError(f"{source}: CRC-32 mismatch (stored {crc:08x}, computed {zlib.crc32(blob[:-4]):08x})")
        f = _HEADER.unpack_from(blob, 0)
        magic, version, hsize, n = f[0], f[1], f[2], f[3]
        if magic != MAGIC:
            raise ImageError(f"{source}: bad magic {magic!r} (expected {MAGIC!r})")
        if version != FORMAT_VERSION:
            raise ImageError(f"{source}: format version {version}, this firmware reads {FORMAT_VERSION}")
        if hsize != HEADER_SIZE:
            raise ImageError(f"{source}: header size {hsize}, expected {HEADER_SIZE}")
        expected = HEADER_SIZE + 12 * n + 4
        if len(blob) != expected:
            raise ImageError(f"{source}: {len(blob)} bytes, header with n = {n} needs {expected}")
        q = f[15:18]
        if q != (Q_REF, Q_UC, Q_GAIN):
            raise ImageError(f"{source}: Q formats {q}, this firmware reads {(Q_REF, Q_UC, Q_GAIN)}")
        arrays = np.frombuffer(blob, dtype="<i4", count=3 * n, offset=HEADER_SIZE).reshape(3, n)
        img = cls(
            n=n, index_offset_pulses=f[4], mm_per_count_nm=f[5], units_per_motor_rev=f[6], lead_nm=f[7],
            crank_speed_mrpm=f[8], slider_min_cu=f[9], slider_max_cu=f[10], dwell_start_k=f[11],
            dwell_end_k=f[12], window_start_k=f[13], window_end_k=f[14], profile_sha256=f[19],
            machine_sha256=f[20],
            ref=tuple(int(v) for v in arrays[0]),
            uc=tuple(int(v) for v in arrays[1]),
            gain=tuple(int(v) for v in arrays[2]),
        )
        if not (0 <= img.index_offset_pulses < n):
            raise ImageError(f"{source}: index offset {img.index_offset_pulses} outside 0..{n - 1}")
        if not img.slider_min_cu < img.slider_max_cu:
            raise ImageError(f"{source}: slider soft limits {img.slider_min_cu}..{img.slider_max_cu} are empty")
        return img

    @classmethod
    def load(cls, path: str | Path) -> "TableImage":
        p = Path(path)
        try:
            blob = p.read_bytes()
        except OSError as exc:
            raise ImageError(f"{p}: cannot read table image: {exc.strerror}") from None
        return cls.from_bytes(blob, source=str(p))

    # -- helpers ---------------------------------------------------------
    def machine_mismatches(self, machine) -> list[str]:
        """Header fields that disagree with a machine file (empty: it fits)."""
        sc = machine.servo_command
        units_per_mm = cu_per_mm(sc.units_per_motor_rev, machine.ballscrew.lead_mm)
        want = {
            "n (crank_encoder.pulses_per_rev)": (self.n, machine.crank_encoder.pulses_per_rev),
            "index_offset_pulses (crank_encoder.index_offset_pulses)":
                (self.index_offset_pulses, machine.crank_encoder.index_offset_pulses),
            "mm_per_count_nm (linear_encoder.mm_per_count)":
                (self.mm_per_count_nm, int(round(machine.linear_encoder.mm_per_count * 1e6))),
            "units_per_motor_rev (servo_command.units_per_motor_rev)":
                (self.units_per_motor_rev, sc.units_per_motor_rev),
            "lead_nm (ballscrew.lead_mm)": (self.lead_nm, int(round(machine.ballscrew.lead_mm * 1e6))),
            "slider_min_cu (servo_command.slider_min_mm)":
                (self.slider_min_cu, int(math.ceil(sc.slider_min_mm * units_per_mm))),
            "slider_max_cu (servo_command.slider_max_mm)":
                (self.slider_max_cu, int(math.floor(sc.slider_max_mm * units_per_mm))),
        }
        return [f"{k}: image {a}, machine {b}" for k, (a, b) in want.items() if a != b]

    def speed_mismatch(self, rpm: float) -> str | None:
        """Why an image cannot run at crank speed ``rpm`` (None: it can).  The
        header's crank_speed_mrpm is the speed the plan was checked at: its
        velocities, accelerations, jerks and torques scale with the speed
        (jerk with its cube), so an image is valid at that speed only (to the
        1/1000 r/min of the header)."""
        want = int(round(float(rpm) * 1000))
        if want != self.crank_speed_mrpm:
            return (f"planned for {self.crank_speed_mrpm / 1000:g} r/min, the press runs at {rpm:g} r/min "
                    "(re-plan: press plan --rpm)")
        return None

    @property
    def units_per_mm(self) -> float:
        return self.units_per_motor_rev / (self.lead_nm * 1e-6)

    @property
    def mm_per_count(self) -> float:
        return self.mm_per_count_nm * 1e-6
