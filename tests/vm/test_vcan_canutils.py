"""Interoperation with can-utils as an independent peer on vcan0 (guest only)."""

from __future__ import annotations

import re
import shutil
import subprocess
import time

import can
import pytest
from vcan_helpers import VCAN, big_rcvbuf, vcan_mtu

pytestmark = pytest.mark.vm


def tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.fail(f"{name} not found: apt-get install -y can-utils on the host")
    return path


def open_bus(*, fd: bool = False) -> can.BusABC:
    bus = can.Bus(interface="socketcan", channel=VCAN, receive_own_messages=False, fd=fd)
    big_rcvbuf(bus.socket)  # type: ignore[attr-defined]
    return bus


def test_cansend_received_by_python_can() -> None:
    with open_bus() as bus:
        subprocess.run([tool("cansend"), VCAN, "123#DEADBEEF"], check=True, timeout=10)
        msg = bus.recv(timeout=5.0)
    assert msg is not None
    assert msg.arbitration_id == 0x123 and not msg.is_extended_id
    assert bytes(msg.data) == bytes.fromhex("DEADBEEF")


def test_cansend_extended_and_fd_received_by_python_can() -> None:
    if vcan_mtu() < 72:
        pytest.skip("no CAN FD on vcan0")
    with open_bus(fd=True) as bus:
        subprocess.run([tool("cansend"), VCAN, "1F334455#1122334455667788"], check=True, timeout=10)
        subprocess.run([tool("cansend"), VCAN, "456##1" + "AB" * 16], check=True, timeout=10)
        ext = bus.recv(timeout=5.0)
        fd = bus.recv(timeout=5.0)
    assert ext is not None and ext.is_extended_id and ext.arbitration_id == 0x1F334455
    assert bytes(ext.data) == bytes.fromhex("1122334455667788")
    assert fd is not None and fd.is_fd and fd.bitrate_switch and fd.arbitration_id == 0x456
    assert bytes(fd.data) == b"\xab" * 16


def candump_one(args: list[str], msg: can.Message, *, fd: bool = False) -> str:
    """Start ``candump -n 1``, send ``msg`` every 50 ms until it exits; its output line."""
    dump = subprocess.Popen(
        [tool("candump"), "-L", "-n", "1", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        with open_bus(fd=fd) as bus:
            deadline = time.monotonic() + 10.0
            while dump.poll() is None and time.monotonic() < deadline:
                bus.send(msg)
                time.sleep(0.05)
        out, err = dump.communicate(timeout=5.0)
    finally:
        if dump.poll() is None:
            dump.kill()
            dump.wait()
    assert dump.returncode == 0, err
    return out.strip()


def test_python_can_frame_seen_by_candump() -> None:
    line = candump_one(
        [VCAN],
        can.Message(arbitration_id=0x7A1, is_extended_id=False, data=b"\x01\x02\x03\x04\x05"),
    )
    m = re.fullmatch(r"\(\d+\.\d+\) (\S+) (\S+)", line)
    assert m, line
    assert m.group(1) == VCAN
    assert m.group(2) == "7A1#0102030405"


def test_python_can_fd_frame_seen_by_candump_with_filter() -> None:
    if vcan_mtu() < 72:
        pytest.skip("no CAN FD on vcan0")
    msg = can.Message(
        arbitration_id=0x18DAF110,
        is_extended_id=True,
        is_fd=True,
        bitrate_switch=True,
        data=bytes(range(24)),
    )
    line = candump_one([f"{VCAN},18DAF110:1FFFFFFF"], msg, fd=True)
    m = re.fullmatch(r"\(\d+\.\d+\) (\S+) 18DAF110##([0-9A-F])([0-9A-F]*)", line)
    assert m, line
    assert m.group(1) == VCAN
    assert int(m.group(2), 16) & 0x1, f"BRS flag not set: {line}"  # CANFD_BRS (FDF=4 may be set)
    assert m.group(3) == bytes(range(24)).hex().upper()
