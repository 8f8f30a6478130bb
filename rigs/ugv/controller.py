"""The UGV balance-controller node (``ugv_balance``): fixed-point H∞, RFL outer law, allocation.

Each tick (on ``UGV_ATT``, 200 Hz), all integer:

1. e = −φ_meas (Q16 rad; plus the ground station's injected output disturbance, if any);
2. the H∞ loop-shaping controllers of both laws (toolchain programs, :mod:`rigs.ugv.realize`)
   run on e — both every tick, so a law switch is bumpless — giving ν_r in Q12 N·m; the active
   one is scaled by ``KSCALE`` (Q8.8);
3. outer law: RFL (``CTRL`` = 0) ν = ν_r + α(φ), α = M g r_w (φ − sinφ) by its series
   φ³/6 − φ⁵/120 (Q16; error < 1e-7 rad at |φ| < 0.5 rad); Jacobian (``CTRL`` = 1) ν = ν_r;
   then |ν| ≤ ``TAU_MAX`` (Q8.8 N·m);
4. allocation χ = χ0 + g·ν (:func:`rigs.ugv.plant.allocation`, integers rad²/s², rounded from
   its exact solution :func:`rigs.ugv.params.allocation_exact`), rotor speed
   Ω_i = ⁴√(χ_i² + χ_{i+3}²) by two integer square roots (Q4 rad/s, ≤ 900 rad/s: a clamp is
   "saturated"), servo angle θ_i = atan2(χ_i, χ_{i+3}) by a 16-step integer CORDIC (Q12 rad);
5. ``UGV_ARM_CMD`` to each arm node (its node ID in the frame ID), echoing the seq.

``IMPL`` = 1 runs the same law in doubles on the cached float matrices (the float twin the
analysis compares with); 0 (default) is the fixed-point program.

Law selection: ``CTRL`` written takes effect at the first tick not saturated; NODE_CMD 48
(arg 0 RFL, 1 Jacobian) is DENIED while saturated (ν clamped at ``TAU_MAX`` or a rotor
command at 900 rad/s in the last ``SAT_HOLD`` ticks) or not armed. NODE_CMD 49 injects the
paper's output disturbance: a half-sine of peak ``arg`` mrad over 2 s added to the measured
roll; DENIED when not armed, already injecting, or arg outside 1..130 mrad (the paper's
0.13 rad).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from controllers.fixedpoint.native import runner
from controllers.fixedpoint.program_io import program_from_dict
from firmware_sim.eeprom import PTYPE_INT16, PTYPE_UINT8, PTYPE_UINT16, ParamDef, ParamStore
from firmware_sim.node import AckResult, CycleModel, McuNode, NodeState
from hil.protocol.codec import Frame
from rigs.ugv.params import ARM_NODES, Q_OMEGA, Q_SERVO, UGVParams, allocation_exact
from rigs.ugv.realize import LAWS, Q_TAU, controller_payload

if TYPE_CHECKING:  # the float twin (numpy) is built when IMPL = 1 asks for it
    from firmware_sim.float_twin import FloatStateSpace

__all__ = ["BalanceController", "UGVCommand", "iatan2", "iroot4"]

_P = UGVParams()
_CHI0, _G = allocation_exact(_P)
CHI0 = [round(v) for v in _CHI0]
"""Hover χ, rad²/s² (integers)."""
G_Q4 = [round(v * 16) for v in _G]
"""∂χ/∂ν, rad²/s² per N·m, Q4."""
OMEGA_MAX_Q4 = round(_P.omega_max * (1 << Q_OMEGA))
SERVO_MAX_Q12 = math.floor(_P.servo_max * (1 << Q_SERVO))
MGR_Q8 = round(_P.M * _P.g * _P.r_w * 256)  # M g r_w, Q8 N·m
TAU_LIMIT_Q12 = (1 << 15) - 1
INJECT_MAX_MRAD = 130
INJECT_TICKS_S = 2.0
_ATAN_Q16 = [round(math.atan(2.0 ** -i) * 65536) for i in range(16)]
_HALF_PI_Q16 = round(math.pi / 2 * 65536)
FLAG_ARMED, FLAG_SAT, FLAG_INJECT, FLAG_FLOAT = 1, 2, 4, 8

_TABLE = (
    ParamDef("CTRL", PTYPE_UINT8, 0, 0, 1, doc="law: 0 robust feedback linearization, 1 Jacobian"),
    ParamDef("IMPL", PTYPE_UINT8, 0, 0, 1, doc="0 fixed-point H∞ program, 1 float twin"),
    ParamDef("KSCALE", PTYPE_UINT16, 256, 128, 384, 8, doc="H∞ output scale (Q8.8, 0.5–1.5)"),
    ParamDef("TAU_MAX", PTYPE_INT16, round(4.7 * 256), 256, round(6.0 * 256), 8,
             doc="|ν| limit, N·m (Q8.8)"),
    ParamDef("SAT_HOLD", PTYPE_UINT16, 40, 1, 2000, doc="ticks a clamp counts as saturated"),
    ParamDef("TLM_DIV", PTYPE_UINT8, 10, 0, 255, doc="ticks between UGV telemetry (0 off)"),
    ParamDef("STAT_DIV", PTYPE_UINT16, 200, 0, 10000, doc="ticks between NODE_STATUS"),
)


class UGVCommand(enum.IntEnum):
    """Balance-controller commands on NODE_CMD (answered with CMD_ACK)."""

    LAW = 48  # arg 0 RFL, 1 Jacobian
    INJECT = 49  # arg peak output disturbance, mrad (1..130)


def iatan2(y: int, x: int) -> int:
    """atan2(y, x) in Q12 rad by a 16-step integer CORDIC (error < 2^-11 rad); (0, 0) → 0."""
    if x == 0 and y == 0:
        return 0
    ang = 0
    if x < 0:  # rotate into the right half-plane
        x, y, ang = (y, -x, _HALF_PI_Q16) if y >= 0 else (-y, x, -_HALF_PI_Q16)
    x <<= 16
    y <<= 16
    for i in range(16):
        if y > 0:
            x, y, ang = x + (y >> i), y - (x >> i), ang + _ATAN_Q16[i]
        else:
            x, y, ang = x - (y >> i), y + (x >> i), ang - _ATAN_Q16[i]
    return (ang + 8) >> 4


def iroot4(s: int) -> int:
    """⁴√s in Q4 for s ≥ 0 (integer): isqrt(isqrt(s·2^16)); Ω = ⁴√(χ_i² + χ_{i+3}²)."""
    return math.isqrt(math.isqrt(s << 16))


def alpha_q12(phi_q16: int) -> int:
    """α(φ) = M g r_w (φ − sinφ) in Q12 N·m for φ in Q16 rad (series to φ⁵, integers)."""
    p3 = (phi_q16 * phi_q16 * phi_q16) >> 32  # φ³, Q16
    p5 = (p3 * phi_q16 * phi_q16) >> 32  # φ⁵, Q16
    s = p3 // 6 - p5 // 120  # φ − sinφ, Q16
    return (MGR_Q8 * s) >> 12  # Q8·Q16 = Q24 → Q12


class BalanceController(McuNode):
    """The balance controller (see the module docstring)."""

    firmware = "ugv_balance"
    tick_frames = ("UGV_ATT",)

    def __init__(self, node_id: int, params: ParamStore, period_s: float = 0.005, **kw: Any
                 ) -> None:
        # Assumption: a Cortex-M4-class MCU at 168 MHz (two 14-state 24-bit programs, ~450 MACs)
        kw.setdefault("cycles", CycleModel(f_cy_hz=168e6, tick_base=400, per_rx_frame=60,
                                           per_tx_frame=60, mul16=4, alu32=1))
        super().__init__(node_id, params, period_s, **kw)
        payload = controller_payload()
        # each program runs as its generated C where that builds (the same bits)
        self.fixed = [runner(program_from_dict(payload[law]["program"]), payload[law]["kind"])
                      for law in LAWS]
        self._kd = [payload[law]["kd"] for law in LAWS]
        self._floats: list[FloatStateSpace] | None = None
        # multiply-accumulates per tick of both programs: (n + 1)² for an n-state SISO law
        self.macs = sum((len(kd["A"]) + 1) ** 2 for kd in self._kd)
        self.law = 0
        self.seq = 0
        self.phi = 0  # measured roll, Q16 rad
        self.p = 0  # roll rate, Q16 rad/s
        self.tau = 0  # ν, Q12 N·m
        self.alpha = 0
        self.omega_ref = [0, 0, 0]  # Q4 rad/s
        self.servo_ref = [0, 0, 0]  # Q12 rad
        self.sat_ticks = 0  # ticks with a clamped rotor command
        self._since_sat = 1 << 30
        self.inject_peak = 0  # mrad
        self.inject_k = 0
        self.inject_ticks = round(INJECT_TICKS_S / period_s)
        self.inject_q16 = 0
        self._cache()

    @staticmethod
    def table() -> Sequence[ParamDef]:
        return _TABLE

    def _cache(self) -> None:
        g = self.params.get
        self.kscale, self.tau_max = g("KSCALE"), g("TAU_MAX") << 4  # Q8.8 → Q12
        self.sat_hold, self.tlm_div, self.stat_div = g("SAT_HOLD"), g("TLM_DIV"), g("STAT_DIV")
        self.impl = g("IMPL")

    def status_divider(self) -> int:
        return int(self.stat_div)

    def on_param_changed(self, d: ParamDef) -> None:
        self._cache()
        if d.name == "IMPL":
            self._reset_laws()

    @property
    def saturated(self) -> bool:
        """ν was clamped at TAU_MAX or a rotor command at 900 rad/s within the last SAT_HOLD
        ticks."""
        return self._since_sat < self.sat_hold

    # --- commands -------------------------------------------------------------------------
    def _on_command(self, f: Frame) -> None:
        cmd, seq, arg = f["command"], f["seq"], f["arg"]
        if cmd == UGVCommand.LAW:
            result = self.command_law(arg)
        elif cmd == UGVCommand.INJECT:
            result = self.command_inject(arg)
        else:
            super()._on_command(f)
            return
        self.send("CMD_ACK", command=cmd, seq=seq, result=int(result))

    def command_law(self, law: int) -> AckResult:
        """Switch law (0 RFL, 1 Jacobian): DENIED when not armed, saturated or law unknown."""
        if self.state != NodeState.ARMED or self.saturated or law not in (0, 1):
            return AckResult.DENIED
        self.law = law
        self.params.write(self.params.index("CTRL"), law)
        return AckResult.ACCEPTED

    def command_inject(self, mrad: int) -> AckResult:
        """Start the output-disturbance half-sine (peak ``mrad``): see the module docstring."""
        if (self.state != NodeState.ARMED or self.inject_k > 0
                or not 1 <= mrad <= INJECT_MAX_MRAD):
            return AckResult.DENIED
        self.inject_peak = mrad
        self.inject_k = 1
        return AckResult.ACCEPTED

    @property
    def floats(self) -> list[FloatStateSpace]:
        """Both laws' float twins (``IMPL`` = 1), built on first use from zero state: numpy
        is imported then, not when the node starts."""
        if self._floats is None:
            from firmware_sim.float_twin import FloatStateSpace

            self._floats = [FloatStateSpace(kd, TAU_LIMIT_Q12) for kd in self._kd]
        return self._floats

    def _reset_laws(self) -> None:
        for r in self.fixed:
            r.reset()
        for f in self._floats or ():
            f.reset()

    def on_arm(self) -> None:
        self._reset_laws()
        self.law = self.params.get("CTRL")
        self._since_sat = 1 << 30
        self.inject_k = 0

    # --- frames and tick ------------------------------------------------------------------
    def on_frame(self, frame: Frame) -> bool:
        if frame.name == "UGV_ATT":
            self.seq, self.phi, self.p = frame["seq"], frame["phi"], frame["p"]
            return True
        return False

    def safe_outputs(self) -> None:
        self.omega_ref = [0, 0, 0]
        self.tau = 0
        if not self.in_tick:
            self._send_cmds(armed=False)

    def _send_cmds(self, *, armed: bool) -> None:
        fl = FLAG_ARMED if armed else 0
        for i, n in enumerate(ARM_NODES):
            self.tx_last.append(self.codec.encode(
                "UGV_ARM_CMD", n, seq=self.seq, omega_ref=self.omega_ref[i],
                servo_ref=self.servo_ref[i], flags=fl))

    def _inject(self) -> int:
        """This tick's injected output disturbance, Q16 rad (the half-sine is a test signal;
        an MCU would read it from a table, here it is math.sin quantized to Q16)."""
        if self.inject_k <= 0:
            return 0
        k = self.inject_k
        self.inject_k = k + 1 if k + 1 <= self.inject_ticks else 0
        s = math.sin(math.pi * (k - 1) / self.inject_ticks)
        return round(self.inject_peak * s * 65.536)  # mrad → Q16 rad

    def allocate(self, tau_q12: int) -> bool:
        """Rotor and servo commands for ν (Q12 N·m); returns True if a rotor was clamped."""
        chi = [CHI0[j] + ((G_Q4[j] * tau_q12) >> 16) for j in range(6)]  # Q4·Q12 → rad²/s²
        clamped = False
        for i in range(3):
            a, b = chi[i], chi[i + 3]
            om = iroot4(a * a + b * b)
            if om > OMEGA_MAX_Q4:
                om, clamped = OMEGA_MAX_Q4, True
            th = iatan2(a, b)
            self.omega_ref[i] = om
            self.servo_ref[i] = max(-SERVO_MAX_Q12, min(SERVO_MAX_Q12, th))
        return clamped

    def control(self) -> int:
        cycles = 0
        if self.state == NodeState.ARMED:
            want = self.params.get("CTRL")
            if want != self.law and not self.saturated:
                self.law = want
            self.inject_q16 = self._inject()
            y = self.phi + self.inject_q16
            e = -y
            bank = self.floats if self.impl else self.fixed
            outs = [c.step_vec([e])[0] for c in bank]
            v = (outs[self.law] * self.kscale) >> 8
            self.alpha = alpha_q12(y) if self.law == 0 else 0
            tau = v + self.alpha
            self.tau = max(-self.tau_max, min(self.tau_max, tau))
            clamped = self.allocate(self.tau) or self.tau != tau
            if clamped:
                self.sat_ticks += 1
                self._since_sat = 0
            else:
                self._since_sat += 1
            cycles = self.macs * 4 * self.cycles.mul16 + 400 * self.cycles.alu32
            self._send_cmds(armed=True)
        else:
            self.allocate(0)
            self.omega_ref = [0, 0, 0]
            self._send_cmds(armed=False)
        if self.tlm_div and self.ticks % self.tlm_div == 0:
            flags = ((FLAG_ARMED if self.state == NodeState.ARMED else 0)
                     | (FLAG_SAT if self.saturated else 0)
                     | (FLAG_INJECT if self.inject_k > 0 else 0)
                     | (FLAG_FLOAT if self.impl else 0))
            lim = (1 << 23) - 1
            self.send("UGV_TLM_ATT", phi=max(-lim, min(lim, self.phi)),
                      p=max(-lim, min(lim, self.p)), law=self.law, flags=flags)
            self.send("UGV_TLM_CTRL", tau=self.tau, alpha=max(-32767, min(32767, self.alpha)),
                      sat_ticks=min(self.sat_ticks, 0xFFFF),
                      inject=max(-32767, min(32767, self.inject_q16 >> 4)))
        return cycles


def omega_servo_of_tau(tau_nm: float) -> tuple[list[float], list[float]]:
    """(Ω rad/s, θ rad) the node commands for ν = ``tau_nm`` (through the integer path; a
    development and test helper)."""
    n = BalanceController(1, ParamStore(BalanceController.table()))
    n.allocate(round(tau_nm * (1 << Q_TAU)))
    return ([o / (1 << Q_OMEGA) for o in n.omega_ref],
            [s / (1 << Q_SERVO) for s in n.servo_ref])

