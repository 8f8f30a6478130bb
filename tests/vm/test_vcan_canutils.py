"""Interoperation with can-utils as an independent peer on vcan0 (guest only)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import can
import pytest
from vcan_helpers import VCAN, big_rcvbuf, vcan_mtu

if TYPE_CHECKING:
    from hil.protocol.codec import Frame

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


# ------------------------------------------------- can-utils as an independent peer of our nodes

#: Node ID of the motor module under test and the speed setpoint sent, counts/tick.
NODE = 1
SETPOINT_COUNTS = 60
#: Tick rate of the plant and MCU in this test, Hz (1 kHz real time is beyond TCG's pace).
RIG_RATE_HZ = 100
#: Wall time allowed for the plant and MCU processes to start in the guest, seconds.
START_TIMEOUT_S = 180.0
CANDUMP_LINE = re.compile(r"\(\d+\.\d+\) (\S+) ([0-9A-F]{3,8})#([0-9A-F]*)")


def cansend_frame(msg: can.Message) -> None:
    """Send ``msg`` with ``cansend`` (the bytes come from the DBC codec, not from here)."""
    assert not msg.is_extended_id and not msg.is_fd
    spec = f"{msg.arbitration_id:03X}#{bytes(msg.data).hex().upper()}"
    subprocess.run([tool("cansend"), VCAN, spec], check=True, timeout=30)


def parse_candump(line: str) -> can.Message | None:
    """A ``candump -L`` line as a python-can message (None for other lines)."""
    m = CANDUMP_LINE.fullmatch(line.strip())
    if m is None or m.group(1) != VCAN:
        return None
    return can.Message(
        arbitration_id=int(m.group(2), 16),
        is_extended_id=len(m.group(2)) > 3,
        data=bytes.fromhex(m.group(3)),
    )


class Candump:
    """``candump -L vcan0`` in the background, its frames decoded with the DBC."""

    def __init__(self) -> None:
        from hil.protocol.codec import Codec, Frame

        self.codec = Codec()
        self.frame_type = Frame
        self.proc = subprocess.Popen(
            [tool("candump"), "-L", VCAN],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.frames: list[Frame] = []
        self.lines = 0
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            msg = parse_candump(line)
            if msg is None:
                continue
            f = self.codec.decode(msg)
            with self._lock:
                self.lines += 1
                if isinstance(f, self.frame_type):
                    self.frames.append(f)

    def wait_for(self, what: str, pred: Callable[[Frame], bool], timeout_s: float,
                 procs: Sequence[subprocess.Popen[bytes]] = ()) -> Frame:
        """The first frame since the start that satisfies ``pred``; fails after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        seen = 0
        while True:
            with self._lock:
                new = self.frames[seen:]
                seen = len(self.frames)
            for f in new:
                if pred(f):
                    return f
            for p in procs:
                assert p.poll() is None, f"{p.args!r} exited with {p.returncode}"
            if time.monotonic() > deadline:
                with self._lock:
                    tail = self.frames[-8:]
                pytest.fail(f"candump saw no {what} within {timeout_s:g} s; last frames {tail}")
            time.sleep(0.02)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._thread.join(5.0)


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[list[subprocess.Popen[bytes]]]:
    """Our plant and motor-module MCU as processes on vcan0 (real time); killed afterwards."""
    bus = f"socketcan:{VCAN}"
    rate = ["--rate", str(RIG_RATE_HZ)]
    cmds = {
        "plant": ["plant", "--model", "os4_motor", "--params",
                  json.dumps({"node": NODE, "substeps": 4}), "--bus", bus, *rate, "--autostart"],
        "mcu": ["mcu", "--firmware", "motor_module", "--node", str(NODE), "--bus", bus, *rate,
                "--store", str(tmp_path / "eeprom.json")],
    }
    procs: list[subprocess.Popen[bytes]] = []
    try:
        for name, args in cmds.items():
            with (tmp_path / f"{name}.log").open("wb") as log:
                procs.append(subprocess.Popen([sys.executable, "-m", "hil.cli", *args],
                                              stdout=log, stderr=subprocess.STDOUT))
        yield procs
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(10.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.mark.timeout(START_TIMEOUT_S + 120)
def test_cansend_arms_mcu_and_sets_setpoint_candump_decodes_status(
    rig: list[subprocess.Popen[bytes]],
) -> None:
    """cansend NODE_CMD arm + MOTOR_SETPOINT; candump shows NODE_STATUS ARMED and MOTOR_TLM."""
    from firmware_sim.node import AckResult, NodeCommand, NodeState
    from hil.protocol.codec import Codec

    codec = Codec()
    dump = Candump()
    try:
        dump.wait_for(
            "NODE_STATUS DISARMED (MCU up)",
            lambda f: f.name == "NODE_STATUS" and f.node == NODE
            and f["state"] == NodeState.DISARMED,
            START_TIMEOUT_S, rig,
        )
        dump.wait_for("MOTOR_SPEED (plant up)", lambda f: f.name == "MOTOR_SPEED",
                      START_TIMEOUT_S, rig)
        cansend_frame(codec.encode("NODE_CMD", NODE, command=NodeCommand.ARM, seq=41, arg=0))
        dump.wait_for(
            "CMD_ACK of ARM",
            lambda f: f.name == "CMD_ACK" and f["command"] == NodeCommand.ARM and f["seq"] == 41
            and f["result"] == AckResult.ACCEPTED,
            30.0, rig,
        )
        cansend_frame(codec.encode("MOTOR_SETPOINT", NODE, setpoint=SETPOINT_COUNTS, seq=42,
                                   ack_req=1))
        dump.wait_for(
            "CMD_ACK of the setpoint",
            lambda f: f.name == "CMD_ACK" and f["command"] == NodeCommand.SETPOINT
            and f["seq"] == 42 and f["result"] == AckResult.ACCEPTED,
            30.0, rig,
        )
        dump.wait_for(
            "NODE_STATUS ARMED",
            lambda f: f.name == "NODE_STATUS" and f.node == NODE
            and f["state"] == NodeState.ARMED and f["fault"] == 0,
            30.0, rig,
        )
        dump.wait_for(
            "MOTOR_TLM armed at the setpoint with the motor turning",
            lambda f: f.name == "MOTOR_TLM" and f.node == NODE
            and f["setpoint"] == SETPOINT_COUNTS and f["state"] == NodeState.ARMED
            and f["speed"] > SETPOINT_COUNTS // 2,
            30.0, rig,
        )
    finally:
        dump.close()
    assert dump.lines > 0


def test_parse_candump_rejects_other_lines() -> None:
    assert parse_candump("(1.0) vcan0 123#DEAD") is not None
    assert parse_candump("(1.0) vcan1 123#DEAD") is None
    assert parse_candump("garbage") is None
