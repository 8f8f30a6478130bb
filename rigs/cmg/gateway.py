"""Gateway extension for the ECP 750 CMG controller node (``rigs.cmg.firmware``).

Telemetry (NAMED_VALUE_FLOAT, at most every ``period_s``, from the node's CMG_TLM_* and
CMG_DAC frames): ``CMG_TH1``, ``CMG_TH2`` gimbal angles (rad), ``CMG_REF1``, ``CMG_REF2``
references (rad), ``CMG_RPM`` rotor speed (rpm), ``CMG_U3``, ``CMG_U4`` control efforts
(torques T3, T4 in N·m from the DAC counts), ``CMG_MODE`` (0 idle, 1 speed loop, 2 H∞),
``CMG_JMP`` encoder jumps flagged. A growing jump count is reported with a STATUSTEXT.

Command (COMMAND_LONG, answered with COMMAND_ACK): ``MAV_CMD_USER_1`` (31010), "CMG control":
param1 node ID (0: the CMG node seen on the bus), param2 action: 1 release the gimbal brakes,
2 engage them, 3 switch to the H∞ controller, 4 back to the speed loop. The node decides; a
refusal is MAV_RESULT_DENIED plus a STATUSTEXT saying why (rotor not at speed, brakes on).
References and the controller realization are node parameters (``N<n>_REF1``, ``N<n>_REF2``
in rad, ``N<n>_CTRL``), set with PARAM_SET; the core gateway turns a refused value into
PARAM_VALUE (old value) + STATUSTEXT.
"""

from __future__ import annotations

import math
import time
from typing import Any

from pymavlink.dialects.v20 import common as mav

from firmware_sim.node import AckResult
from gateway.api import GatewayServiceAPI
from gateway.extensions import GatewayExtension
from hil.errors import PeerTimeoutError
from hil.protocol.codec import Frame
from rigs.cmg.params import RPM, CMGParams

__all__ = ["ACTIONS", "CMGExtension", "CMGTelemetry"]

_P = CMGParams()
BRAKE_CMD, MODE_CMD = 32, 33
#: param2 of MAV_CMD_USER_1 → (NODE_CMD command, arg, description)
ACTIONS: dict[int, tuple[int, int, str]] = {
    1: (BRAKE_CMD, 0, "brake release"),
    2: (BRAKE_CMD, 1, "brake engage"),
    3: (MODE_CMD, 2, "switch to H-inf"),
    4: (MODE_CMD, 1, "switch to speed loop"),
}
_RESULT = {
    AckResult.ACCEPTED: mav.MAV_RESULT_ACCEPTED,
    AckResult.DENIED: mav.MAV_RESULT_DENIED,
    AckResult.UNSUPPORTED: mav.MAV_RESULT_UNSUPPORTED,
    AckResult.FAILED: mav.MAV_RESULT_FAILED,
}


class CMGTelemetry:
    """The latest CMG state the gateway has seen (SI units)."""

    def __init__(self, node: int) -> None:
        self.node = node
        self.theta = (0.0, 0.0)
        self.ref = (0.0, 0.0)
        self.rpm = 0.0
        self.torque = (0.0, 0.0)  # T3, T4, N·m
        self.mode = 0
        self.brakes = 3
        self.enc_jumps = 0
        self.period_s = 4.42e-3


class CMGExtension(GatewayExtension):
    """CMG telemetry and commands (see the module docstring)."""

    name = "cmg"

    def __init__(self, svc: GatewayServiceAPI, *, period_s: float = 0.1) -> None:
        super().__init__(svc)
        self.cmg: dict[int, CMGTelemetry] = {}
        self.period_s = period_s
        self._next = time.monotonic()
        self._jumps_reported: dict[int, int] = {}

    def _tlm(self, node: int) -> CMGTelemetry:
        t = self.cmg.get(node)
        if t is None:
            t = self.cmg[node] = CMGTelemetry(node)
        return t

    def claims(self, name: str) -> bool:
        return name.startswith("CMG_")

    def on_frame(self, frame: Frame) -> None:
        name = frame.name
        if not name.startswith("CMG_") or frame.node == 0:
            return
        if name == "CMG_TLM_ANG":
            t = self._tlm(frame.node)
            t.theta = (frame["theta1"] / _P.k_e1, frame["theta2"] / _P.k_e2)
        elif name == "CMG_TLM_REF":
            t = self._tlm(frame.node)
            t.ref = (frame["ref1"] / _P.k_e1, frame["ref2"] / _P.k_e2)
        elif name == "CMG_TLM_STATE":
            t = self._tlm(frame.node)
            t.rpm = frame["speed"] / (_P.k_e4 * t.period_s) / RPM
            t.mode, t.brakes, t.enc_jumps = frame["mode"], frame["brakes"], frame["enc_jumps"]
            seen = self._jumps_reported.get(frame.node, 0)
            if t.enc_jumps > seen:
                self._jumps_reported[frame.node] = t.enc_jumps
                self.svc.statustext(4, f"CMG node {frame.node}: {t.enc_jumps - seen} encoder "
                                       "jump(s) flagged")
        elif name == "CMG_DAC":
            t = self._tlm(frame.node)
            t.torque = (frame["dac3"] * _P.k_u3, frame["dac4"] * _P.k_u4)

    def periodic(self, now: float) -> None:
        if now < self._next or not self.cmg:
            return
        self._next = now + self.period_s
        t_ms = int(now * 1000) & 0xFFFFFFFF
        send = self.svc.mav.named_value_float_send
        for t in self.cmg.values():
            for key, v in (("CMG_TH1", t.theta[0]), ("CMG_TH2", t.theta[1]),
                           ("CMG_REF1", t.ref[0]), ("CMG_REF2", t.ref[1]),
                           ("CMG_RPM", t.rpm), ("CMG_U3", t.torque[0]),
                           ("CMG_U4", t.torque[1]), ("CMG_MODE", float(t.mode)),
                           ("CMG_JMP", float(t.enc_jumps))):
                send(t_ms, key.encode(), float(v))

    def on_command(self, msg: Any) -> int | None:
        if msg.command != mav.MAV_CMD_USER_1:
            return None
        p1, p2 = msg.param1, msg.param2
        if not (math.isfinite(p1) and math.isfinite(p2)) or int(p2) not in ACTIONS \
                or p2 != int(p2):
            self.svc.statustext(4, f"CMG command: action {p2} unknown (1..4)")
            return int(mav.MAV_RESULT_DENIED)
        node = int(p1) if p1 >= 1 else (min(self.cmg) if self.cmg else 0)
        if node not in self.cmg:
            self.svc.statustext(4, f"CMG command: no CMG node {node}")
            return int(mav.MAV_RESULT_DENIED)
        cmd, arg, what = ACTIONS[int(p2)]
        try:
            r = self.svc.can.command(node, cmd, arg)
        except PeerTimeoutError:
            self.svc.statustext(3, f"CMG node {node}: no answer to {what}")
            return int(mav.MAV_RESULT_FAILED)
        if r != AckResult.ACCEPTED:
            t = self.cmg[node]
            why = (f"rotor {t.rpm:.0f} rpm, not at speed" if cmd == BRAKE_CMD
                   else "brakes on or rotor not at speed")
            self.svc.statustext(4, f"CMG {what} refused: {why}")
        return int(_RESULT[r])
