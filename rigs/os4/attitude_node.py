"""OS4 attitude controller node: PD / PID / LQ on roll, pitch, yaw, mixed to four rotor speeds.

The PC of the paper, as an integer-only node. It ticks on the IMU node's IMU_EULER (100 Hz by
default; the IMU_RATE with the same seq gives the calibrated body rates). Its outputs are the
inputs of the model (9): U2, U3 (N, thrust differences of the roll and pitch pairs) and U4
(N·m, drag torque) — the paper's controller gains are read in these units (A: the paper does
not print them) — mixed around hover into the four propeller speeds

    Ω1² = Ω_h² − U3/(2b) + U4/(4d)     Ω3² = Ω_h² + U3/(2b) + U4/(4d)
    Ω2² = Ω_h² − U2/(2b) − U4/(4d)     Ω4² = Ω_h² + U2/(2b) − U4/(4d)

(rotor numbering and signs as in :mod:`rigs.os4.plant`), sent as MOTOR_SETPOINT (counts per
motor tick) to the motor modules 1..4 with ``seq`` = plant step & 0xFF and ``ack_req`` = 0.
Saturation gives priority to roll and pitch (the paper's Fig. 6: "higher priority to roll and
pitch"): their share is clipped first, yaw gets what room is left; a saturated step freezes
the integrators (conditional anti-windup).

Controllers, chosen by ``CTRL``:

* 0 — the paper's simulation PD (roll/pitch P = 0.8, D = 0.4; yaw P = 0.8, D = 0.5);
* 1 — the paper's experiment PID (roll/pitch P = 0.9, I = 0.3, D = 0.2; yaw P = 0.06, D = 0.02,
  and yaw I = 0.03 (A): the printed 0.3 — OCR-uncertain — makes the yaw loop unstable on model
  (9), Routh: I_z·I = 0.0039 > D·P = 0.0012; set ``PID_Y_I`` to 0.3 to see it);
* 2 — LQ: python-control ``dlqr`` on the linearized model (9) at hover (gyroscopic terms vanish:
  per axis a double integrator, input gain l/I_x, l/I_y or 1/I_z), discretized (ZOH) at the
  controller period, Bryson weights; gains computed when the firmware is built, quantized Q12.

D acts on the measured rate (IMU_RATE), not on the differentiated error (no derivative kick),
converted from the gyro's body rates (p, q, r) to the Euler rates (φ̇, θ̇, ψ̇) the law and
model (9) are written in (:func:`firmware_sim.trig_q.body_to_euler_rates`, integer CORDIC):
at π/4 the raw body rates put the yaw rate into the roll and pitch D terms with opposite signs
(p = φ̇ − sin θ·ψ̇, q = cos φ·θ̇ + sin φ cos θ·ψ̇) and made roll twice as fast as pitch.
Setpoints ``SP_ROLL``, ``SP_PITCH``, ``SP_YAW`` (Q13 rad). No fresh IMU data for ``IMU_TO``
controller ticks while armed → all four setpoints 0 (thrust cut) and FAULT (sensor timeout),
which the gateway reports as a STATUSTEXT.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING

from firmware_sim.eeprom import PTYPE_INT16, PTYPE_UINT8, PTYPE_UINT16, ParamDef, ParamStore
from firmware_sim.node import Fault, McuNode, NodeState
from firmware_sim.trig_q import body_to_euler_rates
from hil.protocol.codec import Frame
from rigs.os4.motor import TWO_PI, MotorParams

if TYPE_CHECKING:  # the airframe module loads numpy; the running firmware needs neither
    from rigs.os4.plant import OS4Params

__all__ = [
    "CTRL_LQ",
    "CTRL_PD",
    "CTRL_PID",
    "LQ_GAINS_Q12",
    "AttitudeNode",
    "LQDesign",
    "design_lq",
    "lq_gains_q12",
]

CTRL_PD, CTRL_PID, CTRL_LQ = 0, 1, 2
GAIN_FRAC = 12  # gains Q12
ANGLE_FRAC = 13  # angles Q13 rad
RATE_FRAC = 11  # rates Q11 rad/s
U_FRAC = 10  # U2, U3 Q10 N
U4_FRAC = 14  # U4 Q14 N·m
CTRL_US = 10_000  # controller period, µs (the IMU output period)
MOTOR_US = 1_000  # motor-module tick (the unit of MOTOR_SETPOINT), µs
PI_Q13 = round(math.pi * (1 << ANGLE_FRAC))
#: The LQ gains of :func:`design_lq` with its defaults, quantized Q12 (k_roll, k_yaw): what
#: the firmware build writes into the image (``tests/test_os4_attitude.py`` re-runs the design
#: and checks these), so the node does not import python-control at boot.
LQ_GAINS_Q12 = (29563, 6546, 1932, 596)


@dataclass(frozen=True)
class LQDesign:
    """Per-axis LQ state feedback u = −K·[angle error, rate] (SI), and the closed-loop poles."""

    k_roll: tuple[float, float]
    k_yaw: tuple[float, float]
    poles_roll: tuple[complex, complex]
    poles_yaw: tuple[complex, complex]


def design_lq(
    dt_s: float = CTRL_US * 1e-6,
    *,
    airframe: OS4Params | None = None,
    angle_max: float = 0.1,
    rate_max: float = 0.5,
    u_max: float = 1.0,
    u4_max: float = 0.05,
) -> LQDesign:
    """python-control ``dlqr`` on the hover linearization of model (9), Bryson weights.

    :param dt_s: controller period, s.
    :param angle_max: acceptable angle error, rad (Q = diag(1/angle_max², 1/rate_max²)).
    :param airframe: the airframe constants (the OS4 proxies by default).
    :param rate_max: acceptable rate, rad/s.
    :param u_max: acceptable U2/U3, N (R = 1/u_max²).
    :param u4_max: acceptable U4, N·m (about the yaw authority left at hover).
    """
    import control  # build-time dependencies, not needed to run the firmware
    import numpy as np

    from rigs.os4.plant import OS4Params

    ap = airframe or OS4Params()
    out: list[tuple[tuple[float, float], tuple[complex, complex]]] = []
    for gain, umax in ((ap.l / ap.Ix, u_max), (1.0 / ap.Iz, u4_max)):
        sys = control.ss([[0.0, 1.0], [0.0, 0.0]], [[0.0], [gain]], np.eye(2), np.zeros((2, 1)))
        sysd = control.sample_system(sys, dt_s, method="zoh")
        q = np.diag([1.0 / angle_max**2, 1.0 / rate_max**2])
        r = np.array([[1.0 / umax**2]])
        k, _, e = control.dlqr(sysd.A, sysd.B, q, r)
        out.append(((float(k[0, 0]), float(k[0, 1])),
                    (complex(e[0]), complex(e[1]))))
    return LQDesign(out[0][0], out[1][0], out[0][1], out[1][1])


def _q12(x: float) -> int:
    return max(0, min(32767, round(x * (1 << GAIN_FRAC))))


def _gain(name: str, value: float, doc: str) -> ParamDef:
    raw = _q12(value)
    return ParamDef(name, PTYPE_INT16, raw, 0, 32767, GAIN_FRAC, doc=doc)


def lq_gains_q12(design: LQDesign) -> tuple[int, int, int, int]:
    """A design's gains quantized as the firmware stores them (Q12)."""
    return (_q12(design.k_roll[0]), _q12(design.k_roll[1]), _q12(design.k_yaw[0]),
            _q12(design.k_yaw[1]))


@cache
def _table() -> tuple[ParamDef, ...]:
    k1, k2, ky1, ky2 = LQ_GAINS_Q12
    mp = MotorParams()
    hover = _hover_counts(mp, 0.24)
    return (
        ParamDef("CTRL", PTYPE_UINT8, CTRL_PID, 0, 2, doc="0 PD, 1 PID, 2 LQ"),
        ParamDef("SP_ROLL", PTYPE_INT16, 0, -PI_Q13 // 2, PI_Q13 // 2, ANGLE_FRAC,
                 doc="roll setpoint, rad"),
        ParamDef("SP_PITCH", PTYPE_INT16, 0, -PI_Q13 // 2, PI_Q13 // 2, ANGLE_FRAC,
                 doc="pitch setpoint, rad"),
        ParamDef("SP_YAW", PTYPE_INT16, 0, -PI_Q13, PI_Q13, ANGLE_FRAC, doc="yaw setpoint, rad"),
        _gain("PD_RP_P", 0.8, "PD roll/pitch P, N/rad"),
        _gain("PD_RP_D", 0.4, "PD roll/pitch D, N·s/rad"),
        _gain("PD_Y_P", 0.8, "PD yaw P, N·m/rad"),
        _gain("PD_Y_D", 0.5, "PD yaw D, N·m·s/rad"),
        _gain("PID_RP_P", 0.9, "PID roll/pitch P, N/rad"),
        _gain("PID_RP_I", 0.3, "PID roll/pitch I, N/(rad·s)"),
        _gain("PID_RP_D", 0.2, "PID roll/pitch D, N·s/rad"),
        _gain("PID_Y_P", 0.06, "PID yaw P, N·m/rad"),
        # the printed yaw I = 0.3 (OCR-uncertain) is unstable on model (9) in these units
        # (Routh: I_z·I > D·P, 0.0039 > 0.0012); 0.03 (A) is the stable reading
        _gain("PID_Y_I", 0.03, "PID yaw I, N·m/(rad·s)"),
        _gain("PID_Y_D", 0.02, "PID yaw D, N·m·s/rad"),
        ParamDef("LQ_RP_K1", PTYPE_INT16, k1, 0, 32767, GAIN_FRAC,
                 read_only=True, doc="LQ roll/pitch angle gain (dlqr), N/rad"),
        ParamDef("LQ_RP_K2", PTYPE_INT16, k2, 0, 32767, GAIN_FRAC,
                 read_only=True, doc="LQ roll/pitch rate gain (dlqr), N·s/rad"),
        ParamDef("LQ_Y_K1", PTYPE_INT16, ky1, 0, 32767, GAIN_FRAC,
                 read_only=True, doc="LQ yaw angle gain (dlqr), N·m/rad"),
        ParamDef("LQ_Y_K2", PTYPE_INT16, ky2, 0, 32767, GAIN_FRAC,
                 read_only=True, doc="LQ yaw rate gain (dlqr), N·m·s/rad"),
        ParamDef("I_LIM", PTYPE_INT16, 1024, 0, 32767, U_FRAC, doc="integrator bound, N"),
        ParamDef("HOVER", PTYPE_UINT8, hover, 0, 120, doc="hover speed, counts/motor tick"),
        ParamDef("W_MIN", PTYPE_UINT8, 12, 0, 120, doc="lowest rotor setpoint when armed"),
        ParamDef("W_MAX", PTYPE_UINT8, 110, 1, 120, doc="highest rotor setpoint"),
        ParamDef("IMU_TO", PTYPE_UINT16, 20, 1, 10000, doc="ticks without IMU data: cut"),
        ParamDef("STAT_DIV", PTYPE_UINT16, 100, 0, 10000, doc="ticks between NODE_STATUS"),
    )


def _hover_counts(mp: MotorParams, mass_kg: float) -> int:
    """Hover propeller speed (thrust = weight/4) in encoder counts per motor tick."""
    omega_prop = math.sqrt(mass_kg * 9.80665 / 4.0 / mp.b)
    return round(mp.counts_per_tick(omega_prop * mp.r, MOTOR_US * 1e-6))


def _mix_constants(mp: MotorParams) -> tuple[int, int]:
    """counts²/N for U2, U3 (1/(2b)) and counts²/(N·m) for U4 (1/(4d)): propeller (rad/s)²
    converted to (counts per motor tick)²."""
    k = TWO_PI / (mp.counts_per_rev * MOTOR_US * 1e-6 * mp.r)  # prop rad/s per count
    return round(1.0 / (2.0 * mp.b * k * k)), round(1.0 / (4.0 * mp.d * k * k))


def _sat(x: int, lim: int) -> int:
    return -lim if x < -lim else lim if x > lim else x


class AttitudeNode(McuNode):
    """The attitude controller firmware (see the module docstring)."""

    firmware = "os4_attitude"
    tick_frames = ("IMU_EULER",)

    def __init__(self, node_id: int, params: ParamStore, period_s: float = 1e-3,
                 **kw: object) -> None:
        super().__init__(node_id, params, period_s, **kw)  # type: ignore[arg-type]
        self.motor_nodes = (1, 2, 3, 4)
        self.c_b, self.c_d = _mix_constants(MotorParams())
        self.angles = (0, 0, 0)
        self.rates = (0, 0, 0)
        self.flags = 0
        self.seq = 0
        self.rate_seq = -1
        self.i_acc = [0, 0, 0]  # integrators, Q(GAIN+ANGLE) N (or N·m) — Q25
        self.since_imu = 0
        self.u = (0, 0, 0)
        self.setpoints = [0, 0, 0, 0]
        self.saturated = False
        self.imu_timeout = False
        self._cache()

    @staticmethod
    def table() -> Sequence[ParamDef]:
        return _table()

    def _cache(self) -> None:
        p = self.params.get
        self.ctrl = p("CTRL")
        self.sp = (p("SP_ROLL"), p("SP_PITCH"), p("SP_YAW"))
        if self.ctrl == CTRL_PD:
            rp, y = (p("PD_RP_P"), 0, p("PD_RP_D")), (p("PD_Y_P"), 0, p("PD_Y_D"))
        elif self.ctrl == CTRL_PID:
            rp = (p("PID_RP_P"), p("PID_RP_I"), p("PID_RP_D"))
            y = (p("PID_Y_P"), p("PID_Y_I"), p("PID_Y_D"))
        else:
            rp, y = (p("LQ_RP_K1"), 0, p("LQ_RP_K2")), (p("LQ_Y_K1"), 0, p("LQ_Y_K2"))
        self.gains = (rp, rp, y)
        self.i_lim = p("I_LIM") << (GAIN_FRAC + ANGLE_FRAC - U_FRAC)
        self.hover, self.w_min, self.w_max = p("HOVER"), p("W_MIN"), p("W_MAX")
        self.imu_to, self.stat_div = p("IMU_TO"), p("STAT_DIV")

    def on_param_changed(self, d: ParamDef) -> None:
        old = self.ctrl
        self._cache()
        if self.ctrl != old:
            self.i_acc = [0, 0, 0]

    def status_divider(self) -> int:
        return int(self.stat_div)

    def on_arm(self) -> None:
        self.i_acc = [0, 0, 0]
        self.since_imu = 0
        self.imu_timeout = False

    def on_frame(self, frame: Frame) -> bool:
        if frame.name == "IMU_RATE":
            self.rates = (frame["p"], frame["q"], frame["r"])
            self.rate_seq = frame["seq"]
            return True
        if frame.name == "IMU_EULER":
            self.angles = (frame["roll"], frame["pitch"], frame["yaw"])
            self.flags, self.seq = frame["flags"], frame["seq"]
            return True
        return False

    # --- outputs --------------------------------------------------------------------------
    def _send_setpoints(self, sp: Sequence[int]) -> None:
        self.setpoints = list(sp)
        for node, s in zip(self.motor_nodes, sp, strict=True):
            self.tx.append(self.codec.encode("MOTOR_SETPOINT", node, setpoint=s,
                                             seq=self.seq & 0xFF, ack_req=0))

    def safe_outputs(self) -> None:
        self.i_acc = [0, 0, 0]
        if not self.in_tick:
            self._send_setpoints([0, 0, 0, 0])

    # --- control --------------------------------------------------------------------------
    def law(self) -> tuple[int, int, int]:
        """U2, U3 (Q10 N) and U4 (Q14 N·m) from the latest angles and rates."""
        out = []
        # the law is a PD on the Euler angles (model 9): D on their rates, not on the gyro's
        # body rates (at π/4 the yaw rate leaks into p with sin θ and into q with sin φ cos θ)
        rates = body_to_euler_rates(self.angles[0], self.angles[1], self.rates)
        for axis in range(3):
            kp, ki, kd = self.gains[axis]
            e = self.sp[axis] - self.angles[axis]
            if axis == 2:  # wrap the yaw error to (−π, π]
                e = (e + PI_Q13) % (2 * PI_Q13) - PI_Q13
            acc = kp * e - ((kd * rates[axis]) << (ANGLE_FRAC - RATE_FRAC))  # Q25
            if ki and self.ctrl == CTRL_PID:
                acc += self.i_acc[axis]
            shift = GAIN_FRAC + ANGLE_FRAC - (U4_FRAC if axis == 2 else U_FRAC)
            out.append((acc + (1 << (shift - 1))) >> shift)
        return out[0], out[1], out[2]

    def _integrate(self) -> None:
        if self.ctrl != CTRL_PID or self.saturated:
            return
        for axis in range(3):
            ki = self.gains[axis][1]
            e = self.sp[axis] - self.angles[axis]
            if axis == 2:
                e = (e + PI_Q13) % (2 * PI_Q13) - PI_Q13
            lim = self.i_lim if axis < 2 else self.i_lim >> (U4_FRAC - U_FRAC)
            self.i_acc[axis] = _sat(self.i_acc[axis] + ki * e * CTRL_US // 1_000_000, lim)

    def mix(self, u2: int, u3: int, u4: int) -> list[int]:
        """Rotor setpoints (counts/motor tick) for U2, U3 (Q10 N), U4 (Q14 N·m) around hover,
        roll/pitch first; sets :attr:`saturated`."""
        h2 = self.hover * self.hover
        lo, hi = self.w_min * self.w_min, self.w_max * self.w_max
        room = max(0, min(h2 - lo, hi - h2))
        r = (u2 * self.c_b + (1 << (U_FRAC - 1))) >> U_FRAC
        p = (u3 * self.c_b + (1 << (U_FRAC - 1))) >> U_FRAC
        y = (u4 * self.c_d + (1 << (U4_FRAC - 1))) >> U4_FRAC
        sat = abs(r) > room or abs(p) > room
        r, p = _sat(r, room), _sat(p, room)
        s1, s3, s2, s4 = h2 - p, h2 + p, h2 - r, h2 + r
        y_hi = min(hi - max(s1, s3), min(s2, s4) - lo)
        y_lo = max(lo - min(s1, s3), max(s2, s4) - hi)
        if y > y_hi or y < y_lo:
            sat = True
            y = max(y_lo, min(y_hi, y))
        self.saturated = sat
        sq = (s1 + y, s2 - y, s3 + y, s4 - y)
        return [min(self.w_max, (math.isqrt(4 * max(0, v)) + 1) >> 1) for v in sq]

    def control(self) -> int:
        fresh = bool(self.flags & 1)
        valid = bool(self.flags & 4)
        self.since_imu = 0 if fresh else self.since_imu + 1
        cycles = 0
        if self.state == NodeState.ARMED and self.since_imu > self.imu_to:
            self.imu_timeout = True
            self.enter_fault(Fault.SENSOR_TIMEOUT)
        if self.state != NodeState.ARMED:
            self.u = (0, 0, 0)
            self._send_setpoints([0, 0, 0, 0])
        elif not valid:  # calibrating: hold hover, no control
            self.u = (0, 0, 0)
            self._send_setpoints([self.hover] * 4)
        else:
            self.u = self.law()
            self._send_setpoints(self.mix(*self.u))
            self._integrate()
            # law + mix, and the Euler-rate map (two 20-step CORDICs, two divisions)
            cycles = 22 * self.cycles.mul16 + 180 * self.cycles.alu32
        flags = (1 if self.state == NodeState.ARMED else 0) | (2 if self.imu_timeout else 0) \
            | (4 if self.saturated else 0)
        self.send("ATT_TLM", seq=self.seq & 0xFF, ctrl=self.ctrl, flags=flags,
                  u_roll=_sat(self.u[0], 32767), u_pitch=_sat(self.u[1], 32767),
                  u_yaw=_sat(self.u[2], 32767))
        return cycles
