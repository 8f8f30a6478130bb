"""Connection strings → python-can buses."""

from __future__ import annotations

import can
import pytest

from hil.bus.connection import BusSpec, open_bus, parse_connection
from hil.errors import BusError, ConfigError


@pytest.mark.parametrize(
    ("conn", "spec"),
    [
        ("socketcan:vcan0", BusSpec("socketcan", "vcan0")),
        ("remote:ws://127.0.0.1:54701/", BusSpec("remote", "ws://127.0.0.1:54701/")),
        ("virtual:test", BusSpec("virtual", "test")),
        ("hilbus:rig", BusSpec("hilbus", "rig")),
        ("pcan:PCAN_USBBUS1?bitrate=500000&fd=true",
         BusSpec("pcan", "PCAN_USBBUS1", {"bitrate": 500000, "fd": True})),
        ("SocketCAN:can0", BusSpec("socketcan", "can0")),
    ],
)
def test_parse(conn: str, spec: BusSpec) -> None:
    assert parse_connection(conn) == spec


@pytest.mark.parametrize(
    ("conn", "msg"),
    [("vcan0", "no scheme"), ("warp:drive", "unknown bus scheme"),
     ("remote:127.0.0.1:54701", "ws://"), ("socketcan:", "channel")],
)
def test_bad(conn: str, msg: str) -> None:
    with pytest.raises(ConfigError, match=msg):
        parse_connection(conn)


def test_open_virtual_round_trip() -> None:
    a, b = open_bus("virtual:conn-test"), open_bus("virtual:conn-test")
    try:
        a.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        m = b.recv(1.0)
        assert m is not None and m.arbitration_id == 0x123
    finally:
        a.shutdown()
        b.shutdown()


def test_open_failure_is_bus_error() -> None:
    with pytest.raises(BusError, match="cannot open bus"):
        open_bus("socketcan:hil_no_such_if0")


def test_rcvbuf_is_refused_on_non_socket_buses() -> None:
    with pytest.raises(ConfigError, match="rcvbuf"):
        open_bus("virtual:rcv-test?rcvbuf=1048576")
