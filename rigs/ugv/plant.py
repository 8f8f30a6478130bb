"""The tri-rotor single-wheel UGV of seed paper 000: roll about the wheel contact, on the bus.

Model (paper §3, eqs. (2), (3), (5)–(17), (25)–(26)); the vehicle is restricted to roll φ about
the contact point (q = r = 0, no translation)::

    I_xx·φ̈ = τ_x,   τ_x = k_f((l + r_w)χ4 + a(χ5 + χ6)) − k_t(−χ1 + χ2/2 + χ3/2)
                          + I_p·Ω1·θ̇1·cosθ1 − ½·I_p(Ω2·θ̇2·cosθ2 + Ω3·θ̇3·cosθ3)
                          + M·g·r_w·sinφ                                        (26)
    χ = [Ω1²sinθ1, Ω2²sinθ2, Ω3²sinθ3, Ω1²cosθ1, Ω2²cosθ2, Ω3²cosθ3],   a = r_w − l/2
    Ω̇_i = λ_bl·Ω_i + k_bl·V_bl,i,  λ_bl = −1/τ_bl                      (2)
    θ̇_i = λ_s·θ_i + k_s·V_s,i,     λ_s = −1/τ_s                        (3)

Ω_i (rad/s) rotor speeds, θ_i (rad) servo tilt angles, V normalized actuator commands (the
paper's "voltages"; reference.md: λ_bl = −(k_v² + B_m R_a)/(I_m R_a), the printed "+" sign of
k_v² is a typo — only τ_bl = −1/λ_bl is used here). The forces F = k_f H_f χ and the other two
torques (τ_y, τ_z) are reacted by the mechanical restraint (Fig. 2): they enter the control
allocation (:func:`allocation`), not the dynamics.

Parameters (P: the paper's; A: assumed, reference.md "Tri-rotor single-wheel UGV"):

=========== ============ ========= ===========================================================
name        value        label     meaning
=========== ============ ========= ===========================================================
tau_bl      0.035 s      P         BLDC time constant
k_bl        10.81        P         BLDC gain, rad/s² per unit V_bl (DC gain k_bl·τ_bl)
tau_s       0.018 s      P         servo time constant
k_s         0.02         P         servo gain, rad/s per unit V_s
omega_max   900 rad/s    P         rotor speed limit (saturation)
F_z         5 N          P         commanded vertical force (Remark 2(b), ≈10 % of M·g)
M           5.1 kg       A         total mass
r_w         0.25 m       A         wheel radius
l_arm       0.20 m       A         arm length (rotor to centre)
I_xx        0.369 kg·m²  A         roll inertia about the contact point
k_f         1e-5         A         thrust constant, N/(rad/s)²
k_t         2e-7         A         drag-torque constant, N·m/(rad/s)²
I_p         3e-5 kg·m²   A         propeller inertia about its axis
servo_max   π rad        A         servo travel ±servo_max (the OCR lost the symbol of "±… rad";
                                   ±π is the range the allocation needs: τ_x < 0 needs cosθ < 0)
g           9.81 m/s²    A         gravity
=========== ============ ========= ===========================================================

With these, the open-loop roll pole is ±√(M·g·r_w/I_xx) = ±5.82 rad/s.

Actuator limits: Ω_i is held in [0, omega_max] (the ESC cannot reverse the rotor), θ_i in
±servo_max (the servo's end stops); the paper's output disturbances are added to the actuator
outputs (Ω + d_bl, θ + d_s, again clamped) before the forces are computed.

Bus (``rigs/ugv/ugv.dbc``): each sample the plant sends ``UGV_ARM_FB`` to each arm node
(measured Ω in Q4 rad/s, θ in Q12 rad — what an ESC and a servo potentiometer report) and then
``UGV_ATT`` to the balance controller (roll φ and roll rate p, Q16 rad and rad/s, plus the
scenario's output disturbance on φ). It waits for the three ``UGV_DRIVE`` frames (V_bl in Q4,
V_s in Q1 units) with the sample's seq, holds them over the period and integrates ``substeps``
RK4 steps.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import numpy.typing as npt

from hil.errors import ConfigError
from hil.plants.base import PlantModel, SensorFrame, check_substeps
from hil.protocol.codec import Frame
from rigs.ugv.params import (
    ARM_NODES,
    CHI1_BIAS,
    CTRL_NODE,
    LABELS,
    Q_OMEGA,
    Q_PHI,
    Q_SERVO,
    Q_VBL,
    Q_VS,
    TS,
    UGVParams,
    allocation_system,
    wrench_rows,
)

__all__ = [
    "ARM_NODES",
    "CHI1_BIAS",
    "CTRL_NODE",
    "LABELS",
    "Q_OMEGA",
    "Q_PHI",
    "Q_SERVO",
    "Q_VBL",
    "Q_VS",
    "TS",
    "Disturbances",
    "UGVParams",
    "UGVPlant",
    "allocation",
    "chi_of",
    "commands_of_chi",
    "derivatives",
    "gyro_torque",
    "hover_commands",
    "linearize_roll",
    "roll_torque",
    "wrench_matrix",
]

FloatArray = npt.NDArray[np.float64]


def chi_of(omega: Sequence[float], theta: Sequence[float]) -> FloatArray:
    """χ = [Ω_i² sinθ_i (i = 1..3), Ω_i² cosθ_i (i = 1..3)], rad²/s²."""
    w = np.asarray(omega, dtype=float) ** 2
    th = np.asarray(theta, dtype=float)
    return np.concatenate([w * np.sin(th), w * np.cos(th)])


def wrench_matrix(p: UGVParams) -> FloatArray:
    """The 6×6 map χ → [F_x, F_y, F_z, τ_x, τ_y, τ_z] (N, N·m) of eqs. (9), (11), (12):
    ``[k_f H_f; k_f H_t − k_t H_f]`` (the torques about the contact point, without gravity and
    gyroscopic terms): :func:`rigs.ugv.params.wrench_rows` as an array."""
    return np.array(wrench_rows(p), dtype=float)


def allocation(p: UGVParams) -> tuple[FloatArray, FloatArray]:
    """Control allocation χ = χ0 + g·τ_x (the force/torque mapping of Remark 1), linear.

    The paper asks F = (0, 0, F_z), τ_y = τ_z = 0 and τ_x the commanded roll torque. Taken
    literally (F_x = F_y = 0 with τ_y = 0) rotor 1 alone makes roll torque, with cosθ1 = ±1:
    its servo flips by π whenever τ_x changes sign, and with I_p = 3e-5 kg·m² and τ_s = 18 ms
    each flip is a gyroscopic kick of ~4 N·m (I_p·Ω·θ̇), as large as the control authority —
    the loop falls over (we ran it). So two of the six conditions are ours (A); the vehicle is
    restrained in everything but roll (Fig. 2), so F_y and τ_y go to the restraint:

    * χ1 = ``chi1_bias`` (rotor 1 tilted to θ1 = π/2 at hover, Ω1 = 387 rad/s): τ_x then moves
      θ1 smoothly within (0, π) — no flip; the cost is a pitch torque τ_y ≈ −0.9 N·m held by
      the restraint;
    * χ4 = χ5 + χ6: the lateral thrust is shared equally between rotor 1 and rotors 2 + 3.

    With F_x = 0, F_z = 5 N, τ_z = 0 and τ_x kept, |τ_x| reaches ~4.8 N·m at 900 rad/s
    (gravity at the initial 0.18 rad: 2.24 N·m). Returns (χ0, g) in rad²/s² and rad²/s² per N·m.
    """
    rows, rhs0, rhs_g = allocation_system(p)
    m = np.array(rows, dtype=float)
    chi0 = np.linalg.solve(m, np.array(rhs0, dtype=float))
    g = np.linalg.solve(m, np.array(rhs_g, dtype=float))
    chi0[np.abs(chi0) < 1e-9 * np.max(np.abs(chi0))] = 0.0  # exact zeros stay zeros
    return chi0, g


def commands_of_chi(chi: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Rotor speeds Ω_i = (χ_i² + χ_{i+3}²)^¼ (rad/s) and servo angles θ_i = atan2(χ_i,
    χ_{i+3}) (rad) realizing χ (float reference of the controller's integer version)."""
    c = np.asarray(chi, dtype=float)
    om = np.sqrt(np.hypot(c[:3], c[3:]))
    th = np.arctan2(c[:3], c[3:])
    return om, th


def hover_commands(p: UGVParams) -> tuple[FloatArray, FloatArray]:
    """(Ω, θ) at τ_x = 0 (upright, F_z only)."""
    chi0, _ = allocation(p)
    return commands_of_chi(chi0)


def gyro_torque(p: UGVParams, omega: Sequence[float], theta: Sequence[float],
                theta_dot: Sequence[float]) -> float:
    """Roll component of the rotors' gyroscopic torque (eq. (26)), N·m."""
    o, t, td = omega, theta, theta_dot
    return p.I_p * (o[0] * td[0] * math.cos(t[0])
                    - 0.5 * (o[1] * td[1] * math.cos(t[1]) + o[2] * td[2] * math.cos(t[2])))


def roll_torque(p: UGVParams, chi: Sequence[float]) -> float:
    """Propulsive plus drag roll torque k_f((l+r_w)χ4 + a(χ5+χ6)) − k_t(−χ1 + χ2/2 + χ3/2),
    N·m (eq. (27): the paper's input ν)."""
    return float(wrench_matrix(p)[3] @ np.asarray(chi, dtype=float))


def _axpy(x: Sequence[float], h: float, k: Sequence[float]) -> list[float]:
    return [a + h * b for a, b in zip(x, k, strict=True)]


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


@functools.lru_cache(maxsize=8)
def _coefficients(p: UGVParams) -> tuple[float, ...]:
    """Roll row of :func:`wrench_matrix` (6 floats) and M·g·r_w, 1/I_xx (hot-path constants)."""
    row = wrench_matrix(p)[3]
    return (*(float(v) for v in row), p.M * p.g * p.r_w, 1.0 / p.I_xx)


def derivatives(p: UGVParams, x: Sequence[float], v_bl: Sequence[float],
                v_s: Sequence[float], d_bl: Sequence[float] = (0.0, 0.0, 0.0),
                d_s: Sequence[float] = (0.0, 0.0, 0.0)) -> tuple[list[float], float]:
    """ẋ for x = [φ, p, Ω1..3, θ1..3] and the gyroscopic roll torque (N·m).

    At a limit (Ω ∈ {0, omega_max}, |θ| = servo_max) an actuator whose derivative pushes
    outward is held (derivative 0). ``d_bl`` (rad/s), ``d_s`` (rad) are output disturbances.
    Plain floats (no numpy): this is the plant's hot path.
    """
    c = _coefficients(p)
    lam_bl, lam_s = -1.0 / p.tau_bl, -1.0 / p.tau_s
    om_max, th_max = p.omega_max, p.servo_max
    dx = [0.0] * 8
    tau = 0.0
    tau_gy = 0.0
    for i in range(3):
        om, th = x[2 + i], x[5 + i]
        d_om = lam_bl * om + p.k_bl * v_bl[i]
        if (om <= 0.0 and d_om < 0.0) or (om >= om_max and d_om > 0.0):
            d_om = 0.0
        d_th = lam_s * th + p.k_s * v_s[i]
        if (th <= -th_max and d_th < 0.0) or (th >= th_max and d_th > 0.0):
            d_th = 0.0
        dx[2 + i], dx[5 + i] = d_om, d_th
        oe = _clamp(om + d_bl[i], 0.0, om_max)
        te = _clamp(th + d_s[i], -th_max, th_max)
        w2 = oe * oe
        ct_, st_ = math.cos(te), math.sin(te)
        tau += c[i] * w2 * st_ + c[3 + i] * w2 * ct_
        tau_gy += (1.0 if i == 0 else -0.5) * p.I_p * oe * d_th * ct_
    tau += tau_gy + c[6] * math.sin(x[0])
    dx[0] = x[1]
    dx[1] = tau * c[7]
    return dx, tau_gy


def linearize_roll(p: UGVParams, eps: float = 1e-6) -> tuple[FloatArray, FloatArray]:
    """Numerical Jacobian (central differences of :func:`derivatives`) of the roll block
    [φ, p] about upright, with the actuators at hover and the roll torque ν as input:
    (A 2×2, B 2×1). Analytically A = [[0, 1], [M g r_w/I_xx, 0]], B = [0, 1/I_xx]ᵀ (29)."""
    om0, th0 = hover_commands(p)
    v_bl = om0 / (p.k_bl * p.tau_bl)
    v_s = th0 / (p.k_s * p.tau_s)
    x0 = np.concatenate([[0.0, 0.0], om0, th0])
    a = np.zeros((2, 2))
    for j in range(2):
        e = np.zeros(8)
        e[j] = eps
        fp, _ = derivatives(p, list(x0 + e), list(v_bl), list(v_s))
        fm, _ = derivatives(p, list(x0 - e), list(v_bl), list(v_s))
        a[:, j] = [(fp[r] - fm[r]) / (2 * eps) for r in range(2)]
    b = np.array([[0.0], [1.0 / p.I_xx]])  # ν enters as a torque: (26) is affine in ν
    return a, b


@dataclass(frozen=True)
class Disturbances:
    """The paper's disturbances (§5), simulated time in s.

    ``out``: roll output disturbance, a half-sine of peak ``out_peak`` rad over [out_t0, out_t1]
    added to the measured roll. ``act``: over [act_t0, act_t1] the BLDC outputs get
    ``bl`` rad/s and the servo outputs ``servo`` rad, each times (1 + U(−noise, noise)) drawn per
    sample and actuator from a generator seeded with ``seed``.
    """

    out_peak: float = 0.0
    out_t0: float = 10.0
    out_t1: float = 12.0
    bl: float = 0.0
    servo: float = 0.0
    act_t0: float = 15.0
    act_t1: float = 17.0
    noise: float = 0.5
    seed: int = 1
    _rng: Any = field(default=None, compare=False, repr=False)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> Disturbances:
        """From a scenario mapping (keys as the fields, all optional).

        :raises ConfigError: unknown keys, non-finite or negative values, t1 < t0.
        """
        d = dict(d or {})
        names = {f.name for f in fields(cls)} - {"_rng"}
        extra = set(d) - names
        if extra:
            raise ConfigError(f"ugv disturbance: unknown keys {sorted(extra)}")
        try:
            kw = {k: (int(v) if k == "seed" else float(v)) for k, v in d.items()}
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"ugv disturbance {d!r}: {exc}") from exc
        for k, v in kw.items():
            if not math.isfinite(v) or v < 0:
                raise ConfigError(f"ugv disturbance: {k} must be finite and >= 0, got {v!r}")
        out = cls(**kw)  # type: ignore[arg-type]
        if out.out_t1 < out.out_t0 or out.act_t1 < out.act_t0 or out.noise > 1.0:
            raise ConfigError("ugv disturbance: need t1 >= t0 and noise <= 1")
        object.__setattr__(out, "_rng", np.random.default_rng(out.seed))
        return out

    def output(self, t: float) -> float:
        """Roll output disturbance at ``t``, rad."""
        if self.out_peak and self.out_t0 <= t < self.out_t1:
            return self.out_peak * math.sin(math.pi * (t - self.out_t0)
                                            / (self.out_t1 - self.out_t0))
        return 0.0

    def actuators(self, t: float) -> tuple[list[float], list[float]]:
        """(d_bl rad/s, d_s rad) per actuator at ``t`` (draws the noise: call once per
        sample)."""
        if not (self.bl or self.servo) or not self.act_t0 <= t < self.act_t1:
            return [0.0] * 3, [0.0] * 3
        rng = self._rng if self._rng is not None else np.random.default_rng(self.seed)
        object.__setattr__(self, "_rng", rng)
        u = rng.uniform(-self.noise, self.noise, 6)
        return ([self.bl * (1 + float(u[i])) for i in range(3)],
                [self.servo * (1 + float(u[3 + i])) for i in range(3)])


def _q(x: float, frac: int, lo: int, hi: int) -> int:
    return max(lo, min(hi, math.floor(x * (1 << frac) + 0.5)))


class UGVPlant(PlantModel):
    """The UGV on the bus (see the module docstring).

    :param phi0: initial roll, rad (paper: 0.18).
    :param substeps: RK4 steps per sample period.
    :param disturbance: :class:`Disturbances` fields (a mapping).
    :param params: overrides of :class:`UGVParams` fields.
    :param hover: start the actuators at their hover state (default True).
    """

    name = "ugv_tri_rotor"

    def __init__(self, phi0: float = 0.18, substeps: int = 5,
                 disturbance: Mapping[str, Any] | None = None,
                 params: Mapping[str, float] | None = None, hover: bool = True) -> None:
        check_substeps("ugv_tri_rotor", substeps)
        if not (isinstance(phi0, (int, float)) and math.isfinite(phi0) and abs(phi0) < 1.0):
            raise ConfigError(f"ugv_tri_rotor: phi0 must be finite, |phi0| < 1 rad, got {phi0!r}")
        try:
            self.p = UGVParams(**dict(params or {}))
        except TypeError as exc:
            raise ConfigError(f"ugv_tri_rotor: {exc}") from exc
        self.substeps = substeps
        self.dist = Disturbances.from_dict(disturbance)
        om0, th0 = hover_commands(self.p) if hover else (np.zeros(3), np.zeros(3))
        self.x = [float(phi0), 0.0, *(float(v) for v in om0), *(float(v) for v in th0)]
        self.v_bl = [0, 0, 0]  # held UGV_DRIVE.vbl, Q4
        self.v_s = [0, 0, 0]  # held UGV_DRIVE.vs, Q1
        self.d_bl = [0.0] * 3
        self.d_s = [0.0] * 3
        self.d_out = 0.0
        self.tau_gy = 0.0
        self.t = 0.0

    # --- PlantModel -------------------------------------------------------------------------
    def actuator_keys(self) -> frozenset[tuple[str, int]]:
        return frozenset(("UGV_DRIVE", n) for n in ARM_NODES)

    def apply(self, frame: Frame) -> bool:
        if frame.name != "UGV_DRIVE" or frame.node not in ARM_NODES:
            return False
        i = ARM_NODES.index(frame.node)
        self.v_bl[i] = int(frame["vbl"])
        self.v_s[i] = int(frame["vs"])
        return True

    def actuator_lost(self, name: str, node: int) -> bool:
        """A silent arm node: its ESC stops driving (V_bl = 0); the servo holds (V_s kept)."""
        if name != "UGV_DRIVE" or node not in ARM_NODES:
            return False
        self.v_bl[ARM_NODES.index(node)] = 0
        return True

    def advance(self, dt_s: float) -> None:
        self.d_bl, self.d_s = self.dist.actuators(self.t)
        vb = [v / (1 << Q_VBL) for v in self.v_bl]
        vs = [v / (1 << Q_VS) for v in self.v_s]
        h = dt_s / self.substeps
        p = self.p
        db, ds = self.d_bl, self.d_s
        om_max, th_max = p.omega_max, p.servo_max
        x = [float(v) for v in self.x]
        for _ in range(self.substeps):
            k1, g1 = derivatives(p, x, vb, vs, db, ds)
            k2, _ = derivatives(p, _axpy(x, 0.5 * h, k1), vb, vs, db, ds)
            k3, _ = derivatives(p, _axpy(x, 0.5 * h, k2), vb, vs, db, ds)
            k4, _ = derivatives(p, _axpy(x, h, k3), vb, vs, db, ds)
            x = [a + (h / 6.0) * (b1 + 2 * b2 + 2 * b3 + b4)
                 for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)]
            for i in range(2, 5):
                x[i] = _clamp(x[i], 0.0, om_max)
            for i in range(5, 8):
                x[i] = _clamp(x[i], -th_max, th_max)
            self.tau_gy = g1
        self.x = x
        self.t += dt_s

    def measured_roll(self) -> float:
        """φ + output disturbance at the current time, rad (what UGV_ATT carries)."""
        return float(self.x[0]) + self.dist.output(self.t)

    def sample(self, step: int) -> list[SensorFrame]:
        seq = step & 0xFFFF
        self.d_out = self.dist.output(self.t)
        out = []
        for i, n in enumerate(ARM_NODES):
            om = _clamp(self.x[2 + i] + self.d_bl[i], 0.0, self.p.omega_max)
            th = _clamp(self.x[5 + i] + self.d_s[i], -self.p.servo_max, self.p.servo_max)
            out.append(SensorFrame("UGV_ARM_FB", n, {
                "seq": seq, "omega": _q(om, Q_OMEGA, 0, 65535),
                "servo": _q(th, Q_SERVO, -32768, 32767)}))
        lim = (1 << 23) - 1
        out.append(SensorFrame("UGV_ATT", CTRL_NODE, {
            "seq": seq, "phi": _q(self.x[0] + self.d_out, Q_PHI, -lim, lim),
            "p": _q(self.x[1], Q_PHI, -lim, lim)}))
        return out

    def truth(self) -> dict[str, float]:
        x = self.x
        d_out = self.dist.output(self.t)
        row = {"phi": float(x[0]), "p": float(x[1]), "y": float(x[0]) + d_out,
               "d_out": d_out, "tau_gy": self.tau_gy}
        for i in range(3):
            row[f"omega{i + 1}"] = float(x[2 + i])
            row[f"theta{i + 1}"] = float(x[5 + i])
            row[f"vbl{i + 1}"] = self.v_bl[i] / (1 << Q_VBL)
            row[f"vs{i + 1}"] = self.v_s[i] / (1 << Q_VS)
            row[f"d_bl{i + 1}"] = self.d_bl[i]
            row[f"d_s{i + 1}"] = self.d_s[i]
        return row
