"""The CAN protocol codec: DBC (cantools) in, frames out. No I/O.

The DBC files (``hilgate.dbc`` for the core frames, shipped as package data, and one per rig's
frame family) define every frame. A frame's 11-bit ID
is ``base | node``: bits 10..4 pick the DBC message (its ``BO_`` id, node 0), bits 3..0 carry
the MCU node ID (1..15; 0 = simulation master). A frame's format must be its DBC message's: a
CAN FD frame for a classic message (or the reverse), or a bit-rate switch on a classic frame,
is refused (``BadReason.FRAME_FORMAT``) even when its length and bytes would decode — the
format is part of the message, as a controller filtering on it would see. Extended (29-bit)
IDs are not the protocol's (``BadReason.EXTENDED_ID``). Decoding never raises on bad input: a frame
that cannot be understood comes back as a :class:`BadFrame` value with the reason, so callers
count and drop it, as pymavlink's robust parser returns ``MAVLink_bad_data``.

What the codec reads of the DBC files comes from :func:`hil.protocol.summary.protocol_summary`
(a checked cache entry, so a process starts without importing cantools); cantools is loaded
where a message needs it (one its bit plan does not cover, an exact refusal) or when
:attr:`Codec.db` is read.

A frame made by :meth:`Codec.encode` is an :class:`EncodedMessage`: it remembers the signals it
was made from, so decoding it again in the same process (the in-process rig hands one object to
every member of its bus) returns the :class:`Frame` without reading the bits, once the message
is checked to be still what was encoded (see :class:`EncodedMessage`).
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import can

from hil.errors import ProtocolError
from hil.protocol.summary import (
    MessageInfo,
    PlanSignal,
    ProtocolSummary,
    bit_plan,
    exact,
    load_database,
    protocol_summary,
    summarize,
)

if TYPE_CHECKING:
    import cantools.database

__all__ = [
    "NODE_MASK",
    "BadFrame",
    "BadReason",
    "Codec",
    "EncodedMessage",
    "Frame",
    "MessageInfo",
    "load_database",
]

NODE_MASK = 0x00F
MAX_NODE = 15


class BadReason(enum.Enum):
    """Why a received frame was dropped."""

    UNKNOWN_ID = "unknown id"
    BAD_DLC = "wrong data length"
    EXTENDED_ID = "extended id (the protocol uses 11-bit ids)"
    REMOTE = "remote frame"
    ERROR_FRAME = "error frame"
    UNDECODABLE = "signals out of range"
    FRAME_FORMAT = "CAN FD / bit-rate-switch flags do not match the DBC message"


@dataclass(frozen=True)
class Frame:
    """A decoded protocol frame: DBC message name, node ID and raw integer signals."""

    name: str
    node: int
    signals: Mapping[str, int] = field(default_factory=dict)
    timestamp: float = 0.0

    def __getitem__(self, key: str) -> int:
        return self.signals[key]


_new_object = object.__new__
_set_attr = object.__setattr__


def _frame(name: str, node: int, signals: Mapping[str, int], timestamp: float) -> Frame:
    """``Frame(name, node, signals, timestamp)`` without the frozen dataclass's ``__init__``
    (an ``object.__setattr__`` call per field, a third of a decode): the same instance
    dictionary, its keys in field order (a test compares both forms)."""
    f: Frame = _new_object(Frame)
    _set_attr(f, "__dict__", {"name": name, "node": node, "signals": signals,
                              "timestamp": timestamp})
    return f


@dataclass(frozen=True)
class BadFrame:
    """A frame that was not understood; counted and dropped by the receiver."""

    reason: BadReason
    arbitration_id: int
    data: bytes
    detail: str = ""


_PlanSignal = PlanSignal
_bit_plan = bit_plan  # moved to hil.protocol.summary (the cache stores the plans)
_exact = exact
# What the hot loops read of it (:func:`_fast_plan`): name, start bit, mask = 2^length - 1,
# sign bit (2^(length - 1) when signed, else 0), raw minimum, raw maximum.
_FastSignal = tuple[str, int, int, int, int, int]


def _fast_plan(plan: tuple[_PlanSignal, ...] | None) -> tuple[_FastSignal, ...] | None:
    """The bit plan with each signal's mask and sign bit computed once, not per frame: the
    same arithmetic (``v & mask`` is ``v & ((1 << length) - 1)``; ``v & sign`` is nonzero
    exactly when ``v >> (length - 1)`` is, for ``0 <= v < 2^length``; ``mask + 1`` is
    ``1 << length``)."""
    if plan is None:
        return None
    return tuple((name, start, (1 << n) - 1, (1 << (n - 1)) if signed else 0, lo, hi)
                 for name, start, n, signed, lo, hi in plan)


class EncodedMessage(can.Message):
    """A :class:`can.Message` made by :meth:`Codec.encode`, which keeps the signals it was made
    from (in the DBC's order, whatever the caller's): a codec on the same database decodes it
    to the same :class:`Frame` as it would from the bits (built once, then shared by every
    reader of the message: frames are read-only), while the message is still as encoded —
    same ID, payload and flags, none of error, remote, extended or bit-rate switch set
    (anything else is decoded from the bits). Only messages whose every accepted value decodes
    back to itself carry the signals (``_exact``).
    """

    __slots__ = ("_aid", "_db", "_fd", "_frame", "_payload", "_signals")

    def __init__(self, arbitration_id: int, payload: bytes, is_fd: bool,
                 db: object | None, signals: dict[str, int]) -> None:
        # every slot as ``can.Message(arbitration_id=..., data=payload, is_extended_id=False,
        # is_fd=...)`` sets it (a test compares them all), without its keyword handling
        self.timestamp = 0.0
        self.arbitration_id = arbitration_id
        self.is_extended_id = False
        self.is_remote_frame = False
        self.is_error_frame = False
        self.channel = None
        self.is_fd = is_fd
        self.is_rx = True
        self.bitrate_switch = False
        self.error_state_indicator = False
        self.data = bytearray(payload)
        self.dlc = len(payload)
        self._db = db
        self._aid = arbitration_id
        self._fd = is_fd
        self._payload = payload
        self._signals: dict[str, int] | None = signals
        self._frame: Frame | None = None

    def drop_view(self) -> None:
        """Forget the signals, keep the bytes: for the last reader of the message (the
        in-process gateway, after which only the CAN logger keeps it, for the run's files),
        so what outlives the exchange is no larger than a plain message. A later decode
        reads the bits."""
        self._db = self._signals = self._frame = None
        self._payload = b""


# What decode reads per base ID: name, length (bytes), CAN FD, bit plan (masks and sign bits
# computed: :func:`_fast_plan`), the message's summary.
_Dec = tuple[str, int, bool, "tuple[_FastSignal, ...] | None", MessageInfo]


class Codec:
    """Encode and decode protocol frames.

    :param db: a cantools database; default the shipped protocol, read from its summary
        (:func:`hil.protocol.summary.protocol_summary`: no cantools import until a message
        needs it).
    """

    def __init__(self, db: cantools.database.can.Database | None = None) -> None:
        summary: ProtocolSummary = protocol_summary() if db is None else summarize(db)
        self._db = db
        #: the identity of this codec's database: an :class:`EncodedMessage` of a codec with
        #: the same token decodes without reading its bits (every default codec of a process
        #: shares the one summary)
        self.token: object = summary if db is None else db
        #: every message at its base ID, in the DBC's order (what the rig's tools list)
        self.messages: tuple[MessageInfo, ...] = summary.messages
        self._by_base: dict[int, MessageInfo] = {}
        self._by_name: dict[str, MessageInfo] = {}
        self._plans: dict[str, tuple[_PlanSignal, ...]] = {}
        #: per base ID / per name, what decode / encode read on every frame: see ``_Dec``;
        #: for encode: base ID, length (bytes), CAN FD, bit plan, and the token when the
        #: message is exact (:func:`_exact`)
        self._dec: dict[int, _Dec] = {}
        self._enc: dict[str, tuple[int, int, bool, tuple[_FastSignal, ...] | None,
                                   object | None, tuple[str, ...]]] = {}
        for msg in self.messages:
            if msg.frame_id & NODE_MASK:
                raise ProtocolError(f"DBC message {msg.name}: id {msg.frame_id:#x} has node bits")
            self._by_base[msg.frame_id] = msg
            self._by_name[msg.name] = msg
            plan = msg.plan
            if plan is not None:
                self._plans[msg.name] = plan
            fast = _fast_plan(plan)
            self._dec[msg.frame_id] = (msg.name, msg.length, msg.is_fd, fast, msg)
            self._enc[msg.name] = (msg.frame_id, msg.length, msg.is_fd, fast,
                                   self.token if msg.exact else None,
                                   tuple(sig[0] for sig in fast or ()))

    @property
    def db(self) -> cantools.database.can.Database:
        """The cantools database (the shipped one is loaded on first use: cantools' import
        and parse, ~0.15 s)."""
        if self._db is None:
            self._db = load_database()
        return self._db

    def _cantools_message(self, name: str) -> Any:
        """The cantools message ``name`` (for what the bit plan does not cover)."""
        return self.db.get_message_by_name(name)

    def seq_mask(self, name: str) -> int:
        """Bit mask of frame ``name``'s ``seq`` signal (0 when it has none)."""
        for sig in self._by_name[name].signals:
            if sig.name == "seq":
                return int((1 << sig.length) - 1)
        return 0

    def frame_id(self, name: str, node: int) -> int:
        """The arbitration ID of frame ``name`` for ``node``."""
        try:
            msg = self._by_name[name]
        except KeyError:
            raise ProtocolError(f"no frame named {name!r} in the DBC") from None
        if not 0 <= node <= MAX_NODE:
            raise ProtocolError(f"node id must be 0..{MAX_NODE}, got {node}")
        return int(msg.frame_id) | node

    def encode(self, name: str, node: int, **signals: int) -> can.Message:
        """Encode frame ``name`` for ``node``; every signal must be given and in range.

        :raises ProtocolError: unknown frame, missing signal or value out of the DBC range.
        """
        known = self._enc.get(name)
        if known is None:
            raise ProtocolError(f"no frame named {name!r} in the DBC")
        if not 0 <= node <= MAX_NODE:
            raise ProtocolError(f"node id must be 0..{MAX_NODE}, got {node}")
        base, length, fd, plan, exact_db, names = known
        fid = base | node
        if plan is not None and len(signals) == len(plan):
            raw = 0
            for sname, start, mask, _, lo, hi in plan:
                v = signals.get(sname)
                if type(v) is not int:  # an IntEnum (AckResult...) or bool is an int too
                    if not isinstance(v, int):
                        break  # cantools gives the exact refusal (or converts a float)
                    signals[sname] = v = int(v)  # (``signals`` is this call's own dict)
                if not lo <= v <= hi:
                    break  # cantools gives the exact refusal
                raw |= (v & mask) << start
            else:
                if exact_db is not None and tuple(signals) != names:
                    signals = {n: signals[n] for n in names}  # the DBC's order, as decoded
                return EncodedMessage(fid, raw.to_bytes(length, "little"), fd, exact_db,
                                      signals)
        import cantools.database

        msg = self._cantools_message(name)
        try:
            data = msg.encode(signals, scaling=False, strict=True)
        except (cantools.database.EncodeError, KeyError, ValueError) as exc:
            raise ProtocolError(f"cannot encode {name}: {exc}") from exc
        return can.Message(arbitration_id=fid, data=data, is_extended_id=False,
                           is_fd=bool(msg.is_fd))

    def decode(self, message: can.Message) -> Frame | BadFrame:
        """Decode a received frame; a frame that can't be understood is a :class:`BadFrame`."""
        if type(message) is EncodedMessage and message._db is self.token:
            m = message
            if (m.data == m._payload and m.arbitration_id == m._aid and m.is_fd is m._fd
                    and not (m.is_extended_id or m.is_remote_frame or m.is_error_frame
                             or m.bitrate_switch)):
                frame = m._frame
                if frame is None or frame.timestamp is not m.timestamp:
                    frame = m._frame = self._known_frame(m)
                return frame
        if message.is_error_frame:
            return BadFrame(BadReason.ERROR_FRAME, message.arbitration_id, bytes(message.data))
        if message.is_remote_frame and not message.is_extended_id:
            return BadFrame(BadReason.REMOTE, message.arbitration_id, bytes(message.data))
        return self._decode(message.arbitration_id, message.data, message.timestamp,
                            message.is_extended_id, message.is_fd, message.bitrate_switch)

    def _known_frame(self, m: EncodedMessage) -> Frame:
        """The frame of an unchanged :class:`EncodedMessage` of this database: its signals in
        the DBC's order, as decoding its bits gives them. A message whose signals another
        reader (another thread) dropped meanwhile (:meth:`EncodedMessage.drop_view`) is
        decoded from its bits."""
        known = self._dec[m._aid & ~NODE_MASK]
        frame = m._frame
        if frame is not None:
            signals = frame.signals  # only the time stamp changed
        else:
            given = m._signals
            if given is None:
                bits = self._decode(m.arbitration_id, m.data, m.timestamp, m.is_extended_id,
                                    m.is_fd, m.bitrate_switch)
                assert isinstance(bits, Frame)  # unchanged and exact: its bits decode
                return bits
            signals = given  # the plan's signals in its order (Codec.encode made it so)
            m._signals = None  # the frame holds them now
        return _frame(known[0], m._aid & NODE_MASK, signals, m.timestamp)

    def decode_fields(self, aid: int, data: bytes, timestamp: float = 0.0, *,
                      extended: bool = False, fd: bool = False, brs: bool = False) \
            -> Frame | BadFrame:
        """:meth:`decode` of a data frame given by its fields (no ``can.Message`` built).

        :param aid: the arbitration ID.
        :param data: the payload bytes.
        :param timestamp: the frame's time stamp (s), kept in the :class:`Frame`.
        :param extended: a 29-bit ID; :param fd: a CAN FD frame; :param brs: bit-rate switch.
        """
        return self._decode(aid, data, timestamp, extended, fd, brs)

    def _decode(self, aid: int, data: bytes | bytearray, timestamp: float, extended: bool,
                fd: bool, brs: bool) -> Frame | BadFrame:
        """:meth:`decode_fields`, positional (``data`` may be the message's bytearray: it is
        copied to ``bytes`` only for a :class:`BadFrame`)."""
        if extended:
            return BadFrame(BadReason.EXTENDED_ID, aid, bytes(data))
        known = self._dec.get(aid & ~NODE_MASK)
        if known is None:
            return BadFrame(BadReason.UNKNOWN_ID, aid, bytes(data))
        name, length, mfd, plan, msg = known
        if bool(fd) != mfd or (brs and not mfd):
            return BadFrame(
                BadReason.FRAME_FORMAT, aid, bytes(data),
                f"{name} is a {'CAN FD' if mfd else 'classic CAN'} frame; got "
                f"{'FD' if fd else 'classic'}"
                f"{' with bit-rate switch' if brs else ''}",
            )
        if len(data) != length:
            return BadFrame(
                BadReason.BAD_DLC, aid, bytes(data),
                f"{name} needs {length} bytes, got {len(data)}",
            )
        if plan is not None:
            raw = int.from_bytes(data, "little")
            out: dict[str, int] = {}
            for sname, start, mask, sign, lo, hi in plan:
                v = (raw >> start) & mask
                if v & sign:
                    v -= mask + 1
                if not lo <= v <= hi:
                    return BadFrame(BadReason.UNDECODABLE, aid, bytes(data),
                                    f"{name}.{sname}={v} out of range")
                out[sname] = v
            return _frame(name, aid & NODE_MASK, out, timestamp)
        import cantools.database

        data = bytes(data)
        cmsg = self._cantools_message(name)
        try:
            signals = cmsg.decode(data, decode_choices=False, scaling=False)
        except (cantools.database.DecodeError, ValueError) as exc:  # pragma: no cover
            return BadFrame(BadReason.UNDECODABLE, aid, data, str(exc))
        for sig in msg.signals:
            v = signals[sig.name]
            if (sig.minimum is not None and v < sig.minimum) or (
                sig.maximum is not None and v > sig.maximum
            ):
                return BadFrame(
                    BadReason.UNDECODABLE, aid, data, f"{msg.name}.{sig.name}={v} out of range"
                )
        return Frame(msg.name, aid & NODE_MASK, signals, timestamp)
