"""Bus load and worst-case response times of the DBC's message set (``press busload``).

Steps, in the order the code runs them:

1. Message set (``message_set``) from config/press.dbc at a crank speed
   ``rpm``, an encoder resolution ``ppr`` and a control divider ``N``:
   crank pulse period ``Tp = 60 / (rpm * ppr)`` s;
   * ``GenMsgSendType "CrankPulse"`` (the loop frames SensorFrame and
     ServoCommand): period ``T = N * Tp``, deadline
     ``D = DeadlinePulses * N * Tp`` (one pulse period times N);
   * ``"Cyclic"``: ``T = GenMsgCycleTime``, ``D = T``;
   * ``"Event"``: sporadic with minimum inter-arrival ``T = GenMsgDelayTime``,
     ``D = T``.
   Queuing jitter ``J`` per message is a parameter (default 0).
2. Worst-case frame length with bit stuffing, including the 3-bit
   interframe space (docs/press-model.md, "CAN facts"; Davis et al. 2007):
   standard ids ``8n + 47 + floor((34 + 8n - 1) / 4)`` bits (135 for 8
   bytes), extended ``8n + 67 + floor((54 + 8n - 1) / 4)`` (160 for 8).
   Transmission time ``C = bits / bitrate``.
3. Utilisation ``U = sum(C / T)``; a warning above the configured share.
4. Worst-case response time, classic fixed-priority non-preemptive CAN
   analysis (Tindell, Burns, Wellings 1994, as revised by Davis, Burns,
   Bril, Lukkien 2007, "Controller Area Network (CAN) schedulability
   analysis: refuted, revisited and revised"), priorities by identifier
   (lower id wins arbitration):
   * blocking ``B_m = max C_k`` over lower-priority frames (one frame
     already on the bus), 0 for the lowest;
   * priority-level busy period
     ``t = B_m + sum_{k in hep(m)} ceil((t + J_k) / T_k) C_k``
     (unbounded if the utilisation of hep(m) is >= 1);
   * instances ``Q_m = ceil((t + J_m) / T_m)``; for each ``q < Q_m`` the
     queuing delay ``w(q) = B_m + q C_m + sum_{k in hp(m)}
     ceil((w(q) + J_k + tau_bit) / T_k) C_k`` iterated to its fixed point;
   * ``R_m = max_q (J_m + w(q) - q T_m + C_m)``; the frame meets its
     deadline if ``R_m <= D_m``.
   All arithmetic is exact (``fractions.Fraction`` in bit times), so a
   figure that lands exactly on a deadline is not blurred by rounding.
5. Loop check: a configuration whose loop frames (CrankPulse) miss their
   deadline is refused (``DeadlineError``); other misses are warnings.
6. Loop chain (reported, and a warning if it exceeds ``N * Tp``): the
   sensor frame (the highest-priority loop frame) is released at the pulse
   and received by ``R_s``; the ISR queues the command ``isr`` later, at
   ``O = R_s + isr``.  From there the command sees blocking ``B``, the
   usual interference of other higher-priority frames and the sensor
   frame's NEXT releases only, at ``N * Tp - O + k N Tp`` (an offset, not a
   critical instant): ``w = B + sum_{k in hp, k != s} ceil((w + J_k + tau)
   / T_k) C_k + max(0, ceil((w + tau - (N Tp - O)) / T_s)) C_s``; the chain
   ends at ``O + w + C_cmd``.  This is what "the command arrives before the
   next pulse" means; adding the two frames' independent worst cases would
   count the sensor frame twice.

The divider table repeats steps 1-5 for several N to show where each stands.

At 20 rpm and 10,000 pulses/rev (Tp = 300 us, 1 Mbit/s) with N = 1 the loop
frames alone take 2 x 135 bits every 300 us (90 % of the bus) and the
ServoCommand's worst case is 135 (blocking) + 135 (SensorFrame) + 135 (its
own) = 405 us > 300 us: N = 1 is refused, N = 2 passes (its chain ends at
540 us + isr of a 600 us period).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Iterable, Mapping, Sequence

from cantools.database.can import Database, Message

from .dbc import cycle_time_ms, deadline_pulses, min_interval_ms, send_type

__all__ = [
    "BusloadError", "DeadlineError", "FrameSpec", "FrameResult", "Analysis", "frame_bits", "message_set",
    "analyse", "analyse_database", "divider_table", "format_analysis", "format_divider_table",
    "check_loop_deadlines",
]

LOOP_SEND_TYPE = "CrankPulse"


class BusloadError(ValueError):
    """The message set cannot be analysed (missing rates, bad parameters)."""


class DeadlineError(BusloadError):
    """A loop frame cannot meet its deadline in the worst case."""


def frame_bits(n_bytes: int, extended: bool = False) -> int:
    """Worst-case bits of a classic CAN data frame incl. stuffing and 3-bit IFS."""
    if not 0 <= n_bytes <= 8:
        raise BusloadError(f"classic CAN frames carry 0 .. 8 data bytes, got {n_bytes}")
    g = 54 if extended else 34  # bits subject to stuffing besides the data
    return g + 8 * n_bytes + 13 + (g + 8 * n_bytes - 1) // 4


@dataclass(frozen=True)
class FrameSpec:
    """One message as the analysis sees it (times in seconds, exact)."""

    name: str
    frame_id: int
    extended: bool
    length: int
    kind: str  # "CrankPulse" | "Cyclic" | "Event"
    period_s: Fraction
    deadline_s: Fraction
    jitter_s: Fraction = Fraction(0)

    @property
    def loop(self) -> bool:
        return self.kind == LOOP_SEND_TYPE

    @property
    def priority_key(self) -> tuple:
        # Arbitration: base (11-bit) id first; a standard frame beats an
        # extended one with the same base id (SRR/IDE recessive).
        if self.extended:
            return (self.frame_id >> 18, 1, self.frame_id)
        return (self.frame_id, 0, 0)


def _period_of(msg: Message, pulse_s: Fraction, divider: int) -> tuple[str, Fraction, Fraction]:
    kind = send_type(msg)
    if kind == LOOP_SEND_TYPE:
        t = pulse_s * divider
        d = t * (deadline_pulses(msg) or 1)
        return kind, t, d
    if kind == "Cyclic":
        ct = cycle_time_ms(msg)
        if ct is None:
            raise BusloadError(f"{msg.name}: cyclic message without GenMsgCycleTime in the DBC")
        t = Fraction(ct, 1000)
        return kind, t, t
    if kind == "Event":
        mi = min_interval_ms(msg)
        if mi is None:
            raise BusloadError(f"{msg.name}: event message without GenMsgDelayTime (minimum interval) in the DBC")
        t = Fraction(mi, 1000)
        return kind, t, t
    raise BusloadError(f"{msg.name}: unknown GenMsgSendType {kind!r}")


def _exact(x: float | int | Fraction) -> Fraction:
    """A user number as an exact fraction (17.3 -> 173/10, not its binary double)."""
    if isinstance(x, Fraction):
        return x
    if isinstance(x, float):
        return Fraction(x).limit_denominator(10**9)
    return Fraction(x)


def message_set(db: Database, *, crank_speed_rpm: float, pulses_per_rev: int, divider: int = 1,
                jitter_us: Mapping[str, float] | None = None) -> list[FrameSpec]:
    """The DBC's messages with periods and deadlines at this operating point."""
    if not crank_speed_rpm > 0:
        raise BusloadError(f"crank speed {crank_speed_rpm!r} r/min must be > 0")
    if not (isinstance(pulses_per_rev, int) and pulses_per_rev > 0):
        raise BusloadError(f"pulses per revolution {pulses_per_rev!r} must be a positive integer")
    if not (isinstance(divider, int) and divider >= 1):
        raise BusloadError(f"control divider {divider!r} must be an integer >= 1")
    jitter_us = dict(jitter_us or {})
    names = {m.name for m in db.messages}
    unknown = sorted(set(jitter_us) - names)
    if unknown:
        raise BusloadError(f"jitter given for unknown message(s): {', '.join(unknown)}")
    pulse_s = Fraction(60) / (_exact(crank_speed_rpm) * pulses_per_rev)
    out = []
    for m in db.messages:
        kind, t, d = _period_of(m, pulse_s, divider)
        j = _exact(jitter_us.get(m.name, 0)) / 1_000_000
        out.append(FrameSpec(m.name, m.frame_id, bool(m.is_extended_frame), m.length, kind, t, d, j))
    return sorted(out, key=lambda s: s.priority_key)


@dataclass(frozen=True)
class FrameResult:
    spec: FrameSpec
    bits: int
    c_s: Fraction
    blocking_s: Fraction
    response_s: Fraction | None  # None: unbounded (hep utilisation >= 1)
    instances: int

    @property
    def rate_hz(self) -> float:
        return float(1 / self.spec.period_s)

    @property
    def share(self) -> float:
        return float(self.c_s / self.spec.period_s)

    @property
    def meets_deadline(self) -> bool:
        return self.response_s is not None and self.response_s <= self.spec.deadline_s

    @property
    def slack_s(self) -> Fraction | None:
        return None if self.response_s is None else self.spec.deadline_s - self.response_s


@dataclass
class Analysis:
    bitrate: int
    frames: list[FrameResult]
    warn_utilisation: float
    crank_speed_rpm: float | None = None
    pulses_per_rev: int | None = None
    divider: int | None = None
    isr_s: Fraction = Fraction(0)
    loop_chain_s: Fraction | None = None  # end-to-end sensor pulse -> command received (step 6)
    warnings: list[str] = field(default_factory=list)

    @property
    def utilisation(self) -> float:
        return float(sum(f.c_s / f.spec.period_s for f in self.frames))

    @property
    def loop_frames(self) -> list[FrameResult]:
        return [f for f in self.frames if f.spec.loop]

    @property
    def loop_period_s(self) -> Fraction | None:
        lf = self.loop_frames
        return lf[0].spec.period_s if lf else None

    @property
    def loop_misses(self) -> list[FrameResult]:
        return [f for f in self.loop_frames if not f.meets_deadline]

    @property
    def other_misses(self) -> list[FrameResult]:
        return [f for f in self.frames if not f.spec.loop and not f.meets_deadline]

    @property
    def loop_ok(self) -> bool:
        return not self.loop_misses


def _response_times(specs: Sequence[FrameSpec], bitrate: int) -> list[FrameResult]:
    """Davis et al. 2007 revised analysis; all times in bit times (Fractions)."""
    c = [frame_bits(s.length, s.extended) for s in specs]
    t = [s.period_s * bitrate for s in specs]
    j = [s.jitter_s * bitrate for s in specs]
    out = []
    for m, spec in enumerate(specs):
        cm, tm, jm = c[m], t[m], j[m]
        b = max(c[m + 1:], default=0)
        hep = range(m + 1)
        u_hep = sum(Fraction(c[k]) / t[k] for k in hep)
        if u_hep >= 1:
            out.append(FrameResult(spec, cm, Fraction(cm, bitrate), Fraction(b, bitrate), None, 0))
            continue
        busy = Fraction(cm)
        while True:  # priority-level busy period (converges since u_hep < 1)
            nxt = b + sum(math.ceil((busy + j[k]) / t[k]) * c[k] for k in hep)
            if nxt == busy:
                break
            busy = Fraction(nxt)
        q_max = math.ceil((busy + jm) / tm)
        worst = Fraction(0)
        for q in range(q_max):
            w = Fraction(b + q * cm)
            while True:
                nxt = b + q * cm + sum(math.ceil((w + j[k] + 1) / t[k]) * c[k] for k in range(m))
                if nxt == w:
                    break
                w = Fraction(nxt)
            worst = max(worst, jm + w - q * tm + cm)
        out.append(FrameResult(spec, cm, Fraction(cm, bitrate), Fraction(b, bitrate), worst / bitrate, q_max))
    return out


def _loop_chain(frames: Sequence[FrameResult], bitrate: int, isr_s: Fraction) -> Fraction | None:
    """Step 6: pulse -> command received, with the sensor frame as an offset."""
    loop = [i for i, f in enumerate(frames) if f.spec.loop]
    if len(loop) != 2:
        return None
    s_i, c_i = loop
    sensor, cmd = frames[s_i], frames[c_i]
    if sensor.response_s is None:
        return None
    t = [f.spec.period_s * bitrate for f in frames]
    j = [f.spec.jitter_s * bitrate for f in frames]
    c = [f.bits for f in frames]
    offset = sensor.response_s * bitrate + isr_s * bitrate + j[c_i]
    # Next sensor release relative to the command's release; negative when the
    # command is queued after the next pulse (that frame may still be pending
    # and is counted).
    phi = t[s_i] - offset
    b = max(c[c_i + 1:], default=0)
    others = [k for k in range(c_i) if k != s_i]
    u = sum(Fraction(c[k]) / t[k] for k in others + [s_i])
    if u >= 1:
        return None
    w = Fraction(b)
    while True:
        nxt = (b + sum(math.ceil((w + j[k] + 1) / t[k]) * c[k] for k in others)
               + max(0, math.ceil((w + 1 - phi) / t[s_i])) * c[s_i])
        if nxt == w:
            break
        w = Fraction(nxt)
    return (offset + w + c[c_i]) / bitrate


def analyse(specs: Iterable[FrameSpec], bitrate: int, *, warn_utilisation: float = 0.7,
            crank_speed_rpm: float | None = None, pulses_per_rev: int | None = None,
            divider: int | None = None, isr_us: float = 0.0) -> Analysis:
    """Lengths, shares and worst-case response times of a message set.

    ``isr_us``: worst time from the sensor frame's reception to the command
    being queued (the controller's ISR), used by the loop chain (step 6).
    """
    if not 0 <= isr_us <= 1e6:
        raise BusloadError(f"ISR time {isr_us!r} us is out of range (allowed 0 .. 1e6 us)")
    if not (isinstance(bitrate, int) and 1_000 <= bitrate <= 1_000_000):
        raise BusloadError(f"bitrate {bitrate!r} is out of range (allowed 1000 .. 1000000 bit/s, classic CAN)")
    specs = sorted(specs, key=lambda s: s.priority_key)
    keys = [s.priority_key[:2] for s in specs]
    if len(set(keys)) != len(keys):
        raise BusloadError("two messages share an identifier: arbitration is undefined")
    isr_s = _exact(isr_us) / 1_000_000
    frames = _response_times(specs, bitrate)
    a = Analysis(bitrate, frames, warn_utilisation, crank_speed_rpm, pulses_per_rev, divider, isr_s,
                 _loop_chain(frames, bitrate, isr_s))
    u = a.utilisation
    if u > warn_utilisation:
        a.warnings.append(f"bus utilisation {100 * u:.1f} % exceeds the configured {100 * warn_utilisation:.0f} %")
    for f in a.other_misses:
        r = "unbounded" if f.response_s is None else f"{_us(f.response_s)} us"
        a.warnings.append(f"{f.spec.name}: worst-case response {r} exceeds its deadline {_us(f.spec.deadline_s)} us")
    chain, lp = a.loop_chain_s, a.loop_period_s
    if lp is not None and a.loop_ok and (chain is None or chain > lp):
        a.warnings.append(
            f"loop chain: the command of a crank pulse may arrive {_us(chain)} us after it, later than the "
            f"next interrupt (N x crank pulse = {_us(lp)} us, ISR time {_us(isr_s)} us)")
    return a


def analyse_database(db: Database, *, bitrate: int, crank_speed_rpm: float, pulses_per_rev: int,
                     divider: int = 1, warn_utilisation: float = 0.7,
                     jitter_us: Mapping[str, float] | None = None, isr_us: float = 0.0) -> Analysis:
    specs = message_set(db, crank_speed_rpm=crank_speed_rpm, pulses_per_rev=pulses_per_rev, divider=divider,
                        jitter_us=jitter_us)
    return analyse(specs, bitrate, warn_utilisation=warn_utilisation, crank_speed_rpm=crank_speed_rpm,
                   pulses_per_rev=pulses_per_rev, divider=divider, isr_us=isr_us)


def check_loop_deadlines(a: Analysis) -> None:
    """Raise DeadlineError if a loop frame misses its deadline."""
    if a.loop_ok:
        return
    parts = []
    for f in a.loop_misses:
        r = "unbounded" if f.response_s is None else f"{_us(f.response_s)} us"
        parts.append(f"{f.spec.name} worst-case response {r} > deadline {_us(f.spec.deadline_s)} us")
    where = ""
    if a.crank_speed_rpm is not None:
        where = (f" at {a.crank_speed_rpm:g} rpm x {a.pulses_per_rev} pulses/rev, N={a.divider}, "
                 f"{a.bitrate:,} bit/s")
    raise DeadlineError("the loop frames cannot meet their deadline" + where + ": " + "; ".join(parts))


def divider_table(db: Database, dividers: Iterable[int], **kw) -> list[Analysis]:
    """One analysis per control divider (same keyword arguments as analyse_database)."""
    return [analyse_database(db, divider=n, **kw) for n in dividers]


# -- formatting -------------------------------------------------------------

def _us(x: Fraction | None) -> str:
    return "inf" if x is None else f"{float(x) * 1e6:.1f}"


def format_analysis(a: Analysis) -> str:
    lines = []
    if a.crank_speed_rpm is not None:
        pulse = Fraction(60) / (_exact(a.crank_speed_rpm) * a.pulses_per_rev)
        lines.append(
            f"Bus load at {a.crank_speed_rpm:g} rpm x {a.pulses_per_rev} pulses/rev (crank pulse {_us(pulse)} us), "
            f"control divider N={a.divider}, {a.bitrate:,} bit/s classic CAN")
    hdr = (f"{'message':<20} {'id':>6} {'bytes':>5} {'bits':>5} {'C us':>7} {'T us':>10} {'D us':>10} "
           f"{'rate Hz':>9} {'share %':>8} {'B us':>7} {'R us':>8} {'slack us':>9}  verdict")
    lines += [hdr, "-" * len(hdr)]
    for f in a.frames:
        s = f.spec
        verdict = "ok" if f.meets_deadline else "MISS"
        if s.loop:
            verdict += " (loop)"
        fid = f"0x{s.frame_id:08X}" if s.extended else f"0x{s.frame_id:03X}"
        lines.append(
            f"{s.name:<20} {fid:>6} {s.length:>5} {f.bits:>5} {_us(f.c_s):>7} {_us(s.period_s):>10} "
            f"{_us(s.deadline_s):>10} {f.rate_hz:>9.1f} {100 * f.share:>8.2f} {_us(f.blocking_s):>7} "
            f"{_us(f.response_s):>8} {_us(f.slack_s):>9}  {verdict}")
    lines.append("-" * len(hdr))
    lines.append(f"total utilisation {100 * a.utilisation:.2f} % "
                 f"({sum(f.rate_hz for f in a.frames):,.1f} frames/s, warn above {100 * a.warn_utilisation:.0f} %)")
    chain, lp = a.loop_chain_s, a.loop_period_s
    if lp is not None:
        names = " -> ".join(f.spec.name for f in a.loop_frames)
        lines.append(f"loop chain pulse -> {names} received (ISR {_us(a.isr_s)} us): {_us(chain)} us "
                     f"against N x crank pulse = {_us(lp)} us")
    return "\n".join(lines)


def format_divider_table(rows: Sequence[Analysis], selected: int | None = None) -> str:
    if not rows:
        return ""
    loop_names = [f.spec.name for f in rows[0].loop_frames]
    hdr = (f"{'N':>3} {'loop period us':>15} {'utilisation %':>14} "
           + " ".join(f"{'R ' + n + ' us':>18}" for n in loop_names)
           + f" {'chain us':>9}  verdict")
    lines = ["Control divider table (interrupt and its loop frames every N crank pulses)", hdr, "-" * len(hdr)]
    for a in rows:
        rs = " ".join(f"{_us(f.response_s):>18}" for f in a.loop_frames)
        verdict = "ok" if a.loop_ok else "MISS: loop deadline"
        if a.loop_ok and a.other_misses:
            verdict = "ok (loop); other deadlines missed"
        chain, lp = a.loop_chain_s, a.loop_period_s
        if a.loop_ok and lp is not None and (chain is None or chain > lp):
            verdict += "; chain > period"
        if a.loop_ok and a.utilisation > a.warn_utilisation:
            verdict += "; utilisation above warning"
        mark = " <" if a.divider == selected else ""
        lines.append(f"{a.divider:>3} {_us(a.loop_period_s):>15} {100 * a.utilisation:>14.2f} {rs} "
                     f"{_us(chain):>9}  {verdict}{mark}")
    return "\n".join(lines)
