"""ECP Model 750 control-moment gyroscope: the 4-DOF nonlinear plant.

Generalized coordinates (seed paper 001, Fig. 1): gimbal angles θ1 (outer, body A), θ2 (body B),
θ3 (inner gimbal, body C, driven by motor 2 with torque T3) and the rotor angle θ4 (body D,
relative to gimbal C, driven by motor 1 with torque T4). All centres of mass sit at the rotor
centre, so the Lagrangian is the kinetic energy, eq. (4) of the paper::

    L = ½ q̇ᵀ M(θ2, θ3) q̇

with the mass matrix (a = J_C + J_D − K_C − I_D, b = I_B + I_C + I_D − K_B,
P = (K_C + I_D)·cos²θ3 + (J_C + J_D)·sin²θ3)::

    M11 = K_A + K_B + b·sin²θ2 + P·cos²θ2     M12 = a·cosθ2·cosθ3·sinθ3
    M13 = −(I_C + I_D)·sinθ2                  M14 = J_D·cosθ2·sinθ3
    M22 = J_B + (J_C + J_D)·cos²θ3 + (K_C + I_D)·sin²θ3
    M24 = J_D·cosθ3      M33 = I_C + I_D      M44 = J_D      M23 = M34 = 0

Lagrange's equations give ``M q̈ + h(q, q̇) = τ`` with, since M depends on θ2 and θ3 only,
``h = (∂M/∂θ2·ω2 + ∂M/∂θ3·ω3)·q̇ − [0, ½ q̇ᵀ ∂M/∂θ2 q̇, ½ q̇ᵀ ∂M/∂θ3 q̇, 0]ᵀ``. The expressions
below were written by hand from that identity; ``tests/test_cmg_plant.py`` re-derives the
equations of motion from eq. (4) with sympy and compares them at random points.

The torques T_n are generalized forces on the relative coordinates: T4 acts between C and D,
T3 between B and C; T1, T2 (no motor on the rig) are disturbance torques on gimbals 1 and 2.
The mass-matrix solve exploits M23 = M34 = 0: axes 3 and 4 are eliminated first (a 2×2 Schur
complement on axes 1, 2 remains), in pure floats. Measured here: the whole right-hand side
(M, h and the solve) takes 1.5 µs, less than ``numpy.linalg.solve`` on the 4×4 alone (3.7 µs);
one RK4 step 7.8 µs (8.9 µs with friction), so 2 sub-steps per 4.42 ms sample cost ~15 µs.

Brakes: an engaged brake is an ideal holonomic constraint (unlimited holding torque): the
gimbal's velocity is set to 0 when the brake engages (an impulsive stop) and its acceleration is
held at 0 while engaged; the remaining coordinates follow the reduced (constrained) equations.
This is exact, unlike a stiff viscous brake that would force tiny RK4 steps.

Friction (off by default, as the paper's model): per axis ``b_i·ω_i + c_i·tanh(ω_i/v_s)``, a
viscous term plus a Coulomb term regularized over the velocity scale ``v_s`` (a true sign()
chatters under fixed-step RK4; the tanh keeps the ODE smooth). RK4 stays stable while
``dt/substeps < 2.7·M_ii·v_s/c_i`` roughly.

Native step: :meth:`CMGPlant.step` runs ``plant_kernel.c`` (the same RK4 and right-hand side
in C, operation for operation: :mod:`hil.native`) when it builds on this machine, else
the Python below; both give the same state to the last bit (``tests/test_native_kernels.py``).
One step of 2 sub-steps: 28 µs in Python, 4 µs through the kernel (2-vCPU EPYC, 2026-12-18).
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

from hil.errors import ConfigError
from hil.native import void_function
from rigs.cmg.params import DAC_MAX_COUNTS, RPM, TS, CMGParams
from rigs.cmg.params import finite_value as _finite

if TYPE_CHECKING:
    import control as ct

__all__ = [
    "DAC_MAX_COUNTS",
    "RPM",
    "TS",
    "CMGFriction",
    "CMGParams",
    "CMGPlant",
    "DACModel",
    "linearize",
    "nutation_frequency",
]

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class CMGFriction:
    """Per-axis friction (axes 1..4): viscous ``viscous[i]`` in N·m·s/rad, Coulomb ``coulomb[i]``
    in N·m, regularized as ``coulomb[i]·tanh(ω_i/coulomb_velocity)`` (``coulomb_velocity`` in
    rad/s)."""

    viscous: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    coulomb: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    coulomb_velocity: float = 0.05

    def __post_init__(self) -> None:
        if len(self.viscous) != 4 or len(self.coulomb) != 4:
            raise ConfigError("CMGFriction: viscous and coulomb need 4 entries (axes 1..4)")
        for name, seq in (("viscous", self.viscous), ("coulomb", self.coulomb)):
            for i, value in enumerate(seq):
                if _finite(f"CMGFriction.{name}[{i}]", value) < 0.0:
                    raise ConfigError(f"CMGFriction.{name}[{i}]: must be >= 0, got {value!r}")
        if _finite("CMGFriction.coulomb_velocity", self.coulomb_velocity) <= 0.0:
            raise ConfigError("CMGFriction.coulomb_velocity: must be > 0")

    @property
    def active(self) -> bool:
        """True if any friction coefficient is non-zero."""
        return any(self.viscous) or any(self.coulomb)


@dataclass(frozen=True)
class DACModel:
    """DAC counts → motor torque: ``T = k_u·clamp(round(counts), −max_counts, max_counts)``.

    The amplifier dynamics are neglected, as in the paper. ``max_counts`` is assumption A
    (:data:`DAC_MAX_COUNTS`): with k_u3 = 9.0874e-5 it bounds T3 to ±2.978 N·m, with
    k_u4 = 1.0772e-5 it bounds T4 to ±0.3530 N·m.
    """

    k_u3: float = 9.0874e-5
    k_u4: float = 1.0772e-5
    max_counts: int = DAC_MAX_COUNTS

    def __post_init__(self) -> None:
        if _finite("DACModel.k_u3", self.k_u3) <= 0 or _finite("DACModel.k_u4", self.k_u4) <= 0:
            raise ConfigError("DACModel: k_u3, k_u4 must be > 0")
        if int(self.max_counts) != self.max_counts or self.max_counts <= 0:
            raise ConfigError(f"DACModel.max_counts: must be a positive integer, got "
                              f"{self.max_counts!r}")

    def clamp(self, counts: float) -> int:
        """Round ``counts`` to the nearest integer and saturate to ±``max_counts``."""
        c = round(_finite("DAC counts", counts))
        return max(-self.max_counts, min(self.max_counts, c))

    def torques(self, dac3: float, dac4: float) -> tuple[float, float]:
        """Torques (T3, T4) in N·m for DAC commands (motor 2, motor 1) in counts."""
        return self.k_u3 * self.clamp(dac3), self.k_u4 * self.clamp(dac4)

    @property
    def torque_limits(self) -> tuple[float, float]:
        """Saturation torques (|T3|max, |T4|max) in N·m."""
        return self.k_u3 * self.max_counts, self.k_u4 * self.max_counts


def nutation_frequency(omega_rad_s: float, params: CMGParams | None = None) -> float:
    """Nutation frequency of eq. (5), rad/s: ``Ω·J_D/√((I_C + I_D)(K_A + K_B + K_C + I_D))``.

    (The paper prints K_D for I_D.) With the paper's inertias this is 0.477357·Ω: ±j19.9955 at
    Ω = 400 rpm; the paper's printed ±j18.8086 corresponds to Ω ≈ 376.3 rpm.
    """
    p = CMGParams() if params is None else params
    om = _finite("omega_rad_s", omega_rad_s)
    return om * p.J_D / math.sqrt((p.I_C + p.I_D) * (p.K_A + p.K_B + p.K_C + p.I_D))


def _linear_matrices(omega: float, p: CMGParams) -> tuple[FloatArray, FloatArray]:
    m11 = p.I_D + p.K_A + p.K_B + p.K_C
    m33 = p.I_C + p.I_D
    a = np.zeros((5, 5))
    a[0, 3] = 1.0
    a[1, 4] = 1.0
    a[2, 4] = p.J_D * omega / m33
    a[4, 2] = -p.J_D * omega / m11
    b = np.zeros((5, 2))
    b[2, 1] = 1.0 / m33
    b[3, 0] = -1.0 / (p.J_B + p.J_C)
    return a, b


_LIN_C = np.array([[1.0, 0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, 0.0]])
# indices of [θ2 θ1 ω3 ω2 ω1] in the plant state [θ1 θ2 θ3 θ4 ω1 ω2 ω3 ω4]
_LIN_STATES = (1, 0, 6, 5, 4)


def linearize(
    omega_rad_s: float,
    params: CMGParams | None = None,
    *,
    method: Literal["analytic", "numeric"] = "analytic",
) -> ct.StateSpace:
    """Linearized model of eq. (5) at θ = 0, ω1 = ω2 = ω3 = 0, ω4 = Ω.

    States [θ2 θ1 ω3 ω2 ω1] (rad, rad/s), inputs [T4 T3] (N·m), outputs [θ2 θ1] (rad);
    continuous time (``dt=0``). ``method="analytic"`` builds eq. (5); ``"numeric"`` takes
    central-difference Jacobians of the nonlinear plant and keeps the same rows and columns.
    """
    p = CMGParams() if params is None else params
    om = _finite("omega_rad_s", omega_rad_s)
    if method == "analytic":
        a, b = _linear_matrices(om, p)
    elif method == "numeric":
        plant = CMGPlant(p)
        x0 = np.zeros(8)
        x0[7] = om
        a8, b8 = plant.jacobian(x0, np.zeros(4))
        idx = list(_LIN_STATES)
        a = a8[np.ix_(idx, idx)]
        b = b8[np.ix_(idx, [3, 2])]
    else:
        raise ConfigError(f"linearize: unknown method {method!r} (use 'analytic' or 'numeric')")
    import control as ct  # design time only: the plant process never linearizes

    return ct.ss(a, b, _LIN_C.copy(), np.zeros((2, 2)), 0,
                 states=["theta2", "theta1", "omega3", "omega2", "omega1"],
                 inputs=["T4", "T3"], outputs=["theta2", "theta1"])


class CMGPlant:
    """Nonlinear 4-DOF CMG integrated with fixed-step RK4.

    State ``x = [θ1 θ2 θ3 θ4 ω1 ω2 ω3 ω4]`` in rad and rad/s (ω_i = dθ_i/dt; ω4 is the rotor
    speed relative to gimbal 3, which encoder 4 measures). Inputs are the generalized torques
    ``u = [T1 T2 T3 T4]`` in N·m, held constant over a step (zero-order hold).

    Parameters
    ----------
    params : CMGParams, optional
        Inertias and sensor/actuator gains (the paper's by default).
    native : bool, optional
        Step through the C kernel when it builds (default True; False: always the Python
        step, which gives the same bits).
    friction : CMGFriction, optional
        Friction model; ``None`` (default) means frictionless, as the paper's model.
    dac : DACModel, optional
        DAC model used by :meth:`step_dac`.
    state : sequence of 8 floats, optional
        Initial state (rad, rad/s); zeros by default.
    """

    def __init__(
        self,
        params: CMGParams | None = None,
        *,
        friction: CMGFriction | None = None,
        dac: DACModel | None = None,
        state: Sequence[float] | None = None,
        native: bool = True,
    ) -> None:
        self.params = CMGParams() if params is None else params
        self.dac = DACModel(self.params.k_u3, self.params.k_u4) if dac is None else dac
        self._friction = friction if friction is not None and friction.active else None
        p = self.params
        self._a = p.J_C + p.J_D - p.K_C - p.I_D
        self._b = p.I_B + p.I_C + p.I_D - p.K_B
        self._kab = p.K_A + p.K_B
        self._kcid = p.K_C + p.I_D
        self._jbcd = p.J_B + p.J_C + p.J_D
        self._icd = p.I_C + p.I_D
        self._jd = p.J_D
        self._ke = (p.k_e1, p.k_e2, p.k_e3, p.k_e4)
        self._brakes = [False, False, False]
        self._x = [0.0] * 8
        self.time = 0.0
        """Simulated time in s (advanced by :meth:`step`)."""
        self._kernel = void_function("rigs.cmg", "plant_kernel.c", "cmg_rk4") if native else None
        if self._kernel is not None:
            fr_ = self._friction
            self._kx: Any = (ctypes.c_double * 8)()  # Any: its slices are floats
            self._ku = (ctypes.c_double * 4)()
            self._kk = (ctypes.c_double * 7)(self._a, self._b, self._kab, self._kcid,
                                             self._jbcd, self._icd, self._jd)
            self._kfr = None if fr_ is None else (ctypes.c_double * 9)(
                *fr_.viscous, *fr_.coulomb, fr_.coulomb_velocity)
        if state is not None:
            self.set_state(state)

    # ---- state -------------------------------------------------------------------------------
    @property
    def state(self) -> FloatArray:
        """A copy of the state [θ1 θ2 θ3 θ4 ω1 ω2 ω3 ω4] (rad, rad/s)."""
        return np.array(self._x, dtype=float)

    @property
    def state_values(self) -> tuple[float, ...]:
        """The state as a tuple of floats (:attr:`state` without the array: for per-step
        readers such as the plant's recorded row)."""
        return tuple(self._x)

    def set_state(self, state: Sequence[float]) -> None:
        """Set the state [θ1..θ4 (rad), ω1..ω4 (rad/s)]; braked gimbals keep ω = 0."""
        if len(state) != 8:
            raise ConfigError(f"CMGPlant.set_state: need 8 values, got {len(state)}")
        x = [_finite(f"state[{i}]", v) for i, v in enumerate(state)]
        for i in range(3):
            if self._brakes[i]:
                x[4 + i] = 0.0
        self._x = x

    @property
    def brakes(self) -> tuple[bool, bool, bool]:
        """Brake state of gimbals 1, 2, 3 (True = engaged)."""
        return self._brakes[0], self._brakes[1], self._brakes[2]

    def set_brake(self, axis: int, engaged: bool) -> None:
        """Engage or release the brake of gimbal ``axis`` (1, 2 or 3).

        Engaging stops the gimbal at once (its velocity is set to 0: an ideal brake).
        """
        if axis not in (1, 2, 3):
            raise ConfigError(f"CMGPlant.set_brake: axis must be 1, 2 or 3, got {axis!r}")
        self._brakes[axis - 1] = bool(engaged)
        if engaged:
            self._x[3 + axis] = 0.0

    # ---- dynamics ----------------------------------------------------------------------------
    def mass_matrix(self, theta2: float, theta3: float) -> FloatArray:
        """The 4×4 mass matrix M(θ2, θ3) in kg·m²."""
        m11, m12, m13, m14, m22, m24 = self._mass(theta2, theta3)
        return np.array([[m11, m12, m13, m14], [m12, m22, 0.0, m24],
                         [m13, 0.0, self._icd, 0.0], [m14, m24, 0.0, self._jd]])

    def _mass(self, q2: float, q3: float) -> tuple[float, float, float, float, float, float]:
        s2, c2, s3, c3 = math.sin(q2), math.cos(q2), math.sin(q3), math.cos(q3)
        a = self._a
        pp = self._kcid + a * s3 * s3
        return (self._kab + self._b * s2 * s2 + pp * c2 * c2, a * c2 * c3 * s3,
                -self._icd * s2, self._jd * c2 * s3, self._jbcd - a * s3 * s3, self._jd * c3)

    def energy(self, state: Sequence[float] | None = None) -> float:
        """Kinetic energy ½ q̇ᵀ M q̇ in J (the Lagrangian: there is no potential energy)."""
        x = self._x if state is None else state
        m11, m12, m13, m14, m22, m24 = self._mass(x[1], x[2])
        w1, w2, w3, w4 = x[4], x[5], x[6], x[7]
        return 0.5 * (m11 * w1 * w1 + m22 * w2 * w2 + self._icd * w3 * w3 + self._jd * w4 * w4) \
            + m12 * w1 * w2 + m13 * w1 * w3 + m14 * w1 * w4 + m24 * w2 * w4

    def momentum(self, state: Sequence[float] | None = None) -> FloatArray:
        """Generalized momenta p = M q̇ (N·m·s); p1 and p4 are conserved when T1 = T4 = 0."""
        x = self.state if state is None else np.asarray(state, dtype=float)
        return self.mass_matrix(float(x[1]), float(x[2])) @ x[4:8]

    def _accel(self, q2: float, q3: float, w1: float, w2: float, w3: float, w4: float,
               t1: float, t2: float, t3: float, t4: float) -> tuple[float, float, float, float]:
        s2, c2, s3, c3 = math.sin(q2), math.cos(q2), math.sin(q3), math.cos(q3)
        a = self._a
        jd = self._jd
        icd = self._icd
        s3s3 = s3 * s3
        pp = self._kcid + a * s3s3
        m11 = self._kab + self._b * s2 * s2 + pp * c2 * c2
        m12 = a * c2 * c3 * s3
        m13 = -icd * s2
        m14 = jd * c2 * s3
        m22 = self._jbcd - a * s3s3
        m24 = jd * c3
        # ∂M/∂θ2
        d11_2 = 2.0 * s2 * c2 * (self._b - pp)
        d12_2 = -a * s2 * c3 * s3
        d13_2 = -icd * c2
        d14_2 = -jd * s2 * s3
        # ∂M/∂θ3
        d11_3 = 2.0 * a * s3 * c3 * c2 * c2
        d12_3 = a * c2 * (c3 * c3 - s3s3)
        d14_3 = jd * c2 * c3
        d22_3 = -2.0 * a * s3 * c3
        d24_3 = -jd * s3
        v21 = d11_2 * w1 + d12_2 * w2 + d13_2 * w3 + d14_2 * w4
        v22 = d12_2 * w1
        v23 = d13_2 * w1
        v24 = d14_2 * w1
        v31 = d11_3 * w1 + d12_3 * w2 + d14_3 * w4
        v32 = d12_3 * w1 + d22_3 * w2 + d24_3 * w4
        v34 = d14_3 * w1 + d24_3 * w2
        r1 = t1 - (v21 * w2 + v31 * w3)
        r2 = t2 - (v22 * w2 + v32 * w3 - 0.5 * (w1 * v21 + w2 * v22 + w3 * v23 + w4 * v24))
        r3 = t3 - (v23 * w2 - 0.5 * (w1 * v31 + w2 * v32 + w4 * v34))
        r4 = t4 - (v24 * w2 + v34 * w3)
        fr = self._friction
        if fr is not None:
            vs = fr.coulomb_velocity
            bv, cc = fr.viscous, fr.coulomb
            r1 -= bv[0] * w1 + cc[0] * math.tanh(w1 / vs)
            r2 -= bv[1] * w2 + cc[1] * math.tanh(w2 / vs)
            r3 -= bv[2] * w3 + cc[2] * math.tanh(w3 / vs)
            r4 -= bv[3] * w4 + cc[3] * math.tanh(w4 / vs)
        b1, b2, b3 = self._brakes
        # eliminate axes 3 (unless braked) and 4: they couple only to axes 1 and 2
        inv44 = 1.0 / jd
        s11 = m11 - m14 * m14 * inv44
        s12 = m12 - m14 * m24 * inv44
        s22 = m22 - m24 * m24 * inv44
        g1 = r1 - m14 * r4 * inv44
        g2 = r2 - m24 * r4 * inv44
        if not b3:
            inv33 = 1.0 / icd
            s11 -= m13 * m13 * inv33
            g1 -= m13 * r3 * inv33
        if b1 and b2:
            a1 = a2 = 0.0
        elif b1:
            a1 = 0.0
            a2 = g2 / s22
        elif b2:
            a2 = 0.0
            a1 = g1 / s11
        else:
            det = s11 * s22 - s12 * s12
            a1 = (s22 * g1 - s12 * g2) / det
            a2 = (s11 * g2 - s12 * g1) / det
        a3 = 0.0 if b3 else (r3 - m13 * a1) / icd
        a4 = (r4 - m14 * a1 - m24 * a2) * inv44
        return a1, a2, a3, a4

    def derivative(self, state: Sequence[float], u: Sequence[float]) -> list[float]:
        """dx/dt for state ``state`` and torques ``u = [T1 T2 T3 T4]`` (N·m), honouring brakes."""
        w1, w2, w3, w4 = state[4], state[5], state[6], state[7]
        acc = self._accel(state[1], state[2], w1, w2, w3, w4, u[0], u[1], u[2], u[3])
        return [w1, w2, w3, w4, acc[0], acc[1], acc[2], acc[3]]

    def step(self, u: Sequence[float], dt: float, *, substeps: int = 1) -> None:
        """Advance by ``dt`` seconds with torques ``u = [T1 T2 T3 T4]`` (N·m) held constant,
        using ``substeps`` RK4 steps of ``dt/substeps``.

        Raises
        ------
        ConfigError
            If ``u`` has not 4 finite entries, or ``dt`` is not finite and > 0.
        """
        if len(u) != 4:
            raise ConfigError(f"CMGPlant.step: u needs 4 torques [T1 T2 T3 T4], got {len(u)}")
        t1, t2, t3, t4 = (float(v) for v in u)
        if not (math.isfinite(t1) and math.isfinite(t2) and math.isfinite(t3)
                and math.isfinite(t4)):
            raise ConfigError(f"CMGPlant.step: torques must be finite, got {list(u)!r}")
        h = float(dt)
        if not (math.isfinite(h) and h > 0.0) or substeps < 1:
            raise ConfigError(f"CMGPlant.step: need finite dt > 0 and substeps >= 1, got "
                              f"dt={dt!r}, substeps={substeps!r}")
        kern = self._kernel
        if kern is not None:
            x, ku, b = self._kx, self._ku, self._brakes
            x[:] = self._x
            ku[0], ku[1], ku[2], ku[3] = t1, t2, t3, t4
            kern(x, self._kk, ku, ctypes.c_double(h), substeps,
                 (1 if b[0] else 0) | (2 if b[1] else 0) | (4 if b[2] else 0), self._kfr)
            self._x = x[:]
            self.time += float(dt)
            return
        h /= substeps
        acc = self._accel
        q1, q2, q3, q4, w1, w2, w3, w4 = self._x
        hh = 0.5 * h
        h6 = h / 6.0
        for _ in range(substeps):
            a1 = acc(q2, q3, w1, w2, w3, w4, t1, t2, t3, t4)
            w1b, w2b, w3b, w4b = (w1 + hh * a1[0], w2 + hh * a1[1], w3 + hh * a1[2],
                                  w4 + hh * a1[3])
            a2 = acc(q2 + hh * w2, q3 + hh * w3, w1b, w2b, w3b, w4b, t1, t2, t3, t4)
            w1c, w2c, w3c, w4c = (w1 + hh * a2[0], w2 + hh * a2[1], w3 + hh * a2[2],
                                  w4 + hh * a2[3])
            a3 = acc(q2 + hh * w2b, q3 + hh * w3b, w1c, w2c, w3c, w4c, t1, t2, t3, t4)
            w1d, w2d, w3d, w4d = (w1 + h * a3[0], w2 + h * a3[1], w3 + h * a3[2],
                                  w4 + h * a3[3])
            a4 = acc(q2 + h * w2c, q3 + h * w3c, w1d, w2d, w3d, w4d, t1, t2, t3, t4)
            q1 += h6 * (w1 + 2.0 * (w1b + w1c) + w1d)
            q2 += h6 * (w2 + 2.0 * (w2b + w2c) + w2d)
            q3 += h6 * (w3 + 2.0 * (w3b + w3c) + w3d)
            q4 += h6 * (w4 + 2.0 * (w4b + w4c) + w4d)
            w1 += h6 * (a1[0] + 2.0 * (a2[0] + a3[0]) + a4[0])
            w2 += h6 * (a1[1] + 2.0 * (a2[1] + a3[1]) + a4[1])
            w3 += h6 * (a1[2] + 2.0 * (a2[2] + a3[2]) + a4[2])
            w4 += h6 * (a1[3] + 2.0 * (a2[3] + a3[3]) + a4[3])
        self._x = [q1, q2, q3, q4, w1, w2, w3, w4]
        self.time += float(dt)

    def step_dac(
        self,
        dac3: float,
        dac4: float,
        dt: float,
        *,
        disturbance: tuple[float, float] = (0.0, 0.0),
        substeps: int = 1,
    ) -> tuple[float, float]:
        """Advance by ``dt`` s with DAC commands (counts) for motor 2 (gimbal 3) and motor 1
        (rotor), plus disturbance torques (T1, T2) in N·m on gimbals 1, 2.

        Returns the applied torques (T3, T4) in N·m, after rounding and saturation.
        """
        t3, t4 = self.dac.torques(dac3, dac4)
        self.step((disturbance[0], disturbance[1], t3, t4), dt, substeps=substeps)
        return t3, t4

    def jacobian(self, state: Sequence[float] | FloatArray, u: Sequence[float] | FloatArray,
                 *, eps: float = 1e-6) -> tuple[FloatArray, FloatArray]:
        """Central-difference Jacobians (∂f/∂x (8×8), ∂f/∂u (8×4)) of :meth:`derivative`."""
        x0 = np.asarray(state, dtype=float)
        u0 = np.asarray(u, dtype=float)
        a = np.zeros((8, 8))
        b = np.zeros((8, 4))
        for i in range(8):
            dx = np.zeros(8)
            dx[i] = eps
            a[:, i] = (np.array(self.derivative(list(x0 + dx), list(u0)))
                       - np.array(self.derivative(list(x0 - dx), list(u0)))) / (2 * eps)
        for j in range(4):
            du = np.zeros(4)
            du[j] = eps
            b[:, j] = (np.array(self.derivative(list(x0), list(u0 + du)))
                       - np.array(self.derivative(list(x0), list(u0 - du)))) / (2 * eps)
        return a, b

    # ---- sensors -----------------------------------------------------------------------------
    def encoder_counts(self) -> tuple[int, int, int, int]:
        """The four incremental encoders, counts: ``floor(k_e_i·θ_i)`` (a count is added when
        a line edge is crossed; zero at power-up). Unbounded Python ints: the rotor encoder
        gains ~1.42e6 counts/s at 400 rpm, so a 32-bit frame field wraps after ~25 min."""
        x = self._x
        ke = self._ke
        return (math.floor(ke[0] * x[0]), math.floor(ke[1] * x[1]),
                math.floor(ke[2] * x[2]), math.floor(ke[3] * x[3]))
