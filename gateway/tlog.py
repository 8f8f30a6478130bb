"""The MAVLink telemetry log (``.tlog``) every ground station and mavlogdump read.

For each packet: an 8-byte big-endian timestamp in µs since the Unix epoch, then the raw packet
exactly as it went over the wire (signature included). The timestamp is wall-clock time because
that is what the format means (mavlogdump prints it as a date); it is never used for timing.
"""

from __future__ import annotations

import struct
import time
from pathlib import Path
from typing import IO

__all__ = ["TlogWriter"]

_TS = struct.Struct(">Q")


class TlogWriter:
    """Append packets to a .tlog file (opened on construction, :meth:`close` is idempotent).

    :param path: the file; truncated if it exists.
    """

    def __init__(self, path: Path) -> None:
        self._f: IO[bytes] | None = open(path, "wb")  # noqa: SIM115 - closed in close()
        self.packets = 0

    def write(self, buf: bytes) -> None:
        """Log one raw packet, stamped now (µs since the epoch)."""
        if self._f is not None:
            self._f.write(_TS.pack(int(time.time() * 1e6)) + bytes(buf))
            self.packets += 1

    def flush(self) -> None:
        """Push buffered packets to the file."""
        if self._f is not None:
            self._f.flush()

    def close(self) -> None:
        """Close the file (idempotent)."""
        if self._f is not None:
            self._f.close()
            self._f = None
