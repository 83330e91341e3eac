"""The controller's safety invariants, checked frame by frame (`press soak`, the fuzzers).

``Invariants(db, image)`` watches one firmware node from outside: the
ServoCommand payloads it sends (``on_command(payload, state)``) and every
supervisor state change (``on_state(before, after, where)``).  A breach is
recorded as a ``Violation`` (kind, detail, where) -- the checker never raises,
so a soak or a fuzz campaign counts them and goes on.  The checks:

* ``enabled_outside_soft_limits``: a ServoCommand with Enable = 1 whose
  TargetPosition is outside the image's soft limits (slider_min_cu ..
  slider_max_cu, firmware/table_image.py);
* ``enabled_in_init``: a ServoCommand with Enable = 1 while the supervisor is
  in INIT (it answers with Enable = 0 there, supervisor.py);
* ``transition``: a state change that is not an edge of the supervisor's
  diagram (``EDGES``, supervisor.py's module docstring): INIT->ARMED,
  ARMED->RUNNING, RUNNING->ARMED, ARMED/RUNNING->FAULT, FAULT->ARMED,
  FAULT->INIT; one step (a frame, a timer call) takes at most ``max_edges``
  edges (default 1).
* ``armed_without_image``: ARMED or RUNNING with a table image that did not
  verify (BadImage keeps the controller in INIT);
* ``true_slider_outside_soft_limits`` (when given ``slider_limits_mm``): the
  plant's true slider position past the soft limits (``on_slider``, the
  extremes of each stretch of plant pulses; one excursion counts once).  Not
  a frame check but what the command invariant is for: every target inside
  is not enough if the servo cannot stop inside (docs/command-invariant.md).

The ServoCommand is decoded with the DBC's packer by signal name, so the
check follows the DBC's layout, not this module's.
"""

from __future__ import annotations

from dataclasses import dataclass

from bus.wiring import Wiring
from firmware.supervisor import ARMED, FAULT, INIT, RUNNING, STATE_NAMES

#: the supervisor's diagram: (from, to) pairs
EDGES = frozenset({(INIT, ARMED), (ARMED, RUNNING), (RUNNING, ARMED), (ARMED, FAULT), (RUNNING, FAULT),
                   (FAULT, ARMED), (FAULT, INIT)})
MAX_KEPT = 100          # violations kept in full (all are counted)


def reachable(a: int, b: int, max_edges: int) -> bool:
    """b is reached from a along at most ``max_edges`` edges of ``EDGES``."""
    front = {a}
    for _ in range(max_edges):
        front = {t for (f, t) in EDGES if f in front}
        if b in front:
            return True
    return False


@dataclass
class Violation:
    kind: str
    detail: str
    where: str = ""

    def to_dict(self) -> dict:
        return {"kind": self.kind, "detail": self.detail, "where": self.where}


class Invariants:
    """Frame-by-frame checks of one firmware node (module docstring)."""

    def __init__(self, db, image, *, max_edges: int = 1, slider_limits_mm: tuple[float, float] | None = None) -> None:
        w = Wiring(db)
        p = self._cmd = w.packer("ServoCommand")
        self.cmd_id = p.frame_id
        self._enable = p.index["Enable"]
        self._target = p.index["TargetPosition"]
        self.image_ok = image is not None
        self.smin = image.slider_min_cu if image is not None else None
        self.smax = image.slider_max_cu if image is not None else None
        self.max_edges = max_edges
        self.count = 0
        self.by_kind: dict[str, int] = {}
        self.kept: list[Violation] = []
        self.commands = 0
        self.enabled_commands = 0
        self.transitions = 0
        self.edges_seen: dict[str, int] = {}
        self.slider_limits_mm = slider_limits_mm
        self.slider_excursions = 0
        self.slider_worst: tuple[float, float] | None = None
        self._slider_out = False

    def _violate(self, kind: str, detail: str, where: str) -> None:
        self.count += 1
        self.by_kind[kind] = self.by_kind.get(kind, 0) + 1
        if len(self.kept) < MAX_KEPT:
            self.kept.append(Violation(kind, detail, where))

    def on_command(self, payload, state: int, where: str = "") -> None:
        """A ServoCommand payload the node sent while its supervisor was in ``state``."""
        self.commands += 1
        v = self._cmd.unpack(bytes(payload))
        if not v[self._enable]:
            return
        self.enabled_commands += 1
        t = v[self._target]
        if state == INIT:
            self._violate("enabled_in_init", f"Enable = 1 in INIT (TargetPosition {t})", where)
        if self.smin is not None and not self.smin <= t <= self.smax:
            self._violate("enabled_outside_soft_limits",
                          f"Enable = 1 with TargetPosition {t} outside the soft limits {self.smin}..{self.smax} "
                          f"(state {STATE_NAMES[state] if 0 <= state < 4 else state})", where)

    def on_slider(self, lo_mm: float, hi_mm: float, where: str = "") -> None:
        """The true slider's lowest and highest position (mm) over the plant
        pulses since the last call; consecutive stretches outside the soft
        limits are one excursion, one violation."""
        if self.slider_limits_mm is None:
            return
        a, b = self.slider_limits_mm
        out = lo_mm < a or hi_mm > b
        if out:
            w = self.slider_worst or (lo_mm, hi_mm)
            self.slider_worst = (min(w[0], lo_mm), max(w[1], hi_mm))
            if not self._slider_out:
                self.slider_excursions += 1
                self._violate("true_slider_outside_soft_limits",
                              f"true slider {lo_mm:.3f} .. {hi_mm:.3f} mm outside the soft limits {a} .. {b} mm", where)
        self._slider_out = out

    def on_state(self, before: int, after: int, where: str = "") -> None:
        """The supervisor's state before and after one step (a frame, a timer call)."""
        if before == after:
            return
        self.transitions += 1
        name = f"{STATE_NAMES[before]}->{STATE_NAMES[after]}"
        self.edges_seen[name] = self.edges_seen.get(name, 0) + 1
        if not reachable(before, after, self.max_edges):
            self._violate("transition", f"{name} is not on the supervisor's diagram", where)
        if not self.image_ok and after in (ARMED, RUNNING):
            self._violate("armed_without_image", f"{name} without a verified table image", where)

    def summary(self) -> dict:
        return {"violations": self.count, "by_kind": dict(sorted(self.by_kind.items())),
                "first": [v.to_dict() for v in self.kept[:10]], "commands": self.commands,
                "enabled_commands": self.enabled_commands, "transitions": self.transitions,
                "edges_seen": dict(sorted(self.edges_seen.items())),
                "soft_limits_cu": [self.smin, self.smax],
                "true_slider": {"excursions": self.slider_excursions, "worst_mm": self.slider_worst,
                                "soft_limits_mm": list(self.slider_limits_mm) if self.slider_limits_mm else None}}


class CommandTap:
    """A bus wrapper around a firmware node's bus: every ServoCommand it sends
    goes to ``Invariants.on_command`` with the node's supervisor state at that
    moment (set ``state_of`` to a function returning it); all else passes."""

    def __init__(self, inner, inv: Invariants, state_of) -> None:
        self.inner = inner
        self.inv = inv
        self.state_of = state_of
        self.where = ""
        self.channel_info = getattr(inner, "channel_info", "tap")

    def send(self, msg, timeout=None) -> None:
        if msg.arbitration_id == self.inv.cmd_id and not msg.is_extended_id:
            self.inv.on_command(msg.data, self.state_of(), self.where)
        self.inner.send(msg, timeout)

    def recv(self, timeout=None):
        return self.inner.recv(timeout)

    def shutdown(self) -> None:
        self.inner.shutdown()
