"""The gateway's links: bad input, floods, MAVLink 2 signing, routing between endpoints, loops
between two gateways, link statistics and the .tlog (read by pymavlink's mavlogdump)."""

from __future__ import annotations

import contextlib
import random
import shutil
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mav

from gateway.signing import SigningConfig, key_from_passphrase, signing_timestamp_now
from gateway.testing import GatewayRig, encoder, free_udp_port, pack
from hil.protocol.mavlink import connect

KEY = key_from_passphrase("hilgate test key")


@pytest.fixture
def rig() -> Iterator[GatewayRig]:
    with GatewayRig() as r:
        r.ground_station().wait_ready(10.0)
        yield r


@pytest.fixture
def sock() -> Iterator[socket.socket]:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        yield s
    finally:
        s.close()


def link_stats(rig: GatewayRig, i: int = 0) -> Any:
    return rig.gw.mav.router.links[i].stats


def settle(pred: Any, timeout_s: float = 3.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred() and time.monotonic() < deadline:
        time.sleep(0.01)


def still_serving(rig: GatewayRig, within_s: float = 5.0) -> float:
    """Read a parameter (over CAN, too), retrying as a ground station does: a UDP request
    can be lost in a full socket buffer. Returns the seconds it took."""
    t0 = time.monotonic()
    while True:
        try:
            assert rig._stations[0].read_param("N1_KP", 0.5) == pytest.approx(10.0)
            return time.monotonic() - t0
        except TimeoutError:
            if time.monotonic() - t0 > within_s:
                raise


# --- bad input ------------------------------------------------------------------------------
def test_random_bytes_are_counted_and_dropped(rig: GatewayRig, sock: socket.socket) -> None:
    rng = random.Random(6)
    before = rig.gw.mav.dropped_packets
    for _ in range(200):
        blob = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
        sock.sendto(blob, ("127.0.0.1", rig.port))
    settle(lambda: rig.gw.mav.dropped_packets - before >= 150)
    assert rig.gw.mav.dropped_packets - before >= 150
    still_serving(rig)


def test_truncated_packet_does_not_swallow_the_next(rig: GatewayRig, sock: socket.socket
                                                    ) -> None:
    enc = encoder()
    good = pack(enc, enc.param_request_read_encode(1, 1, b"N1_KI", -1))
    sock.sendto(good[:-5], ("127.0.0.1", rig.port))
    sock.sendto(good, ("127.0.0.1", rig.port))
    gcs = rig._stations[0]
    # the answer goes to the socket that asked: read it there
    sock.settimeout(3.0)
    parser = mav.MAVLink(None)
    got = None
    deadline = time.monotonic() + 3.0
    while got is None and time.monotonic() < deadline:
        for m in parser.parse_buffer(sock.recv(4096)) or []:
            if m.get_type() == "PARAM_VALUE" and m.param_id == "N1_KI":
                got = m
    assert got is not None and got.param_value == pytest.approx(148 / 1024)
    assert link_stats(rig).truncated == 1
    assert gcs is not None


def test_crc_broken_packet_is_counted_as_crc_error(rig: GatewayRig, sock: socket.socket
                                                    ) -> None:
    enc = encoder()
    good = pack(enc, enc.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                             1, 0, 0, 0, 0, 0, 0))
    bad = good[:-2] + bytes([good[-2] ^ 0x55, good[-1]])
    sock.sendto(bad, ("127.0.0.1", rig.port))
    settle(lambda: link_stats(rig).crc_errors == 1)
    assert link_stats(rig).crc_errors == 1
    assert rig.gw.mav.commands_executed == 0  # never acted on
    assert rig.runner.node.state != 2
    still_serving(rig)


def test_unknown_message_id_is_counted_not_handled(rig: GatewayRig, sock: socket.socket
                                                    ) -> None:
    payload = b"\x01\x02\x03\x04"
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 255, 190, 0xBCDE, 0x0A)
    sock.sendto(hdr + payload + b"\x00\x00", ("127.0.0.1", rig.port))
    settle(lambda: link_stats(rig).unknown_ids == 1)
    assert link_stats(rig).unknown_ids == 1
    still_serving(rig)


def test_oversize_fields_and_payloads(rig: GatewayRig, sock: socket.socket) -> None:
    gcs = rig._stations[0]
    # a full 16-character unknown name (no NUL): answered with PARAM_ERROR naming it whole
    gcs.conn.mav.param_request_read_send(1, 1, b"N1_XXXXXXXXXXXXX", -1)
    e = gcs.wait(lambda m: m.get_type() == "PARAM_ERROR", 3.0, "PARAM_ERROR")
    assert e.param_id == "N1_XXXXXXXXXXXXX"
    # a payload longer than the message (extension bytes we don't know): decoded, served
    body = struct.pack("<hBB16s", -1, 1, 1, b"N1_KP") + b"\xAA" * 40
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(body), 0, 0, 9, 255, 190,
                      mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ, 0)
    crc = mav.x25crc(hdr[1:] + body)
    crc.accumulate(bytes([mav.MAVLink_param_request_read_message.crc_extra]))
    sock.sendto(hdr + body + struct.pack("<H", crc.crc), ("127.0.0.1", rig.port))
    sock.settimeout(3.0)
    parser = mav.MAVLink(None)
    got = None
    deadline = time.monotonic() + 3.0
    while got is None and time.monotonic() < deadline:
        for m in parser.parse_buffer(sock.recv(4096)) or []:
            if m.get_type() == "PARAM_VALUE" and m.param_id == "N1_KP":
                got = m
    assert got is not None
    # a length byte claiming more than the datagram holds: truncated, counted
    before = link_stats(rig).truncated
    sock.sendto(hdr[:1] + b"\xff" + hdr[2:] + body[:10], ("127.0.0.1", rig.port))
    settle(lambda: link_stats(rig).truncated == before + 1)
    assert link_stats(rig).truncated == before + 1
    still_serving(rig)


def test_flood_is_bounded_and_the_daemon_keeps_serving(rig: GatewayRig, sock: socket.socket
                                                        ) -> None:
    enc = encoder(system=77)
    hb = pack(enc, enc.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0))
    junk = bytes(range(256))
    # a bound the flood surely exceeds within one pass: at the default 256 a gateway that kept
    # pace with the sender (all 20 003 datagrams read, none deferred) failed this test once
    rig.gw.mav.router.max_per_poll = 16
    t0 = time.monotonic()
    for i in range(20_000):
        sock.sendto(hb if i % 2 else junk, ("127.0.0.1", rig.port))
    flood_s = time.monotonic() - t0
    assert still_serving(rig) < 5.0
    st = link_stats(rig)
    # the kernel drops what overflows the socket buffer; what got in was counted, and each
    # loop pass stopped at max_per_poll packets so the CAN side kept its turn
    assert st.packets_rx > 200 and st.bad_data > 100
    assert st.flood_deferred >= 1
    assert flood_s < 30


def test_param_list_flood_is_not_amplified(rig: GatewayRig, sock: socket.socket) -> None:
    enc = encoder()
    req = pack(enc, enc.param_request_list_encode(1, 1))
    for _ in range(300):
        sock.sendto(req, ("127.0.0.1", rig.port))
    sock.settimeout(0.1)
    parser = mav.MAVLink(None)
    n = 0
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        try:
            data = sock.recv(65536)
        except TimeoutError:
            continue
        for m in parser.parse_buffer(data) or []:
            n += m.get_type() == "PARAM_VALUE"
    assert 10 <= n < 300 * 10 // 4  # each request restarts the list, no 3000 replies
    still_serving(rig)


# --- signing --------------------------------------------------------------------------------
@pytest.fixture
def signed() -> Iterator[GatewayRig]:
    with GatewayRig(signing=SigningConfig(KEY)) as r:
        gcs = r.ground_station()
        gcs.conn.setup_signing(KEY, sign_outgoing=True)
        gcs.wait_ready(10.0)
        yield r


def arm_packet(enc: Any, confirmation: int = 0) -> bytes:
    return pack(enc, enc.command_long_encode(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM,
                                             confirmation, 1, 0, 0, 0, 0, 0, 0))


def guard(rig: GatewayRig) -> Any:
    g = rig.gw.mav.router.links[0].guard
    assert g is not None
    return g.stats


def test_signed_commands_are_served(signed: GatewayRig) -> None:
    gcs = signed._stations[0]
    assert gcs.arm(True) == mav.MAV_RESULT_ACCEPTED
    hb = gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, 3.0, "hb")
    assert hb._signed  # the gateway signs what it sends on the link


def test_unsigned_forged_and_replayed_commands_are_refused_and_counted(
        signed: GatewayRig, sock: socket.socket) -> None:
    addr = ("127.0.0.1", signed.port)
    sock.sendto(arm_packet(encoder()), addr)  # unsigned
    sock.sendto(arm_packet(encoder(key=key_from_passphrase("wrong"))), addr)  # forged
    genuine = arm_packet(encoder(system=254, key=KEY))
    sock.sendto(genuine, addr)  # executed once
    sock.sendto(genuine, addr)  # replayed
    settle(lambda: guard(signed).rejected >= 3)
    st = guard(signed)
    assert (st.unsigned_rejected, st.forged, st.replayed) == (1, 1, 1)
    settle(lambda: signed.gw.mav.commands_executed == 1)
    assert signed.gw.mav.commands_executed == 1
    # RADIO_STATUS is allowed unsigned
    enc = encoder(system=51, component=68)
    sock.sendto(pack(enc, enc.radio_status_encode(200, 190, 100, 10, 10, 0, 0)), addr)
    settle(lambda: guard(signed).unsigned_accepted == 1)
    assert guard(signed).unsigned_accepted == 1


def test_forged_future_timestamp_does_not_lock_out_the_sender(signed: GatewayRig,
                                                              sock: socket.socket) -> None:
    addr = ("127.0.0.1", signed.port)
    now = signing_timestamp_now()
    # pymavlink's check_signature would store this timestamp before finding the bad signature
    forged = encoder(system=254, key=key_from_passphrase("attacker"), timestamp=now + 10**9)
    sock.sendto(arm_packet(forged), addr)
    settle(lambda: guard(signed).forged == 1)
    sock.sendto(arm_packet(encoder(system=254, key=KEY, timestamp=now + 100)), addr)
    settle(lambda: signed.gw.mav.commands_executed == 1)
    assert signed.gw.mav.commands_executed == 1 and guard(signed).forged == 1


def test_per_link_signing_leaves_other_links_open() -> None:
    port, p2 = free_udp_port(), free_udp_port()
    rig = GatewayRig(endpoints=[f"udpin:127.0.0.1:{port}", f"udpin:127.0.0.1:{p2}"],
                     signing=SigningConfig(KEY), signed_links=[0])
    with rig:
        open_gcs = rig.ground_station(f"udpout:127.0.0.1:{p2}")
        open_gcs.wait_ready()
        assert open_gcs.arm(True) == mav.MAV_RESULT_ACCEPTED  # unsigned link 1
        signed_side = rig.ground_station(f"udpout:127.0.0.1:{port}")
        with pytest.raises(TimeoutError):
            signed_side.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, timeout_s=0.5, retries=1)
        assert rig.gw.mav.router.links[0].guard is not None
        assert rig.gw.mav.router.links[1].guard is None


def test_a_packet_signed_for_one_link_cannot_be_replayed_on_another(sock: socket.socket
                                                                    ) -> None:
    p0, p1 = free_udp_port(), free_udp_port()
    with GatewayRig(endpoints=[f"udpin:127.0.0.1:{p0}", f"udpin:127.0.0.1:{p1}"],
                    signing=SigningConfig(KEY)) as rig:
        genuine = arm_packet(encoder(system=254, key=KEY))
        sock.sendto(genuine, ("127.0.0.1", p0))
        settle(lambda: rig.gw.mav.commands_executed == 1)
        time.sleep(rig.gw.mav.router.dedupe_window_s + 0.1)  # not caught as a loop
        sock.sendto(genuine, ("127.0.0.1", p1))
        g1 = rig.gw.mav.router.links[1].guard
        assert g1 is not None
        settle(lambda: g1.stats.replayed == 1)
        assert g1.stats.replayed == 1 and rig.gw.mav.commands_executed == 1


def test_keys_from_file_or_passphrase(tmp_path: Path) -> None:
    import hashlib

    from gateway.daemon import signing_config
    from gateway.signing import load_key
    from hil.errors import ConfigError

    # the derivation MAVProxy's "signing setup" and DroneCAN's mavcan use
    assert key_from_passphrase("abc") == hashlib.sha256(b"abc").digest()
    raw, hexf, bad = tmp_path / "k.bin", tmp_path / "k.hex", tmp_path / "bad"
    raw.write_bytes(KEY)
    hexf.write_text(KEY.hex() + "\n")
    bad.write_text("not a key")
    assert load_key(raw) == KEY and load_key(hexf) == KEY
    with pytest.raises(ConfigError):
        load_key(bad)
    with pytest.raises(ConfigError):
        signing_config(raw, "also a passphrase")
    cfg = signing_config(passphrase="hilgate test key", allow_unsigned=[109, 0])
    assert cfg is not None and cfg.key == KEY and cfg.allow_unsigned == {109, 0}
    assert signing_config() is None


# --- routing --------------------------------------------------------------------------------
def test_routing_by_target_between_endpoints() -> None:
    p0, p1 = free_udp_port(), free_udp_port()
    with GatewayRig(endpoints=[f"udpin:127.0.0.1:{p0}", f"udpin:127.0.0.1:{p1}"]) as rig:
        gcs = rig.ground_station(f"udpout:127.0.0.1:{p0}")
        gcs.wait_ready()
        other = connect(f"udpout:127.0.0.1:{p1}", system=2, component=1)  # another vehicle
        try:
            deadline = time.monotonic() + 5
            seen_by_gcs = None
            while seen_by_gcs is None and time.monotonic() < deadline:
                other.mav.heartbeat_send(mav.MAV_TYPE_GROUND_ROVER, mav.MAV_AUTOPILOT_GENERIC,
                                         0, 0, 4)
                with contextlib.suppress(TimeoutError):
                    seen_by_gcs = gcs.wait(lambda m: m.get_type() == "HEARTBEAT"
                                           and m.get_srcSystem() == 2, 0.3, "vehicle 2")
            assert seen_by_gcs is not None  # broadcast forwarded link 1 → link 0
            gcs.conn.mav.command_long_send(2, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0,
                                           0)
            got = other.recv_match(type="COMMAND_LONG", blocking=True, timeout=3)
            assert got is not None and got.target_system == 2
            assert got.get_srcSystem() == 255  # forwarded unchanged
            # and the gateway did not act on a command for system 2
            with pytest.raises(TimeoutError):
                gcs.wait(lambda m: m.get_type() == "COMMAND_ACK", 0.5, "ack")
            assert rig.gw.mav.router.links[0].stats.forwarded_in >= 1
        finally:
            other.close()


def test_tcp_server_endpoint() -> None:
    from hil.bus.relay import free_port

    port = free_port()
    with GatewayRig(endpoints=[f"tcpin:127.0.0.1:{port}"]) as rig:
        gcs = rig.ground_station(f"tcp:127.0.0.1:{port}")
        gcs.wait_ready()
        assert gcs.fetch_params()["N1_SPD_MAX"] == 120


def test_serial_endpoint_on_a_pty() -> None:
    import os

    master, slave = os.openpty()
    try:
        with GatewayRig(endpoints=[f"{os.ttyname(slave)},115200"]) as rig:
            assert not rig.gw.mav.router.links[0].datagram
            enc = encoder()
            parser = mav.MAVLink(None)
            got = None
            deadline = time.monotonic() + 5
            os.set_blocking(master, False)
            next_ask = 0.0
            while got is None and time.monotonic() < deadline:
                if time.monotonic() >= next_ask:  # until the node's parameters are loaded
                    next_ask = time.monotonic() + 0.5
                    os.write(master, pack(enc, enc.param_request_read_encode(
                        1, 1, b"N1_SPD_MAX", -1)))
                try:
                    data = os.read(master, 4096)
                except BlockingIOError:
                    time.sleep(0.01)
                    continue
                for m in parser.parse_buffer(data) or []:
                    if m.get_type() == "PARAM_VALUE" and m.param_id == "N1_SPD_MAX":
                        got = m
            assert got is not None and got.param_value == 120
    finally:
        os.close(master)
        os.close(slave)


def test_no_loop_between_two_gateways() -> None:
    p0, p1, p2 = free_udp_port(), free_udp_port(), free_udp_port()
    a = GatewayRig(endpoints=[f"udpin:127.0.0.1:{p0}", f"udpin:127.0.0.1:{p1}",
                              f"udpin:127.0.0.1:{p2}"], telemetry_hz=1.0)
    b = GatewayRig(endpoints=[f"udpout:127.0.0.1:{p1}", f"udpout:127.0.0.1:{p2}"], system=2,
                   telemetry_hz=1.0)
    with a, b:
        gcs = a.ground_station(f"udpout:127.0.0.1:{p0}")
        gcs.wait_ready()
        gcs.wait(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 2, 5.0,
                 "gateway 2 through gateway 1")

        def rx() -> int:
            return sum(link.stats.packets_rx for link in a.gw.mav.router.links[1:])

        def sent() -> int:
            return a.gw.mav.router.sent + b.gw.mav.router.sent

        r0, s0 = rx(), sent()
        time.sleep(2.0)
        received, originated = rx() - r0, sent() - s0
        loops = sum(link.stats.loops for link in a.gw.mav.router.links)
        loops += sum(link.stats.loops for link in b.gw.mav.router.links)
    assert loops > 0
    # Gateway 1 hears, on its two links to gateway 2, what gateway 2 sends (on both) and its
    # own messages bounced back once each: 2 × what both originate. Without loop breaking
    # every broadcast would circle between the two gateways as fast as they can forward.
    assert originated > 10
    assert received <= 2 * originated + 20


def test_sequence_gaps_are_counted(rig: GatewayRig, sock: socket.socket) -> None:
    enc = encoder(system=42)
    for seq in (0, 1, 5, 6):
        enc.seq = seq
        sock.sendto(pack(enc, enc.heartbeat_encode(6, 8, 0, 0, 4)), ("127.0.0.1", rig.port))
    settle(lambda: link_stats(rig).seq_gaps == 3)
    assert link_stats(rig).seq_gaps == 3
    assert rig.gw.mav.stats()["links"][rig.gw.mav.router.links[0].name]["seq_gaps"] == 3


def test_tlog_is_read_by_mavlogdump(tmp_path: Path) -> None:
    tlog = tmp_path / "gw.tlog"
    with GatewayRig(tlog=tlog) as rig:
        gcs = rig.ground_station()
        gcs.wait_ready()
        assert gcs.arm(True) == mav.MAV_RESULT_ACCEPTED
    tool = shutil.which("mavlogdump.py")
    cmd = [tool] if tool else [sys.executable, "-m", "pymavlink.tools.mavlogdump"]
    out = subprocess.run([*cmd, "--types", "HEARTBEAT,COMMAND_LONG,COMMAND_ACK", str(tlog)],
                         capture_output=True, text=True, timeout=60, check=True).stdout
    assert "COMMAND_ACK" in out and "COMMAND_LONG" in out and "HEARTBEAT" in out
    # timestamps are the 8-byte µs since the epoch: mavlogdump prints today's date
    assert time.strftime("%Y-%m-%d") in out


def test_ground_station_parses_every_packet_of_a_datagram(sock: socket.socket) -> None:
    port = free_udp_port()
    conn = connect(f"udpin:127.0.0.1:{port}", system=255, component=190)
    try:
        enc = encoder(system=9, component=1)
        two = b"".join(pack(enc, enc.heartbeat_encode(6, 8, 0, 0, 4)) for _ in range(2))
        one = pack(enc, enc.heartbeat_encode(6, 8, 0, 0, 4))
        sock.sendto(two, ("127.0.0.1", port))
        sock.sendto(one[:-3], ("127.0.0.1", port))  # truncated: garbage
        sock.sendto(one, ("127.0.0.1", port))
        got: list[int] = []
        deadline = time.monotonic() + 3
        while len(got) < 3 and time.monotonic() < deadline:
            m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.1)
            if m is not None:
                got.append(m.get_seq())
        assert got == [0, 1, 2] and conn.partial_drops == 1
    finally:
        conn.close()


def test_main_gateway_serves_extra_endpoints_and_writes_stats(tmp_path: Path) -> None:
    import json
    import signal as sig

    p0, p1 = free_udp_port(), free_udp_port()
    stats = tmp_path / "stats.json"
    code = ("import sys; from pathlib import Path; from gateway.daemon import main_gateway; "
            f"sys.exit(main_gateway('virtual:main-gw', 'udpin:127.0.0.1:{p0}', "
            f"extra_mavlink=['udpin:127.0.0.1:{p1}'], signing_passphrase='pw', "
            f"signed_links=[1], stats=Path({str(stats)!r}), system=7))")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True,
                            cwd=Path(__file__).resolve().parents[1])
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("gateway:") and "(signed)" in line
        gcs_conn = connect(f"udpout:127.0.0.1:{p0}", system=255, component=190)
        try:
            hb = None
            deadline = time.monotonic() + 5
            while hb is None and time.monotonic() < deadline:
                gcs_conn.mav.heartbeat_send(6, 8, 0, 0, 4)
                hb = gcs_conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            assert hb is not None and hb.get_srcSystem() == 7
        finally:
            gcs_conn.close()
    finally:
        proc.send_signal(sig.SIGTERM)
        proc.wait(10)
    assert proc.returncode == 0
    data = json.loads(stats.read_text())
    links = data["links"]
    assert set(links) == {f"udpin:127.0.0.1:{p0}", f"udpin:127.0.0.1:{p1}"}
    assert links[f"udpin:127.0.0.1:{p0}"]["packets_rx"] >= 1
    assert "sig_forged" in links[f"udpin:127.0.0.1:{p1}"]
