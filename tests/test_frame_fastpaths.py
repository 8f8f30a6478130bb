"""The per-frame fast paths of the lockstep step against their reference forms.

* :class:`hil.protocol.codec.EncodedMessage`: every slot as ``can.Message(...)`` sets it; its
  decode (the signals it was encoded from) against decoding a plain copy of its bytes, also
  after the message was changed in any field decode reads, after :meth:`drop_view`, and by a
  codec of another database (which must read the bits).
* ``_exact`` (which messages may carry their signals) on hand-made plans; the plain decode
  (its frames built by ``_frame``) against the bit plan written out, on random payloads.
* Bad frames (wrong length, unknown ID, a changed encoded frame) are still counted and dropped
  by the node, the plant and the gateway.
* :class:`hil.rig.buslogger.BusLogger`: the in-process ``take`` (no lock) and the thread
  (one notify per batch) record the same frames and stamps; ``stop_recording_at`` still wakes.
* The motor plant's RK4 with the derivative inlined against the stage-by-stage form, bit for
  bit.
"""

from __future__ import annotations

import math
import random
from pathlib import Path
from typing import Any

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.bus.ordered import OrderedBus
from hil.protocol.codec import (
    BadFrame,
    BadReason,
    Codec,
    EncodedMessage,
    Frame,
    _exact,
    _fast_plan,
    load_database,
)
from hil.rig.buslogger import BusLogger
from rigs.os4.motor import MotorParams, OS4MotorPlant, motor_derivative

CODEC = Codec()
MESSAGES = sorted(load_database().messages, key=lambda m: m.name)
SLOTS = [s for s in can.Message.__slots__ if s != "__weakref__"]


def _plain(msg: can.Message) -> can.Message:
    """The same frame as a plain ``can.Message`` (what a bus process receives): every slot
    copied (the payload as a new bytearray)."""
    out = can.Message()
    for slot in SLOTS:
        setattr(out, slot, getattr(msg, slot))
    out.data = bytearray(msg.data)
    return out


def _same(a: Frame | BadFrame, b: Frame | BadFrame) -> None:
    """Equal, and for frames the signals in the same order (the mcap writer iterates them)."""
    assert type(a) is type(b) and a == b
    if isinstance(a, Frame) and isinstance(b, Frame):
        assert list(a.signals.items()) == list(b.signals.items())
        assert math.copysign(1.0, a.timestamp) == math.copysign(1.0, b.timestamp)


def _signals(msg: Any) -> st.SearchStrategy[dict[str, int]]:
    return st.fixed_dictionaries({s.name: st.integers(int(s.minimum), int(s.maximum))
                                  for s in msg.signals})


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: m.name)
@settings(max_examples=25, deadline=None)
@given(data=st.data(), node=st.integers(0, 15))
def test_encoded_message_is_a_plain_message_and_decodes_like_its_bytes(
        msg: Any, data: st.DataObject, node: int) -> None:
    signals = data.draw(_signals(msg))
    # the caller's order of the keywords need not be the DBC's
    shuffled = dict(data.draw(st.permutations(list(signals.items()))))
    enc = CODEC.encode(msg.name, node, **shuffled)
    ref = can.Message(arbitration_id=msg.frame_id | node,
                      data=bytes(msg.encode(signals, scaling=False, strict=True)),
                      is_extended_id=False, is_fd=bool(msg.is_fd))
    assert type(enc) is EncodedMessage
    for slot in SLOTS:
        assert getattr(enc, slot) == getattr(ref, slot), slot
        assert type(getattr(enc, slot)) is type(getattr(ref, slot)), slot
    want = CODEC.decode(_plain(enc))
    first = CODEC.decode(enc)
    _same(first, want)
    other = Codec()  # another reader in the same process, same database
    _same(other.decode(enc), want)
    assert CODEC.decode(enc) is first  # built once, shared


def _changes(enc: can.Message) -> list[tuple[str, Any]]:
    flipped = bytearray(enc.data)
    if flipped:
        flipped[0] ^= 0x01
    return [("data", flipped), ("data", bytearray(enc.data[:-1])),
            ("data", bytearray(enc.data) + b"\x00"), ("arbitration_id", enc.arbitration_id ^ 1),
            ("arbitration_id", 0x7F1), ("is_extended_id", True), ("is_fd", not enc.is_fd),
            ("is_fd", 1), ("bitrate_switch", True), ("is_remote_frame", True),
            ("is_error_frame", True), ("timestamp", 12.5), ("timestamp", -0.0)]


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: m.name)
def test_a_changed_encoded_message_decodes_from_its_fields(msg: Any) -> None:
    rng = random.Random(msg.frame_id)
    for _ in range(3):
        signals = {s.name: rng.randint(int(s.minimum), int(s.maximum)) for s in msg.signals}
        probe = CODEC.encode(msg.name, 3, **signals)
        for field, value in _changes(probe):
            for decode_first in (False, True):
                enc = CODEC.encode(msg.name, 3, **signals)
                if decode_first:
                    CODEC.decode(enc)  # the frame is built and kept before the change
                setattr(enc, field, value)
                _same(CODEC.decode(enc), CODEC.decode(_plain(enc)))
        enc = CODEC.encode(msg.name, 3, **signals)
        want = CODEC.decode(_plain(enc))
        assert isinstance(enc, EncodedMessage)
        enc.drop_view()
        _same(CODEC.decode(enc), want)


def test_a_codec_of_another_database_reads_the_bits() -> None:
    # ID 0x100 is MOTOR_SPEED in the shipped DBC; here it is another frame
    dbc = ('VERSION ""\n\nBU_: X\n\nBO_ 256 OTHER: 5 X\n'
           ' SG_ a : 0|8@1+ (1,0) [0|255] "" X\n SG_ b : 8|32@1- (1,0) [-100|100] "" X\n')
    db = cantools.database.load_string(dbc, database_format="dbc")
    assert isinstance(db, cantools.database.can.Database)
    other = Codec(db)
    enc = CODEC.encode("MOTOR_SPEED", 1, seq=7, counts=-3, flags=0)
    CODEC.decode(enc)
    got = other.decode(enc)
    assert got == other.decode(_plain(enc))
    assert isinstance(got, BadFrame) and got.reason is BadReason.UNDECODABLE  # b = -196608
    back = other.encode("OTHER", 1, a=7, b=-3)
    _same(CODEC.decode(back), CODEC.decode(_plain(back)))


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: m.name)
def test_plain_decode_reads_what_the_bit_plan_reads(msg: Any) -> None:
    name, length, _fd, plan, _m = CODEC._dec[msg.frame_id]
    assert plan is not None
    rng = random.Random(msg.frame_id)
    payloads = [bytes([fill]) * length for fill in (0x00, 0xFF, 0x80, 0x7F)]
    payloads += [rng.randbytes(length) for _ in range(200)]
    for payload in payloads:
        raw = int.from_bytes(payload, "little")
        ref: dict[str, int] = {}
        bad = None
        for sname, start, mask, sign, lo, hi in plan:  # the bit plan, as _decode runs it
            v = (raw >> start) & mask
            v = v - (mask + 1) if v & sign else v
            if not lo <= v <= hi:
                bad = f"{name}.{sname}={v} out of range"
                break
            ref[sname] = v
        got = CODEC.decode_fields(msg.frame_id | 2, payload)
        if bad is None:
            assert isinstance(got, Frame) and list(got.signals.items()) == list(ref.items())
        else:
            assert isinstance(got, BadFrame) and got.detail == bad


def test_exact_plans() -> None:
    assert all(CODEC._enc[m.name][4] is CODEC.token for m in MESSAGES)  # the shipped DBC: all

    def fast(*sigs: tuple[str, int, int, bool, int, int]) -> Any:
        return tuple(sigs)

    assert _exact(fast(("a", 0, 8, False, 0, 255), ("b", 8, 8, True, -128, 127)), 2)
    assert not _exact(fast(("a", 0, 8, False, 0, 256)), 1)  # 256 is masked to 0
    assert not _exact(fast(("a", 0, 8, True, -129, 0)), 1)
    assert not _exact(fast(("a", 0, 8, False, 0, 255), ("b", 4, 8, False, 0, 255)), 2)
    assert not _exact(fast(("a", 4, 8, False, 0, 255)), 1)  # past the message's end
    assert not _exact(fast(("a", 0, 4, False, 0, 15), ("a", 4, 4, False, 0, 15)), 1)
    assert not _exact(None, 1)
    assert _fast_plan(None) is None


def test_bad_frames_are_still_counted_and_dropped(tmp_path: Path) -> None:
    from firmware_sim.runner import NodeRunner, make_node
    from gateway.canside import CanSide
    from hil.plants.base import make_plant
    from hil.plants.runner import PlantRunner

    bus = OrderedBus()
    node = make_node("motor_module", 1, store=tmp_path / "ee.json", period_s=1e-3)
    member = bus.member()
    runner = NodeRunner(node, member, lockstep=True, plant_timeout_s=5.0)
    member.on_frame = runner.take_lockstep
    plant = PlantRunner(make_plant("os4_motor", {}), bus.member(), 1e-3)
    gw = CanSide(bus.member())
    src = bus.member()
    good_speed = CODEC.encode("MOTOR_SPEED", 1, seq=0, counts=0, flags=0)
    short = CODEC.encode("MOTOR_SPEED", 1, seq=0, counts=0, flags=0)
    short.data = short.data[:4]  # a changed encoded frame: 4 bytes of 5
    bad = [
        can.Message(arbitration_id=0x101, data=b"\x00\x00", is_extended_id=False),  # length
        short,
        can.Message(arbitration_id=0x7F1, data=b"", is_extended_id=False),  # unknown ID
        can.Message(arbitration_id=0x111, data=b"\x00\x00\xff\xff\x00",  # duty out of range
                    is_extended_id=False),
        CODEC.encode("MOTOR_PWM", 1, seq=0, duty=5, flags=0),
    ]
    bad[-1].data[2:4] = b"\xff\xff"  # an encoded frame changed into an out-of-range duty
    before = (node.malformed, plant.malformed, gw.malformed)
    for msg in bad:
        src.send(msg)
    while gw.drain():
        pass
    while (got := plant.bus.recv(timeout=0)) is not None:
        assert plant._handle(got) is None
    # every one is node 1's (its filter: node 1 and 0); the plant's filter: MOTOR_PWM only
    assert node.malformed - before[0] == len(bad)
    assert plant.malformed - before[1] == 2
    assert gw.malformed - before[2] == len(bad)
    ticks = node.ticks
    src.send(good_speed)
    assert node.malformed - before[0] == len(bad) and node.ticks == ticks + 1
    for member in list(bus.members):
        member.shutdown()


def _logger_frames(logger: BusLogger) -> list[tuple[float, int, int, bytes]]:
    return [(f.t, f.step, f.message.arbitration_id, bytes(f.message.data))
            for f in logger.frames]


def _traffic() -> list[can.Message]:
    c = CODEC
    out = [c.encode("SIM_STATUS", 0, state=1, step=0, period_us=1000)] * 2  # a repeat
    for k in range(1, 40):
        out.append(c.encode("MOTOR_SPEED", 1, seq=k & 0xFFFF, counts=k, flags=0))
        out.append(c.encode("MOTOR_PWM", 1, seq=k & 0xFFFF, duty=k, flags=0))
        if k % 10 == 0:
            out.append(c.encode("NODE_STATUS", 1, state=2, fault=0, cpu_load=3,
                                rx_overflow=0, overruns=0, malformed=0))
    out.append(c.encode("SIM_STATUS", 0, state=1, step=40, period_us=1000))
    return out


def test_logger_take_and_thread_record_the_same_frames() -> None:
    traffic = _traffic()
    inline = BusLogger(OrderedBus().member(), 1e-3, lockstep=True)
    inline.start_recording()
    for msg in traffic:
        inline.take(msg)
    inline.stop_recording_at(40, timeout_s=0.0)
    # the reference stamps: round(step * period, 9), the step from seq or SIM_STATUS
    assert [f.t for f in inline.frames] == [round(f.step * 1e-3, 9) for f in inline.frames]
    assert len(inline.frames) == len(traffic) - 1  # the paused plant's repeat is dropped
    assert inline.sim_status == (1, 40) and inline.node_status == {1: (2, 0)}

    with can.Bus(interface="virtual", channel="hB_logger", receive_own_messages=False) as tx:
        rx = can.Bus(interface="virtual", channel="hB_logger", receive_own_messages=False)
        threaded = BusLogger(rx, 1e-3, lockstep=True)
        threaded.start()
        try:
            threaded.start_recording()
            for msg in traffic:
                tx.send(msg)
            threaded.stop_recording_at(40, timeout_s=20.0)  # woken by the thread's notify
            assert threaded.sim_status == (1, 40)
        finally:
            threaded.close()
    assert _logger_frames(threaded) == _logger_frames(inline)


def _advance_by_stages(p: OS4MotorPlant, dt_s: float) -> None:
    """The motor plant's RK4 written stage by stage on :func:`motor_derivative`."""
    u, h = p.voltage, dt_s / p.substeps
    w, th = p.omega, p.theta
    for _ in range(p.substeps):
        k1 = motor_derivative(p.p, w, u)
        k2 = motor_derivative(p.p, w + 0.5 * h * k1, u)
        k3 = motor_derivative(p.p, w + 0.5 * h * k2, u)
        k4 = motor_derivative(p.p, w + h * k3, u)
        th += h * (w + (h / 6.0) * (k1 + k2 + k3))
        w += (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    p.omega, p.theta = w, th


@pytest.mark.parametrize("substeps", [1, 4, 7])
def test_motor_rk4_inlined_is_bit_identical(substeps: int) -> None:
    rng = random.Random(substeps)
    params = MotorParams(R=0.8, d=9e-7)
    a = OS4MotorPlant(substeps=substeps, params=params, omega0=-50.0)
    b = OS4MotorPlant(substeps=substeps, params=params, omega0=-50.0)
    for k in range(1500):
        if k % 50 == 0:
            a.duty = b.duty = rng.randrange(0, params.pwm_max + 1)
        a.advance(1e-3)
        _advance_by_stages(b, 1e-3)
        assert (a.omega.hex(), a.theta.hex()) == (b.omega.hex(), b.theta.hex()), k
    assert a.omega > 0  # it spun up from running backwards


def _frames_named(msg: Any) -> list[Frame]:
    out = []
    for node in (0, 1, 2, 5):
        for which in range(3):
            vals = {s.name: (int(s.minimum), int(s.maximum),
                             (int(s.minimum) + int(s.maximum)) // 2)[which] for s in msg.signals}
            out.append(Frame(msg.name, node, vals))
    return out


@pytest.mark.parametrize("name", ["cmg", "os4", "planar_quad", "ugv"])
def test_extensions_act_on_no_frame_they_do_not_claim(name: str) -> None:
    # the gateway hands an extension only the frames it claims: on every other frame of the
    # DBC its on_frame must do nothing (no call on the service, no change of its state)
    from unittest import mock

    from gateway.extensions import load_extensions

    svc = mock.MagicMock()
    (ext,) = load_extensions(svc, [name])
    assert any(ext.claims(m.name) for m in MESSAGES)
    for msg in MESSAGES:
        if ext.claims(msg.name):
            continue
        before = {k: repr(v) for k, v in vars(ext).items()}
        svc.reset_mock()
        for frame in _frames_named(msg):
            ext.on_frame(frame)
        assert svc.mock_calls == [], msg.name
        assert {k: repr(v) for k, v in vars(ext).items()} == before, msg.name


def test_gateway_routes_frames_to_the_listeners_that_claim_them() -> None:
    from gateway.canside import CanSide

    bus = OrderedBus()
    side = CanSide(bus.member())
    seen: list[tuple[str, str]] = []
    side.add_listener(lambda f: seen.append(("all", f.name)))
    side.add_listener(lambda f: seen.append(("motor", f.name)), lambda n: n.startswith("MOTOR"))
    side.listeners.append(lambda f: seen.append(("legacy", f.name)))
    src = bus.member()
    src.send(CODEC.encode("MOTOR_SPEED", 1, seq=1, counts=2, flags=0))
    src.send(CODEC.encode("SIM_STATUS", 0, state=1, step=1, period_us=1000))
    while side.drain():
        pass
    side.add_listener(lambda f: seen.append(("late", f.name)))  # the routes are rebuilt
    src.send(CODEC.encode("MOTOR_SPEED", 1, seq=2, counts=2, flags=0))
    while side.drain():
        pass
    assert seen == [("all", "MOTOR_SPEED"), ("motor", "MOTOR_SPEED"), ("legacy", "MOTOR_SPEED"),
                    ("all", "SIM_STATUS"), ("legacy", "SIM_STATUS"),
                    ("all", "MOTOR_SPEED"), ("motor", "MOTOR_SPEED"), ("late", "MOTOR_SPEED"),
                    ("legacy", "MOTOR_SPEED")]
    for m in list(bus.members):
        m.shutdown()


def test_frame_factory_builds_what_the_dataclass_builds() -> None:
    import dataclasses
    import pickle

    from hil.protocol.codec import _frame

    for args in (("MOTOR_SPEED", 1, {"seq": 3, "counts": -2, "flags": 0}, 0.0),
                 ("SIM_STATUS", 0, {}, 12.25), ("X", 15, {"a": 1}, -0.0)):
        ref, got = Frame(*args), _frame(*args)
        assert type(got) is Frame and got == ref and repr(got) == repr(ref)
        assert list(vars(got).items()) == list(vars(ref).items())
        assert dataclasses.asdict(got) == dataclasses.asdict(ref)
        assert dataclasses.replace(got, node=2) == dataclasses.replace(ref, node=2)
        assert pickle.loads(pickle.dumps(got)) == ref
        with pytest.raises(dataclasses.FrozenInstanceError):
            got.node = 3  # type: ignore[misc]


def test_signals_dropped_by_another_reader_meanwhile_are_read_from_the_bits() -> None:
    # another thread's gateway dropped the signals between this reader's check and its
    # build: the frame comes from the bits, the same frame
    enc = CODEC.encode("MOTOR_TLM", 2, setpoint=-5, speed=7, duty=300, state=2, tick=9)
    assert isinstance(enc, EncodedMessage)
    want = CODEC.decode(_plain(enc))
    enc._signals = None  # what drop_view leaves, before its database is cleared
    _same(CODEC.decode(enc), want)
