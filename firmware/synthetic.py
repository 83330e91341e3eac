"""Deterministic synthetic inputs for the firmware: a table image and a
recorded-style sequence of sensor frames (golden trace, vectors, benchmark).

Not the planner and not the plant: a simple closed-form punch path with a
dwell, the slider feed-forward of a constant ∂s/∂y, and known disturbances,
so the firmware can be tested and measured on its own.  Every random choice
takes a seed.

Image (n = 10000 crank counts, index 8700 pulses after TDC like press.yaml):
    θ(k) = 2π (k + index_offset) / n from TDC
    r(k) = round(-(S/2)(1 - cos θ) / 0.02 mm), S = 78 mm, flattened to its
           minimum over the dwell ±7.2° about 180° (k = 6300)
    u_c(k) = round((31.4478 mm + 5 mm (1 - cos θ)) * 13107.2 cu/mm)
    g(k) = round(G * 65536) (Q16.16), constant
Sensor sequence: y(k) = r(k) + offset + step + ramp + a ±1 count dither
(seeded), and scripted faults (an E2E corruption, a repeated frame, a lost
frame) at given ticks.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from .table_image import TableImage

N = 10000
INDEX_OFFSET = 8700
MM_PER_COUNT_NM = 20000
UNITS_PER_REV = 131072
LEAD_NM = 10_000_000
DSDY = -3.3                                            # slider mm per punch mm in the dwell
G_CU_PER_COUNT = DSDY * 0.02 * UNITS_PER_REV / 10.0     # cu per linear count (~ -865)


def synthetic_image(n: int = N, index_offset: int = INDEX_OFFSET) -> TableImage:
    stroke_mm = 78.0
    dwell_half = int(round(n * 7.2 / 360.0))
    k_mid = (n // 2 - index_offset) % n             # crank count of 180 deg
    ref = []
    for k in range(n):
        th = 2.0 * math.pi * ((k + index_offset) % n) / n
        ref.append(int(round(-(stroke_mm / 2.0) * (1.0 - math.cos(th)) / 0.02)))
    bottom = min(ref)
    for j in range(-dwell_half, dwell_half + 1):
        ref[(k_mid + j) % n] = bottom
    cu_mm = UNITS_PER_REV / 10.0
    uc = [int(round((31.4478 + 5.0 * (1.0 - math.cos(2.0 * math.pi * ((k + index_offset) % n) / n))) * cu_mm))
          for k in range(n)]
    g = int(round(G_CU_PER_COUNT * 65536))
    w_half = int(round(n * 20.0 / 360.0))
    return TableImage(
        n=n, index_offset_pulses=index_offset, mm_per_count_nm=MM_PER_COUNT_NM,
        units_per_motor_rev=UNITS_PER_REV, lead_nm=LEAD_NM, crank_speed_mrpm=20000,
        slider_min_cu=int(round(-5.0 * UNITS_PER_REV / 10.0)),
        slider_max_cu=int(round(62.0 * UNITS_PER_REV / 10.0)),
        dwell_start_k=(k_mid - dwell_half) % n, dwell_end_k=(k_mid + dwell_half) % n,
        window_start_k=(k_mid - w_half) % n, window_end_k=(k_mid + w_half) % n,
        profile_sha256=bytes(32), machine_sha256=bytes(32),
        ref=tuple(ref), uc=tuple(uc), gain=(g,) * n,
    )


@dataclass(frozen=True)
class Tick:
    """One planned sensor frame."""

    k: int
    y: int
    t_us: int
    encoder_fault: int = 0
    corrupt: bool = False      # flip a payload bit after protection (CRC error)
    repeat: bool = False       # resend the previous frame's payload
    drop: bool = False         # never sent (a lost frame)


def sensor_plan(image: TableImage, ticks: int, *, seed: int, start_k: int, period_us: int = 300,
                offset: int = 3, step_at: int | None = None, step: int = 0,
                ramp_per_1000: int = 0, dither: bool = True,
                corrupt_at: tuple[int, ...] = (), repeat_at: tuple[int, ...] = (),
                drop_at: tuple[int, ...] = (), jump_at: int | None = None) -> list[Tick]:
    """A deterministic sequence of sensor frames along the image's r(k)."""
    rng = random.Random(seed)
    out = []
    for i in range(ticks):
        k = (start_k + i) % image.n
        y = image.ref[k] + offset + (ramp_per_1000 * i) // 1000
        if step_at is not None and i >= step_at:
            y += step
        if dither:
            y += rng.choice((-1, 0, 0, 1))
        if jump_at is not None and i == jump_at:
            y += 500
        out.append(Tick(k=k, y=y, t_us=i * period_us, corrupt=i in corrupt_at,
                        repeat=i in repeat_at, drop=i in drop_at))
    return out
