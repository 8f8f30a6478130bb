"""The DBC codec: every frame round-trips; bad frames come back as values."""

from __future__ import annotations

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.node import AckResult, NodeCommand
from hil.errors import ProtocolError
from hil.protocol.codec import BadFrame, BadReason, Codec, Frame, load_database

CODEC = Codec()
MESSAGES = load_database().messages


def _signals(msg: object) -> st.SearchStrategy[dict[str, int]]:
    return st.fixed_dictionaries({
        s.name: st.integers(int(s.minimum), int(s.maximum))
        for s in msg.signals  # type: ignore[attr-defined]
    })


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: m.name)
@settings(max_examples=60, deadline=None)
@given(data=st.data(), node=st.integers(0, 15))
def test_round_trip(msg: object, data: st.DataObject, node: int) -> None:
    signals = data.draw(_signals(msg))
    frame = CODEC.encode(msg.name, node, **signals)  # type: ignore[attr-defined]
    assert frame.arbitration_id == msg.frame_id | node  # type: ignore[attr-defined]
    assert not frame.is_extended_id
    out = CODEC.decode(frame)
    assert isinstance(out, Frame)
    assert (out.name, out.node, dict(out.signals)) == (msg.name, node, signals)  # type: ignore[attr-defined]


def test_ids_leave_node_bits_free() -> None:
    assert all(m.frame_id & 0xF == 0 for m in MESSAGES)
    assert len({m.frame_id for m in MESSAGES}) == len(MESSAGES)


@given(data=st.binary(max_size=8), aid=st.integers(0, 0x7FF))
def test_decode_never_raises(data: bytes, aid: int) -> None:
    out = CODEC.decode(can.Message(arbitration_id=aid, data=data, is_extended_id=False))
    assert isinstance(out, Frame | BadFrame)


def test_wrong_dlc_is_bad_frame() -> None:
    out = CODEC.decode(can.Message(arbitration_id=0x101, data=b"\x01\x02", is_extended_id=False))
    assert isinstance(out, BadFrame) and out.reason is BadReason.BAD_DLC
    assert "MOTOR_SPEED" in out.detail


def test_unknown_extended_remote() -> None:
    unknown = CODEC.decode(can.Message(arbitration_id=0x7F1, data=b"", is_extended_id=False))
    assert isinstance(unknown, BadFrame) and unknown.reason is BadReason.UNKNOWN_ID
    ext = CODEC.decode(can.Message(arbitration_id=0x101, data=bytes(5), is_extended_id=True))
    assert isinstance(ext, BadFrame) and ext.reason is BadReason.EXTENDED_ID
    rtr = CODEC.decode(can.Message(arbitration_id=0x101, is_remote_frame=True, dlc=5,
                                   is_extended_id=False))
    assert isinstance(rtr, BadFrame) and rtr.reason is BadReason.REMOTE


def test_out_of_range_signal_on_the_wire_is_bad() -> None:
    # MOTOR_PWM.duty is 0..1023 in the DBC; 0xFFFF on the wire is not a duty
    out = CODEC.decode(can.Message(arbitration_id=0x111, data=b"\x00\x00\xff\xff\x00",
                                   is_extended_id=False))
    assert isinstance(out, BadFrame) and out.reason is BadReason.UNDECODABLE


def test_encode_refuses_out_of_range_and_unknown() -> None:
    with pytest.raises(ProtocolError):
        CODEC.encode("MOTOR_PWM", 1, seq=0, duty=2000, flags=0)
    with pytest.raises(ProtocolError):
        CODEC.encode("NO_SUCH_FRAME", 1)
    with pytest.raises(ProtocolError):
        CODEC.encode("MOTOR_PWM", 16, seq=0, duty=1, flags=0)
    with pytest.raises(ProtocolError):
        CODEC.encode("MOTOR_PWM", 1, seq=0)  # missing signals


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: m.name)
def test_frame_format_must_match_the_dbc(msg: object) -> None:
    """A classic message sent as CAN FD (same length, same bytes), or with a bit-rate switch,
    is refused as a value; the encoder gives the DBC's format."""
    good = CODEC.encode(msg.name, 1, **{s.name: int(s.minimum)  # type: ignore[attr-defined]
                                        for s in msg.signals})  # type: ignore[attr-defined]
    assert good.is_fd == bool(msg.is_fd)  # type: ignore[attr-defined]
    for fd, brs in ((not good.is_fd, False), (good.is_fd, not good.is_fd)):
        bad = can.Message(arbitration_id=good.arbitration_id, data=good.data, is_fd=fd,
                          bitrate_switch=brs, is_extended_id=False)
        f = CODEC.decode(bad)
        assert isinstance(f, BadFrame) and f.reason == BadReason.FRAME_FORMAT, (fd, brs)
    assert isinstance(CODEC.decode(good), Frame)


def test_enum_and_bool_values_take_the_bit_plan_and_decode_as_plain_ints() -> None:
    """Firmware and gateway pass IntEnums (AckResult, NodeCommand) and bools: they encode as
    their integers without cantools (whose first use loads it: ~50 ms in a node's first
    CMD_ACK, measured 2026-12-17 on the 2-vCPU EPYC), and the frame read back holds plain ints."""
    codec = Codec()
    ack = codec.encode("CMD_ACK", 3, command=NodeCommand.ARM, seq=7, result=AckResult.DENIED)
    cmd = codec.encode("NODE_CMD", 3, command=NodeCommand.DISARM, seq=True, arg=0)
    assert codec._db is None  # the bit plan did it all
    assert bytes(ack.data) == bytes(codec.encode("CMD_ACK", 3, command=int(NodeCommand.ARM),
                                                 seq=7, result=int(AckResult.DENIED)).data)
    for msg in (ack, cmd):
        f = codec.decode(msg)
        assert isinstance(f, Frame)
        assert all(type(v) is int for v in f.signals.values()), f.signals
    seq = codec.decode(cmd)
    assert isinstance(seq, Frame) and seq["seq"] == 1
    with pytest.raises(ProtocolError):  # out of range: still cantools' exact refusal
        codec.encode("CMD_ACK", 3, command=NodeCommand.ARM, seq=7, result=1000)
