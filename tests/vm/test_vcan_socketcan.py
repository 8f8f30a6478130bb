"""python-can's socketcan interface on vcan0, between separate processes (guest only)."""

from __future__ import annotations

import can
import pytest
from vcan_helpers import VCAN, VCAN_SYS, Peer, big_rcvbuf, vcan_mtu

pytestmark = pytest.mark.vm


def open_bus(
    *, fd: bool = False, filters: list[can.typechecking.CanFilter] | None = None
) -> can.BusABC:
    bus = can.Bus(
        interface="socketcan",
        channel=VCAN,
        receive_own_messages=False,
        fd=fd,
        can_filters=filters,
    )
    big_rcvbuf(bus.socket)  # type: ignore[attr-defined]
    return bus


def test_vcan0_is_up() -> None:
    assert (VCAN_SYS / "operstate").read_text().strip() in {"up", "unknown"}
    assert int((VCAN_SYS / "flags").read_text(), 16) & 0x1  # IFF_UP


def test_round_trip_between_processes(peers: list[Peer]) -> None:
    """Standard and extended IDs, DLC 0..8, each echoed by another process with ID+1."""
    frames = [
        can.Message(arbitration_id=0x10 + i, is_extended_id=False, data=bytes(range(i % 9)))
        for i in range(50)
    ] + [
        can.Message(arbitration_id=0x1ABC_DE00 + i, is_extended_id=True, data=b"\xa5" * 8)
        for i in range(50)
    ]
    peer = Peer("echo", str(len(frames)))
    peers.append(peer)
    with open_bus() as bus:
        peer.go()
        for sent in frames:
            bus.send(sent)
            got = bus.recv(timeout=5.0)
            assert got is not None, f"no echo for {sent}"
            assert got.arbitration_id == sent.arbitration_id + 1
            assert got.is_extended_id == sent.is_extended_id
            assert bytes(got.data) == bytes(sent.data)
            assert got.dlc == len(sent.data)
            assert got.channel == VCAN
    peer.finish()


def test_burst_from_other_process_arrives_complete_and_in_order(peers: list[Peer]) -> None:
    """5000 back-to-back frames from one process reach a receiver with a large SO_RCVBUF intact."""
    count = 5000
    peer = Peer("send", str(count))
    peers.append(peer)
    with open_bus(filters=[{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}]) as bus:
        peer.go()
        seqs: list[int] = []
        while len(seqs) < count:
            msg = bus.recv(timeout=5.0)
            if msg is None:
                break
            seqs.append(int.from_bytes(msg.data, "big"))
    peer.finish()
    assert seqs == list(range(count)), f"received {len(seqs)}/{count}"


def test_can_fd_round_trip(peers: list[Peer]) -> None:
    if vcan_mtu() < 72:
        pytest.skip(f"{VCAN} mtu {vcan_mtu()} < 72: no CAN FD")
    payloads = [bytes(range(n)) for n in (0, 8, 12, 16, 20, 24, 32, 48, 64)]
    peer = Peer("echo", str(len(payloads)), "--fd")
    peers.append(peer)
    with open_bus(fd=True) as bus:
        peer.go()
        for data in payloads:
            sent = can.Message(
                arbitration_id=0x321,
                is_extended_id=False,
                is_fd=True,
                bitrate_switch=True,
                data=data,
            )
            bus.send(sent)
            got = bus.recv(timeout=5.0)
            assert got is not None
            assert got.is_fd and got.bitrate_switch
            assert got.arbitration_id == 0x322
            assert bytes(got.data) == data
    peer.finish()


def test_kernel_filter_drops_other_ids(peers: list[Peer]) -> None:
    """A filter on ID 0x101 (the peer's replies) lets nothing else through."""
    peer = Peer("echo", "3")
    peers.append(peer)
    with open_bus(filters=[{"can_id": 0x101, "can_mask": 0x7FF, "extended": False}]) as bus:
        peer.go()
        for arb in (0x200, 0x300, 0x100):  # replies 0x201, 0x301, 0x101
            bus.send(can.Message(arbitration_id=arb, is_extended_id=False, data=b"\x01"))
        got = bus.recv(timeout=5.0)
        assert got is not None and got.arbitration_id == 0x101
        assert bus.recv(timeout=0.3) is None
    peer.finish()
