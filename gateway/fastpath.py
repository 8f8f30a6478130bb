"""The router's fast path: MAVLink packets checked and addressed from their raw bytes.

Why not pymavlink's parser: ``MAVLink.decode`` unpacks every field of every packet into a
message object (struct unpack, field reordering, string stripping, an instance per packet),
then the router used three of those fields and forwarded the original bytes. At tens of
thousands of packets a second that decoding was most of the router's time. Here a packet is
framed from its header (MAVLink 2 ``0xFD`` and MAVLink 1 ``0xFE``), its message ID looked up in
the dialect, its CRC checked with the dialect's ``crc_extra`` (pymavlink's own CRC routine,
``fastcrc`` when installed), and ``target_system`` / ``target_component`` read at their offsets
in the payload. Only the packets the gateway itself handles are then decoded by pymavlink
(:meth:`FrameParser.decode`).

The checks and their order are pymavlink's (``MAVLink.__parse_char_legacy`` and
``MAVLink.decode`` with ``robust_parsing``), so a packet is accepted, counted as bad or as
unknown exactly as before:

* bytes that do not start a packet, up to the next ``0xFD``/``0xFE``: one bad prefix;
* a MAVLink 2 packet with incompatibility flags other than "signed": bad (counted with the bad
  prefixes, as before); the packet's length is skipped;
* a message ID outside the dialect: unknown (its CRC cannot be checked); its length skipped;
* a CRC mismatch: a CRC error; its length skipped;
* a packet not complete at the end of a datagram: truncated (on a stream it waits for more).

Offsets come from the generated message classes: ``ordered_fieldnames`` is the wire order,
``fieldtypes`` (in ``fieldnames`` order) the types, ``array_lengths`` (in wire order) the
array sizes; their sum is checked against the class's ``unpacker.size``. MAVLink 2 drops the
payload's trailing zero bytes, so a target field beyond the received payload is 0.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from types import ModuleType
from typing import Any, Final

__all__ = ["BAD_FLAGS", "BAD_PREFIX", "CRC_ERROR", "GOOD", "TRUNCATED", "UNKNOWN_ID",
           "DecodeError", "Frame", "FrameParser", "MessageSpec", "crc16", "field_offsets",
           "message_specs"]

# Frame kinds
GOOD: Final = 0
UNKNOWN_ID: Final = 1
CRC_ERROR: Final = 2
BAD_PREFIX: Final = 3
BAD_FLAGS: Final = 4  # MAVLink 2 incompatibility flags other than "signed"
TRUNCATED: Final = 5  # a datagram ending inside a packet (not a packet: no header fields)

#: One framed packet: ``(kind, raw, system, component, seq, msg_id, crc, signed,
#: target_system, target_component)``. ``raw`` is the packet's bytes (signature included); the
#: fields are those read before the verdict (all 0 for bad prefixes, bad flags and truncated
#: ends; the target fields only for GOOD).
#: A plain tuple: the router handles one per packet, and a tuple is the cheapest record.
Frame = tuple[int, bytes, int, int, int, int, int, bool, int, int]

#: ``(crc_extra, target_system offset, target_component offset)`` of a message ID; an offset
#: of :data:`NO_FIELD` means the message has no such field (it reads as 0, like a truncated one).
MessageSpec = tuple[int, int, int]
NO_FIELD: Final = 1 << 16

_SIZES = {"char": 1, "uint8_t": 1, "int8_t": 1, "uint16_t": 2, "int16_t": 2, "uint32_t": 4,
          "int32_t": 4, "float": 4, "uint64_t": 8, "int64_t": 8, "double": 8}
_MAGIC = re.compile(b"[\xfd\xfe]")
_V2, _V1 = 0xFD, 0xFE
_SIGNED = 0x01
_SIG_LEN = 13


def _crc16_py(data: bytes, initial: int = 0xFFFF) -> int:
    crc = initial
    for b in bytes(data):
        tmp = b ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = (crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)
    return crc & 0xFFFF


_fast_crc: Callable[[bytes, int], int] | None
try:
    from fastcrc.crc16 import mcrf4xx as _fast_crc  # what pymavlink uses when installed
except ImportError:  # pragma: no cover - fastcrc is a pymavlink dependency
    _fast_crc = None

#: CRC-16/MCRF4XX (MAVLink's X.25 checksum) of ``data`` starting from ``initial``.
crc16: Callable[[bytes, int], int] = _fast_crc if _fast_crc is not None else _crc16_py

class DecodeError(ValueError):
    """pymavlink refused to decode a packet the fast path accepted (``reason``: its words)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


_specs_cache: dict[str, dict[int, MessageSpec]] = {}


def message_specs(dialect: ModuleType) -> dict[int, MessageSpec]:
    """The :data:`MessageSpec` of every message ID of a pymavlink dialect module (cached).

    :raises RuntimeError: a message class whose field sizes do not add up to its wire size
        (a pymavlink whose generated classes this module does not understand).
    """
    cached = _specs_cache.get(dialect.__name__)
    if cached is not None:
        return cached
    specs: dict[int, MessageSpec] = {}
    for msg_id, cls in dialect.mavlink_map.items():
        offsets = field_offsets(cls)
        specs[int(msg_id)] = (int(cls.crc_extra), offsets.get("target_system", NO_FIELD),
                              offsets.get("target_component", NO_FIELD))
    _specs_cache[dialect.__name__] = specs
    return specs


def field_offsets(cls: Any) -> dict[str, int]:
    """Payload offset of each field of a pymavlink message class (wire order).

    :raises RuntimeError: the sizes do not add up to the class's ``unpacker.size``.
    """
    types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
    offsets: dict[str, int] = {}
    off = 0
    for name, count in zip(cls.ordered_fieldnames, cls.array_lengths, strict=True):
        offsets[name] = off
        off += _SIZES[types[name]] * max(1, count)
    if off != cls.unpacker.size:
        raise RuntimeError(f"{cls.msgname}: field sizes add up to {off} bytes, "
                           f"pymavlink packs {cls.unpacker.size}")
    return offsets


class FrameParser:
    """Frames and checks the packets of one link (see the module docstring).

    :param dialect: the pymavlink dialect module (``pymavlink.dialects.v20.common``).
    :param datagram: each :meth:`feed` is one datagram holding whole packets (UDP); else a
        byte stream (TCP, serial) whose unfinished packet waits for the next read.
    """

    def __init__(self, dialect: ModuleType, *, datagram: bool) -> None:
        self.specs = message_specs(dialect)
        self.datagram = datagram
        self._pending = b""
        self._decoder: Any = dialect.MAVLink(None)  # never signs nor checks signatures
        self._error: type[Exception] = dialect.MAVError

    def pending(self) -> int:
        """Bytes of an unfinished packet held from a stream."""
        return len(self._pending)

    def feed(self, data: bytes) -> list[Frame]:
        """Frame the packets in ``data`` (one datagram, or the next bytes of the stream)."""
        if self._pending:
            data = self._pending + data
            self._pending = b""
        out: list[Frame] = []
        append = out.append
        specs = self.specs
        crc = crc16
        n = len(data)
        i = 0
        while i < n:
            magic = data[i]
            if magic == _V2:
                if n - i < 3:
                    break
                plen = data[i + 1]
                flags = data[i + 2]
                sig = _SIG_LEN if flags & _SIGNED else 0
                end = i + plen + 12 + sig
                if end > n:
                    break
                raw = data if i == 0 and end == n else data[i:end]
                if flags & ~_SIGNED:
                    append((BAD_FLAGS, raw, 0, 0, 0, 0, 0, False, 0, 0))
                    i = end
                    continue
                msg_id = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
                spec = specs.get(msg_id)
                if spec is None:
                    append((UNKNOWN_ID, raw, data[i + 5], data[i + 6], data[i + 4], msg_id, 0,
                            False, 0, 0))
                    i = end
                    continue
                p = i + 10  # payload
                c = p + plen  # checksum
            elif magic == _V1:
                if n - i < 3:
                    break
                plen = data[i + 1]
                sig = 0
                end = i + plen + 8
                if end > n:
                    break
                raw = data if i == 0 and end == n else data[i:end]
                msg_id = data[i + 5]
                spec = specs.get(msg_id)
                if spec is None:
                    append((UNKNOWN_ID, raw, data[i + 3], data[i + 4], data[i + 2], msg_id, 0,
                            False, 0, 0))
                    i = end
                    continue
                p = i + 6
                c = p + plen
            else:
                m = _MAGIC.search(data, i + 1)
                j = n if m is None else m.start()
                append((BAD_PREFIX, data[i:j], 0, 0, 0, 0, 0, False, 0, 0))
                i = j
                continue
            extra, ts, tc = spec
            got = data[c] | data[c + 1] << 8
            if crc(bytes((extra,)), crc(data[i + 1:c], 0xFFFF)) != got:
                append((CRC_ERROR, raw, 0, 0, 0, msg_id, got, False, 0, 0))
            elif magic == _V2:
                append((GOOD, raw, data[i + 5], data[i + 6], data[i + 4], msg_id, got,
                        sig != 0, data[p + ts] if ts < plen else 0,
                        data[p + tc] if tc < plen else 0))
            else:
                append((GOOD, raw, data[i + 3], data[i + 4], data[i + 2], msg_id, got, False,
                        data[p + ts] if ts < plen else 0, data[p + tc] if tc < plen else 0))
            i = end
        if i < n:
            if self.datagram:
                append((TRUNCATED, data[i:], 0, 0, 0, 0, 0, False, 0, 0))
            else:
                self._pending = data[i:]
        return out

    def decode(self, raw: bytes, signed: bool) -> Any:
        """The pymavlink message of a GOOD packet whose signature the caller checked
        (``signed``: it carried a good one, as pymavlink's ``_signed``).

        :raises DecodeError: pymavlink refuses it (its reason says why).
        """
        try:
            msg = self._decoder.decode(bytearray(raw))
        except self._error as exc:
            raise DecodeError(str(getattr(exc, "message", exc))) from exc
        if signed:
            msg._signed = True
            msg._link_id = raw[-_SIG_LEN]
        return msg
