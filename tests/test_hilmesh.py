"""hilmesh-specific behaviour (the shared contract is in test_transport_contract.py)."""

from __future__ import annotations

import os
import select
import signal
import struct
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from hil.bus import open_bus
from hil.bus.mesh import MAX_MEMBERS, MeshBus, MeshChannel
from hil.errors import BusError

SEQ = struct.Struct("<HI")


@pytest.fixture
def channel(tmp_path: Path) -> Iterator[MeshChannel]:
    ch = MeshChannel(runtime_dir=tmp_path)
    yield ch
    ch.close()


def frame(tag: int, seq: int, *, arb: int = 0x100, fd: bool = False) -> can.Message:
    data = SEQ.pack(tag, seq) + (bytes(58) if fd else b"")
    return can.Message(arbitration_id=arb, is_extended_id=False, is_fd=fd, data=data)


def drain(bus: can.BusABC, idle_s: float = 0.5) -> list[tuple[int, int]]:
    out = []
    while (msg := bus.recv(idle_s)) is not None:
        out.append(SEQ.unpack_from(bytes(msg.data)))
    return out


def test_overload_of_batched_sends_is_counted_per_frame(channel: MeshChannel) -> None:
    """send_many into a FIFO that fills: each write lost whole, its frames counted."""
    tx, rx = can.Bus(**channel.bus_kwargs()), can.Bus(**channel.bus_kwargs())
    try:
        assert isinstance(tx, MeshBus) and isinstance(rx, MeshBus)
        n = 60_000
        for i in range(0, n, 3):
            tx.send_many([frame(1, i), frame(1, i + 1), frame(1, i + 2)])
        assert rx.dropped > 0 and rx.dropped % 3 == 0
        got = drain(rx)
        assert len(got) + rx.dropped == n
        assert [s for _, s in got] == list(range(len(got)))  # whole batches, in order
    finally:
        tx.shutdown()
        rx.shutdown()


def test_overload_is_counted_and_survivors_keep_order(channel: MeshChannel) -> None:
    tx, rx = can.Bus(**channel.bus_kwargs()), can.Bus(**channel.bus_kwargs())
    try:
        n = 60_000  # more than a 1 MiB FIFO holds (32-byte records): the receiver never reads
        for i in range(n):
            tx.send(frame(1, i))
        assert isinstance(rx, MeshBus)
        assert rx.dropped > 0
        got = drain(rx)
        assert len(got) + rx.dropped == n
        seqs = [s for _, s in got]
        assert seqs == sorted(seqs) and seqs[0] == 0  # the oldest frames survive, in order
    finally:
        tx.shutdown()
        rx.shutdown()


def test_records_split_across_reads_arrive_whole(channel: MeshChannel) -> None:
    # 88-byte FD records: a 64 KiB read ends inside one of them
    tx, rx = can.Bus(**channel.bus_kwargs()), can.Bus(**channel.bus_kwargs())
    try:
        n = 3000
        for i in range(n):
            tx.send(frame(2, i, fd=True))
        msgs = []
        while (msg := rx.recv(0.5)) is not None:
            msgs.append(msg)
        assert [SEQ.unpack_from(bytes(m.data))[1] for m in msgs] == list(range(n))
        assert all(m.is_fd and len(m.data) == 64 and bytes(m.data)[6:] == bytes(58)
                   for m in msgs)
    finally:
        tx.shutdown()
        rx.shutdown()


def test_filters_published_so_the_receiver_is_not_woken(channel: MeshChannel) -> None:
    tx = can.Bus(**channel.bus_kwargs())
    rx = can.Bus(**channel.bus_kwargs(),
                 can_filters=[{"can_id": 0x200, "can_mask": 0x7FF, "extended": False}])
    try:
        for i in range(50):
            tx.send(frame(3, i, arb=0x100))
        readable, _, _ = select.select([rx.fileno()], [], [], 0.2)
        assert readable == []  # nothing was written to its FIFO at all
        tx.send(frame(3, 99, arb=0x200))
        assert drain(rx, 0.5) == [(3, 99)]
    finally:
        tx.shutdown()
        rx.shutdown()


MEMBER = r"""
import sys, time
from hil.bus import open_bus
bus = open_bus(sys.argv[1])
print("joined", flush=True)
time.sleep(60)
"""


def test_a_killed_member_is_reaped_by_the_next_sender(channel: MeshChannel) -> None:
    child = subprocess.Popen([sys.executable, "-c", MEMBER, channel.conn],
                             stdout=subprocess.PIPE)
    tx = can.Bus(**channel.bus_kwargs())
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == b"joined"
        assert child.pid in {pid for _, pid in channel.members()}
        tx.send(frame(4, 0))  # reaches the child
        os.kill(child.pid, signal.SIGKILL)
        child.wait(10)
        tx.send(frame(4, 1))  # EPIPE: the dead member is removed, the send succeeds
        assert child.pid not in {pid for _, pid in channel.members()}
        assert [pid for _, pid in channel.members()] == [os.getpid()]
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        tx.shutdown()


def test_channel_full_is_a_clear_error(channel: MeshChannel) -> None:
    buses = [can.Bus(**channel.bus_kwargs()) for _ in range(MAX_MEMBERS)]
    try:
        with pytest.raises(can.CanInitializationError, match="full"):
            can.Bus(**channel.bus_kwargs())
        buses.pop().shutdown()
        buses.append(can.Bus(**channel.bus_kwargs()))  # a freed slot is reused
    finally:
        for b in buses:
            b.shutdown()


def test_threads_sharing_a_bus_keep_their_order(channel: MeshChannel) -> None:
    tx, rx = can.Bus(**channel.bus_kwargs()), can.Bus(**channel.bus_kwargs())
    try:
        def burst(tag: int) -> None:
            for i in range(500):
                tx.send(frame(tag, i))

        threads = [threading.Thread(target=burst, args=(t,)) for t in (5, 6)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        got = drain(rx)
        assert len(got) == 1000
        for tag in (5, 6):
            assert [s for t, s in got if t == tag] == list(range(500))
    finally:
        tx.shutdown()
        rx.shutdown()


def test_notifier_uses_fileno(channel: MeshChannel) -> None:
    tx, rx = can.Bus(**channel.bus_kwargs()), can.Bus(**channel.bus_kwargs())
    reader = can.BufferedReader()
    notifier = can.Notifier(rx, [reader], timeout=0.1)
    try:
        tx.send(frame(7, 1))
        msg = reader.get_message(5.0)
        assert msg is not None and SEQ.unpack_from(bytes(msg.data)) == (7, 1)
    finally:
        notifier.stop()
        tx.shutdown()
        rx.shutdown()


def test_bad_channel_and_bad_registry_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(can.CanInitializationError):
        MeshBus("../etc", runtime_dir=tmp_path)
    with pytest.raises(BusError, match="registry"):
        ch = MeshChannel("broken", runtime_dir=tmp_path)
        ch.dir.mkdir(parents=True)
        (ch.dir / "registry").write_bytes(b"NOPE" + bytes(20000))
        open_bus(ch.conn)


def test_closed_bus_refuses_and_close_is_idempotent(channel: MeshChannel) -> None:
    bus = can.Bus(**channel.bus_kwargs())
    bus.shutdown()
    bus.shutdown()
    with pytest.raises(can.CanOperationError):
        bus.send(frame(8, 0))
    with pytest.raises(can.CanOperationError):
        bus.recv(0)


def test_channel_files_removed_only_when_empty(tmp_path: Path) -> None:
    ch = MeshChannel(runtime_dir=tmp_path)
    bus = can.Bus(**ch.bus_kwargs())
    ch.close()
    assert ch.dir.is_dir()  # a live member keeps it
    bus.shutdown()
    ch.close()
    ch.close()
    assert not ch.dir.exists()


def test_invalid_frames_are_refused_and_nothing_is_sent(channel: MeshChannel) -> None:
    classic = MeshBus(channel.channel, runtime_dir=channel.runtime_dir, fd=False)
    rx = can.Bus(**channel.bus_kwargs())
    try:
        with pytest.raises(can.CanOperationError, match="fd=False"):
            classic.send(can.Message(arbitration_id=0x10, is_fd=True, data=bytes(12)))
        nine = can.Message(arbitration_id=0x10, data=bytes(8), check=False)
        nine.data = bytearray(9)  # a classic frame with 9 bytes
        with pytest.raises(can.CanOperationError, match="9 data bytes"):
            classic.send(nine)
        assert rx.recv(0.2) is None  # neither reached the bus
        classic.send(frame(9, 1))
        assert drain(rx) == [(9, 1)]
    finally:
        classic.shutdown()
        rx.shutdown()
