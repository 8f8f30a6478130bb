"""WakeableBus: a descriptor for python-can buses that have none."""

from __future__ import annotations

import secrets
import select

import can
import pytest

from hil.bus.wakeable import WakeableBus, with_descriptor


def pair() -> tuple[can.BusABC, can.BusABC]:
    ch = f"wake-{secrets.token_hex(4)}"
    return can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)


def test_a_virtual_bus_gets_a_descriptor_that_wakes_select() -> None:
    tx, inner = pair()
    bus = with_descriptor(inner)
    try:
        assert isinstance(bus, WakeableBus)
        assert select.select([bus.fileno()], [], [], 0.1)[0] == []  # nothing yet
        assert bus.recv(0.05) is None
        for i in range(50):
            tx.send(can.Message(arbitration_id=0x100 + i, is_extended_id=False, data=b"x"))
        assert select.select([bus.fileno()], [], [], 5.0)[0] == [bus.fileno()]
        got = [bus.recv(2.0) for _ in range(50)]
        assert [m.arbitration_id for m in got if m is not None] == [0x100 + i for i in range(50)]
        assert bus.recv(0.05) is None
        bus.send(can.Message(arbitration_id=0x7, is_extended_id=False, data=b"y"))
        back = tx.recv(2.0)
        assert back is not None and back.arbitration_id == 0x7
    finally:
        bus.shutdown()
        bus.shutdown()
        tx.shutdown()
    with pytest.raises(can.CanOperationError):
        bus.recv(0)
    with pytest.raises(can.CanOperationError):
        bus.send(can.Message(arbitration_id=1))


def test_filters_reach_the_wrapped_bus() -> None:
    tx, inner = pair()
    bus = WakeableBus(inner)
    try:
        bus.set_filters([{"can_id": 0x200, "can_mask": 0x7FF, "extended": False}])
        tx.send(can.Message(arbitration_id=0x100, is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x200, is_extended_id=False))
        msg = bus.recv(2.0)
        assert msg is not None and msg.arbitration_id == 0x200
        assert bus.recv(0.1) is None
    finally:
        bus.shutdown()
        tx.shutdown()


def test_recv_0_finds_an_accepted_frame_behind_a_rejected_one() -> None:
    """Frames queued before a filter change: ``recv(timeout=0)`` skips the rejected one and
    returns the accepted one behind it (python-can's recv would return None after the first,
    and the drained descriptor would not wake a select for the second)."""
    tx, inner = pair()
    bus = WakeableBus(inner)
    try:
        tx.send(can.Message(arbitration_id=0x100, is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x200, is_extended_id=False))
        assert select.select([bus.fileno()], [], [], 5.0)[0] == [bus.fileno()]
        for _ in range(500):  # both frames in the wrapper's queue
            if len(bus._queue) == 2:
                break
            select.select([], [], [], 0.01)
        assert len(bus._queue) == 2
        bus.set_filters([{"can_id": 0x200, "can_mask": 0x7FF, "extended": False}])
        msg = bus.recv(0)
        assert msg is not None and msg.arbitration_id == 0x200
        assert bus.recv(0) is None
    finally:
        bus.shutdown()
        tx.shutdown()


def test_a_bus_with_a_descriptor_is_left_alone(tmp_path: object) -> None:
    from hil.bus.mesh import MeshChannel

    ch = MeshChannel(runtime_dir=str(tmp_path))
    bus = can.Bus(**ch.bus_kwargs())
    try:
        assert with_descriptor(bus) is bus
    finally:
        bus.shutdown()
        ch.close()


class _Broken(can.BusABC):
    """A bus whose receive fails (a relay that went away)."""

    def __init__(self) -> None:
        super().__init__(channel="broken")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        raise can.CanOperationError("relay gone")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("relay gone")


def test_a_failing_wrapped_bus_is_a_clear_error_not_a_hang() -> None:
    bus = WakeableBus(_Broken())
    try:
        with pytest.raises(can.CanOperationError, match="relay gone"):
            bus.recv(5.0)
    finally:
        bus.shutdown()
