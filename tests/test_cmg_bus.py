"""The CMG on the bus, in process: frames, firmware logic, bad input, fixed vs float."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from firmware_sim.eeprom import ParamStatus, ParamStore
from firmware_sim.node import AckResult, NodeCommand
from hil.errors import ConfigError
from hil.protocol.codec import Codec, Frame
from rigs.cmg.analysis import process_period, run_twin, step_metrics
from rigs.cmg.firmware import (
    K_E1,
    CMGCommand,
    CMGController,
    CMGMode,
    build_fixed_controller,
)
from rigs.cmg.gateway import CMGExtension
from rigs.cmg.plant_io import CMGBusPlant

RATE = 226.2443438914
TS = process_period(RATE)
CODEC = Codec()


def node() -> CMGController:
    return CMGController(1, ParamStore(CMGController.table()), TS)


def answers(fw: CMGController, name: str) -> list[Frame]:
    out = []
    for m in fw.tx + fw.tx_last:
        f = CODEC.decode(m)
        assert isinstance(f, Frame)
        if f.name == name:
            out.append(f)
    fw.tx.clear()
    fw.tx_last.clear()
    return out


def send(fw: CMGController, name: str, **sig: int) -> None:
    fw.receive(CODEC.encode(name, 1, **sig))
    fw.service()


def feed(fw: CMGController, enc: tuple[int, int, int, int], seq: int) -> None:
    send(fw, "CMG_ENC12", enc1=enc[0], enc2=enc[1])
    send(fw, "CMG_ENC34", enc3=enc[2], enc4=enc[3] % (1 << 32))
    send(fw, "CMG_SAMPLE", seq=seq & 0xFFFF, brakes=3, flags=0)
    fw.tick()


@pytest.mark.parametrize("name,signals", [
    ("CMG_ENC12", {"enc1": -2**31, "enc2": 2**31 - 1}),
    ("CMG_ENC34", {"enc3": -5, "enc4": 2**32 - 1}),
    ("CMG_SAMPLE", {"seq": 65535, "brakes": 7, "flags": 0}),
    ("CMG_DAC", {"seq": 12, "dac3": -32767, "dac4": 32767, "brakes": 3, "flags": 5}),
    ("CMG_TLM_ANG", {"theta1": -81504, "theta2": 16300}),
    ("CMG_TLM_REF", {"ref1": 24451, "ref2": -1}),
    ("CMG_TLM_STATE", {"seq": 3, "speed": 6286, "mode": 2, "brakes": 0, "enc_jumps": 9}),
])
def test_dbc_round_trip(name: str, signals: dict[str, int]) -> None:
    f = CODEC.decode(CODEC.encode(name, 1, **signals))
    assert isinstance(f, Frame) and f.name == name and f.node == 1
    assert dict(f.signals) == signals


def test_plant_frames_and_brakes() -> None:
    p = CMGBusPlant(node=2, disturbance=[{"t": 0.0, "duration": 1.0, "torque": [0.01, 0.0]}])
    names = [sf.name for sf in p.sample(70000)]
    assert names == ["CMG_ENC12", "CMG_ENC34", "CMG_SAMPLE"]
    assert p.sample(70000)[2].signals["seq"] == 70000 & 0xFFFF
    assert p.brake_bits == 3
    f = CODEC.decode(CODEC.encode("CMG_DAC", 2, seq=0, dac3=0, dac4=0, brakes=0, flags=0))
    assert isinstance(f, Frame) and p.apply(f) and p.brake_bits == 0
    p.advance(TS)  # gimbal 1 feels T1 once released
    assert p.plant.state[4] > 0
    assert not p.apply(Frame("CMG_DAC", 3, {}))  # another node's frame


def test_plant_rejects_bad_disturbance() -> None:
    with pytest.raises(ConfigError):
        CMGBusPlant(disturbance=[{"t": 1.0, "duration": 0.5, "torque": [1.0]}])
    with pytest.raises(ConfigError):
        CMGBusPlant(disturbance=[{"t": 1.0, "length": 0.5, "torque": [1.0, 0.0]}])


def test_brake_release_refused_before_speed_accepted_after() -> None:
    fw = node()
    send(fw, "NODE_CMD", command=NodeCommand.ARM, seq=1, arg=0)
    answers(fw, "CMD_ACK")
    feed(fw, (0, 0, 0, 0), 0)
    send(fw, "NODE_CMD", command=CMGCommand.BRAKE, seq=2, arg=0)
    (ack,) = answers(fw, "CMD_ACK")
    assert ack["result"] == AckResult.DENIED and fw.brakes == 3
    send(fw, "NODE_CMD", command=CMGCommand.MODE, seq=3, arg=2)  # H∞ with brakes on
    (ack,) = answers(fw, "CMD_ACK")
    assert ack["result"] == AckResult.DENIED and fw.mode == CMGMode.SPEED
    c4 = 0
    for k in range(1, 4):  # the rotor at 400 rpm: spd_ref counts per tick
        c4 += fw.spd_ref
        feed(fw, (0, 0, 0, c4), k)
    send(fw, "NODE_CMD", command=CMGCommand.BRAKE, seq=4, arg=0)
    (ack,) = answers(fw, "CMD_ACK")
    assert ack["result"] == AckResult.ACCEPTED and fw.brakes == 0
    send(fw, "NODE_CMD", command=CMGCommand.MODE, seq=5, arg=2)
    (ack,) = answers(fw, "CMD_ACK")
    assert ack["result"] == AckResult.ACCEPTED and fw.mode == CMGMode.HINF


def test_reference_outside_travel_refused() -> None:
    fw = node()
    i = fw.params.index("REF2")
    send(fw, "PARAM_REQ", op=1, index=i, seq=1, value=round(0.7 * 65536))
    (resp,) = answers(fw, "PARAM_RESP")
    assert resp["status"] == ParamStatus.OUT_OF_RANGE and resp["value"] == 0
    assert fw.ref == [0, 0]
    send(fw, "PARAM_REQ", op=1, index=fw.params.index("REF1"), seq=2, value=round(0.3 * 65536))
    (resp,) = answers(fw, "PARAM_RESP")
    assert resp["status"] == ParamStatus.OK and fw.ref[0] == round(0.3 * K_E1)


def test_encoder_jump_flagged_not_integrated() -> None:
    fw = node()
    for k in range(5):
        feed(fw, (10 * k, 0, 0, 6000 * k), k)
    assert fw.pos[0] == 40 and fw.enc_jumps == 0
    feed(fw, (50 + 100_000, 0, 0, 30000), 5)  # gimbal 1 jumps 100k counts in one tick
    dac = answers(fw, "CMG_DAC")[-1]
    assert fw.enc_jumps == 1 and dac["flags"] & 8
    assert fw.pos[0] == 50  # continued at the last rate, the jump not integrated
    feed(fw, (60 + 100_000, 0, 0, 36000), 6)  # a consistent rate again after the offset
    assert fw.pos[0] == 60 and fw.enc_jumps == 1
    feed(fw, (70 + 100_000, 0, 0, (1 << 32) + 42000), 7)  # rotor counter wraps: no jump
    assert fw.enc_jumps == 1 and fw.speed == 6000


def test_rotor_jump_flagged() -> None:
    fw = node()
    for k in range(3):
        feed(fw, (0, 0, 0, 6000 * k), k)
    feed(fw, (0, 0, 0, 12000 + 50_000), 3)
    assert fw.enc_jumps == 1 and fw.speed == 6000


def test_fixed_point_open_loop_error_small() -> None:
    """The realization against its own float design on a reference-step excitation."""
    real = build_fixed_controller()
    u = np.zeros((600, 4))
    u[:, 1] = 0.3 * K_E1  # θ1 reference step, deviation form
    u[100:, 3] = np.linspace(0, 0.3 * K_E1, 500)  # θ1 following
    yi = real.simulate(np.round(u).astype(np.int64))
    yf = real.simulate_float(np.round(u))
    assert np.max(np.abs(yi - yf)) <= 3.0  # DAC counts


@pytest.fixture(scope="module")
def twins() -> dict[int, Any]:
    n = round(27.0 * RATE)
    sched = {round(17 * RATE): {"REF1": 0.3}, round(22 * RATE): {"REF2": 0.2}}
    return {c: run_twin({"node": 1}, sched, n, TS, ctrl=c) for c in (0, 1)}


def test_bumpless_switch_and_tracking(twins: dict[int, Any]) -> None:
    a = twins[0]
    k = int(np.argmax(a.mode == 2))
    assert abs(k * TS - 15.0) < 2 * TS  # the firmware's own schedule
    assert abs(a.rpm[k] - 400.0) < 1.0
    assert abs(a.dac4[k] - a.dac4[k - 1]) <= 100 and a.dac3[k] == 0  # no kick at the switch
    m = step_metrics(a.t, a.theta1, 17.0, float(a.theta1[round(17 * RATE)]), 0.3, 22.0)
    assert m["overshoot_pct"] is not None and m["overshoot_pct"] < 15
    assert m["settle_time_s"] is not None and m["settle_time_s"] < 5


def test_fixed_within_bound_of_float(twins: dict[int, Any]) -> None:
    a, b = twins[0], twins[1]
    h = a.mode == 2
    assert np.max(np.abs(a.theta1[h] - b.theta1[h])) < 1e-4  # rad
    assert np.max(np.abs(a.theta2[h] - b.theta2[h])) < 1e-4
    assert np.max(np.abs(a.dac3[h] - b.dac3[h])) < 20  # DAC counts


class _Can:
    def __init__(self, result: AckResult) -> None:
        self.result = result
        self.sent: list[tuple[int, int, int]] = []

    def command(self, node: int, command: int, arg: int = 0) -> AckResult:
        self.sent.append((node, command, arg))
        return self.result


def _ext(result: AckResult) -> tuple[CMGExtension, list[str], _Can]:
    texts: list[str] = []
    can = _Can(result)
    svc = SimpleNamespace(can=can, statustext=lambda sev, text: texts.append(text), mav=None)
    ext = CMGExtension(svc)  # type: ignore[arg-type]
    ext.on_frame(Frame("CMG_TLM_STATE", 1, {"seq": 0, "speed": 100, "mode": 1, "brakes": 3,
                                           "enc_jumps": 0}))
    return ext, texts, can


def _cmd(action: float) -> Any:
    return SimpleNamespace(command=mav.MAV_CMD_USER_1, param1=0.0, param2=action)


def test_gateway_brake_release_denied_with_statustext() -> None:
    ext, texts, can = _ext(AckResult.DENIED)
    assert ext.on_command(_cmd(1)) == mav.MAV_RESULT_DENIED
    assert can.sent == [(1, CMGCommand.BRAKE, 0)]
    assert texts and "not at speed" in texts[-1]


def test_gateway_command_accepted_and_bad_action() -> None:
    ext, texts, can = _ext(AckResult.ACCEPTED)
    assert ext.on_command(_cmd(3)) == mav.MAV_RESULT_ACCEPTED
    assert can.sent == [(1, CMGCommand.MODE, 2)]
    assert ext.on_command(_cmd(9)) == mav.MAV_RESULT_DENIED and "unknown" in texts[-1]
    assert ext.on_command(SimpleNamespace(command=mav.MAV_CMD_USER_2)) is None


def test_gateway_reports_encoder_jumps() -> None:
    ext, texts, _ = _ext(AckResult.ACCEPTED)
    ext.on_frame(Frame("CMG_TLM_STATE", 1, {"seq": 1, "speed": 6286, "mode": 2, "brakes": 0,
                                           "enc_jumps": 2}))
    assert "2 encoder jump" in texts[-1]
    assert abs(ext.cmg[1].rpm - 400) < 1


def test_hinf_tick_cycles_follow_the_programs_multiply_accumulates() -> None:
    """An H∞ tick is costed by the terms the program runs (43 multiply-accumulates in the
    shipped design, 4 × mul16 each, as the UGV controller costs its own), not a fixed
    count; a speed-loop tick by its PID."""
    from firmware_sim.node import NodeState

    fw = node()
    prog = fw.fixed.program
    assert fw.macs == sum(len(st.terms) for st in prog.statements) == 43
    fw.state = NodeState.ARMED
    fw.auto = False
    fw.mode = CMGMode.SPEED
    c = fw.cycles
    assert fw.control() == 3 * c.mul16 + 14 * c.alu32
    fw._enter_hinf()
    assert fw.mode == CMGMode.HINF
    assert fw.control() == 43 * 4 * c.mul16 + 40 * c.alu32
