"""One place that opens pymavlink connections, always MAVLink 2.

pymavlink picks the wire protocol from the ``MAVLINK20`` environment variable when a dialect is
loaded (``mavutil.set_dialect``); there is no argument for it, so :func:`connect` sets the
variable before every connection it opens.
"""

from __future__ import annotations

import os
from typing import Any

__all__ = ["connect"]


def connect(conn: str, *, system: int, component: int, dialect: str = "common") -> Any:
    """Open a MAVLink 2 connection (pymavlink connection string, e.g. ``udpin:127.0.0.1:14550``).
    """
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    c = mavutil.mavlink_connection(conn, source_system=system, source_component=component,
                                   dialect=dialect)
    if c.WIRE_PROTOCOL_VERSION != "2.0":  # pragma: no cover - pymavlink contract
        raise RuntimeError("pymavlink did not load a MAVLink 2 dialect")
    if conn.startswith(("udpin:", "udpout:", "udp:")):
        _parse_per_datagram(c)
    return c


def _parse_per_datagram(c: Any) -> None:
    """Make each UDP datagram a fresh start for the parser.

    pymavlink's parser keeps an unfinished packet across reads; on a stream that is right, on
    UDP it lets one truncated or garbage datagram swallow the next valid one. A datagram holds
    whole packets, so what is left over when a new one arrives is garbage: drop it (counted in
    ``c.partial_drops``) before parsing the new datagram.
    """
    orig = c.recv
    c.partial_drops = 0

    def recv(n: int | None = None) -> Any:
        data = orig() if n is None else orig(n)
        mav = c.mav
        if data and mav.buf_len() > 0:
            c.partial_drops += 1
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = 8  # HEADER_LEN_V1 + 2, as the parser starts
            mav.have_prefix_error = False
        return data

    c.recv = recv
