"""The socketcand protocol in raw mode: handshake, ``< send >``, ``< frame >``, the byte-stream scanner.

As python-can 4.6.1's client speaks it (can/interfaces/socketcand/socketcand.py):

    server -> client  ``< hi >``
    client -> server  ``< open CHANNEL >``       server -> ``< ok >``
    client -> server  ``< rawmode >``            server -> ``< ok >``
    client -> server  ``< send ID LEN B0 B1 ... >``   (ID 3 hex digits standard,
                      8 extended; LEN and bytes hex, bytes 1-2 digits)
    server -> client  ``< frame ID SECS.USECS DATA >`` (DATA uppercase hex, no
                      spaces; an empty frame keeps the double space)

plus ``< echo >`` (answered ``< echo >``) and ``< error ID SECS.USECS ... >``.

``split_messages(buf, pos, max_line)`` is the incremental parser of a byte
stream: the bodies of every complete ``< ... >`` from ``pos`` on, where the
unfinished tail starts, and, in strict mode (the server), the first
protocol error (bytes outside ``< >``, ``<`` inside a message, a message
longer than ``max_line``) -- the bodies before it stay valid.  The client is
lenient (strict=False): bytes outside messages are skipped.
"""

from __future__ import annotations

__all__ = [
    "DEFAULT_HOST", "DEFAULT_PORT", "MAX_LINE", "HI", "OK", "ECHO", "RAWMODE", "ProtocolError", "open_line",
    "split_messages", "parse_send", "format_send", "format_frame", "parse_frame", "parse_error_frame",
    "valid_channel",
]

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 29536
#: Longest accepted message between '<' and '>' (a CAN FD send is < 220 bytes).
MAX_LINE = 512

HI = b"< hi >"
OK = b"< ok >"
ECHO = b"< echo >"
RAWMODE = b"< rawmode >"

_HEXDIGITS = b"0123456789abcdefABCDEF"
_LEN = {b"%X" % n: n for n in range(9)}
_CHANNEL_OK = frozenset(b"abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.-")
#: Data byte -> its send token (uppercase hex, 1-2 digits).
_TOK = tuple(b"%X" % b for b in range(256))


def _hex_table() -> dict[bytes, bytes]:
    """Every accepted spelling of a data byte token -> its 2-digit uppercase form."""
    t: dict[bytes, bytes] = {}
    for i in range(256):
        up = b"%02X" % i
        t[b"%X" % i] = up
        t[b"%x" % i] = up
        lo, hi = b"%02x" % i, up
        for a in (lo[:1], hi[:1]):
            for b in (lo[1:], hi[1:]):
                t[a + b] = up
    return t


_HEX = _hex_table()


class ProtocolError(Exception):
    """A peer broke the protocol (the server drops that client with this reason)."""


def open_line(channel: str) -> bytes:
    return b"< open %s >" % str(channel).encode("ascii")


def valid_channel(name: bytes) -> bool:
    """1-32 characters of letters, digits, ``_.-``."""
    return 1 <= len(name) <= 32 and all(ch in _CHANNEL_OK for ch in name)


def split_messages(buf: bytes, strict: bool = True,
                   max_line: int = MAX_LINE) -> tuple[list[bytes], int, ProtocolError | None]:
    """The bodies of the complete messages in ``buf``, where the rest starts, and the first error."""
    bodies: list[bytes] = []
    n = len(buf)
    pos = 0
    find = buf.find
    while pos < n:
        start = find(b"<", pos)
        if start < 0:
            if strict and buf[pos:].strip():
                return bodies, pos, ProtocolError(f"garbage outside < >: {buf[pos:pos + 40]!r}")
            return bodies, n, None
        if strict and start > pos and buf[pos:start].strip():
            return bodies, pos, ProtocolError(f"garbage outside < >: {buf[pos:start][:40]!r}")
        end = find(b">", start + 1)
        if end < 0:
            if strict and n - start > max_line:
                return bodies, start, ProtocolError(f"line longer than {max_line} bytes")
            return bodies, start, None
        body = buf[start + 1:end]
        if strict:
            if end - start > max_line:
                return bodies, start, ProtocolError(f"line longer than {max_line} bytes")
            if b"<" in body:
                return bodies, start, ProtocolError(f"'<' inside a message: {body[:40]!r}")
        bodies.append(body)
        pos = end + 1
    return bodies, pos, None


def parse_send(parts: list[bytes]) -> tuple[int, bool, bytes]:
    """``send ID LEN B0 ...`` split on blanks -> (identifier, extended, uppercase hex data)."""
    if len(parts) < 3:
        raise ProtocolError(f"malformed send: {b' '.join(parts)[:60]!r}")
    idt = parts[1]
    if idt.translate(None, _HEXDIGITS) or not (len(idt) <= 3 or len(idt) == 8):
        raise ProtocolError(f"bad CAN identifier {idt[:12]!r}")
    can_id = int(idt, 16)
    ext = len(idt) == 8
    if can_id > (0x1FFFFFFF if ext else 0x7FF):
        raise ProtocolError(f"CAN identifier {idt!r} out of range")
    dlc = _LEN.get(parts[2].upper())
    if dlc is None:
        raise ProtocolError(f"bad length {parts[2][:8]!r} (allowed 0 .. 8)")
    toks = parts[3:]
    if len(toks) != dlc:
        raise ProtocolError(f"length {dlc} but {len(toks)} data bytes")
    try:
        hexdata = b"".join([_HEX[t] for t in toks])
    except KeyError:
        raise ProtocolError(f"bad data byte in {b' '.join(toks)[:40]!r}") from None
    return can_id, ext, hexdata


def format_send(can_id: int, ext: bool, data, n: int) -> bytes:
    """The ``< send ... >`` line of the first ``n`` bytes of ``data``."""
    tok = _TOK
    body = b" ".join([tok[b] for b in data[:n]])
    if ext:
        return b"< send %08X %X %s >" % (can_id & 0x1FFFFFFF, n, body)
    return b"< send %03X %X %s >" % (can_id & 0x7FF, n, body)


def format_frame(can_id: int, ext: bool, ts: bytes, hexdata: bytes) -> bytes:
    """The ``< frame ... >`` line; ``ts`` is ``b"%.6f" % seconds``, ``hexdata`` uppercase hex."""
    return (b"< frame %08X %s %s >" if ext else b"< frame %03X %s %s >") % (can_id, ts, hexdata)


def parse_frame(parts: list[bytes]) -> tuple[float, int, bool, bytearray]:
    """``frame ID SECS.USECS [DATA]`` split on blanks (at least 3 parts) -> (time, id, extended, data)."""
    idt = parts[1]
    data = bytearray.fromhex(parts[3].decode("ascii")) if len(parts) > 3 else bytearray()
    return float(parts[2]), int(idt, 16), len(idt) != 3, data


def parse_error_frame(parts: list[bytes]) -> tuple[float, int]:
    """``error ID SECS.USECS ...`` (at least 3 parts) -> (time, 29-bit identifier)."""
    return float(parts[2]), int(parts[1], 16) & 0x1FFFFFFF
