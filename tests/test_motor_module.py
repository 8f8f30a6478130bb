"""The motor-module firmware as pure logic: FIFO, parameters, commands, watchdogs."""

from __future__ import annotations

from pathlib import Path

import can

from firmware_sim.eeprom import ParamStatus
from firmware_sim.node import Fault, NodeCommand, NodeState
from firmware_sim.runner import make_node
from hil.protocol.codec import Codec, Frame

C = Codec()


def node(tmp_path: Path | None = None) -> object:
    return make_node("motor_module", 1, store=tmp_path / "ee.json" if tmp_path else None)


def sent(n: object) -> list[Frame]:
    out = []
    for m in n.tx + n.tx_last:  # type: ignore[attr-defined]
        f = C.decode(m)
        assert isinstance(f, Frame)
        out.append(f)
    n.tx.clear()  # type: ignore[attr-defined]
    n.tx_last.clear()  # type: ignore[attr-defined]
    return out


def feed(n: object, *msgs: can.Message) -> None:
    for m in msgs:
        n.receive(m)  # type: ignore[attr-defined]
    n.service()  # type: ignore[attr-defined]


def arm(n: object) -> None:
    feed(n, C.encode("NODE_CMD", 1, command=NodeCommand.ARM, seq=1, arg=0))
    assert n.state == NodeState.ARMED  # type: ignore[attr-defined]
    sent(n)


def test_fifo_overflow_is_counted() -> None:
    n = node()
    msg = C.encode("MOTOR_SPEED", 1, seq=0, counts=5, flags=0)
    results = [n.receive(msg) for _ in range(20)]  # type: ignore[attr-defined]
    assert results.count(True) == 16 and n.rx_overflow == 4  # type: ignore[attr-defined]


def test_malformed_and_foreign_frames_are_counted_and_dropped() -> None:
    n = node()
    feed(n, can.Message(arbitration_id=0x101, data=b"\x00", is_extended_id=False),
         can.Message(arbitration_id=0x7E1, data=b"", is_extended_id=False),
         C.encode("MOTOR_SPEED", 2, seq=0, counts=5, flags=0))
    assert n.malformed == 2 and n.foreign == 1 and n.speed == 0  # type: ignore[attr-defined]
    n.tick()  # type: ignore[attr-defined]
    status = [f for f in sent(n) if f.name == "NODE_STATUS"]
    assert not status or status[0]["malformed"] == 2


def test_param_protocol(tmp_path: Path) -> None:
    n = node(tmp_path)
    feed(n, C.encode("PARAM_REQ", 1, op=2, index=0, seq=1, value=0))
    out = sent(n)
    name = b"".join(bytes(f[f"c{i}"] for i in range(6)) for f in out if f.name == "PARAM_NAME")
    assert name.rstrip(b"\0") == b"KP"
    resp = out[-1]
    assert resp.name == "PARAM_RESP" and resp["value"] == 10240 and resp["frac_bits"] == 10
    # out of range: refused with the protocol's status, value unchanged
    idx = n.params.index("SPD_MAX")  # type: ignore[attr-defined]
    feed(n, C.encode("PARAM_REQ", 1, op=1, index=idx, seq=2, value=999))
    resp = sent(n)[-1]
    assert resp["status"] == ParamStatus.OUT_OF_RANGE and resp["value"] == 120
    # a good write is applied to the controller and persisted
    feed(n, C.encode("PARAM_REQ", 1, op=1, index=0, seq=3, value=2048))
    assert sent(n)[-1]["status"] == ParamStatus.OK
    assert n.pid.kp == 2048  # type: ignore[attr-defined]
    assert make_node("motor_module", 1, store=tmp_path / "ee.json").params.get("KP") == 2048
    feed(n, C.encode("PARAM_REQ", 1, op=0, index=77, seq=4, value=0))
    assert sent(n)[-1]["status"] == ParamStatus.UNKNOWN
    feed(n, C.encode("PARAM_REQ", 1, op=3, index=0, seq=5, value=0))
    assert sent(n)[-1]["status"] == ParamStatus.BAD_OP


def test_speed_loop_outputs_and_seq_echo() -> None:
    n = node()
    arm(n)
    feed(n, C.encode("MOTOR_SETPOINT", 1, setpoint=60, seq=1, ack_req=1))
    ack = sent(n)
    assert ack[0].name == "CMD_ACK" and ack[0]["result"] == 0
    feed(n, C.encode("MOTOR_SPEED", 1, seq=1234, counts=0, flags=0))
    n.tick()  # type: ignore[attr-defined]
    out = sent(n)
    assert out[-1].name == "MOTOR_PWM"  # the actuator frame is always the last one
    # (KP + KI)·e in Q10, rounded: (10240 + 148)·60 / 1024 = 608.67 → 609
    assert out[-1]["seq"] == 1234 and out[-1]["duty"] == 609
    # setpoint above SPD_MAX is denied and not taken
    feed(n, C.encode("MOTOR_SETPOINT", 1, setpoint=150, seq=2, ack_req=1))
    assert sent(n)[0]["result"] == 1 and n.setpoint == 60  # type: ignore[attr-defined]


def test_sensor_watchdog_failsafe() -> None:
    n = node()
    arm(n)
    feed(n, C.encode("MOTOR_SETPOINT", 1, setpoint=60, seq=1, ack_req=0),
         C.encode("MOTOR_SPEED", 1, seq=1, counts=0, flags=0))
    duties = []
    for _ in range(60):  # WDG_SENS = 50 ticks without a speed frame
        n.tick()  # type: ignore[attr-defined]
        duties += [f["duty"] for f in sent(n) if f.name == "MOTOR_PWM"]
    assert n.state == NodeState.FAULT and n.fault & Fault.SENSOR_TIMEOUT  # type: ignore[attr-defined]
    assert duties[0] > 0 and duties[-1] == 0
    assert duties.index(0) == 50
    # arming is denied until the fault is cleared
    feed(n, C.encode("NODE_CMD", 1, command=NodeCommand.ARM, seq=9, arg=0))
    assert sent(n)[-1]["result"] == 1
    feed(n, C.encode("NODE_CMD", 1, command=NodeCommand.CLEAR_FAULT, seq=10, arg=0))
    assert n.state == NodeState.DISARMED  # type: ignore[attr-defined]


def test_setpoint_watchdog() -> None:
    n = node()
    arm(n)
    feed(n, C.encode("MOTOR_SETPOINT", 1, setpoint=60, seq=1, ack_req=0))
    for _ in range(501):
        feed(n, C.encode("MOTOR_SPEED", 1, seq=0, counts=50, flags=0))
        n.tick()  # type: ignore[attr-defined]
        sent(n)
    assert n.fault & Fault.SETPOINT_TIMEOUT and n.duty == 0  # type: ignore[attr-defined]


def test_cycle_budget_reports_load_and_overruns() -> None:
    n = node()
    arm(n)
    feed(n, C.encode("MOTOR_SPEED", 1, seq=0, counts=0, flags=0))
    n.tick()  # type: ignore[attr-defined]
    load_1k = n.cpu_load  # type: ignore[attr-defined]
    assert 20 <= load_1k <= 100 and n.overruns == 0  # type: ignore[attr-defined]
    fast = make_node("motor_module", 1, period_s=1e-4)  # 10 kHz: more work than the PIC has
    arm(fast)
    feed(fast, C.encode("MOTOR_SPEED", 1, seq=0, counts=0, flags=0))
    fast.tick()  # type: ignore[attr-defined]
    assert fast.overruns == 1 and fast.cpu_load > 100  # type: ignore[attr-defined]


def test_toolchain_realization_by_name_runs_the_same_bits() -> None:
    """The firmware binding: a scenario can name any toolchain realization; the toolchain's
    FixedPID configured as the built-in Q5.10 PID gives the same duty every tick."""
    import random

    spec = {"realization": "pid", "kp": 10240, "ki": 148, "kd": 600, "frac": 10,
            "out_min": 0, "out_max": 1023, "i_limit": 1023, "d_shift": 2}
    a = make_node("motor_module", 1)
    a.params.set("KD", 600)  # type: ignore[attr-defined]
    a.on_param_changed(a.params.table[a.params.index("KD")])  # type: ignore[attr-defined]
    b = make_node("motor_module", 1, options={"controller": spec})
    assert type(b.law).__name__ == "FixedPID"  # type: ignore[attr-defined]
    rng = random.Random(7)
    for n in (a, b):
        arm(n)
    sp = 0
    for k in range(3000):
        if k % 300 == 0:
            sp = rng.randint(0, 120)
        y = rng.randint(0, 130)
        duties = []
        for n in (a, b):
            feed(n, C.encode("MOTOR_SETPOINT", 1, setpoint=sp, seq=k & 0xFF, ack_req=0),
                 C.encode("MOTOR_SPEED", 1, seq=k, counts=y, flags=0))
            n.tick()  # type: ignore[attr-defined]
            duties.append([f["duty"] for f in sent(n) if f.name == "MOTOR_PWM"])
        assert duties[0] == duties[1], k


def test_unknown_firmware_option_is_refused() -> None:
    import pytest

    from hil.errors import ConfigError

    with pytest.raises(ConfigError, match="motor_module"):
        make_node("motor_module", 1, options={"warp": 9})
