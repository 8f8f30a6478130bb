"""The codec's bit plan (its fast path) against cantools itself, on every frame of the DBC."""

from __future__ import annotations

from typing import Any

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.errors import ProtocolError
from hil.protocol.codec import BadFrame, Codec, load_database

CODEC = Codec()
MESSAGES = sorted(m.name for m in load_database().messages)


def _reference_encode(name: str, signals: dict[str, Any]) -> bytes | None:
    """cantools' checked encode, or None when it refuses."""
    try:
        return bytes(load_database().get_message_by_name(name).encode(
            signals, scaling=False, strict=True))
    except (cantools.database.EncodeError, KeyError, ValueError):
        return None


def test_every_shipped_frame_has_a_plan() -> None:
    # the shipped protocol is all little-endian integers: nothing falls back to cantools
    assert set(CODEC._plans) == set(MESSAGES)


@pytest.mark.parametrize("name", MESSAGES)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_plan_encodes_like_cantools(name: str, data: st.DataObject) -> None:
    msg = load_database().get_message_by_name(name)
    signals: dict[str, Any] = {}
    for sig in msg.signals:
        lo, hi = int(sig.minimum), int(sig.maximum)
        # in range mostly, sometimes just outside it
        signals[sig.name] = data.draw(st.integers(lo - 2, hi + 2) | st.integers(lo, hi))
    if data.draw(st.booleans()) and signals:
        if data.draw(st.booleans()):
            signals.pop(next(iter(signals)))  # a missing signal
        else:
            signals["not_a_signal"] = 0  # an extra one
    want = _reference_encode(name, signals)
    node = 1
    if want is None:
        with pytest.raises(ProtocolError):
            CODEC.encode(name, node, **signals)
    else:
        got = CODEC.encode(name, node, **signals)
        assert bytes(got.data) == want
        assert got.arbitration_id == msg.frame_id | node and not got.is_extended_id


@pytest.mark.parametrize("name", MESSAGES)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_plan_decodes_like_cantools(name: str, data: st.DataObject) -> None:
    msg = load_database().get_message_by_name(name)
    payload = data.draw(st.binary(min_size=msg.length, max_size=msg.length))
    frame = CODEC.decode(can.Message(arbitration_id=msg.frame_id | 2, data=payload,
                                     is_extended_id=False))
    ref = msg.decode(payload, decode_choices=False, scaling=False)
    in_range = all(sig.minimum <= ref[sig.name] <= sig.maximum for sig in msg.signals)
    if in_range:
        assert not isinstance(frame, BadFrame)
        assert dict(frame.signals) == ref and frame.node == 2 and frame.name == name
    else:
        assert isinstance(frame, BadFrame) and "out of range" in frame.detail


def test_float_and_bool_values_take_cantools_path() -> None:
    # not ints: cantools decides (it rounds a float), so both paths agree by construction
    a = CODEC.encode("MOTOR_SPEED", 1, seq=2.0, counts=-3, flags=0)  # type: ignore[arg-type]
    b = CODEC.encode("MOTOR_SPEED", 1, seq=2, counts=-3, flags=0)
    assert bytes(a.data) == bytes(b.data)
