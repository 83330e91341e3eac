"""Controller parameters changed over CAN (ControllerParameter 0x040): validate, stage, swap.

The operator station sets one PID parameter per frame: Kp, Ki or Kd
(Q15.16 raw, 0 .. 1000 like config/controller.yaml), the integral
separation threshold epsilon (Q0 counts, 1 .. 100000) or a segment's first
crank count FromCount (Q0, 0 .. n-1), of a piecewise gain segment
(``GainSet`` 0, ``Segment`` index) or of the fixed gains of the P/PD/PID
modes (``GainSet`` 1, segment 0).  Steps, in the order they run:

1. Reception (``ParameterStore.request``, the node, outside the ISR):
   validate against the parameters as they will be once everything already
   accepted is applied: parameter valid for the gain set, segment index
   present, value in range, FromCount keeping segment 0 at 0 and the
   segments strictly increasing.  A rejection is answered at once and
   counted (``rejected``, per reason); nothing changes.
2. Staging: the accepted value goes into a shadow ``ControllerParams``;
   from it the node builds, still outside the ISR, everything the ISR reads
   (``Shadow``: the gain tables of every mode, the per-count flash records
   with their segment numbers) -- the expensive part, a few milliseconds for
   a FromCount change, never inside an interrupt.  Answer: Accepted.
3. Swap (``Isr`` at the first tick whose loop is open: outside the working
   window, or not RUNNING, or open-loop mode): a handful of reference
   assignments, so the switch is atomic between two ticks.  The incremental
   PID form makes it bumpless (a new Kp multiplies delta e, not e; the
   accumulated u carries over), and the loop being open at the switch means
   no tick of the dwell sees a half-changed segment.  The ISR counts the
   swap (``param_swaps``); the node then answers Applied for every tag that
   was staged.

Integer only: raw values are compared and stored as the Q formats the ISR
uses (config.py's ``Gains``); real values appear only in ``describe``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from .params import ControllerParams, Gains
from .fixed import Q16

KP, KI, KD, EPSILON, FROM_COUNT = 0, 1, 2, 3, 4
SEGMENTS, FIXED = 0, 1

APPLIED, ACCEPTED, REJECTED_RANGE, REJECTED_SEGMENT, REJECTED_PARAMETER, REJECTED_ORDER, REJECTED_BUSY = range(7)
RESULT_NAMES = ("applied", "accepted", "rejected_range", "rejected_segment", "rejected_parameter",
                "rejected_order", "rejected_busy")

GAIN_MAX_RAW = 1000 << Q16          # 1000.0 in Q15.16, the schema's bound (config.py _GAINS)
EPS_MIN, EPS_MAX = 1, 100_000       # counts, the schema's bound
MAX_PENDING = 16                    # staged requests awaiting the swap


@dataclass(frozen=True)
class Request:
    gain_set: int      # SEGMENTS or FIXED
    segment: int
    parameter: int     # KP .. FROM_COUNT
    value: int         # raw, Q per parameter
    tag: int


@dataclass(frozen=True)
class Shadow:
    """Everything the ISR swaps in at once (built outside the interrupt)."""

    params: ControllerParams
    tables: dict          # mode -> (kp, ki, kd, eps) tuples per segment
    gains: dict           # mode -> tuple of (kp, ki, kd, eps) per segment
    seg: bytes            # segment index per crank count
    tab: tuple            # flash records (r, u_c, g, 0 / 1 + segment) per crank count


def _field(param: int) -> str:
    return ("kp", "ki", "kd", "eps", "from_count")[param]


def check(params: ControllerParams, n: int, req: Request) -> int:
    """ACCEPTED if ``req`` may be applied to ``params`` (n: pulses per
    revolution of the image), else the rejection code."""
    if req.parameter not in (KP, KI, KD, EPSILON, FROM_COUNT):
        return REJECTED_PARAMETER
    if req.gain_set == FIXED:
        if req.parameter == FROM_COUNT:
            return REJECTED_PARAMETER
        if req.segment != 0:
            return REJECTED_SEGMENT
    elif req.gain_set == SEGMENTS:
        if not 0 <= req.segment < len(params.segments):
            return REJECTED_SEGMENT
    else:
        return REJECTED_PARAMETER
    v = req.value
    if req.parameter in (KP, KI, KD):
        return ACCEPTED if 0 <= v <= GAIN_MAX_RAW else REJECTED_RANGE
    if req.parameter == EPSILON:
        return ACCEPTED if EPS_MIN <= v <= EPS_MAX else REJECTED_RANGE
    if not 0 <= v < n:
        return REJECTED_RANGE
    segs = params.segments
    i = req.segment
    if i == 0:
        return ACCEPTED if v == 0 else REJECTED_ORDER
    if v <= segs[i - 1].from_count or (i + 1 < len(segs) and v >= segs[i + 1].from_count):
        return REJECTED_ORDER
    return ACCEPTED


def apply(params: ControllerParams, req: Request) -> ControllerParams:
    """``params`` with the (already checked) request applied."""
    name = _field(req.parameter)
    if req.gain_set == FIXED:
        return dataclasses.replace(params, fixed=dataclasses.replace(params.fixed, **{name: req.value}))
    segs = list(params.segments)
    segs[req.segment] = dataclasses.replace(segs[req.segment], **{name: req.value})
    return dataclasses.replace(params, segments=tuple(segs))


def describe(params: ControllerParams) -> dict:
    """The gains in configuration units (summary JSON)."""
    def one(g: Gains) -> dict:
        return {"from_count": g.from_count, "kp": g.kp / (1 << Q16), "ki": g.ki / (1 << Q16),
                "kd": g.kd / (1 << Q16), "epsilon_counts": g.eps}
    return {"fixed": one(params.fixed), "segments": [one(s) for s in params.segments]}


class ParameterStore:
    """The node's side of parameter changes: current and staged parameters,
    staged tags, counters (see the module docstring)."""

    def __init__(self, params: ControllerParams, n: int) -> None:
        self.current = params
        self.staged: ControllerParams | None = None
        self.n = n
        self.pending: list[Request] = []
        self.received = 0
        self.applied = 0
        self.rejected = 0
        self.by_result = {name: 0 for name in RESULT_NAMES}

    def request(self, req: Request) -> int:
        """Validate and stage one request; returns ACCEPTED or the rejection."""
        self.received += 1
        base = self.staged or self.current
        res = check(base, self.n, req)
        if res == ACCEPTED and len(self.pending) >= MAX_PENDING:
            res = REJECTED_BUSY
        if res != ACCEPTED:
            self.rejected += 1
            self.by_result[RESULT_NAMES[res]] += 1
            return res
        self.staged = apply(base, req)
        self.pending.append(req)
        self.by_result["accepted"] += 1
        return ACCEPTED

    def take_staged(self) -> ControllerParams | None:
        """The staged parameters to build a shadow from (once per staging)."""
        return self.staged

    def swapped(self) -> list[Request]:
        """The ISR swapped the shadow in: the staged parameters are current;
        returns the requests to acknowledge as Applied."""
        done, self.pending = self.pending, []
        if self.staged is not None:
            self.current = self.staged
            self.staged = None
        self.applied += len(done)
        self.by_result["applied"] += len(done)
        return done

    def summary(self) -> dict:
        return {"received": self.received, "applied": self.applied, "rejected": self.rejected,
                "pending": len(self.pending), "by_result": dict(self.by_result), "gains": describe(self.current)}
