"""Frame flags shared by hilgate's own transports (hilbus hub, hilmesh): message ⇄ bits.

Both transports carry a python-can :class:`can.Message` as a small binary header (flags, data
length, arbitration ID, ...) plus the data bytes; this module holds the part they share.
"""

from __future__ import annotations

import select
import time

import can

__all__ = ["F_BRS", "F_ERROR", "F_ESI", "F_EXTENDED", "F_FD", "F_REMOTE", "flags_of",
           "message_of", "payload_of", "wait_readable"]

_FOREVER_S = 3600.0  # a wait with no deadline sleeps in slices of this, s

F_EXTENDED = 0x01
F_REMOTE = 0x02
F_ERROR = 0x04
F_FD = 0x08
F_BRS = 0x10
F_ESI = 0x20

_new_message = can.Message.__new__


def flags_of(msg: can.Message) -> int:
    """The flag bits of ``msg``."""
    return (
        (F_EXTENDED if msg.is_extended_id else 0)
        | (F_REMOTE if msg.is_remote_frame else 0)
        | (F_ERROR if msg.is_error_frame else 0)
        | (F_FD if msg.is_fd else 0)
        | (F_BRS if msg.bitrate_switch else 0)
        | (F_ESI if msg.error_state_indicator else 0)
    )


def payload_of(msg: can.Message) -> tuple[bytes, int]:
    """``(data bytes, length field)`` of ``msg``: the length is the DLC of a remote frame.

    :raises ValueError: more data bytes than the frame type allows (8, or 64 for CAN FD).
    """
    data = bytes(msg.data) if msg.data is not None else b""
    limit = 64 if msg.is_fd else 8
    if len(data) > limit:
        raise ValueError(f"{len(data)} data bytes exceed the {limit}-byte limit of this frame")
    return data, (msg.dlc if msg.is_remote_frame else len(data))


def message_of(flags: int, length: int, arb: int, data: bytes, *, channel: str,
               is_rx: bool) -> can.Message:
    """A received :class:`can.Message` (timestamp: now on the monotonic clock, s).

    Built without :class:`can.Message`'s constructor (it costs about 3 µs a frame, most of a
    receive): the same attributes, set directly, as ``can.Message(..., check=False)`` sets
    them (``data`` a new :class:`bytearray`, empty for a remote frame; ``dlc`` its length, the
    length field for a remote frame).
    """
    msg = _new_message(can.Message)
    msg.timestamp = time.monotonic_ns() / 1e9
    msg.arbitration_id = arb
    msg.is_extended_id = bool(flags & F_EXTENDED)
    msg.is_error_frame = bool(flags & F_ERROR)
    msg.channel = channel
    msg.is_fd = bool(flags & F_FD)
    msg.is_rx = is_rx
    msg.bitrate_switch = bool(flags & F_BRS)
    msg.error_state_indicator = bool(flags & F_ESI)
    if flags & F_REMOTE:
        msg.is_remote_frame = True
        msg.data = bytearray()
        msg.dlc = length
    else:
        msg.is_remote_frame = False
        msg.data = bytearray(data)
        msg.dlc = len(data)
    return msg


def wait_readable(fd: int, deadline_ns: int | None, what: str) -> bool:
    """Wait until ``fd`` is readable or the monotonic ``deadline_ns`` passes (None: wait in
    slices of an hour); False when the deadline had already passed.

    ``select`` rather than ``poll``: its timeout has µs resolution (``poll()`` and socket
    timeouts round up to whole ms).

    :raises can.CanOperationError: the descriptor is closed or invalid (``what`` names the bus).
    """
    if deadline_ns is None:
        left = _FOREVER_S
    else:
        left = (deadline_ns - time.monotonic_ns()) / 1e9
        if left <= 0:
            return False
    try:
        select.select([fd], [], [], left)
    except (OSError, ValueError) as exc:
        raise can.CanOperationError(f"{what} receive failed: {exc}") from exc
    return True
