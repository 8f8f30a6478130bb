"""The gateway daemon: one loop serving the CAN side and the MAVLink side.

``hil gateway --bus CONN --mavlink CONN`` runs :func:`main_gateway` until SIGTERM/SIGINT.
"""

from __future__ import annotations

import logging
import signal
from pathlib import Path
from types import FrameType

from gateway.canside import CanSide
from gateway.mavside import MavlinkService
from hil.bus.connection import open_bus

__all__ = ["Gateway", "main_gateway"]

log = logging.getLogger(__name__)


class Gateway:
    """The CAN side and the MAVLink side in one single-threaded loop."""

    def __init__(
        self,
        bus_conn: str,
        mavlink_conn: str,
        *,
        lockstep: bool = False,
        tlog: Path | None = None,
        expect_nodes: int = 0,
        telemetry_hz: float = 10.0,
    ) -> None:
        self.can = CanSide(open_bus(bus_conn))
        try:
            self.mav = MavlinkService(mavlink_conn, self.can, keepalive=not lockstep, tlog=tlog,
                                      expect_nodes=expect_nodes, telemetry_hz=telemetry_hz)
        except BaseException:
            self.can.bus.shutdown()
            raise
        self._stop = False

    def stop(self, *_: object) -> None:
        """End the loop."""
        self._stop = True

    def run(self) -> None:
        """Serve until :meth:`stop`."""
        while not self._stop:
            # Drain the CAN side (bounded, so MAVLink is never starved), then MAVLink.
            for _ in range(64):
                if self.can.poll(0.002) is None:
                    break
            self.mav.poll()

    def close(self) -> None:
        """Close both sides (idempotent)."""
        self.mav.close()
        self.can.bus.shutdown()


def main_gateway(
    bus_conn: str,
    mavlink_conn: str,
    *,
    lockstep: bool = False,
    tlog: Path | None = None,
    expect_nodes: int = 0,
) -> int:
    """Entry point of ``hil gateway``; returns the exit code."""
    gw = Gateway(bus_conn, mavlink_conn, lockstep=lockstep, tlog=tlog, expect_nodes=expect_nodes)

    def on_signal(signum: int, frame: FrameType | None) -> None:
        gw.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    print(f"gateway: CAN {bus_conn} <-> MAVLink {mavlink_conn}", flush=True)
    try:
        gw.run()
    finally:
        gw.close()
    return 0
