"""The router's fast path (gateway.fastpath): packets framed, checked and addressed from their
raw bytes must be exactly what pymavlink's parser makes of them, and the router must route,
count and verify them as before (targets, truncated MAVLink 2 payloads, CRC errors, unknown
IDs, signatures, loops)."""

from __future__ import annotations

import re
import socket
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v10 import common as mav1
from pymavlink.dialects.v20 import ardupilotmega as apm
from pymavlink.dialects.v20 import common as mav

from gateway import fastpath as fp
from gateway.router import Link, Router
from gateway.signing import SigningConfig, key_from_passphrase, signing_timestamp_now
from gateway.testing import encoder, free_udp_port, pack
from gateway.tlog import TlogWriter

KEY = key_from_passphrase("hilgate fast path")
GW = (1, 1)  # the router's own system and component

_INT_RANGES = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 0xFFFF),
               "int16_t": (-0x8000, 0x7FFF), "uint32_t": (0, 0xFFFFFFFF),
               "int32_t": (-(2**31), 2**31 - 1), "uint64_t": (0, 2**64 - 1),
               "int64_t": (-(2**63), 2**63 - 1)}


def _value(draw: Callable[..., Any], ftype: str, count: int) -> Any:
    if ftype == "char":
        return draw(st.binary(min_size=0 if count else 1, max_size=max(1, count)))
    if ftype in ("float", "double"):
        one = st.floats(allow_nan=False, allow_infinity=False,
                        width=32 if ftype == "float" else 64)
    else:
        lo, hi = _INT_RANGES[ftype]
        # zeros often, so MAVLink 2 truncates payloads (and target fields) often
        one = st.one_of(st.just(0), st.integers(lo, hi))
    if count:
        return draw(st.lists(one, min_size=count, max_size=count))
    return draw(one)


@st.composite
def messages(draw: Callable[..., Any], dialect: Any = mav) -> Any:
    """Any message of the dialect, every field drawn (zeros likely)."""
    cls = dialect.mavlink_map[draw(st.sampled_from(sorted(dialect.mavlink_map)))]
    counts = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    values = [_value(draw, t, counts[n]) for n, t in zip(cls.fieldnames, cls.fieldtypes,
                                                          strict=True)]
    return cls(*values)


def can_frame(enc: Any, target: tuple[int, int], counter: int = 0) -> bytes:
    return pack(enc, enc.can_frame_encode(target[0], target[1], 0, 8, 0x123456 | 1 << 31,
                                          struct.pack("<II", counter, 0)))


# --- the dialect tables --------------------------------------------------------------------
@pytest.mark.parametrize("dialect", [mav, apm], ids=["common", "ardupilotmega"])
def test_field_offsets_agree_with_pymavlinks_struct_format(dialect: Any) -> None:
    for cls in dialect.mavlink_map.values():
        offsets = fp.field_offsets(cls)
        # one format item per wire field: its offset is the size of the items before it
        items = re.findall(r"(\d*[a-zA-Z])", cls.unpacker.format.lstrip("<"))
        assert len(items) == len(cls.ordered_fieldnames), cls.msgname
        for k, name in enumerate(cls.ordered_fieldnames):
            assert offsets[name] == struct.calcsize("<" + "".join(items[:k])), (cls.msgname,
                                                                                 name)
    specs = fp.message_specs(dialect)
    assert specs[mav.MAVLINK_MSG_ID_CAN_FRAME] == (132, 4, 5)
    assert specs[mav.MAVLINK_MSG_ID_HEARTBEAT] == (50, fp.NO_FIELD, fp.NO_FIELD)


def test_pure_python_crc_matches_pymavlinks() -> None:
    data = bytes(range(256)) * 2
    assert fp._crc16_py(data) == mav.x25crc(data).crc == fp.crc16(data, 0xFFFF)
    assert fp._crc16_py(data[10:], fp._crc16_py(data[:10])) == mav.x25crc(data).crc


# --- one packet: the fast path reads what pymavlink decodes -------------------------------
@settings(max_examples=400, deadline=None)
@given(msg=messages(), src=st.tuples(st.integers(1, 255), st.integers(0, 255)),
       seq=st.integers(0, 255), signed=st.booleans())
def test_any_packet_reads_as_pymavlink_decodes_it(msg: Any, src: tuple[int, int], seq: int,
                                                  signed: bool) -> None:
    enc = encoder(*src, key=KEY if signed else None)
    enc.seq = seq
    raw = pack(enc, msg)
    [frame] = fp.FrameParser(mav, datagram=True).feed(raw)
    kind, fraw, sysid, compid, fseq, msg_id, crc, fsigned, tsys, tcomp = frame
    ref = mav.MAVLink(None).decode(bytearray(raw))
    assert kind == fp.GOOD and fraw == raw
    assert (sysid, compid, fseq, msg_id, crc) == (src[0], src[1], seq, type(msg).id, ref.get_crc())
    assert fsigned == signed
    # what the router routed on before: the decoded message's target fields, else 0
    assert (tsys, tcomp) == (getattr(ref, "target_system", 0),
                             getattr(ref, "target_component", 0))


@settings(max_examples=150, deadline=None)
@given(msg=messages(mav1), src=st.tuples(st.integers(1, 255), st.integers(0, 255)))
def test_mavlink1_packets_read_as_pymavlink_decodes_them(msg: Any, src: tuple[int, int]
                                                         ) -> None:
    raw = pack(encoder(*src, dialect=mav1), msg)
    assert raw[0] == 0xFE
    [frame] = fp.FrameParser(mav, datagram=True).feed(raw)
    ref = mav.MAVLink(None).decode(bytearray(raw))
    assert frame[0] == fp.GOOD
    assert frame[2:6] == (src[0], src[1], 0, type(msg).id)
    assert frame[8:] == (getattr(ref, "target_system", 0), getattr(ref, "target_component", 0))


def test_target_fields_beyond_a_truncated_payload_read_as_zero() -> None:
    enc = encoder()
    # COMMAND_LONG: target_system at 30, target_component at 31, confirmation at 32
    raw = pack(enc, enc.command_long_encode(7, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    assert raw[1] == 31  # the zero target_component and confirmation were dropped
    [frame] = fp.FrameParser(mav, datagram=True).feed(raw)
    assert frame[0] == fp.GOOD and frame[8:] == (7, 0)
    # CAN_FRAME with every field zero: an empty payload (MAVLink 2 keeps one byte)
    raw = pack(enc, enc.can_frame_encode(0, 0, 0, 0, 0, bytes(8)))
    [frame] = fp.FrameParser(mav, datagram=True).feed(raw)
    assert raw[1] <= 1 and frame[0] == fp.GOOD and frame[8:] == (0, 0)


# --- whole datagrams: the same framing and verdicts as pymavlink's parser ----------------
def _pymavlink_kinds(data: bytes) -> tuple[list[tuple[int, bytes]], bool]:
    p = mav.MAVLink(None)
    p.robust_parsing = True
    out = []
    for m in p.parse_buffer(data) or []:
        t = m.get_type()
        if t == "BAD_DATA":
            reason = m.reason.lower()
            kind = (fp.CRC_ERROR if "crc" in reason else fp.BAD_FLAGS if "incompat" in reason
                    else fp.BAD_PREFIX if "prefix" in reason else -1)
            out.append((kind, bytes(m.data)))
        elif t.startswith("UNKNOWN_"):
            out.append((fp.UNKNOWN_ID, bytes(m.get_msgbuf())))
        else:
            out.append((fp.GOOD, bytes(m.get_msgbuf())))
    return out, p.buf_len() > 0


@st.composite
def datagrams(draw: Callable[..., Any]) -> bytes:
    """Packets, junk, corrupted and unknown packets, run together; maybe cut short."""
    enc = encoder()
    parts = []
    for _ in range(draw(st.integers(1, 5))):
        what = draw(st.sampled_from(["good", "junk", "flip", "flags", "unknown"]))
        if what == "junk":
            parts.append(draw(st.binary(min_size=1, max_size=40)))
            continue
        raw = bytearray(pack(enc, draw(messages())))
        if what == "flip":
            i = draw(st.integers(1, len(raw) - 1))
            raw[i] ^= draw(st.integers(1, 255))
        elif what == "flags" and raw[0] == 0xFD:
            raw[2] |= draw(st.sampled_from([2, 4, 0x80]))
        elif what == "unknown" and raw[0] == 0xFD:
            raw[7:10] = (0xBCDE).to_bytes(3, "little")
        parts.append(bytes(raw))
    data = b"".join(parts)
    if draw(st.booleans()):
        data = data[:draw(st.integers(1, len(data)))]
    return data


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=datagrams())
def test_datagrams_frame_as_pymavlink_frames_them(data: bytes) -> None:
    frames = fp.FrameParser(mav, datagram=True).feed(data)
    truncated = bool(frames) and frames[-1][0] == fp.TRUNCATED
    got = [(f[0], f[1]) for f in frames if f[0] != fp.TRUNCATED]
    assert (got, truncated) == _pymavlink_kinds(data)


def test_stream_keeps_an_unfinished_packet_for_the_next_read() -> None:
    enc = encoder()
    a, b = can_frame(enc, (250, 0), 1), can_frame(enc, (250, 0), 2)
    parser = fp.FrameParser(mav, datagram=False)
    first = parser.feed(a + b[:7])
    assert [f[0] for f in first] == [fp.GOOD] and parser.pending() == 7
    second = parser.feed(b[7:])
    assert [(f[0], f[1]) for f in second] == [(fp.GOOD, b)] and parser.pending() == 0


# --- the router ----------------------------------------------------------------------------
class Net:
    """A Router (system 1, component 1) with a ``udpin`` link 0 we send to from ``gcs``, and
    ``udpout`` links to peer sockets ``peers[k]`` (links 1, 2...)."""

    def __init__(self, n_out: int = 2, signing: SigningConfig | None = None) -> None:
        self.router = Router(system=GW[0], component=GW[1])
        self.port = free_udp_port()
        self.router.add(f"udpin:127.0.0.1:{self.port}", signing=signing)
        self.gcs = self._sock()
        self.peers = []
        for _ in range(n_out):
            s = self._sock(bind=True)
            self.router.add(f"udpout:127.0.0.1:{s.getsockname()[1]}")
            self.peers.append(s)
        self.got: list[tuple[Link, Any]] = []

    @staticmethod
    def _sock(bind: bool = False) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if bind:
            s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        return s

    def send(self, *datagrams: bytes) -> None:
        for d in datagrams:
            self.gcs.sendto(d, ("127.0.0.1", self.port))

    def pump(self, until: Callable[[], bool], timeout_s: float = 2.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.got.extend(self.router.poll())
            if until():
                return
            time.sleep(0.001)

    def received(self, k: int) -> list[bytes]:
        """What peer ``k`` (link k + 1) got."""
        out = []
        while True:
            try:
                out.append(self.peers[k].recv(65536))
            except BlockingIOError:
                return out

    def stats(self, i: int = 0) -> Any:
        return self.router.links[i].stats

    def close(self) -> None:
        self.router.close()
        for s in (self.gcs, *self.peers):
            s.close()


@pytest.fixture
def net() -> Iterator[Net]:
    n = Net()
    try:
        yield n
    finally:
        n.close()


def test_targeted_packet_is_forwarded_unchanged_and_not_decoded(net: Net) -> None:
    enc = encoder(200, 125)
    pkts = [can_frame(enc, (250, 0), i) for i in range(20)]
    net.send(*pkts)
    net.pump(lambda: net.stats().forwarded_in == 40)
    assert net.received(0) == pkts and net.received(1) == pkts  # 250 unknown: every link
    assert net.got == []  # not for the gateway
    assert net.stats().packets_rx == 20 and net.router.routes[(200, 125)] == {0}


def test_packets_for_the_gateway_are_decoded_broadcasts_also_forwarded(net: Net) -> None:
    enc = encoder()
    cmd = pack(enc, enc.command_long_encode(*GW, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    hb = pack(enc, enc.heartbeat_encode(6, 8, 0, 0, 4))
    other_comp = pack(enc, enc.command_long_encode(GW[0], 99, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    net.send(cmd + hb, other_comp)  # two packets in one datagram
    net.pump(lambda: net.stats().packets_rx == 3)
    assert [m.get_type() for _, m in net.got] == ["COMMAND_LONG", "HEARTBEAT"]
    m = net.got[0][1]
    assert (m.command, m.param1, m.get_srcSystem(), m.get_seq()) == (400, 1.0, 255, 0)
    assert bytes(m.get_msgbuf()) == cmd
    # the broadcast and the one for another component of our system went on, not the command
    assert net.received(0) == [hb, other_comp] == net.received(1)


def test_routing_follows_the_learned_table(net: Net) -> None:
    veh = encoder(2, 1)
    net.send(can_frame(encoder(), (250, 0)))  # so link 1's socket has an address to answer
    net.pump(lambda: net.stats().forwarded_in == 2)
    _, addr = net.peers[0].recvfrom(100)
    net.peers[0].sendto(pack(veh, veh.heartbeat_encode(2, 3, 0, 0, 4)), addr)
    net.pump(lambda: (2, 1) in net.router.routes)
    net.received(0), net.received(1)
    assert net.router.routes[(2, 1)] == {1}
    to2 = can_frame(encoder(), (2, 0))
    to2c = pack(encoder(), encoder().command_long_encode(2, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0))
    to3 = can_frame(encoder(), (3, 0))
    net.send(to2, to2c, to3)
    net.pump(lambda: net.stats().packets_rx == 4)
    assert net.received(0) == [to2, to2c, to3]  # system 2 lives on link 1
    assert net.received(1) == [to3]  # unknown system 3: every other link
    # the vehicle's heartbeat (broadcast) went to links 0 and 2, never back to link 1
    assert net.stats(1).forwarded_in == 2


def test_component_0_of_our_system_reaches_our_other_components(net: Net) -> None:
    gcs = encoder()
    to_all_of_us = pack(gcs, gcs.command_long_encode(GW[0], 0, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    net.send(to_all_of_us)  # no other component of ours known yet: handled here only
    net.pump(lambda: len(net.got) == 1)
    assert net.received(0) == [] and net.received(1) == []
    net.send(can_frame(encoder(), (250, 0)))  # so link 2's socket has an address to answer
    net.pump(lambda: net.stats().forwarded_in == 2)
    _, addr = net.peers[1].recvfrom(100)
    net.received(0)
    camera = encoder(GW[0], 100)  # a component of our own system, on link 2
    net.peers[1].sendto(pack(camera, camera.heartbeat_encode(30, 8, 0, 0, 4)), addr)
    net.pump(lambda: (GW[0], 100) in net.router.routes)
    net.received(0)
    again = pack(gcs, gcs.command_long_encode(GW[0], 0, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    net.send(again)
    net.pump(lambda: len(net.got) == 3)  # the camera's heartbeat and the command
    assert [m.get_type() for _, m in net.got[1:]] == ["HEARTBEAT", "COMMAND_LONG"]
    assert net.received(1) == [again]  # to the camera's link
    assert net.received(0) == []  # not to links without components of ours


def test_crc_broken_packet_is_counted_and_dropped(net: Net) -> None:
    good = can_frame(encoder(), (250, 0))
    bad = good[:12] + bytes([good[12] ^ 0x40]) + good[13:]
    net.send(bad, good[:-1] + bytes([good[-1] ^ 1]))
    net.pump(lambda: net.stats().crc_errors == 2)
    st_ = net.stats()
    assert (st_.crc_errors, st_.bad_data, st_.packets_rx, st_.forwarded_in) == (2, 2, 2, 0)
    assert net.received(0) == [] and net.router.routes == {}


def test_unknown_ids_junk_and_truncation_are_counted(net: Net) -> None:
    payload = b"\x01\x02\x03\x04"
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 255, 190, 0xBCDE, 0x0A)
    unknown = hdr + payload + b"\x00\x00"
    good = can_frame(encoder(), (250, 0))
    net.send(unknown, b"junk" + good, good[:-3])
    net.pump(lambda: net.stats().truncated == 1 and net.stats().forwarded_in == 2)
    st_ = net.stats()
    assert (st_.unknown_ids, st_.bad_prefix, st_.bad_data, st_.truncated) == (1, 1, 1, 1)
    assert st_.packets_rx == 3  # the unknown, the junk, the good one; truncated: no packet
    assert net.received(0) == [good]


def test_own_packets_and_duplicates_from_another_link_are_loops() -> None:
    n = Net(n_out=1)
    try:
        mine = can_frame(encoder(*GW), (250, 0))
        other = can_frame(encoder(9, 1), (250, 0))
        n.send(mine, other)
        n.pump(lambda: n.stats().packets_rx == 2)
        assert n.stats().loops == 1 and n.received(0) == [other]
        # the same packet coming back on link 1 (a second router in a loop): dropped
        n.router.links[1].write(b"")  # give link 1's socket a local address
        _, addr = n.peers[0].recvfrom(100)
        n.peers[0].sendto(other, addr)
        n.pump(lambda: n.stats(1).packets_rx == 1)
        assert n.stats(1).loops == 1 and n.stats(1).forwarded_in == 0
    finally:
        n.close()


def test_sequence_gaps_per_sender(net: Net) -> None:
    enc = encoder(42, 1)
    pkts = []
    for seq in (0, 1, 5, 6):
        enc.seq = seq
        pkts.append(can_frame(enc, (250, 0)))
    net.send(*pkts)
    net.pump(lambda: net.stats().packets_rx == 4)
    assert net.stats().seq_gaps == 3


def test_flood_is_bounded_per_poll(net: Net) -> None:
    pkts = [can_frame(encoder(), (250, 0), i) for i in range(300)]
    net.send(*pkts)
    time.sleep(0.1)
    n = len(list(net.router.poll()))
    assert n == 0 and net.stats().packets_rx == net.router.max_per_poll
    assert net.stats().flood_deferred == 1
    net.pump(lambda: net.stats().packets_rx == 300)


# --- signing -------------------------------------------------------------------------------
def test_signed_packets_are_verified_then_forwarded_byte_for_byte() -> None:
    n = Net(n_out=1, signing=SigningConfig(KEY))
    try:
        enc = encoder(254, 1, key=KEY)
        signed = can_frame(enc, (250, 0))
        assert signed[2] & 1
        unsigned = can_frame(encoder(254, 2), (250, 0))
        forged = can_frame(encoder(254, 3, key=key_from_passphrase("wrong")), (250, 0))
        cmd = pack(enc, enc.command_long_encode(*GW, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        radio = pack(encoder(51, 68), encoder(51, 68).radio_status_encode(1, 2, 3, 4, 5, 6, 7))
        n.send(signed, unsigned, forged, signed, cmd, radio)  # the 2nd ``signed``: a replay
        n.pump(lambda: n.stats().packets_rx == 6)
        g = n.router.links[0].guard
        assert g is not None
        s = g.stats
        assert (s.good, s.unsigned_rejected, s.forged, s.replayed, s.unsigned_accepted) == (
            2, 1, 1, 1, 1)
        assert n.stats().bad_signature == 3 and n.stats().bad_data == 3
        assert n.received(0) == [signed, radio]  # unchanged: still verifiable downstream
        [(_, m), (_, r)] = n.got
        assert m.get_type() == "COMMAND_LONG" and m._signed and m.get_link_id() == 0
        assert r.get_type() == "RADIO_STATUS" and not r._signed
    finally:
        n.close()


def test_a_forged_future_timestamp_does_not_lock_the_sender_out() -> None:
    n = Net(n_out=1, signing=SigningConfig(KEY))
    try:
        now = signing_timestamp_now()
        n.send(can_frame(encoder(254, 1, key=key_from_passphrase("x"), timestamp=now + 10**9),
                         (250, 0)))
        genuine = can_frame(encoder(254, 1, key=KEY, timestamp=now + 100), (250, 0))
        n.send(genuine)
        n.pump(lambda: n.stats().packets_rx == 2)
        assert n.received(0) == [genuine]
    finally:
        n.close()


def test_tlog_gets_every_good_packet(tmp_path: Any) -> None:
    from gateway.tlog import TlogWriter

    n = Net(n_out=1)
    n.router.tlog = TlogWriter(tmp_path / "r.tlog")
    try:
        good = can_frame(encoder(), (250, 0))
        n.send(good, b"junk", good[:-1] + b"\x00")
        n.pump(lambda: n.stats().packets_rx == 3)
        n.router.tlog.close()
        data = (tmp_path / "r.tlog").read_bytes()
        assert data[8:] == good and len(data) == 8 + len(good)
    finally:
        n.close()


def test_on_read_runs_before_each_datagram_is_logged(tmp_path: Path) -> None:
    """The lockstep gateway's hook: called as each datagram is read, before its packets are
    stamped into the tlog, so a clock it advances (the CAN frames taken) stamps them."""
    clock = [1_000_000]
    tlog = TlogWriter(tmp_path / "t.tlog", clock=lambda: clock[0])
    n = Net(n_out=0)
    n.router.tlog = tlog
    calls: list[int] = []

    def on_read() -> None:
        calls.append(tlog.packets)
        clock[0] += 1000

    n.router.on_read = on_read
    try:
        enc = encoder()
        hb = enc.heartbeat_encode(6, 8, 0, 0, 4)
        n.send(pack(enc, hb))
        n.pump(lambda: len(n.got) == 1)
        n.send(pack(enc, hb) + pack(enc, hb))  # one datagram, two packets
        n.pump(lambda: len(n.got) == 3)
    finally:
        n.close()
        tlog.close()
    assert calls == [0, 1]  # once per datagram, before its packets were logged
    data = (tmp_path / "t.tlog").read_bytes()
    stamps = [struct.unpack_from(">Q", data, off)[0] for off in (0, 8 + len(pack(enc, hb)))]
    assert stamps == [1_001_000, 1_002_000]
