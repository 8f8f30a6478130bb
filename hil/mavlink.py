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
    return c
