"""Gateway extension for the tri-rotor UGV (``rigs.ugv.controller``, ``rigs.ugv.arm``).

Telemetry, registered when the first UGV frame is seen (so a bench without a UGV is unchanged):

* ATTITUDE (10 Hz by default, MAV_CMD_SET_MESSAGE_INTERVAL changes it): roll and roll speed
  (rad, rad/s) from the balance controller's ``UGV_TLM_ATT``; pitch, yaw and their rates 0
  (the vehicle is restrained to roll);
* NAMED_VALUE_FLOAT (10 Hz): ``UGV_W1``..``UGV_W3`` rotor speeds (rad/s) and ``UGV_S1``..
  ``UGV_S3`` servo angles (rad) from the arm nodes' ``UGV_ARM_TLM``; ``UGV_TAU`` roll torque
  command (N·m), ``UGV_LAW`` (0 RFL, 1 Jacobian), ``UGV_SAT`` (1 while rotors saturate).

Parameters: the node's own (``N1_CTRL`` law, ``N1_KSCALE`` H∞ gain scale, ``N1_TAU_MAX``
torque limit, ...) through the core's PARAM_SET/PARAM_VALUE; a value out of range is refused
by the node's store.

Command (COMMAND_LONG ``MAV_CMD_USER_2`` = 31011, answered with COMMAND_ACK), param1 action:

1. select law, param2 0 RFL / 1 Jacobian → NODE_CMD 48; the node refuses (DENIED) while its
   rotors saturate or when not armed;
2. inject the paper's output disturbance, param2 peak in rad (0 < peak ≤ 0.13) → NODE_CMD 49
   (mrad); refused here when out of range (DENIED + STATUSTEXT), by the node when not armed
   or already injecting;
3. arm the UGV nodes (arms first, then the balance controller); refused when the last roll
   seen exceeds ``ARM_MAX_ROLL`` (0.3 rad: beyond it the rotors cannot right the vehicle);
4. disarm the UGV nodes (always accepted).

A refusal is MAV_RESULT_DENIED with a STATUSTEXT saying why. param3 is the balance
controller's node ID (0: the one seen on the bus).
"""

from __future__ import annotations

import math
import time
from typing import Any

from pymavlink.dialects.v20 import common as mav

from firmware_sim.node import AckResult, NodeCommand
from gateway.api import GatewayServiceAPI
from gateway.extensions import GatewayExtension
from hil.errors import PeerTimeoutError
from hil.protocol.codec import Frame

__all__ = ["ARM_MAX_ROLL", "UGV_CMD", "UGVExtension"]

UGV_CMD = 31011  # MAV_CMD_USER_2 (MAV_CMD_USER_1 is the CMG's)
LAW_CMD, INJECT_CMD = 48, 49
ARM_MAX_ROLL = 0.3
INJECT_MAX_RAD = 0.13
Q16, Q12, Q4 = 2.0 ** -16, 2.0 ** -12, 2.0 ** -4
FLAG_SAT = 2
_RESULT = {
    AckResult.ACCEPTED: mav.MAV_RESULT_ACCEPTED,
    AckResult.DENIED: mav.MAV_RESULT_DENIED,
    AckResult.UNSUPPORTED: mav.MAV_RESULT_UNSUPPORTED,
    AckResult.FAILED: mav.MAV_RESULT_FAILED,
}


class UGVExtension(GatewayExtension):
    """UGV telemetry and commands (see the module docstring)."""

    name = "ugv"

    def __init__(self, svc: GatewayServiceAPI, *, period_s: float = 0.1) -> None:
        super().__init__(svc)
        self.period_s = period_s
        self.ctrl_node = 0
        self.roll = 0.0
        self.rate = 0.0
        self.law = 0
        self.flags = 0
        self.tau = 0.0
        self.omega: dict[int, float] = {}
        self.servo: dict[int, float] = {}
        self._registered = False
        self._next = time.monotonic()
        self.refused = 0

    def _register(self) -> None:
        if not self._registered:
            self._registered = True
            self.svc.register_stream(mav.MAVLINK_MSG_ID_ATTITUDE, self._attitude, 0.1)

    def _attitude(self) -> None:
        t_ms = int(time.monotonic() * 1000) & 0xFFFFFFFF
        self.svc.mav.attitude_send(t_ms, self.roll, 0.0, 0.0, self.rate, 0.0, 0.0)

    def claims(self, name: str) -> bool:
        return name.startswith("UGV_TLM") or name == "UGV_ARM_TLM"

    def on_frame(self, frame: Frame) -> None:
        n = frame.name
        if not n.startswith("UGV_TLM") and n != "UGV_ARM_TLM":
            return
        self._register()
        if n == "UGV_TLM_ATT":
            self.ctrl_node = frame.node
            self.roll, self.rate = frame["phi"] * Q16, frame["p"] * Q16
            self.law, self.flags = frame["law"], frame["flags"]
        elif n == "UGV_TLM_CTRL":
            self.tau = frame["tau"] * Q12
        else:
            self.omega[frame.node] = frame["omega"] * Q4
            self.servo[frame.node] = frame["servo"] * Q12

    def periodic(self, now: float) -> None:
        if not self._registered or now < self._next:
            return
        self._next = now + self.period_s
        t_ms = int(now * 1000) & 0xFFFFFFFF
        send = self.svc.mav.named_value_float_send
        for i, node in enumerate(sorted(self.omega)):
            send(t_ms, f"UGV_W{i + 1}".encode(), float(self.omega[node]))
            send(t_ms, f"UGV_S{i + 1}".encode(), float(self.servo[node]))
        send(t_ms, b"UGV_TAU", float(self.tau))
        send(t_ms, b"UGV_LAW", float(self.law))
        send(t_ms, b"UGV_SAT", 1.0 if self.flags & FLAG_SAT else 0.0)

    def stats(self) -> dict[str, int]:
        return {"ugv_refused": self.refused}

    def _deny(self, why: str) -> int:
        self.refused += 1
        self.svc.statustext(4, f"UGV: {why}")
        return int(mav.MAV_RESULT_DENIED)

    def _node_cmd(self, node: int, cmd: int, arg: int, what: str) -> AckResult | None:
        try:
            return self.svc.can.command(node, cmd, arg)
        except PeerTimeoutError:
            self.svc.statustext(3, f"UGV node {node}: no answer to {what}")
            return None

    def on_command(self, msg: Any) -> int | None:
        if msg.command != UGV_CMD:
            return None
        p1, p2, p3 = msg.param1, msg.param2, msg.param3
        if not all(math.isfinite(v) for v in (p1, p2, p3)) or p1 not in (1, 2, 3, 4):
            return self._deny(f"action {p1} unknown (1 law, 2 inject, 3 arm, 4 disarm)")
        node = int(p3) if p3 >= 1 else self.ctrl_node
        if node not in self.svc.can.nodes:
            return self._deny(f"no balance controller node {node}")
        action = int(p1)
        if action == 1:
            if p2 not in (0, 1):
                return self._deny(f"law {p2} unknown (0 RFL, 1 Jacobian)")
            r = self._node_cmd(node, LAW_CMD, int(p2), "select law")
            if r is None:
                return int(mav.MAV_RESULT_FAILED)
            if r != AckResult.ACCEPTED:
                sat = "rotors saturated" if self.flags & FLAG_SAT else "not armed or saturated"
                self._deny(f"law switch refused: {sat}")
            return int(_RESULT[r])
        if action == 2:
            if not 0.0 < p2 <= INJECT_MAX_RAD:
                return self._deny(f"disturbance {p2} rad outside (0, {INJECT_MAX_RAD}]")
            r = self._node_cmd(node, INJECT_CMD, max(1, round(p2 * 1000)), "inject")
            if r is None:
                return int(mav.MAV_RESULT_FAILED)
            if r != AckResult.ACCEPTED:
                self._deny("inject refused: not armed or already injecting")
            return int(_RESULT[r])
        if action == 3 and abs(self.roll) > ARM_MAX_ROLL:
            return self._deny(f"arm refused: roll {self.roll:.3f} rad beyond {ARM_MAX_ROLL}")
        cmd = NodeCommand.ARM if action == 3 else NodeCommand.DISARM
        worst = AckResult.ACCEPTED
        for n in [*sorted(self.omega), node]:
            r = self._node_cmd(n, int(cmd), 0, "arm" if action == 3 else "disarm")
            if r is None:
                return int(mav.MAV_RESULT_FAILED)
            if r != AckResult.ACCEPTED:
                worst = r
        return int(_RESULT[worst])
