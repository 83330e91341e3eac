"""Hot-path frame packers generated from the DBC, and a checked codec.

cantools is the reference for the bit layout, but its encode/decode costs
tens of microseconds per frame; the controller's interrupt (one per 300 us
crank pulse) unpacks a SensorFrame and packs a ServoCommand every tick.  At
start-up ``Codec(db)`` therefore turns every message of the database into two
straight-line Python functions and compiles them once:

1. For each signal take its position in an integer view of the frame:
   little-endian (Intel) signals are contiguous in
   ``int.from_bytes(data, "little")`` starting at the DBC start bit;
   big-endian (Motorola) signals are contiguous in
   ``int.from_bytes(data, "big")`` with their LSB at
   ``(L-1-start//8)*8 + start%8 - (length-1)`` (DBC sawtooth numbering).
2. ``pack(*raw)``: OR together ``(raw_i & mask_i) << pos_i`` (one expression
   per byte order) and turn it into bytes (``struct`` for 1/2/4/8-byte
   frames, ``int.to_bytes`` otherwise).  Values are MASKED to their width:
   an out-of-range raw value is silently truncated (two's complement for
   negative values), never an error -- use ``Codec.encode`` for a checked
   encode.  Unused bits are 0 (cantools' ``padding=False``).
3. ``unpack(data)``: one ``struct.unpack`` / ``int.from_bytes``, then ``(v >> pos) & mask`` per
   signal; signed signals are sign-extended with ``(x ^ s) - s``,
   ``s = 1 << (length-1)``.  ``data`` must be exactly ``length`` bytes
   (``ValueError`` otherwise; any bytes-like object is accepted).

Contract of a packer (``codec.packer(name)``):

* ``.name``, ``.frame_id``, ``.length`` (bytes), ``.is_extended``;
* ``.signals``: tuple of signal names in the DBC's order (the order of the
  ``SG_`` lines, cantools' ``message.signals``); ``pack`` takes and
  ``unpack`` returns the RAW integer values in exactly this order (no scale
  or offset; signed signals as signed Python ints);
* ``.index``: name -> position in ``.signals``;
* ``.source``: the generated Python source (for inspection and tracebacks).

Multiplexed messages and float signals are not supported by the generator
and are refused at start-up with ``CodecError`` naming the message.

The slower checked path ``Codec.encode(name, values)`` validates that every
signal is given exactly once, that raw values are integers fitting their bit
width, and (``strict=True``) that they lie within the DBC's ``[min|max]``
with cantools' own rule (tolerance ``|scale| * 1e-6`` on the scaled value;
values found in the signal's value table are exempt).  ``Codec.decode``
mirrors ``cantools ... decode(scaling=..., decode_choices=...)``.  Both are
proven equal to cantools bit for bit in tests/bus/test_bus_codec.py.
"""

from __future__ import annotations

import hashlib
import linecache
import math
import struct
from dataclasses import dataclass
from typing import Any, Callable, Mapping

from cantools.database.can import Database, Message, Signal

__all__ = ["Codec", "CodecError", "EncodeRangeError", "Packer"]


class CodecError(ValueError):
    """A message/signal is unknown, a frame has the wrong length, or the
    database holds something the generator does not support."""


class EncodeRangeError(CodecError):
    """A raw or scaled signal value is outside what the signal can carry."""


#: Frame lengths packed with a single struct code (unsigned 1, 2, 4, 8 bytes).
_STRUCT_CODES = {1: "B", 2: "H", 4: "I", 8: "Q"}


def _be_lsb(sig: Signal, length: int) -> int:
    """LSB position of a Motorola signal in int.from_bytes(data, 'big')."""
    msb = (length - 1 - sig.start // 8) * 8 + sig.start % 8
    return msb - (sig.length - 1)


@dataclass(frozen=True)
class _Field:
    name: str
    pos: int
    length: int
    signed: bool
    big_endian: bool


def _fields(msg: Message) -> list[_Field]:
    if msg.is_multiplexed() or msg.is_container:
        raise CodecError(f"message {msg.name}: multiplexed/container messages are not supported by bus.codec")
    out = []
    for s in msg.signals:
        if s.conversion.is_float:
            raise CodecError(f"message {msg.name}: float signal {s.name} is not supported by bus.codec")
        if s.byte_order == "little_endian":
            pos, be = s.start, False
        else:
            pos, be = _be_lsb(s, msg.length), True
        if pos < 0 or pos + s.length > 8 * msg.length:
            raise CodecError(f"message {msg.name}: signal {s.name} does not fit in {msg.length} bytes")
        out.append(_Field(s.name, pos, s.length, bool(s.is_signed), be))
    return out


def _gen_source(fn: str, msg: Message, fields: list[_Field]) -> str:
    """Python source of ``pack_<fn>`` and ``unpack_<fn>`` for one message."""
    L = msg.length
    nbits = 8 * L
    args = [f"a{i}" for i in range(len(fields))]
    le_terms, be_terms = [], []
    for a, f in zip(args, fields):
        mask = (1 << f.length) - 1
        term = f"({a} & {mask:#x})" + (f" << {f.pos}" if f.pos else "")
        (be_terms if f.big_endian else le_terms).append(term)
    le = " | ".join(le_terms) or "0"
    be = " | ".join(be_terms) or "0"
    fmt = _STRUCT_CODES.get(L)  # struct is a little faster than int.to_bytes
    if not fields:
        pack_expr = repr(bytes(L))
    elif not be_terms:
        pack_expr = f"_pk_le{L}({le})" if fmt else f"({le}).to_bytes({L}, 'little')"
    elif not le_terms:
        pack_expr = f"_pk_be{L}({be})" if fmt else f"({be}).to_bytes({L}, 'big')"
    else:
        pack_expr = f"(({le}) | _fb(({be}).to_bytes({L}, 'big'), 'little')).to_bytes({L}, 'little')"

    sig = ", ".join(args) + (", /" if args else "")
    lines = [
        f"def pack_{fn}({sig}):",
        f"    # {msg.name} (0x{msg.frame_id:03X}, {L} bytes): {', '.join(f.name for f in fields)}",
        f"    return {pack_expr}",
        "",
        f"def unpack_{fn}(data):",
    ]
    views = []
    if any(not f.big_endian for f in fields):
        views.append(("v", "le", "little"))
    if any(f.big_endian for f in fields):
        views.append(("w", "be", "big"))
    if fmt and views:
        # struct checks the length itself; the try costs nothing in 3.11.
        lines.append("    try:")
        lines += [f"        {var}, = _up_{tag}{L}(data)" for var, tag, _ in views]
        lines.append("    except _StructError:")
        lines.append(f"        raise _bad_length({msg.name!r}, {L}, data) from None")
    else:
        lines.append(f"    if len(data) != {L}:")
        lines.append(f"        raise _bad_length({msg.name!r}, {L}, data)")
        lines += [f"    {var} = _fb(data, {order!r})" for var, _, order in views]
    exprs = []
    for f in fields:
        var = "w" if f.big_endian else "v"
        mask = (1 << f.length) - 1
        top = f.pos + f.length == nbits
        if f.pos == 0 and top:
            e = var
        elif f.pos == 0:
            e = f"{var} & {mask:#x}"
        elif top:
            e = f"{var} >> {f.pos}"
        else:
            e = f"{var} >> {f.pos} & {mask:#x}"
        if f.signed:
            sb = 1 << (f.length - 1)
            e = f"(({e}) ^ {sb:#x}) - {sb:#x}"
        exprs.append(e)
    tup = "(" + ", ".join(exprs) + ("," if len(exprs) == 1 else "") + ")"
    lines.append(f"    return {tup}")
    lines.append("")
    return "\n".join(lines)


def _bad_length(name: str, length: int, data: Any) -> ValueError:
    return ValueError(f"{name}: expected {length} data bytes, got {len(data)}")


class Packer:
    """Generated pack/unpack of one message (see the module docstring)."""

    __slots__ = ("name", "frame_id", "length", "is_extended", "signals", "index", "pack", "unpack",
                 "source", "message", "_checks")

    def __init__(self, msg: Message, pack: Callable[..., bytes], unpack: Callable[[Any], tuple],
                 source: str):
        self.name: str = msg.name
        self.frame_id: int = msg.frame_id
        self.length: int = msg.length
        self.is_extended: bool = bool(msg.is_extended_frame)
        self.signals: tuple[str, ...] = tuple(s.name for s in msg.signals)
        self.index: dict[str, int] = {n: i for i, n in enumerate(self.signals)}
        self.pack = pack
        self.unpack = unpack
        self.source = source
        self.message = msg
        self._checks = tuple(_SignalCheck(msg, s) for s in msg.signals)

    def __repr__(self) -> str:
        return f"Packer({self.name}, 0x{self.frame_id:03X}, {self.length} bytes, {len(self.signals)} signals)"


class _SignalCheck:
    """Range rules of one signal for the checked encode."""

    __slots__ = ("qual", "signal", "conv", "bit_lo", "bit_hi", "lo_raw", "hi_raw", "minimum", "maximum", "tol",
                 "choices")

    def __init__(self, msg: Message, s: Signal):
        self.qual = f"{msg.name}.{s.name}"
        self.signal = s
        self.conv = s.conversion
        if s.is_signed:
            self.bit_lo, self.bit_hi = -(1 << (s.length - 1)), (1 << (s.length - 1)) - 1
        else:
            self.bit_lo, self.bit_hi = 0, (1 << s.length) - 1
        self.minimum, self.maximum = s.minimum, s.maximum
        scale = s.conversion.scale
        self.tol = abs(scale) * 1e-6
        self.choices = s.conversion.choices or {}
        # The DBC range in raw units (cantools checks the scaled value with a
        # tolerance of |scale|*1e-6, i.e. 1e-6 raw units: the same set of
        # integers; tests/bus/test_bus_codec.py checks both sides of every bound).
        lo, hi = self.bit_lo, self.bit_hi
        if scale:
            bounds = []
            for lim in (s.minimum, s.maximum):
                bounds.append(None if lim is None else (lim - s.conversion.offset) / scale)
            rmin, rmax = (bounds if scale > 0 else bounds[::-1])
            if rmin is not None:
                lo = max(lo, math.ceil(rmin - 1e-6))
            if rmax is not None:
                hi = min(hi, math.floor(rmax + 1e-6))
        self.lo_raw, self.hi_raw = lo, hi

    def to_raw(self, value: Any, scaling: bool, strict: bool) -> int:
        if not scaling and type(value) is int:  # fast path: integer bounds equal cantools' scaled rule
            if (self.lo_raw <= value <= self.hi_raw) if strict else (self.bit_lo <= value <= self.bit_hi):
                return value
        if isinstance(value, str) or (not isinstance(value, (int, float)) and hasattr(value, "value")):
            try:
                raw = self.conv.choice_to_number(str(value))
            except (KeyError, AttributeError):
                raise EncodeRangeError(f"{self.qual}: {value!r} is not in the signal's value table") from None
            return self._fit(raw, value)
        if isinstance(value, bool):
            value = int(value)
        if scaling:
            if not isinstance(value, (int, float)) or (isinstance(value, float) and not math.isfinite(value)):
                raise EncodeRangeError(f"{self.qual}: expected a finite number, got {value!r}")
            scaled = value
            raw = int(self.conv.numeric_scaled_to_raw(value))
        else:
            if not isinstance(value, int):
                raise EncodeRangeError(f"{self.qual}: raw value must be an int, got {type(value).__name__} {value!r}")
            raw = value
            scaled = self.conv.raw_to_scaled(raw, decode_choices=False)
        if strict and raw not in self.choices:
            if (self.minimum is not None and scaled < self.minimum - self.tol) or (
                self.maximum is not None and scaled > self.maximum + self.tol
            ):
                raise EncodeRangeError(
                    f"{self.qual}: {'value' if scaling else 'raw value'} {value!r} is out of range "
                    f"(DBC [{self.minimum}|{self.maximum}] {self.signal.unit or ''}".rstrip()
                    + f", raw {self.lo_raw} .. {self.hi_raw})"
                )
        return self._fit(raw, value)

    def _fit(self, raw: int, value: Any) -> int:
        if not (self.bit_lo <= raw <= self.bit_hi):
            kind = "signed" if self.signal.is_signed else "unsigned"
            raise EncodeRangeError(
                f"{self.qual}: {value!r} (raw {raw}) does not fit a {kind} {self.signal.length}-bit signal "
                f"(raw {self.bit_lo} .. {self.bit_hi})"
            )
        return raw


#: generated sources compiled so far (sha1 -> namespace), least recently used first
_COMPILED: dict[str, dict[str, Any]] = {}
COMPILED_KEEP = 8


def _compiled(source: str) -> dict[str, Any]:
    """The namespace of ``source`` executed, compiled once per distinct source.

    The generated functions are pure (no state), so every codec of one
    database shares them: a process that builds codecs again and again (a
    node restarted, a fault injector per episode) neither compiles again --
    compiling is the bulk of building one, and its churn fragments the
    allocator's arenas -- nor registers the source again (linecache never
    drops an entry).  The source is registered under its hash so that
    tracebacks through generated code show it."""
    key = hashlib.sha1(source.encode()).hexdigest()
    ns = _COMPILED.pop(key, None)
    if ns is None:
        filename = f"<bus.codec generated {key[:12]}>"
        linecache.cache[filename] = (len(source), None, source.splitlines(True), filename)
        ns = {"_fb": int.from_bytes, "_bad_length": _bad_length, "_StructError": struct.error}
        for n, code in _STRUCT_CODES.items():
            ns[f"_pk_le{n}"] = struct.Struct("<" + code).pack
            ns[f"_pk_be{n}"] = struct.Struct(">" + code).pack
            ns[f"_up_le{n}"] = struct.Struct("<" + code).unpack
            ns[f"_up_be{n}"] = struct.Struct(">" + code).unpack
        exec(compile(source, filename, "exec"), ns)
        if len(_COMPILED) >= COMPILED_KEEP:
            old = next(iter(_COMPILED))
            del _COMPILED[old]
            linecache.cache.pop(f"<bus.codec generated {old[:12]}>", None)
    _COMPILED[key] = ns
    return ns


class Codec:
    """All messages of a database, packed and unpacked by generated code."""

    def __init__(self, db: Database):
        self.db = db
        parts = []
        plan = []
        for i, msg in enumerate(db.messages):
            fn = f"m{i}"
            src = _gen_source(fn, msg, _fields(msg))
            parts.append(src)
            plan.append((fn, msg, src))
        source = "\n".join(parts)
        ns = _compiled(source)
        self.source = source
        self._by_name: dict[str, Packer] = {}
        self._by_id: dict[tuple[int, bool], Packer] = {}
        for fn, msg, src in plan:
            p = Packer(msg, ns[f"pack_{fn}"], ns[f"unpack_{fn}"], src)
            self._by_name[msg.name] = p
            self._by_id[(msg.frame_id, bool(msg.is_extended_frame))] = p

    # -- lookup -------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._by_name)

    def packer(self, name: str) -> Packer:
        try:
            return self._by_name[name]
        except KeyError:
            raise CodecError(f"unknown message {name!r} (known: {', '.join(self._by_name)})") from None

    def packer_for_id(self, frame_id: int, is_extended: bool = False) -> Packer:
        try:
            return self._by_id[(frame_id, bool(is_extended))]
        except KeyError:
            kind = "extended" if is_extended else "standard"
            raise CodecError(f"unknown {kind} frame id 0x{frame_id:03X}") from None

    def __contains__(self, name: str) -> bool:
        return name in self._by_name

    # -- checked convenience path ------------------------------------------
    def encode(self, name: str, values: Mapping[str, Any], *, scaling: bool = False, strict: bool = True) -> bytes:
        """Encode a dict of signal values (raw ints by default) with checks.

        Every signal of the message must be given, and no other.  With
        ``scaling=True`` values are physical (scale/offset applied with
        cantools' rounding; value-table names accepted).  Raises
        ``EncodeRangeError`` naming message, signal, value and allowed range.
        """
        p = self.packer(name)
        if len(values) != len(p.signals) or any(k not in p.index for k in values):
            missing = [s for s in p.signals if s not in values]
            extra = [k for k in values if k not in p.index]
            what = []
            if missing:
                what.append(f"missing {', '.join(missing)}")
            if extra:
                what.append(f"unknown {', '.join(map(str, extra))}")
            raise CodecError(f"{name}: signals do not match the DBC ({'; '.join(what)})")
        raws = [c.to_raw(values[c.signal.name], scaling, strict) for c in p._checks]
        return p.pack(*raws)

    def decode(self, frame_id: int, data: bytes, *, scaling: bool = False, decode_choices: bool = False,
               is_extended: bool = False) -> tuple[str, dict[str, Any]]:
        """Decode a frame to ``(message name, {signal: value})``.

        Raw ints by default; ``scaling=True`` applies scale/offset exactly as
        cantools does; ``decode_choices=True`` returns value-table names.
        Unknown ids and wrong lengths raise ``CodecError``.
        """
        p = self.packer_for_id(frame_id, is_extended)
        if len(data) != p.length:
            raise CodecError(f"{p.name}: expected {p.length} data bytes, got {len(data)}")
        raw = p.unpack(data)
        if not scaling and not decode_choices:
            return p.name, dict(zip(p.signals, raw))
        out: dict[str, Any] = {}
        for c, r in zip(p._checks, raw):
            if scaling:
                out[c.signal.name] = c.conv.raw_to_scaled(r, decode_choices)
            elif decode_choices and c.choices and r in c.choices:
                out[c.signal.name] = c.choices[r]
            else:
                out[c.signal.name] = r
        return p.name, out
