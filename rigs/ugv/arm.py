"""The UGV arm node (``ugv_arm``): one MCU per rotor group, driving its ESC and its servo.

One node kind for both actuators of an arm (three instances, nodes 2, 3, 4 = rotors 1, 2, 3):
on the vehicle each arm carries a BLDC and a tilt servo side by side, so one driver board per
arm is the natural wiring, and one kind instead of two (ESC, servo) halves the node processes
and lockstep hops per sample (the rig runs 4 MCU processes instead of 7).

The paper's actuators are open-loop first-order systems driven by normalized commands
(eqs. (2), (3): Ω̇ = −Ω/τ_bl + k_bl·V_bl, θ̇ = −θ/τ_s + k_s·V_s); they have no inner speed or
position loop, so this node has none either: it inverts the DC gains in integers,
V_bl = Ω_ref/(k_bl·τ_bl) (Q4 in, Q4 out) and V_s = θ_ref/(k_s·τ_s) (Q12 rad in, Q1 out),
after clamping Ω_ref to [0, 900] rad/s and θ_ref to the servo travel ±π rad. It ticks on the
balance controller's ``UGV_ARM_CMD`` and answers with ``UGV_DRIVE`` (same seq). Safe state
(disarmed, fault, or a command flagged disarmed): V_bl = 0 (rotor coasts down), servo command
held. The measured Ω and θ (``UGV_ARM_FB`` from the plant: the ESC's commutation speed and the
servo potentiometer) go to the gateway in ``UGV_ARM_TLM``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from firmware_sim.eeprom import PTYPE_UINT8, PTYPE_UINT16, ParamDef, ParamStore
from firmware_sim.node import CycleModel, McuNode, NodeState
from hil.protocol.codec import Frame
from rigs.ugv.params import Q_OMEGA, Q_SERVO, Q_VBL, Q_VS, UGVParams

__all__ = ["KINV_BL", "KINV_S", "ArmNode"]

_P = UGVParams()
KINV_BL = round(65536 * (1 << Q_VBL) / ((1 << Q_OMEGA) * _P.k_bl * _P.tau_bl))
"""V_bl (Q4) per Ω_ref (Q4 rad/s), Q16: 1/(k_bl·τ_bl)."""
KINV_S = round(65536 * (1 << Q_VS) / ((1 << Q_SERVO) * _P.k_s * _P.tau_s))
"""V_s (Q1) per θ_ref (Q12 rad), Q16: 1/(k_s·τ_s)."""
OMEGA_MAX_Q4 = round(_P.omega_max * (1 << Q_OMEGA))
SERVO_MAX_Q12 = int(_P.servo_max * (1 << Q_SERVO))
FLAG_ARMED, FLAG_SPEED_LIM, FLAG_TRAVEL_LIM = 1, 2, 4

_TABLE = (
    ParamDef("TLM_DIV", PTYPE_UINT8, 10, 0, 255, doc="ticks between UGV_ARM_TLM (0 off)"),
    ParamDef("STAT_DIV", PTYPE_UINT16, 200, 0, 10000, doc="ticks between NODE_STATUS"),
)


class ArmNode(McuNode):
    """An arm's ESC + servo driver (see the module docstring)."""

    firmware = "ugv_arm"
    tick_frames = ("UGV_ARM_CMD",)

    def __init__(self, node_id: int, params: ParamStore, period_s: float = 0.005, **kw: Any
                 ) -> None:
        kw.setdefault("cycles", CycleModel(f_cy_hz=48e6, tick_base=200, per_rx_frame=40,
                                           per_tx_frame=40, mul16=4, alu32=1))
        super().__init__(node_id, params, period_s, **kw)
        self.seq = 0
        self.omega_ref = 0  # Q4 rad/s
        self.servo_ref = 0  # Q12 rad
        self.cmd_armed = False
        self.omega = 0  # measured, Q4 rad/s
        self.servo = 0  # measured, Q12 rad
        self.vbl = 0  # Q4
        self.vs = 0  # Q1
        self.flags = 0

    @staticmethod
    def table() -> Sequence[ParamDef]:
        return _TABLE

    def status_divider(self) -> int:
        return int(self.params.get("STAT_DIV"))

    def on_frame(self, frame: Frame) -> bool:
        if frame.name == "UGV_ARM_CMD":
            self.seq = frame["seq"]
            self.omega_ref, self.servo_ref = frame["omega_ref"], frame["servo_ref"]
            self.cmd_armed = bool(frame["flags"] & FLAG_ARMED)
            return True
        if frame.name == "UGV_ARM_FB":
            self.omega, self.servo = frame["omega"], frame["servo"]
            return True
        return False

    def safe_outputs(self) -> None:
        self.vbl = 0
        if not self.in_tick:
            self._send()

    def _send(self) -> None:
        self.send_actuator("UGV_DRIVE", seq=self.seq, vbl=self.vbl, vs=self.vs, flags=self.flags)

    def control(self) -> int:
        armed = self.state == NodeState.ARMED and self.cmd_armed
        om = min(max(self.omega_ref, 0), OMEGA_MAX_Q4)
        th = max(-SERVO_MAX_Q12, min(SERVO_MAX_Q12, self.servo_ref))
        self.flags = ((FLAG_ARMED if armed else 0)
                      | (FLAG_SPEED_LIM if om != self.omega_ref else 0)
                      | (FLAG_TRAVEL_LIM if th != self.servo_ref else 0))
        if armed:
            self.vbl = (om * KINV_BL + (1 << 15)) >> 16
            self.vs = (th * KINV_S + (1 << 15)) >> 16
        else:
            self.vbl = 0  # the servo holds its last command
        div = self.params.get("TLM_DIV")
        if div and self.ticks % div == 0:
            self.send("UGV_ARM_TLM", omega=self.omega, servo=self.servo, vbl=self.vbl, vs=self.vs)
        self._send()
        return 2 * self.cycles.mul16 + 12 * self.cycles.alu32
