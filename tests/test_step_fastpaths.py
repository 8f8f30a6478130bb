"""The in-process step's fast paths against their reference forms, on real frames.

* :meth:`hil.bus.ordered.OrderedBus.route` (the routing table kept per ID) against
  :meth:`~hil.bus.ordered.OrderedBus.route_reference` (every member's filters evaluated), for
  every frame ID of the protocol and every node, with the filters the in-process rig installs;
  the table follows members joining, leaving and changing filters.
* :meth:`hil.rig.inprocess.InProcessRig.run_until` pauses the cyclic garbage collector and
  gives it back as it found it.
* The codec's precomputed masks and sign bits (``_fast_plan``) against the bit plan they come
  from, and decode/encode of the boundary payloads against cantools for every DBC message.
"""

from __future__ import annotations

import dataclasses
import gc
from collections import defaultdict
from pathlib import Path
from typing import Any

import can
import pytest

from hil.bus.ordered import OrderedBus, OrderedMember
from hil.protocol.codec import BadFrame, Codec, _bit_plan, _fast_plan, load_database
from hil.rig.inprocess import InProcessRig
from hil.rig.scenario import load_scenario, resolve_settings

CODEC = Codec()
MESSAGES = sorted(load_database().messages, key=lambda m: m.name)


def _node_filters(node: int) -> list[dict[str, int | bool]]:
    # what firmware_sim.runner.NodeRunner installs
    return [{"can_id": node, "can_mask": 0x00F, "extended": False},
            {"can_id": 0, "can_mask": 0x00F, "extended": False}]


def _rig_bus() -> tuple[OrderedBus, list[OrderedMember]]:
    """The members of an in-process OS4 rig, in its join order: logger, control (SIM_STATUS
    only), plant, six nodes, gateway; plus a member whose filter has no ``extended`` key."""
    bus = OrderedBus()
    members = [bus.member(lambda m: None), bus.member()]
    members[1].set_filters([{"can_id": CODEC.frame_id("SIM_STATUS", 0), "can_mask": 0x7FF,
                             "extended": False}])
    members.append(bus.member())
    for node in range(1, 7):
        m = bus.member(lambda m: None)
        m.set_filters(_node_filters(node))  # type: ignore[arg-type]
        members.append(m)
    members.append(bus.member())
    any_format = bus.member()
    any_format.set_filters([{"can_id": 0x100, "can_mask": 0x700}])
    members.append(any_format)
    return bus, members


def _every_frame() -> list[can.Message]:
    out = [CODEC.encode(m.name, node, **{s.name: int(s.minimum or 0) for s in m.signals})
           for m in MESSAGES for node in range(16)]
    # and IDs no DBC message has, in both formats
    out += [can.Message(arbitration_id=aid, data=b"", is_extended_id=ext)
            for aid in (0x000, 0x00F, 0x7F3, 0x123) for ext in (False, True)]
    out.append(can.Message(arbitration_id=0x1ABCDE01, data=b"", is_extended_id=True))
    return out


def test_route_table_matches_the_filter_rule_for_every_frame() -> None:
    bus, members = _rig_bus()
    for msg in _every_frame():
        aid, ext = msg.arbitration_id, msg.is_extended_id
        assert bus.route(aid, ext) == bus.route_reference(aid, ext)
        assert bus.route(aid, ext) is bus.route(aid, ext)  # kept, not recomputed
    for m in members:
        m.shutdown()


def test_delivery_follows_filter_changes_joins_and_leaves() -> None:
    bus = OrderedBus()
    seen: dict[str, list[int]] = defaultdict(list)
    a = bus.member(lambda m: seen["a"].append(m.arbitration_id))
    src = bus.member()
    frame = CODEC.encode("NODE_STATUS", 3, state=1, fault=0, cpu_load=0, rx_overflow=0,
                         overruns=0, malformed=0)
    src.send(frame)
    a.set_filters(_node_filters(4))  # type: ignore[arg-type]
    src.send(frame)  # node 3's frame: a no longer takes it
    b = bus.member(lambda m: seen["b"].append(m.arbitration_id))
    src.send(frame)  # b joined: it takes it
    a.set_filters(None)
    b.shutdown()
    src.send(frame)  # a takes everything again, b is gone
    assert seen["a"] == [frame.arbitration_id] * 2
    assert seen["b"] == [frame.arbitration_id]
    for m in list(bus.members):
        m.shutdown()


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: m.name)
def test_fast_plan_is_the_bit_plan(msg: Any) -> None:
    plan = _bit_plan(msg)
    fast = _fast_plan(plan)
    assert plan is not None and fast is not None
    for (name, start, n, signed, lo, hi), (fname, fstart, mask, sign, flo, fhi) in \
            zip(plan, fast, strict=True):
        assert (fname, fstart, flo, fhi) == (name, start, lo, hi)
        assert mask == (1 << n) - 1 and mask + 1 == 1 << n
        assert sign == ((1 << (n - 1)) if signed else 0)
        for v in (0, 1, mask >> 1, (mask >> 1) + 1, mask):  # v & sign <=> v >> (n - 1)
            assert bool(v & sign) == bool(signed and v >> (n - 1))


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: m.name)
def test_boundary_payloads_decode_and_encode_like_cantools(msg: Any) -> None:
    for fill in (0x00, 0xFF, 0x80, 0x7F, 0x55, 0xAA):
        payload = bytes([fill]) * msg.length
        got = CODEC.decode(can.Message(arbitration_id=msg.frame_id | 5, data=payload,
                                       is_extended_id=False, is_fd=bool(msg.is_fd)))
        ref = msg.decode(payload, decode_choices=False, scaling=False)
        if not all(s.minimum <= ref[s.name] <= s.maximum for s in msg.signals):
            assert isinstance(got, BadFrame) and "out of range" in got.detail
            continue
        assert not isinstance(got, BadFrame) and dict(got.signals) == ref
        back = CODEC.encode(msg.name, 5, **ref)
        assert bytes(back.data) == bytes(msg.encode(ref, scaling=False, strict=True))


@pytest.mark.parametrize("enabled", [True, False])
def test_run_until_restores_the_collector(tmp_path: Path, enabled: bool) -> None:
    # the in-process step loop pauses the cyclic collector; whatever it found, it leaves
    sc = dataclasses.replace(load_scenario("os4_motor_step"), duration_s=0.3)
    port = 46390 if enabled else 46391
    rig = InProcessRig(sc, resolve_settings(sc, cli={"mavlink": f"udpin:127.0.0.1:{port}"}),
                       tmp_path)
    was = gc.isenabled()
    try:
        rig.start(lambda text: None)
        assert rig.plant is not None
        if not enabled:
            gc.disable()
        rig.run_until(120)
        assert gc.isenabled() is enabled
        assert rig.plant.step == 120
    finally:
        if was:
            gc.enable()
        rig.close()
