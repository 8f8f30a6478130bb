"""Hostile bytes against the real processes: a ``hil gateway`` and a ``hil mcu`` on a hilmesh
channel, the ground station's packets encoded by pymavlink and sent over loopback UDP, a
misbehaving node played by the test on the same channel (issue 13)."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from typing import Any

import can
import pytest
from gw_procs import ProcRig
from pymavlink.dialects.v20 import common as mav

from hil.protocol.codec import Codec

pytestmark = pytest.mark.slow
CODEC = Codec()
NAN, INF = math.nan, math.inf
C = mav


@pytest.fixture(scope="module")
def rig() -> Iterator[ProcRig]:
    with ProcRig() as r:
        yield r


def kp(rig: ProcRig) -> float:
    m = rig.param("N1_KP")
    assert m is not None, "no PARAM_VALUE"
    return float(m.param_value)


HOSTILE_COMMANDS: list[tuple[int, tuple[float, ...], int]] = [
    (C.MAV_CMD_COMPONENT_ARM_DISARM, (NAN,), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_COMPONENT_ARM_DISARM, (INF,), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_COMPONENT_ARM_DISARM, (0.7,), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_DO_MOTOR_TEST, (NAN, 0, 10, 0), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_DO_MOTOR_TEST, (1, INF, 10, 0), C.MAV_RESULT_UNSUPPORTED),
    (C.MAV_CMD_DO_MOTOR_TEST, (-INF, 0, 10, 0), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_DO_MOTOR_TEST, (1, 0, 10, NAN), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_SET_MESSAGE_INTERVAL, (NAN, 1000), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_SET_MESSAGE_INTERVAL, (INF, 1000), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_SET_MESSAGE_INTERVAL, (70000, 1000), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_SET_MESSAGE_INTERVAL, (-1, 1000), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_SET_MESSAGE_INTERVAL, (1, 1e10), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_SET_MESSAGE_INTERVAL, (1, NAN), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_GET_MESSAGE_INTERVAL, (70000,), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_GET_MESSAGE_INTERVAL, (-INF,), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_REQUEST_MESSAGE, (NAN,), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_REQUEST_MESSAGE, (-5,), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_REQUEST_MESSAGE, (C.MAVLINK_MSG_ID_MESSAGE_INTERVAL, -3), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_REQUEST_MESSAGE, (C.MAVLINK_MSG_ID_MESSAGE_INTERVAL, NAN), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_CAN_FORWARD, (NAN,), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_CAN_FORWARD, (INF,), C.MAV_RESULT_DENIED),
    (C.MAV_CMD_USER_1, (NAN, NAN), C.MAV_RESULT_DENIED),
]


@pytest.mark.parametrize("use_int", [False, True], ids=["COMMAND_LONG", "COMMAND_INT"])
def test_hostile_command_params_are_refused_and_the_gateway_lives(rig: ProcRig,
                                                                  use_int: bool) -> None:
    before = kp(rig)
    for cmd, params, want in HOSTILE_COMMANDS:
        ack = rig.command(cmd, *params, use_int=use_int)
        assert ack is not None, f"no COMMAND_ACK for {cmd} {params}: {rig.log()[-800:]}"
        assert ack.result == want, (cmd, params, ack.result)
        assert rig.alive(), rig.log()[-2000:]
    # after the ACK the gateway still answers (what used to crash came after the ACK)
    assert rig.heartbeat() is not None and rig.alive()
    assert not rig.armed() and kp(rig) == before


def test_a_long_interval_is_reported_not_packed_out_of_range(rig: ProcRig) -> None:
    ack = rig.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, C.MAVLINK_MSG_ID_SYSTEM_TIME, 2e9)
    assert ack is not None and ack.result == C.MAV_RESULT_ACCEPTED
    iv = rig.recv(lambda m: m.get_type() == "MESSAGE_INTERVAL")
    assert iv is not None and iv.interval_us == 2_000_000_000
    ack = rig.command(C.MAV_CMD_SET_MESSAGE_INTERVAL, C.MAVLINK_MSG_ID_SYSTEM_TIME, 0)
    assert ack is not None and ack.result == C.MAV_RESULT_ACCEPTED and rig.alive()


class FakeNode:
    """Node 9 as a misbehaving firmware: a NODE_STATUS with state 12, a parameter table whose
    descriptors are impossible (frac_bits 127, ptype 15) beside a good one, and CMD_ACKs with
    result 200."""

    NODE = 9

    def __init__(self, rig: ProcRig) -> None:
        self.bus = rig.bus
        assert self.bus is not None
        self._stop = False
        self.acks_sent = 0
        self.thread = threading.Thread(target=self.run, daemon=True)

    def send(self, name: str, **sig: int) -> None:
        assert self.bus is not None
        self.bus.send(CODEC.encode(name, self.NODE, **sig))

    def status(self, state: int) -> None:
        raw = CODEC.encode("NODE_STATUS", self.NODE, state=1, fault=0, cpu_load=0,
                           rx_overflow=0, overruns=0, malformed=0)
        data = bytearray(raw.data)
        data[0] = (data[0] & 0xF0) | state  # state 4..15 is in the DBC's bit range
        assert self.bus is not None
        self.bus.send(can.Message(arbitration_id=raw.arbitration_id, data=bytes(data),
                                  is_extended_id=False))

    def run(self) -> None:
        table = [("GOOD", 6, 0, 42), ("BADQ", 9, 127, 2**31 - 1), ("BADT", 15, 0, 1)]
        assert self.bus is not None
        while not self._stop:
            m = self.bus.recv(0.05)
            if m is None:
                continue
            f = CODEC.decode(m)
            if not hasattr(f, "name") or getattr(f, "node", 0) != self.NODE:
                continue
            if f.name == "PARAM_REQ":  # type: ignore[union-attr]
                i = f["index"]  # type: ignore[index]
                ok = i < len(table)
                name, ptype, frac, value = table[i] if ok else ("", 0, 0, 0)
                if f["op"] == 2 and ok:  # type: ignore[index]
                    raw = name.encode().ljust(18, b"\0")
                    for part in range(3):
                        self.send("PARAM_NAME", index=i, part=part,
                                  **{f"c{k}": raw[6 * part + k] for k in range(6)})
                self.send("PARAM_RESP", index=i, count=len(table), status=0 if ok else 1,
                          ptype=ptype, frac_bits=frac, value=value)
            elif f.name == "NODE_CMD":  # type: ignore[union-attr]
                self.send("CMD_ACK", command=f["command"], seq=f["seq"],  # type: ignore[index]
                          result=200)
                self.acks_sent += 1

    def stop(self) -> None:
        self._stop = True
        self.thread.join(2)


def test_a_misbehaving_node_does_not_kill_the_gateway() -> None:
    with ProcRig() as rig:
        fake = FakeNode(rig)
        fake.thread.start()
        try:
            for state in (4, 9, 15):
                fake.status(state)
            fake.status(1)  # a good one: the node is found and its table loaded
            deadline = time.monotonic() + 20
            good = None
            while good is None and time.monotonic() < deadline:
                good = rig.param("N9_GOOD", 1.0)
            assert good is not None and good.param_value == 42, rig.log()[-1500:]
            assert rig.param("N9_BADQ", 0.5) is None  # skipped, not served
            # the whole list and the FTP file are served with the node present
            rig.drain()
            rig.send_msg(rig.enc.param_request_list_encode(1, 1))
            names = set()
            end = time.monotonic() + 5
            while time.monotonic() < end and "N9_GOOD" not in names:
                m = rig.recv(lambda m: m.get_type() == "PARAM_VALUE", 1.0)
                if m is not None:
                    names.add(m.param_id)
            assert "N9_GOOD" in names and not {"N9_BADQ", "N9_BADT"} & names
            # ARM: node 1 accepts, node 9 answers result 200 (dropped): FAILED once the
            # gateway's wait for node 9 ends (5 s in lockstep: gateway.daemon), and node 1 is
            # disarmed again. The test waits longer than that wait (it waited exactly 5 s, and
            # the answer came after 5.005-5.06 s)
            ack = rig.command(C.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, timeout_s=15.0)
            assert ack is not None and ack.result == C.MAV_RESULT_FAILED
            assert fake.acks_sent >= 1
            assert rig.alive() and not rig.armed()
        finally:
            fake.stop()
        assert rig.stop_gateway() == 0
        can_stats: dict[str, Any] = rig.stats_json()["can"]
        assert can_stats["bad_values"] >= 3 + fake.acks_sent - 1, can_stats
        assert can_stats["bad_descriptors"] == 2, can_stats


def _node_cmd(rig: ProcRig, command: int, seq: int, **flags: bool) -> can.Message | None:
    """NODE_CMD to node 1 with ``flags`` (is_fd, bitrate_switch); its CMD_ACK or None."""
    good = CODEC.encode("NODE_CMD", 1, command=command, seq=seq, arg=0)
    rig.can_send(can.Message(arbitration_id=good.arbitration_id, data=good.data,
                             is_extended_id=False, **flags))
    ack_id = CODEC.frame_id("CMD_ACK", 1)
    return rig.can_recv(lambda m: m.arbitration_id == ack_id and m.data[1] == seq, 1.5)


def test_an_fd_frame_with_a_classic_arm_does_not_arm_the_node(rig: ProcRig) -> None:
    """The hil mcu process refuses a NODE_CMD ARM sent as CAN FD (classic length) or with a
    bit-rate switch: no CMD_ACK, counted in NODE_STATUS.malformed; the classic one arms."""
    status_id = CODEC.frame_id("NODE_STATUS", 1)
    assert _node_cmd(rig, 1, 201, is_fd=True) is None
    assert _node_cmd(rig, 1, 202, is_fd=True, bitrate_switch=True) is None
    assert _node_cmd(rig, 1, 203, bitrate_switch=True) is None
    st = rig.can_recv(lambda m: m.arbitration_id == status_id, 5.0)
    assert st is not None
    status = CODEC.decode(st)
    assert getattr(status, "signals", {}).get("state") == 1  # still DISARMED
    assert status["malformed"] >= 3  # type: ignore[index]
    ack = _node_cmd(rig, 1, 204)  # the classic frame: accepted
    assert ack is not None and ack.data[2] == 0
    assert _node_cmd(rig, 2, 205) is not None  # disarm again


def test_a_signed_arm_captured_before_a_restart_is_refused_after_it() -> None:
    """Capture a signed ARM, restart the gateway process, replay it: refused (sig_replayed),
    nothing armed; the ground station that goes on signing is still served."""
    from gateway.signing import key_from_passphrase, signing_timestamp_now
    from gateway.testing import encoder, pack

    key = key_from_passphrase("replay-test")
    with ProcRig(["--signing-passphrase", "replay-test"], key=key) as rig:
        rig.enc.signing.timestamp = signing_timestamp_now()  # (the rig took long to start)
        arm = pack(rig.enc, rig.enc.command_long_encode(1, 1, C.MAV_CMD_COMPONENT_ARM_DISARM,
                                                        0, 1, 0, 0, 0, 0, 0, 0))
        rig.drain()
        rig.send(arm)  # the captured packet, accepted the first time
        ack = rig.recv(lambda m: m.get_type() == "COMMAND_ACK", 3.0)
        assert ack is not None and ack.result == C.MAV_RESULT_ACCEPTED
        ack = rig.command(C.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
        assert ack is not None and ack.result == C.MAV_RESULT_ACCEPTED
        assert rig.stop_gateway() == 0
        rig.start_gateway()
        # wait until it serves, signing as another component (another stream): the replay is
        # then the first packet of the captured stream (255, 190) since the restart
        live, rig.enc = rig.enc, encoder(component=191, key=key)
        rig.wait_ready()
        rig.drain()
        rig.send(arm)  # the replay
        assert rig.recv(lambda m: m.get_type() == "COMMAND_ACK", 3.0) is None
        assert not rig.armed()
        rig.enc = live
        ack = rig.command(C.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)  # the live sender goes on
        assert ack is not None and ack.result == C.MAV_RESULT_ACCEPTED
        assert rig.stop_gateway() == 0
        link = next(iter(rig.stats_json()["links"].values()))
        assert link["sig_replayed"] == 1, link
