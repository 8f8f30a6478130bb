"""The UGV nodes in process: integer arithmetic against floats, frames, refusals, the twin."""

from __future__ import annotations

import math
import random
from typing import Any

import pytest

from firmware_sim.eeprom import ParamStore
from firmware_sim.node import AckResult, NodeCommand
from hil.protocol.codec import Codec, Frame
from rigs.ugv.arm import ArmNode
from rigs.ugv.controller import (
    CHI0,
    G_Q4,
    BalanceController,
    UGVCommand,
    alpha_q12,
    iatan2,
    iroot4,
    omega_servo_of_tau,
)
from rigs.ugv.params import allocation_exact
from rigs.ugv.plant import UGVParams, allocation, commands_of_chi

CODEC = Codec()
P = UGVParams()


@pytest.mark.parametrize("changes", [{}, {"F_z": 7.5}, {"l_arm": 0.17, "r_w": 0.3},
                                     {"k_f": 1.3e-5, "k_t": 3e-7}, {"M": 4.2, "g": 9.80665}])
def test_exact_allocation_rounds_to_the_float_solution_integers(changes: dict[str, float]
                                                                ) -> None:
    """The node's integer allocation (exact rationals, no numpy at start) is the integers the
    float solve (numpy, :func:`rigs.ugv.plant.allocation`) rounds to, and within its rounding
    errors of it."""
    p = UGVParams(**changes)
    chi0_f, g_f = allocation(p)
    chi0_x, g_x = allocation_exact(p)
    assert [round(float(v)) for v in chi0_f] == [round(v) for v in chi0_x]
    assert [round(float(v) * 16) for v in g_f] == [round(v * 16) for v in g_x]
    scale = max(abs(float(v)) for v in chi0_f)
    assert max(abs(float(a) - float(b)) for a, b in zip(chi0_f, chi0_x, strict=True)) \
        < 1e-9 * scale
    if not changes:
        assert [round(float(v)) for v in chi0_f] == CHI0
        assert [round(float(v) * 16) for v in g_f] == G_Q4


def test_integer_atan2_root_and_rfl_term_against_floats() -> None:
    rng = random.Random(5)
    for _ in range(2000):
        y, x = rng.randint(-900_000, 900_000), rng.randint(-900_000, 900_000)
        err = abs(iatan2(y, x) / 4096 - math.atan2(y, x))
        assert min(err, 2 * math.pi - err) < 2 ** -11
        s = rng.randint(0, 10**12)
        assert abs(iroot4(s) / 16 - s ** 0.25) < 0.07
    assert iatan2(0, 0) == 0
    mgr = P.M * P.g * P.r_w
    for phi in (-0.5, -0.18, 0.0, 0.05, 0.18, 0.4):
        a = alpha_q12(round(phi * 65536)) / 4096
        assert a == pytest.approx(mgr * (phi - math.sin(phi)), abs=2e-3)
    assert alpha_q12(round(0.18 * 65536)) > 0


@pytest.mark.parametrize("tau", [-4.5, -1.0, 0.02, 1.7, 4.5])
def test_allocation_on_the_mcu_matches_the_float_allocation(tau: float) -> None:
    om, th = omega_servo_of_tau(tau)
    chi0, g = allocation(P)
    omf, thf = commands_of_chi(chi0 + g * tau)
    for i in range(3):
        assert om[i] == pytest.approx(float(omf[i]), abs=0.2)
        d = abs(th[i] - float(thf[i]))
        assert min(d, 2 * math.pi - d) < 2e-3


def _ctl() -> BalanceController:
    return BalanceController(1, ParamStore(BalanceController.table()), 0.005)


def _answers(node: BalanceController | ArmNode, name: str) -> list[Frame]:
    out = []
    for m in node.tx + node.tx_last:
        f = CODEC.decode(m)
        assert isinstance(f, Frame)
        if f.name == name:
            out.append(f)
    node.tx.clear()
    node.tx_last.clear()
    return out


def _cmd(node: BalanceController, command: int, arg: int) -> int:
    node.receive(CODEC.encode("NODE_CMD", 1, command=command, seq=7, arg=arg))
    node.service()
    acks = _answers(node, "CMD_ACK")
    assert len(acks) == 1 and acks[0]["command"] == command
    return int(acks[0]["result"])


def _tick(node: BalanceController, phi: float, seq: int) -> list[Frame]:
    node.receive(CODEC.encode("UGV_ATT", 1, seq=seq, phi=round(phi * 65536), p=0))
    node.service()
    node.tick()
    return _answers(node, "UGV_ARM_CMD")


def test_law_switch_is_refused_while_saturated_and_inject_out_of_range() -> None:
    c = _ctl()
    assert _cmd(c, UGVCommand.LAW, 1) == AckResult.DENIED  # not armed
    assert _cmd(c, NodeCommand.ARM, 0) == AckResult.ACCEPTED
    cmds = _tick(c, 0.18, 1)  # the linear law asks far more torque than the rotors give
    assert [f.node for f in cmds] == [2, 3, 4] and all(f["seq"] == 1 for f in cmds)
    assert c.saturated and c.tau == -c.tau_max  # ν clamped at TAU_MAX (4.8 N·m)
    assert cmds[0]["omega_ref"] > 850 * 16 and c.sat_ticks == 1
    assert _cmd(c, UGVCommand.LAW, 1) == AckResult.DENIED
    assert c.law == 0
    assert _cmd(c, UGVCommand.INJECT, 131) == AckResult.DENIED
    assert _cmd(c, UGVCommand.INJECT, 0) == AckResult.DENIED
    assert _cmd(c, UGVCommand.LAW, 2) == AckResult.DENIED
    for k in range(60):  # upright and quiet: the saturation hold runs out
        _tick(c, 0.0, 2 + k)
    for k in range(400):
        _tick(c, 0.0, 62 + k)
    assert not c.saturated
    assert _cmd(c, UGVCommand.LAW, 1) == AckResult.ACCEPTED and c.law == 1
    assert c.params.get("CTRL") == 1
    assert _cmd(c, UGVCommand.INJECT, 50) == AckResult.ACCEPTED
    assert _cmd(c, UGVCommand.INJECT, 50) == AckResult.DENIED  # already injecting


def test_arm_node_inverts_the_dc_gains_and_is_safe_when_disarmed() -> None:
    a = ArmNode(3, ParamStore(ArmNode.table()), 0.005)

    def cmd(om: float, th: float, armed: bool) -> Frame:
        a.receive(CODEC.encode("UGV_ARM_CMD", 3, seq=9, omega_ref=round(om * 16),
                               servo_ref=round(th * 4096), flags=int(armed)))
        a.service()
        a.tick()
        (d,) = _answers(a, "UGV_DRIVE")
        return d

    d = cmd(500.0, 1.0, True)
    assert d["vbl"] == 0 and d["seq"] == 9  # node not armed: safe
    a.receive(CODEC.encode("NODE_CMD", 3, command=NodeCommand.ARM, seq=1, arg=0))
    a.service()
    a.tx.clear()
    d = cmd(500.0, 1.0, True)
    assert d["vbl"] / 16 * P.k_bl * P.tau_bl == pytest.approx(500.0, abs=0.05)
    assert d["vs"] / 2 * P.k_s * P.tau_s == pytest.approx(1.0, abs=2e-4)
    d = cmd(1000.0, -3.5, True)  # beyond the limits: clamped and flagged
    assert d["vbl"] / 16 * P.k_bl * P.tau_bl == pytest.approx(900.0, abs=0.05)
    assert d["vs"] / 2 * P.k_s * P.tau_s == pytest.approx(-math.pi, abs=1e-3)
    assert d["flags"] == 1 | 2 | 4
    held = d["vs"]
    d = cmd(500.0, 1.0, False)  # the controller says disarmed: rotor off, servo held
    assert d["vbl"] == 0 and d["vs"] == held


def test_in_process_twin_balances_both_laws() -> None:
    from rigs.ugv.twin import run_twin

    for ctrl in (0, 1):
        r = run_twin({"phi0": 0.18, "substeps": 4}, 600, 0.005, ctrl=ctrl, impl=0)
        assert abs(r["phi"][-1]) < 0.02  # 3 s: back to within 20 mrad (the ~1 s tail)
        assert max(abs(r["phi"][200:])) < 0.1 and max(r["omega1"]) <= 900.0


class _Can:
    def __init__(self, result: AckResult) -> None:
        self.result = result
        self.sent: list[tuple[int, int, int]] = []
        self.nodes = {1: None, 2: None, 3: None, 4: None}

    def command(self, node: int, cmd: int, arg: int = 0) -> AckResult:
        self.sent.append((node, cmd, arg))
        return self.result


def _ext(result: AckResult) -> tuple[Any, list[str], _Can, list[Any]]:
    from types import SimpleNamespace

    from rigs.ugv.gateway import UGVExtension

    can, texts, sent = _Can(result), [], []
    mav_out = SimpleNamespace(attitude_send=lambda *a: sent.append(("ATT", a)),
                              named_value_float_send=lambda *a: sent.append(("NVF", a)))
    streams: dict[int, Any] = {}
    svc = SimpleNamespace(can=can, statustext=lambda sev, text: texts.append(text), mav=mav_out,
                          register_stream=lambda mid, f, iv: streams.setdefault(mid, f))
    ext = UGVExtension(svc)
    ext.on_frame(Frame("UGV_TLM_ATT", 1, {"phi": round(0.1 * 65536), "p": -65536, "law": 0,
                                          "flags": 3}))
    for n in (2, 3, 4):
        ext.on_frame(Frame("UGV_ARM_TLM", n, {"omega": 16 * 400, "servo": 4096, "vbl": 0,
                                              "vs": 0}))
    streams[30]()  # ATTITUDE, registered on the first UGV frame
    return ext, texts, can, sent


def _mav(action: float, arg: float = 0.0) -> Any:
    from types import SimpleNamespace

    from rigs.ugv.gateway import UGV_CMD

    return SimpleNamespace(command=UGV_CMD, param1=action, param2=arg, param3=0.0)


def test_gateway_telemetry_commands_and_refusals() -> None:
    from pymavlink.dialects.v20 import common as mav

    ext, texts, can, sent = _ext(AckResult.DENIED)
    (att,) = [a for k, a in sent if k == "ATT"]
    assert att[1] == pytest.approx(0.1, abs=1e-4) and att[4] == pytest.approx(-1.0)
    ext.periodic(1e9)
    names = {a[1] for k, a in sent if k == "NVF"}
    assert {b"UGV_W1", b"UGV_S3", b"UGV_TAU", b"UGV_LAW", b"UGV_SAT"} <= names
    # the node refuses the law switch (saturated): DENIED and why
    assert ext.on_command(_mav(1, 1)) == mav.MAV_RESULT_DENIED
    assert can.sent == [(1, 48, 1)] and "saturated" in texts[-1]
    # bad input refused by the gateway itself: nothing goes to CAN
    for bad in (_mav(2, 0.2), _mav(2, -0.01), _mav(1, 3), _mav(7), _mav(float("nan"))):
        assert ext.on_command(bad) == mav.MAV_RESULT_DENIED
    assert len(can.sent) == 1
    ext.roll = 0.5
    assert ext.on_command(_mav(3)) == mav.MAV_RESULT_DENIED and "roll" in texts[-1]
    ok, _, can2, _ = _ext(AckResult.ACCEPTED)
    assert ok.on_command(_mav(2, 0.13)) == mav.MAV_RESULT_ACCEPTED
    assert ok.on_command(_mav(3)) == mav.MAV_RESULT_ACCEPTED
    assert can2.sent == [(1, 49, 130), (2, 1, 0), (3, 1, 0), (4, 1, 0), (1, 1, 0)]
    from types import SimpleNamespace

    assert ext.on_command(SimpleNamespace(command=31010)) is None  # not ours (the CMG's)


def test_float_twin_is_built_when_impl_asks_for_it_and_starts_from_zero() -> None:
    """IMPL = 1: the float twins (numpy) are built on first use, from zero state, and see
    every tick's input from then on, as twins built at start and reset on arm did."""
    import numpy as np

    from firmware_sim.float_twin import FloatStateSpace
    from rigs.ugv.realize import LAWS, controller_payload

    store = ParamStore(BalanceController.table())
    store.write(store.index("IMPL"), 1)
    c = BalanceController(1, store, 0.005)
    assert c._floats is None  # not built at start
    assert _cmd(c, NodeCommand.ARM, 0) == AckResult.ACCEPTED
    refs = [FloatStateSpace(controller_payload()[law]["kd"], 32767) for law in LAWS]
    for k, phi in enumerate((0.05, 0.04, 0.02, -0.01, 0.0, 0.03)):
        _tick(c, phi, k + 1)
        for r in refs:
            r.step_vec([-round(phi * 65536)])
    assert c._floats is not None
    for mine, ref in zip(c.floats, refs, strict=True):
        assert np.array_equal(mine.x, ref.x) and np.any(mine.x != 0.0)
