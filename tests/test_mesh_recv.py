"""hilmesh's receive path and per-ID caches, on real buses (FIFOs of a real channel).

The receiving bus applies its own filters to every buffered record (``recv(timeout=0)`` is
None only when no accepted frame is buffered); a sender's per-ID routing follows filter and
membership changes; a received frame carries every attribute of the frame sent.
"""

from __future__ import annotations

import fcntl
import os
import select
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from hil.bus.channel import channel_dir
from hil.bus.connection import batch_sender
from hil.bus.mesh import MeshBus, MeshChannel
from hil.bus.meshreg import open_channel_lock


@pytest.fixture
def channel(tmp_path: Path) -> Iterator[MeshChannel]:
    ch = MeshChannel(runtime_dir=tmp_path)
    yield ch
    ch.close()


def join(channel: MeshChannel, *, fd: bool = True,
         receive_own_messages: bool = False) -> MeshBus:
    return MeshBus(channel.channel, runtime_dir=channel.runtime_dir, fd=fd,
                   receive_own_messages=receive_own_messages)


def std(arb: int, tag: int = 0) -> can.Message:
    return can.Message(arbitration_id=arb, is_extended_id=False, data=bytes([tag]))


def readable(bus: can.BusABC) -> bool:
    return bool(select.select([bus.fileno()], [], [], 0.05)[0])


def test_recv_zero_skips_rejected_records_buffered_with_accepted_ones(
        channel: MeshChannel) -> None:
    tx, rx = join(channel), join(channel)
    try:
        # written before rx's filters were published: every one lands in rx's FIFO
        for i, arb in enumerate((0x100, 0x101, 0x200, 0x102, 0x201, 0x103)):
            tx.send(std(arb, i))
        rx.set_filters([{"can_id": 0x200, "can_mask": 0x7F0, "extended": False}])
        got = []
        while (msg := rx.recv(timeout=0)) is not None:
            got.append((msg.arbitration_id, msg.data[0]))
        assert got == [(0x200, 2), (0x201, 4)]
        # nothing accepted is left behind: the FIFO is empty and a select does not wake...
        assert not readable(rx)
        # ...until the next accepted frame, which recv(0) then returns
        tx.send(std(0x202, 9))
        assert readable(rx)
        msg = rx.recv(timeout=0)
        assert msg is not None and (msg.arbitration_id, msg.data[0]) == (0x202, 9)
        assert rx.last_seq == last_seq(channel)
    finally:
        tx.shutdown()
        rx.shutdown()


def last_seq(channel: MeshChannel) -> int:
    """The channel's last global sequence number (what the last frame sent got)."""
    probe = join(channel)  # a joining bus reads it from the registry
    try:
        return probe.last_seq
    finally:
        probe.shutdown()


def test_recv_with_timeout_waits_past_rejected_records(channel: MeshChannel) -> None:
    tx, rx = join(channel), join(channel)
    try:
        tx.send(std(0x100))
        rx.set_filters([{"can_id": 0x200, "can_mask": 0x7FF}])
        t0 = time.monotonic()
        assert rx.recv(timeout=0.2) is None  # only a rejected frame came: the full wait
        assert time.monotonic() - t0 >= 0.19
        tx.send(std(0x200, 7))
        msg = rx.recv(timeout=5.0)
        assert msg is not None and msg.arbitration_id == 0x200 and msg.data[0] == 7
    finally:
        tx.shutdown()
        rx.shutdown()


def test_fd_frames_skipped_on_a_classic_bus_within_the_call(channel: MeshChannel) -> None:
    tx = join(channel)
    rx = join(channel, fd=False)
    try:
        tx.send(can.Message(arbitration_id=0x100, is_extended_id=False, is_fd=True,
                            data=bytes(64)))
        tx.send(std(0x101, 3))
        msg = rx.recv(timeout=0)
        assert msg is not None and msg.arbitration_id == 0x101 and not msg.is_fd
        assert rx.recv(timeout=0) is None
    finally:
        tx.shutdown()
        rx.shutdown()


def test_routing_follows_filter_changes_and_new_members(channel: MeshChannel) -> None:
    tx, rx = join(channel), join(channel)
    late: MeshBus | None = None
    try:
        tx.send(std(0x100))  # routes 0x100 to rx (no filters yet)
        assert rx.recv(timeout=1.0) is not None
        rx.set_filters([{"can_id": 0x200, "can_mask": 0x7FF}])
        tx.send(std(0x100))  # the route was recomputed: rx is not written, not woken
        assert not readable(rx)
        tx.send(std(0x200))
        assert readable(rx)
        assert rx.recv(timeout=0) is not None
        rx.set_filters(None)  # everything again
        late = join(channel)  # joins after the route was cached
        tx.send(std(0x100, 5))
        for peer in (rx, late):
            msg = peer.recv(timeout=1.0)
            assert msg is not None and (msg.arbitration_id, msg.data[0]) == (0x100, 5)
    finally:
        for bus in (tx, rx, late):
            if bus is not None:
                bus.shutdown()


def test_received_frames_carry_every_attribute(channel: MeshChannel) -> None:
    tx = join(channel, receive_own_messages=True)
    rx = join(channel)
    frames = [
        can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02"),
        can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=bytes(8)),
        can.Message(arbitration_id=0x7FF, is_extended_id=False, is_remote_frame=True, dlc=6),
        can.Message(arbitration_id=0x55, is_extended_id=False, is_fd=True,
                    bitrate_switch=True, error_state_indicator=True, data=bytes(range(48))),
        can.Message(arbitration_id=0x0, is_extended_id=False, is_error_frame=True,
                    data=b"\x04"),
        can.Message(arbitration_id=0x10, is_extended_id=False, data=b""),
    ]
    try:
        for f in frames:
            tx.send(f)
        for bus, is_rx in ((rx, True), (tx, False)):
            for f in frames:
                msg = bus.recv(timeout=1.0)
                assert msg is not None
                assert type(msg.data) is bytearray
                assert (msg.channel, msg.is_rx) == (channel.channel, is_rx)
                assert msg.equals(f, timestamp_delta=None, check_channel=False,
                                  check_direction=False), (msg, f)
                assert msg.timestamp == pytest.approx(time.monotonic(), abs=5.0)
    finally:
        tx.shutdown()
        rx.shutdown()


def test_settle_waits_for_a_send_in_progress(channel: MeshChannel) -> None:
    """A member that received a frame can wait until its sender has written it to every
    member (the channel lock a send holds): another process mid-send keeps settle() waiting."""
    a, b = join(channel), join(channel)
    try:
        a.send(std(0x10, 1))
        assert b.recv(1.0) is not None
        b.settle()  # nobody sending: returns at once
        sender = open_channel_lock(channel_dir(channel.channel, channel.runtime_dir,
                                               kind="hilmesh"))  # a send, held
        done = threading.Event()

        def settle() -> None:
            b.settle()
            done.set()

        t = threading.Thread(target=settle, daemon=True)
        t.start()
        assert not done.wait(0.3)
        fcntl.flock(sender, fcntl.LOCK_UN)
        os.close(sender)
        assert done.wait(5.0)
        b.shutdown()
        with pytest.raises(can.CanOperationError):
            b.settle()
    finally:
        a.shutdown()
        b.shutdown()


def test_send_many_is_sends_in_order_routed_per_frame(channel: MeshChannel) -> None:
    """send_many: each frame its own record, in order, each member getting the frames its
    filters take; more frames than one write holds; an invalid frame: none sent."""
    tx, a, b = join(channel), join(channel), join(channel, fd=False)
    try:
        b.set_filters([{"can_id": 0x200, "can_mask": 0x700}])
        frames = [std(0x100 + 0x100 * (k % 2), k) for k in range(120)]  # > one write
        tx.send(std(0x300, 200))
        tx.send_many(frames)
        tx.send(std(0x200, 201))
        got_a = []
        while (m := a.recv(timeout=0.5)) is not None:
            got_a.append((m.arbitration_id, m.data[0]))
        assert got_a == [(0x300, 200), *[(f.arbitration_id, f.data[0]) for f in frames],
                         (0x200, 201)]
        got_b = []
        while (m := b.recv(timeout=0.2)) is not None:
            got_b.append((m.arbitration_id, m.data[0]))
        assert got_b == [(f.arbitration_id, f.data[0]) for f in frames
                         if f.arbitration_id == 0x200] + [(0x200, 201)]
        fd = can.Message(arbitration_id=0x200, is_extended_id=False, is_fd=True,
                         data=bytes(12))
        with pytest.raises(can.CanOperationError):
            b.send_many([std(0x200, 1), fd])  # b is a classic bus: an FD frame is refused
        assert a.recv(timeout=0.2) is None  # ... and the good one before it was not sent
        assert batch_sender(tx) == tx.send_many
        virtual = can.Bus(interface="virtual", channel="send_many_test")
        try:
            assert batch_sender(virtual) is None
        finally:
            virtual.shutdown()
    finally:
        for bus in (tx, a, b):
            bus.shutdown()
