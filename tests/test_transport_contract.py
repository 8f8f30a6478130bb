"""One contract, every bus transport (python-can's back2back style).

Transports: ``virtual`` (in-process), ``remote`` (a python-can-remote relay child process),
``hilbus`` (a hilbus hub child process), ``hilmesh`` (hub-less: no server) and
``socketcan:vcan0`` when ``/sys/class/net/vcan0`` exists.
``HIL_CONTRACT_BUSES=socketcan:vcan0,hilbus`` selects the list explicitly.

Checks: broadcast to all peers, own-echo option, per-sender and global ordering (two senders,
two receivers that must agree), CAN FD, extended IDs, no silent loss under a burst (delivered +
counted drops = sent), idempotent shutdown, and sender/receiver in separate OS processes. No
check depends on timing; timeouts only bound a failure.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import secrets
import struct
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import pytest

from hil.bench.servers import ChildRelay
from hil.bench.stats import sequence_gaps
from hil.bus import open_bus
from hil.bus.loopback import HubProcess, LoopbackBus
from hil.bus.mesh import MeshChannel
from hil.bus.relay import RelayProcess, free_port
from hil.errors import BusError

RECV_TIMEOUT_S = 5.0  # bounds a failing test; no check depends on it
SEQ = struct.Struct("<HI")  # sender tag, sequence number


def _default_buses() -> list[str]:
    buses = ["virtual", "remote", "hilbus", "hilmesh"]
    if Path("/sys/class/net/vcan0").exists():
        buses.append("socketcan:vcan0")
    return buses


BUSES = [b.strip() for b in os.environ.get("HIL_CONTRACT_BUSES", "").split(",") if b.strip()]
BUSES = BUSES or _default_buses()


@dataclass
class Transport:
    """How to open peers on one transport for one test."""

    name: str
    opener: Callable[[bool], can.BusABC]
    conn: str | None  # a connection string another process can open; None = in-process only
    fd: bool = True
    fd_reason: str = ""
    total_order: bool = True
    order_reason: str = ""
    opened: list[can.BusABC] = field(default_factory=list)

    def open(self, receive_own_messages: bool = False) -> can.BusABC:
        bus = self.opener(receive_own_messages)
        self.opened.append(bus)
        return bus

    def close_all(self) -> None:
        for bus in self.opened:
            bus.shutdown()
        self.opened.clear()


@pytest.fixture(scope="module", params=BUSES)
def server(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[
    tuple[str, Any]
]:
    """The transport's shared server (relay, hub) for the module, or None."""
    name: str = request.param
    if name == "remote":
        if importlib.util.find_spec("hil.cli") is not None:
            relay: Any = RelayProcess().start()
        else:
            relay = ChildRelay(free_port())
        try:
            yield name, relay
        finally:
            relay.close()
    elif name == "hilbus":
        hub = HubProcess(runtime_dir=tmp_path_factory.mktemp("hilrt")).start()
        try:
            yield name, hub
        finally:
            hub.close()
    elif name == "hilmesh":
        mesh = MeshChannel(runtime_dir=tmp_path_factory.mktemp("hilmesh"))
        try:
            yield name, mesh
        finally:
            mesh.close()
    elif name.startswith("socketcan:"):
        iface = name.split(":", 1)[1]
        if not Path(f"/sys/class/net/{iface}").exists():
            pytest.skip(f"no {iface} on this host")
        yield name, iface
    elif name == "virtual":
        yield name, None
    else:
        pytest.fail(f"unknown transport {name!r} in HIL_CONTRACT_BUSES")


@pytest.fixture
def transport(server: tuple[str, Any]) -> Iterator[Transport]:
    name, srv = server
    if name == "virtual":
        channel = f"contract-{secrets.token_hex(4)}"
        t = Transport(
            name,
            lambda own: can.Bus(interface="virtual", channel=channel, receive_own_messages=own),
            None,
            total_order=False,
            order_reason=_NO_TOTAL_ORDER,
        )
    elif name == "remote":
        conn: str = srv.conn
        t = Transport(
            name, lambda own: open_bus(conn, receive_own_messages=own), conn,
            total_order=False, order_reason=f"relay on a virtual bus: {_NO_TOTAL_ORDER}",
        )
    elif name == "hilbus":
        hub: HubProcess = srv
        conn = f"{hub.conn}?runtime_dir={hub.runtime_dir}"
        t = Transport(name, lambda own: open_bus(conn, receive_own_messages=own), conn)
    elif name == "hilmesh":
        conn = srv.conn
        t = Transport(name, lambda own: open_bus(conn, receive_own_messages=own), conn)
    else:
        conn = f"socketcan:{srv}?fd=true"
        t = Transport(name, lambda own: open_bus(conn, receive_own_messages=own), conn,
                      total_order=not str(srv).startswith("vcan"),
                      order_reason="vcan delivers each frame in the sending CPU's context: "
                                   "senders on two CPUs reach receivers in different orders")
    try:
        yield t
    finally:
        t.close_all()


# python-can's VirtualBus.send puts a copy in each receiver's queue in a loop without a lock
# (can/interfaces/virtual.py), so two concurrent senders can reach two receivers in different
# orders; the python-can-remote relay serves every client from a thread on such a virtual bus.
_NO_TOTAL_ORDER = (
    "no total order: python-can's VirtualBus delivers to each receiver queue without a lock, "
    "so concurrent senders interleave differently per receiver"
)


def frame(tag: int, seq: int, *, arb: int = 0x100) -> can.Message:
    return can.Message(arbitration_id=arb, is_extended_id=False, data=SEQ.pack(tag, seq))


def drain(bus: can.BusABC, *, expect: int | None = None, idle_s: float = 1.0) -> list[can.Message]:
    """Receive until ``expect`` frames arrived, or until the bus is idle for ``idle_s``."""
    out: list[can.Message] = []
    while expect is None or len(out) < expect:
        msg = bus.recv(RECV_TIMEOUT_S if expect is not None else idle_s)
        if msg is None:
            break
        out.append(msg)
    return out


def tags_seqs(msgs: list[can.Message]) -> list[tuple[int, int]]:
    return [SEQ.unpack(bytes(m.data)) for m in msgs if len(m.data) == SEQ.size]


SENDER_SCRIPT = r"""
import struct, sys
from hil.bus import open_bus
conn, tag, n, barrier = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
import can
bus = open_bus(conn)
print("ready", flush=True)
sys.stdin.readline()  # the test releases every sender at once
for i in range(n):
    bus.send(can.Message(arbitration_id=0x100 + tag, is_extended_id=False,
                         data=struct.pack("<HI", tag, i)))
bus.shutdown()
"""


@contextlib.contextmanager
def sender_processes(conn: str, tags: list[int], n: int) -> Iterator[Callable[[], None]]:
    """Sender child processes, each with its own bus; call the yielded function to start them."""
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", SENDER_SCRIPT, conn, str(tag), str(n), "-"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        )
        for tag in tags
    ]
    try:
        for p in procs:
            assert p.stdout is not None
            assert p.stdout.readline().strip() == b"ready"

        def go() -> None:
            for p in procs:
                assert p.stdin is not None
                p.stdin.write(b"go\n")
                p.stdin.flush()

        yield go
        for p in procs:
            assert p.wait(60) == 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()


class TestTransportContract:
    """The behaviour every transport must share."""

    def test_broadcast_to_all_peers_without_own_echo(self, transport: Transport) -> None:
        a, b, c = transport.open(), transport.open(), transport.open()
        a.send(frame(1, 7))
        for peer in (b, c):
            msg = peer.recv(RECV_TIMEOUT_S)
            assert msg is not None
            assert tags_seqs([msg]) == [(1, 7)]
        assert a.recv(0.2) is None  # no own echo unless asked

    def test_own_echo_option(self, transport: Transport) -> None:
        a = transport.open(receive_own_messages=True)
        b = transport.open()
        a.send(frame(2, 1))
        own = a.recv(RECV_TIMEOUT_S)
        assert own is not None and tags_seqs([own]) == [(2, 1)]
        got = b.recv(RECV_TIMEOUT_S)
        assert got is not None and tags_seqs([got]) == [(2, 1)]

    def test_per_sender_order(self, transport: Transport) -> None:
        a, b = transport.open(), transport.open()
        n = 300
        for i in range(n):
            a.send(frame(3, i))
        got = tags_seqs(drain(b, expect=n))
        assert got == [(3, i) for i in range(n)]

    def _interleaved(self, transport: Transport) -> tuple[list[tuple[int, int]], ...]:
        """Two senders (other processes when possible) × 400 frames, seen by two receivers."""
        r1, r2 = transport.open(), transport.open()
        n = 400
        if transport.conn is not None:  # senders in two other OS processes
            with sender_processes(transport.conn, [10, 11], n) as go:
                go()
                got1 = tags_seqs(drain(r1, expect=2 * n))
                got2 = tags_seqs(drain(r2, expect=2 * n))
        else:  # in-process transport: two sender threads
            s1, s2 = transport.open(), transport.open()
            start = threading.Barrier(2)

            def burst(bus: can.BusABC, tag: int) -> None:
                start.wait()
                for i in range(n):
                    bus.send(frame(tag, i))

            threads = [threading.Thread(target=burst, args=(s, t)) for s, t in ((s1, 10), (s2, 11))]
            for th in threads:
                th.start()
            for th in threads:
                th.join()
            got1 = tags_seqs(drain(r1, expect=2 * n))
            got2 = tags_seqs(drain(r2, expect=2 * n))
        return got1, got2

    def test_interleaved_senders_keep_per_sender_order(self, transport: Transport) -> None:
        for got in self._interleaved(transport):
            assert len(got) == 800
            for tag in (10, 11):
                assert [s for t, s in got if t == tag] == list(range(400))

    def test_global_order_identical_at_two_receivers(self, transport: Transport) -> None:
        if not transport.total_order:
            pytest.skip(f"{transport.name}: {transport.order_reason}")
        got1, got2 = self._interleaved(transport)
        assert len(got1) == 800
        assert got1 == got2  # one total order, as bus arbitration gives

    def test_can_fd_64_bytes(self, transport: Transport) -> None:
        if not transport.fd:
            pytest.skip(f"{transport.name}: {transport.fd_reason}")
        a, b = transport.open(), transport.open()
        payload = bytes(range(64))
        a.send(can.Message(arbitration_id=0x123, is_extended_id=False, is_fd=True,
                           bitrate_switch=True, data=payload))
        msg = b.recv(RECV_TIMEOUT_S)
        assert msg is not None
        assert msg.is_fd and msg.bitrate_switch
        assert bytes(msg.data) == payload and msg.dlc == 64

    def test_extended_and_standard_ids(self, transport: Transport) -> None:
        a, b = transport.open(), transport.open()
        a.send(can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, data=b"\x01"))
        a.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"\x02"))
        got = drain(b, expect=2)
        assert [(m.arbitration_id, m.is_extended_id) for m in got] == [
            (0x1FFFFFFF, True), (0x7FF, False)
        ]

    def test_no_silent_loss_under_burst(self, transport: Transport) -> None:
        a, b = transport.open(), transport.open()
        n = 3000
        for i in range(n):  # the receiver does not read during the burst: worst case
            a.send(frame(4, i))
        got = tags_seqs(drain(b, idle_s=1.5))
        gaps = sequence_gaps([s for _, s in got], expected_first=0, expected_last=n - 1)
        dropped = int(getattr(b, "dropped", 0))
        assert gaps.duplicates == 0 and gaps.reordered == 0
        assert gaps.received + dropped == n, f"{gaps.missing} frames lost, {dropped} counted"

    def test_cross_process_sender(self, transport: Transport) -> None:
        if transport.conn is None:
            pytest.skip(f"{transport.name} is in-process only")
        rx = transport.open()
        n = 200
        with sender_processes(transport.conn, [20], n) as go:
            go()
            got = tags_seqs(drain(rx, expect=n))
        assert got == [(20, i) for i in range(n)]

    def test_shutdown_idempotent(self, transport: Transport) -> None:
        bus = transport.open()
        bus.shutdown()
        bus.shutdown()


# ----------------------------------------------------------------- hilbus-specific behaviour


@pytest.fixture
def runtime_dir(tmp_path: Path) -> Path:
    return tmp_path


def test_hilbus_without_hub_is_a_clear_error(runtime_dir: Path) -> None:
    with pytest.raises(can.CanInitializationError, match="no hilbus hub"):
        can.Bus(interface="hilbus", channel="absent", runtime_dir=str(runtime_dir))
    with pytest.raises(BusError, match="no hilbus hub"):
        open_bus(f"hilbus:absent?runtime_dir={runtime_dir}")


def test_hilbus_bad_channel_name(runtime_dir: Path) -> None:
    with pytest.raises(can.CanInitializationError):
        LoopbackBus("../etc", runtime_dir=runtime_dir)


def test_hilbus_overload_is_counted(runtime_dir: Path) -> None:
    """A receiver that does not read loses frames beyond its queue, and counts each one."""
    with HubProcess(runtime_dir=runtime_dir, queue_frames=16) as hub:
        tx = can.Bus(**hub.bus_kwargs())
        rx = can.Bus(**hub.bus_kwargs())
        try:
            n = 2000
            for i in range(n):
                tx.send(frame(5, i))
            got = tags_seqs(drain(rx, idle_s=1.5))
            assert isinstance(rx, LoopbackBus)
            assert rx.dropped > 0
            assert len(got) + rx.dropped == n
            seqs = [s for _, s in got]
            assert seqs == sorted(seqs)  # survivors keep their order
        finally:
            tx.shutdown()
            rx.shutdown()


def test_hilbus_second_hub_refused_and_close_idempotent(runtime_dir: Path) -> None:
    hub = HubProcess("dup", runtime_dir=runtime_dir).start()
    try:
        with pytest.raises(BusError):
            HubProcess("dup", runtime_dir=runtime_dir).start()
        bus = can.Bus(**hub.bus_kwargs())
        bus.shutdown()
    finally:
        hub.close()
        hub.close()
    assert hub.pid is None


def test_hilbus_gone_hub_fails_send(runtime_dir: Path) -> None:
    hub = HubProcess(runtime_dir=runtime_dir).start()
    bus = can.Bus(**hub.bus_kwargs())
    try:
        hub.close()
        with pytest.raises(can.CanOperationError):
            bus.send(frame(6, 0), timeout=1.0)
    finally:
        bus.shutdown()


def test_hilbus_notifier_uses_fileno(runtime_dir: Path) -> None:
    with HubProcess(runtime_dir=runtime_dir) as hub:
        tx = can.Bus(**hub.bus_kwargs())
        rx = can.Bus(**hub.bus_kwargs())
        reader = can.BufferedReader()
        notifier = can.Notifier(rx, [reader], timeout=0.1)
        try:
            assert rx.fileno() >= 0
            tx.send(frame(7, 1))
            msg = reader.get_message(RECV_TIMEOUT_S)
            assert msg is not None and tags_seqs([msg]) == [(7, 1)]
        finally:
            notifier.stop()
            tx.shutdown()
            rx.shutdown()
