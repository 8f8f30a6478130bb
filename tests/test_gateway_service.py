"""The gateway's MAVLink services against a pymavlink ground station: parameters (with 16-char
names, PARAM_ERROR, nodes appearing and vanishing), MAVLink FTP, commands (COMMAND_INT,
retries, message intervals), TIMESYNC, SYSTEM_TIME, STATUSTEXT pacing, SYS_STATUS."""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Iterator, Sequence
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mav

from firmware_sim.eeprom import PTYPE_INT32, ParamDef, ParamStore
from firmware_sim.runner import make_node
from gateway.ftp import OP_ACK, OP_BURST_READ, OP_NAK, OP_OPEN_RO, OP_TERMINATE, pack_params
from gateway.testing import GatewayRig, encoder, free_udp_port, pack
from hil.bus.connection import open_bus
from hil.rig.gcs import GroundStation
from rigs.os4.motor_module import MotorModule

N_PARAMS = len(MotorModule.table()) + 1  # the motor module's table and the long name


class LongNameModule(MotorModule):
    """A motor module with one 13-character parameter: ``N1_`` + 13 = 16 on MAVLink."""

    @staticmethod
    def table() -> Sequence[ParamDef]:
        return (*MotorModule.table(), ParamDef("ABCDEFGHIJKLM", PTYPE_INT32, 70000, 0, 10**6))


def long_name_node(node_id: int = 1) -> LongNameModule:
    return LongNameModule(node_id, ParamStore(LongNameModule.table()))


@pytest.fixture
def rig() -> Iterator[GatewayRig]:
    with GatewayRig([long_name_node()]) as r:
        r.ground_station().wait_ready(10.0)
        yield r


def gcs_of(rig: GatewayRig) -> GroundStation:
    return rig._stations[0]


def wait_type(gcs: GroundStation, mtype: str, timeout_s: float = 3.0, **fields: Any) -> Any:
    return gcs.wait(lambda m: m.get_type() == mtype and all(
        getattr(m, k) == v for k, v in fields.items()), timeout_s, mtype)


# --- parameters -----------------------------------------------------------------------------
def test_sixteen_character_name_has_no_nul_and_round_trips(rig: GatewayRig) -> None:
    gcs = gcs_of(rig)
    params = gcs.fetch_params()
    assert params["N1_ABCDEFGHIJKLM"] == 70000
    assert len(params) == N_PARAMS
    gcs.conn.mav.param_request_read_send(1, 1, b"N1_ABCDEFGHIJKLM", -1)
    m = wait_type(gcs, "PARAM_VALUE", param_id="N1_ABCDEFGHIJKLM")
    raw = bytes(m.get_msgbuf())
    assert b"N1_ABCDEFGHIJKLM\x00" not in raw and b"N1_ABCDEFGHIJKLM" in raw
    assert m.param_type == mav.MAV_PARAM_TYPE_INT32 and m.param_count == N_PARAMS
    assert gcs.set_param("N1_ABCDEFGHIJKLM", 12345) == 12345
    assert rig.runner.node.params.get("ABCDEFGHIJKLM") == 12345


def test_set_param_takes_the_whole_answer_and_returns_the_held_value(rig: GatewayRig) -> None:
    """A value the Q format cannot hold: the gateway echoes the request, then sends the held
    value; set_param returns the held one and leaves none of its answer unread (a read-back
    right after would take a late held-value message as its own answer)."""
    gcs = gcs_of(rig)
    held = round(0.15 * 1024) / 1024  # N1_KI is Q10
    for _ in range(3):
        assert gcs.set_param("N1_KI", 0.15) == pytest.approx(held, abs=1e-7)
        late = []
        while (m := gcs.conn.recv_match(blocking=False)) is not None:
            late.append(m)
        assert not [m for m in late if m.get_type() == "PARAM_VALUE"], late
        assert gcs.read_param("N1_KI") == pytest.approx(held, abs=1e-7)
    assert gcs.sync(2.0)


def test_index_count_and_types_are_consistent(rig: GatewayRig) -> None:
    gcs = gcs_of(rig)
    gcs.conn.mav.param_request_list_send(1, 1)
    seen: dict[int, Any] = {}
    while len(seen) < N_PARAMS:
        m = wait_type(gcs, "PARAM_VALUE")
        seen[m.param_index] = m
    assert sorted(seen) == list(range(N_PARAMS))
    assert {m.param_count for m in seen.values()} == {N_PARAMS}
    types = {m.param_id: m.param_type for m in seen.values()}
    assert types["N1_KP"] == mav.MAV_PARAM_TYPE_REAL32  # Q5.10 → real, C-cast
    assert types["N1_SPD_MAX"] == mav.MAV_PARAM_TYPE_INT16
    assert types["N1_D_SHIFT"] == mav.MAV_PARAM_TYPE_UINT8
    # read by index gives the same name
    gcs.conn.mav.param_request_read_send(1, 1, b"", 5)
    m = wait_type(gcs, "PARAM_VALUE", param_index=5)
    assert m.param_id == seen[5].param_id


def test_unknown_parameter_gets_param_error(rig: GatewayRig) -> None:
    gcs = gcs_of(rig)
    gcs.conn.mav.param_request_read_send(1, 1, b"N1_NOPE", -1)
    e = wait_type(gcs, "PARAM_ERROR")
    assert e.param_id == "N1_NOPE" and e.error == mav.MAV_PARAM_ERROR_DOES_NOT_EXIST
    assert e.target_system == 255
    gcs.conn.mav.param_set_send(1, 1, b"N1_SPD_MAX", 5000.0, mav.MAV_PARAM_TYPE_INT16)
    e = wait_type(gcs, "PARAM_ERROR", param_id="N1_SPD_MAX")
    assert e.error == mav.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE


def test_param_value_is_broadcast_to_every_client() -> None:
    with GatewayRig(endpoints=None) as r:
        a = r.ground_station()
        a.wait_ready()
        b = r.ground_station(system=254)
        b.wait_ready()  # b has sent heartbeats: the gateway knows it
        a.set_param("N1_KP", 9.0)
        m = wait_type(b, "PARAM_VALUE", param_id="N1_KP")
        assert m.param_value == pytest.approx(9.0)


def test_nodes_appear_and_vanish_and_the_list_follows() -> None:
    nodes = [make_node("motor_module", 1), make_node("motor_module", 2)]
    # a lockstep node with no plant sends NODE_STATUS every 2 s: the timeout must exceed that
    with GatewayRig(nodes, lockstep=False, node_timeout_s=2.5) as r:
        gcs = r.ground_station()
        gcs.wait_ready()
        assert len(gcs.fetch_params()) == 2 * len(MotorModule.table())
        r.stop_node(1)  # node 2 goes silent (its idle NODE_STATUS stops)
        msg = gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "node 2 lost" in m.text,
                       8.0, "node lost")
        assert "NODE_STATUS" in msg.text
        params = gcs.fetch_params()
        assert len(params) == len(MotorModule.table())
        assert all(k.startswith("N1_") for k in params)


# --- FTP ------------------------------------------------------------------------------------
def ftp(gcs: GroundStation, seq: int, opcode: int, *, session: int = 0, size: int = 0,
        offset: int = 0, data: bytes = b"") -> list[Any]:
    payload = struct.pack("<HBBBBBBI", seq, session, opcode, size, 0, 0, 0, offset) + data
    gcs.conn.mav.file_transfer_protocol_send(0, 1, 1, list(payload.ljust(251, b"\0")))
    out = [wait_type(gcs, "FILE_TRANSFER_PROTOCOL", 2.0)]
    while True:
        hdr = struct.unpack("<HBBBBBBI", bytes(out[-1].payload[:12]))
        if hdr[3] != OP_BURST_READ or hdr[2] != OP_ACK or hdr[6]:
            return out
        out.append(wait_type(gcs, "FILE_TRANSFER_PROTOCOL", 2.0))


def test_ftp_serves_param_pck_in_ardupilot_format(rig: GatewayRig) -> None:
    gcs = gcs_of(rig)
    t0 = time.monotonic()
    (ack,) = ftp(gcs, 7, OP_OPEN_RO, size=33, data=b"@PARAM/param.pck?withdefaults=1")
    seq, session, op, size, req, _b, _p, _o = struct.unpack("<HBBBBBBI", bytes(ack.payload[:12]))
    assert (seq, op, req, size) == (8, OP_ACK, OP_OPEN_RO, 4)
    length = struct.unpack("<I", bytes(ack.payload[12:16]))[0]
    data = b""
    for m in ftp(gcs, 9, OP_BURST_READ, session=session, size=239):
        hdr = struct.unpack("<HBBBBBBI", bytes(m.payload[:12]))
        data += bytes(m.payload[12:12 + hdr[3]])
    assert len(data) == length
    assert time.monotonic() - t0 < 1.9  # no client timeout (2 s) involved
    magic, n, total = struct.unpack("<HHH", data[:6])
    assert (magic, n, total) == (0x671B, N_PARAMS, N_PARAMS)
    expect = [(f"N1_{p.name}", p.to_real(p.default), p.frac_bits > 0)
              for p in LongNameModule.table()]
    assert data == pack_params(expect)
    # MAVProxy's own decoder, when installed, agrees
    decoder = pytest.importorskip("MAVProxy.modules.lib.param_ftp")
    decoded = decoder.ftp_param_decode(data)
    assert [(nm.decode(), v) for nm, v, _t in decoded.params] == [
        (nm, pytest.approx(v)) for nm, v, _f in expect]
    (end,) = ftp(gcs, 11, OP_TERMINATE, session=session)
    assert struct.unpack("<HBBBBBBI", bytes(end.payload[:12]))[2] == OP_ACK


def test_ftp_other_paths_are_nacked_at_once(rig: GatewayRig) -> None:
    gcs = gcs_of(rig)
    (nak,) = ftp(gcs, 1, OP_OPEN_RO, size=9, data=b"/etc/pass")
    hdr = struct.unpack("<HBBBBBBI", bytes(nak.payload[:12]))
    assert hdr[2] == OP_NAK and nak.payload[12] == 10  # FileNotFound
    (nak,) = ftp(gcs, 3, 3, size=1, data=b"/")  # ListDirectory: not served
    assert struct.unpack("<HBBBBBBI", bytes(nak.payload[:12]))[2] == OP_NAK
    (nak,) = ftp(gcs, 5, OP_BURST_READ, session=3, size=239)  # no such session
    assert nak.payload[12] == 4


# --- commands -------------------------------------------------------------------------------
def test_retry_by_confirmation_is_not_executed_twice(rig: GatewayRig) -> None:
    gcs = gcs_of(rig)
    before = rig.gw.mav.commands_executed
    for confirmation in (0, 1, 2):
        gcs.conn.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, confirmation,
                                       1, 0, 0, 0, 0, 0, 0)
        ack = wait_type(gcs, "COMMAND_ACK", command=mav.MAV_CMD_COMPONENT_ARM_DISARM)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        assert (ack.target_system, ack.target_component) == (255, 190)
    assert rig.gw.mav.commands_executed == before + 1
    assert rig.gw.mav.command_retries == 2
    # a new command (confirmation 0) executes again
    assert gcs.arm(False) == mav.MAV_RESULT_ACCEPTED
    assert rig.gw.mav.commands_executed == before + 2


def test_command_int_is_served_like_command_long(rig: GatewayRig) -> None:
    gcs = gcs_of(rig)
    gcs.conn.mav.command_int_send(1, 1, 0, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0,
                                  1, 0, 0, 0, 0, 0, 0)
    ack = wait_type(gcs, "COMMAND_ACK", command=mav.MAV_CMD_COMPONENT_ARM_DISARM)
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    assert rig.runner.node.state == 2  # ARMED, over CAN
    gcs.conn.mav.command_int_send(1, 1, 0, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    ack = wait_type(gcs, "COMMAND_ACK", command=mav.MAV_CMD_NAV_TAKEOFF)
    assert ack.result == mav.MAV_RESULT_UNSUPPORTED


def test_set_message_interval_streams_and_stops(rig: GatewayRig) -> None:
    gcs = gcs_of(rig)
    r = gcs.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_SYSTEM_TIME, 20_000)
    assert r == mav.MAV_RESULT_ACCEPTED
    iv = wait_type(gcs, "MESSAGE_INTERVAL", message_id=mav.MAVLINK_MSG_ID_SYSTEM_TIME)
    assert iv.interval_us == 20_000
    t0 = time.monotonic()
    n = 0
    while time.monotonic() - t0 < 0.5:
        try:
            gcs.wait(lambda m: m.get_type() == "SYSTEM_TIME", 0.1, "SYSTEM_TIME")
            n += 1
        except TimeoutError:
            pass
    assert 12 <= n <= 40  # 50 Hz for 0.5 s (1 Hz by default)
    st = wait_type(gcs, "SYSTEM_TIME")
    assert abs(st.time_unix_usec / 1e6 - time.time()) < 5 and st.time_boot_ms > 0
    assert gcs.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_SYSTEM_TIME,
                       -1) == mav.MAV_RESULT_ACCEPTED
    time.sleep(0.1)
    with pytest.raises(TimeoutError):
        gcs.wait(lambda m: m.get_type() == "SYSTEM_TIME", 1.5, "SYSTEM_TIME")
    # unknown message: refused, and its interval reads as 0 (not available)
    assert gcs.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == mav.MAV_RESULT_DENIED
    assert gcs.command(mav.MAV_CMD_GET_MESSAGE_INTERVAL, 9999) == mav.MAV_RESULT_ACCEPTED
    assert wait_type(gcs, "MESSAGE_INTERVAL", message_id=9999).interval_us == 0


def test_request_message(rig: GatewayRig) -> None:
    gcs = gcs_of(rig)
    assert gcs.command(mav.MAV_CMD_REQUEST_MESSAGE,
                       mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == mav.MAV_RESULT_ACCEPTED
    av = wait_type(gcs, "AUTOPILOT_VERSION")
    assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert gcs.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_MESSAGE_INTERVAL,
                       mav.MAVLINK_MSG_ID_HEARTBEAT) == mav.MAV_RESULT_ACCEPTED
    assert wait_type(gcs, "MESSAGE_INTERVAL", message_id=0).interval_us == 1_000_000
    assert gcs.command(mav.MAV_CMD_REQUEST_MESSAGE, 9999) == mav.MAV_RESULT_DENIED


def test_extensions_can_register_streams(rig: GatewayRig) -> None:
    svc = rig.gw.mav
    svc.register_stream(mav.MAVLINK_MSG_ID_ATTITUDE,
                        lambda: svc.mav.attitude_send(0, 0.1, 0.2, 0.3, 0, 0, 0))
    gcs = gcs_of(rig)
    assert gcs.command(mav.MAV_CMD_REQUEST_MESSAGE,
                       mav.MAVLINK_MSG_ID_ATTITUDE) == mav.MAV_RESULT_ACCEPTED
    assert wait_type(gcs, "ATTITUDE").roll == pytest.approx(0.1)


# --- time and status ------------------------------------------------------------------------
def test_timesync_mirrors_ts1_and_answers_only_the_requester(rig: GatewayRig) -> None:
    gcs = gcs_of(rig)
    gcs.conn.mav.timesync_send(0, 123456789)
    m = wait_type(gcs, "TIMESYNC", ts1=123456789)
    assert m.tc1 > 0
    # a TIMESYNC answer (tc1 != 0) is not answered again
    gcs.conn.mav.timesync_send(5, 42)
    with pytest.raises(TimeoutError):
        wait_type(gcs, "TIMESYNC", 0.5, ts1=42)


def test_statustext_is_rate_limited_and_chunked(rig: GatewayRig) -> None:
    gcs = gcs_of(rig)
    for i in range(15):
        rig.gw.mav.statustext(6, f"burst {i}")
    rig.gw.mav.statustext(6, "L" * 60 + "end")
    times: list[tuple[float, Any]] = []
    t0 = time.monotonic()
    while len(times) < 17:
        m = wait_type(gcs, "STATUSTEXT", 4.0)
        if m.text.startswith(("burst", "L")) or m.text == "end":
            times.append((time.monotonic() - t0, m))
    span = times[-1][0] - times[0][0]
    assert span >= 1.4  # 17 texts at ≤ 10/s
    chunks = [m for _t, m in times if m.id != 0]
    assert [m.chunk_seq for m in chunks] == [0, 1] and chunks[1].text == "L" * 10 + "end"


def test_sys_status_health_follows_node_state(rig: GatewayRig) -> None:
    gcs = gcs_of(rig)
    st = wait_type(gcs, "SYS_STATUS", 3.0)
    motors = mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    assert st.onboard_control_sensors_present & motors
    assert st.onboard_control_sensors_health & motors
    assert st.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK
    from hil.protocol.codec import Codec

    bus = open_bus(rig.bus_conn)
    try:  # the node reports FAULT
        bus.send(Codec().encode("NODE_STATUS", 1, state=3, fault=4, cpu_load=0, rx_overflow=0,
                                overruns=0, malformed=0))
        st = gcs.wait(lambda m: m.get_type() == "SYS_STATUS"
                      and not m.onboard_control_sensors_health & motors, 3.0, "unhealthy")
    finally:
        bus.shutdown()
    assert st.onboard_control_sensors_present & motors


def test_ftp_server_read_eof_reset_and_eviction() -> None:
    from gateway.ftp import ERR_EOF, OP_READ, OP_RESET, FtpServer

    content = bytes(range(256)) * 2  # 512 bytes: 239 + 239 + 34
    srv = FtpServer(lambda path: content if path == "f" else None, max_sessions=2)

    def req(seq: int, op: int, session: int = 0, size: int = 0, offset: int = 0,
            data: bytes = b"") -> list[tuple[tuple[int, ...], bytes]]:
        """(seq, session, opcode, size, req_opcode, burst_complete, pad, offset), data."""
        payload = struct.pack("<HBBBBBBI", seq, session, op, size, 0, 0, 0, offset) + data
        out = []
        for r in srv.handle(payload.ljust(251, b"\0")):
            assert len(r) == 251
            out.append((struct.unpack("<HBBBBBBI", r[:12]), r[12:12 + r[4]]))
        return out

    ((hdr, body),) = req(0, OP_OPEN_RO, session=9, size=1, data=b"f")
    assert hdr[1] == 9 and hdr[2] == OP_ACK and struct.unpack("<I", body)[0] == 512
    data = b""
    for off in (0, 239, 478):
        ((hdr, body),) = req(1, OP_READ, session=9, size=239, offset=off)
        assert hdr[2] == OP_ACK and hdr[7] == off
        data += body
    assert data == content
    ((hdr, body),) = req(2, OP_READ, session=9, size=239, offset=512)
    assert hdr[2] == OP_NAK and body == bytes([ERR_EOF])
    # burst from an offset: complete flag on the last packet, sizes add up
    burst = req(3, OP_BURST_READ, session=9, size=100, offset=12)
    assert sum(len(b) for _h, b in burst) == 500 and burst[-1][0][5] == 1
    assert all(h[5] == 0 for h, _b in burst[:-1])
    # more sessions than allowed: the oldest is evicted, not the server locked
    req(4, OP_OPEN_RO, session=1, size=1, data=b"f")
    req(5, OP_OPEN_RO, session=2, size=1, data=b"f")
    assert srv.evicted == 1 and req(6, OP_READ, session=9, size=10)[0][0][2] == OP_NAK
    assert req(7, OP_RESET)[0][0][2] == OP_ACK and not srv.sessions
    assert req(8, 99)[0][1] == bytes([7])  # unknown opcode
    assert srv.handle(b"\x01") == []  # short payload: ignored


def test_set_param_against_a_vehicle_that_ignores_timesync() -> None:
    """A vehicle that answers PARAM_SET but never TIMESYNC: set_param still returns the value
    it reported (after the sync's timeout), and sync() says it got no answer."""
    port = free_udp_port()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(0.2)
    stop = threading.Event()
    seen: list[str] = []

    def vehicle() -> None:
        enc, parser = encoder(1, 1), mav.MAVLink(None)
        parser.robust_parsing = True
        while not stop.is_set():
            try:
                data, addr = sock.recvfrom(65536)
            except TimeoutError:
                continue
            for m in parser.parse_buffer(data) or []:
                seen.append(m.get_type())
                if m.get_type() == "PARAM_SET":
                    sock.sendto(pack(enc, enc.param_value_encode(
                        m.param_id.encode(), m.param_value, mav.MAV_PARAM_TYPE_REAL32, 1, 0)),
                        addr)

    t = threading.Thread(target=vehicle, daemon=True)
    t.start()
    gcs = GroundStation(f"udpout:127.0.0.1:{port}", patience=0.3)
    try:
        t0 = time.monotonic()
        assert gcs.set_param("X_GAIN", 2.5) == 2.5
        assert 0.3 < time.monotonic() - t0 < 5.0  # waited for the sync (1.5 s × 0.3), then on
        assert not gcs.sync(0.2)
    finally:
        gcs.close()
        stop.set()
        t.join(2.0)
        sock.close()
    assert "PARAM_SET" in seen and "TIMESYNC" in seen
