"""``socketcan:vcan0?rcvbuf=N`` sets the receive buffer of the bus's socket (guest only)."""

from __future__ import annotations

import socket

from hil.bus.connection import open_bus


def test_rcvbuf_option_sets_the_socket_buffer() -> None:
    bus = open_bus("socketcan:vcan0?rcvbuf=4194304")
    try:
        sock = bus.socket  # type: ignore[attr-defined]
        # the kernel doubles the value it stores (bookkeeping); at least what we asked for
        assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= 4194304
    finally:
        bus.shutdown()
