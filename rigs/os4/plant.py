"""The OS4 quadrotor test-bench: attitude on a 3-DOF joint, four propulsion groups, an IMU.

Rotational dynamics, eq. (9) of Bouabdallah, Noth & Siegwart (IROS 2004), in ZYX Euler angles
η = (φ, θ, ψ) (rad) as the paper writes them:

    φ̈ = θ̇ψ̇ (I_y − I_z)/I_x − (J_r/I_x) θ̇ Ω_r + (l/I_x) U2
    θ̈ = φ̇ψ̇ (I_z − I_x)/I_y + (J_r/I_y) φ̇ Ω_r + (l/I_y) U3
    ψ̈ = φ̇θ̇ (I_x − I_y)/I_z + U4/I_z

with the propeller speeds Ω_i (rad/s) of rotors 1 (+x), 2 (−y), 3 (−x), 4 (+y):

    U2 = b(Ω4² − Ω2²)  [N],   U3 = b(Ω3² − Ω1²)  [N],
    U4 = d(Ω1² + Ω3² − Ω2² − Ω4²)  [N·m],   Ω_r = Ω2 + Ω4 − Ω1 − Ω3  [rad/s].

Rotors 2 and 4 spin about +z (body), 1 and 3 about −z, so Ω_r·J_r is the net rotor angular
momentum along +z and −ω × (J_r Ω_r ẑ) gives the signs of the gyroscopic terms above; each
rotor's drag reaction opposes its spin, which gives U4's signs (the OCR of eq. 7 is unreadable;
this is the physically consistent choice). Translations are locked (the joint is at the centre
of mass), so thrust only enters through U2, U3. Each propulsion group is the motor model of
:mod:`rigs.os4.motor` (eq. 13), driven by its motor module's PWM.

Parameters: I_x = I_y = 7.5e-3, I_z = 1.3e-2 kg·m², l = 0.23 m, b, d, J_r from
:class:`~rigs.os4.motor.MotorParams` — all (S) proxies from later OS4 papers (reference.md);
motor constants (A).

Sensors (all (A), an MT9-B-like IMU at ``imu_div`` plant steps, 500 Hz by default):
accelerometer (specific force R^T·(0, 0, g), 1 mg/count, σ = 10 mg, bias), magnetometer
(Earth field (210, 0, −420) mG in the earth frame x-north/z-up, 1 mG/count, σ = 5 mG), gyro
(body rates from the Euler rates, Q11 rad/s, σ = 0.01 rad/s, bias (0.03, −0.02, 0.015) rad/s).
Noise from a seeded generator: the same seed gives the same run. Four encoders as
:class:`~rigs.os4.motor.OS4MotorPlant` (counts per step on MOTOR_SPEED, node IDs 1..4).

The bench is held at ``initial_angles`` for ``hold_s`` s (the joint clamped while the IMU
calibrates and the rotors spin up), then released.
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from hil.errors import ConfigError
from hil.native import void_function
from hil.plants.base import PlantModel, SensorFrame, check_substeps
from hil.protocol.codec import Frame
from rigs.os4.motor import TWO_PI, MotorParams, motor_derivative

__all__ = [
    "GYRO_LSB",
    "SENTINEL",
    "IMUModel",
    "OS4BenchPlant",
    "OS4Params",
    "body_rates",
    "eq9_accel",
    "euler_to_quat",
    "rotation",
    "rotation_rows",
    "rotor_inputs",
    "rows_to_body",
    "to_body",
]

G0 = 9.80665  # m/s², 1 g
GYRO_LSB = 1.0 / 2048.0  # rad/s per count (Q11)
SENTINEL = -32768  # "no data" in an IMU raw field
MAG_EARTH_MG = (210.0, 0.0, -420.0)  # Earth field in the earth frame (x north, z up), mG (A)
GRAVITY_MG = (0.0, 0.0, 1000.0)  # specific force at rest in the earth frame (z up), mg


@dataclass(frozen=True)
class OS4Params:
    """Airframe constants (SI). (S) proxies from later OS4 papers (reference.md)."""

    Ix: float = 7.5e-3  # kg·m² (S)
    Iy: float = 7.5e-3  # kg·m² (S)
    Iz: float = 1.3e-2  # kg·m² (S)
    l: float = 0.23  # rotor arm, m (S)  # noqa: E741 - the paper's symbol

    def __post_init__(self) -> None:
        for name in ("Ix", "Iy", "Iz", "l"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"os4 parameter {name} must be finite and > 0, got {v}")


@dataclass(frozen=True)
class IMUModel:
    """IMU noise and bias (A). σ in sensor units per sample; biases per axis."""

    gyro_sigma: float = 0.01  # rad/s
    gyro_bias: tuple[float, float, float] = (0.03, -0.02, 0.015)  # rad/s
    accel_sigma: float = 10.0  # mg
    accel_bias: tuple[float, float, float] = (5.0, -4.0, 6.0)  # mg
    mag_sigma: float = 5.0  # mG
    mag_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)  # mG


def imu_model_from(fields: Mapping[str, Any] | None) -> IMUModel:
    """An :class:`IMUModel` from scenario fields (unknown names: TypeError; a σ that is not a
    finite number ≥ 0 or a bias that is not three finite numbers: ConfigError)."""
    m = IMUModel(**dict(fields or {}))
    for name in ("gyro_sigma", "accel_sigma", "mag_sigma"):
        v = getattr(m, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                or v < 0:
            raise ConfigError(f"os4_bench: imu.{name} must be a finite number >= 0, got {v!r}")
    for name in ("gyro_bias", "accel_bias", "mag_bias"):
        v = getattr(m, name)
        if not isinstance(v, (list, tuple)) or len(v) != 3 or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                for x in v):
            raise ConfigError(f"os4_bench: imu.{name} must be three finite numbers, got {v!r}")
    def vec(v: Sequence[float]) -> tuple[float, float, float]:
        return float(v[0]), float(v[1]), float(v[2])

    return replace(m, gyro_bias=vec(m.gyro_bias), accel_bias=vec(m.accel_bias),
                   mag_bias=vec(m.mag_bias))


Rows = tuple[tuple[float, float, float], tuple[float, float, float],
             tuple[float, float, float]]


def rotation_rows(phi: float, theta: float, psi: float) -> Rows:
    """The rows of R = Rz(ψ)·Ry(θ)·Rx(φ), body → earth (ZYX Euler angles, rad), as floats:
    the one place its entries are computed (:func:`rotation`, :func:`to_body`,
    :func:`rows_to_body`)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return ((cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf),
            (sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf),
            (-st, ct * sf, ct * cf))


def rotation(phi: float, theta: float, psi: float) -> np.ndarray:
    """Body → earth rotation matrix R = Rz(ψ)·Ry(θ)·Rx(φ) (ZYX Euler, rad)."""
    return np.array(rotation_rows(phi, theta, psi))


def to_body(phi: float, theta: float, psi: float,
            v: Sequence[float]) -> tuple[float, float, float]:
    """Rᵀ·v: the earth-frame vector ``v`` in the body frame (R of :func:`rotation_rows`;
    ZYX Euler angles in rad; ``v`` in any unit, the result in the same).

    Component i is ``(R[0][i]·v0 + R[1][i]·v1) + R[2][i]·v2`` in plain doubles. Not
    ``rotation(...).T @ v``: numpy hands that product to its BLAS, whose kernels choose their
    own summation order and may fuse multiply-adds by CPU, so the last bit (and a count
    rounded at .5) could differ between machines. On the 2-vCPU EPYC's OpenBLAS 0.3.31 the
    two agree bit for bit (150,000 random attitudes and vectors, 2026-12-18;
    ``tests/test_os4_plant.py`` checks the order, and the product to rounding).
    """
    return rows_to_body(rotation_rows(phi, theta, psi), v)


def rows_to_body(rows: Rows, v: Sequence[float]) -> tuple[float, float, float]:
    """:func:`to_body` with R's rows already computed (:func:`rotation_rows`), for several
    vectors at one attitude: the same sums in the same order."""
    r0, r1, r2 = rows
    v0, v1, v2 = v[0], v[1], v[2]
    return ((r0[0] * v0 + r1[0] * v1) + r2[0] * v2,
            (r0[1] * v0 + r1[1] * v1) + r2[1] * v2,
            (r0[2] * v0 + r1[2] * v1) + r2[2] * v2)


def euler_to_quat(phi: float, theta: float, psi: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the body → earth rotation (ZYX Euler angles, rad)."""
    cf, sf = math.cos(phi / 2), math.sin(phi / 2)
    ct, st = math.cos(theta / 2), math.sin(theta / 2)
    cp, sp = math.cos(psi / 2), math.sin(psi / 2)
    return (cf * ct * cp + sf * st * sp, sf * ct * cp - cf * st * sp,
            cf * st * cp + sf * ct * sp, cf * ct * sp - sf * st * cp)


def body_rates(eta: Sequence[float], eta_dot: Sequence[float]) -> tuple[float, float, float]:
    """Body rates (p, q, r) in rad/s from the Euler angles and their rates."""
    phi, theta = eta[0], eta[1]
    dphi, dtheta, dpsi = eta_dot
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    return (dphi - st * dpsi, cf * dtheta + sf * ct * dpsi, -sf * dtheta + cf * ct * dpsi)


def rotor_inputs(mp: MotorParams, omega_prop: Sequence[float]) -> tuple[float, float, float,
                                                                        float]:
    """(U2 [N], U3 [N], U4 [N·m], Ω_r [rad/s]) of eq. (9) from the propeller speeds."""
    w1, w2, w3, w4 = omega_prop
    s1, s2, s3, s4 = w1 * w1, w2 * w2, w3 * w3, w4 * w4
    return (mp.b * (s4 - s2), mp.b * (s3 - s1), mp.d * (s1 + s3 - s2 - s4), w2 + w4 - w1 - w3)


def eq9_accel(ap: OS4Params, j_r: float, eta_dot: Sequence[float], u: Sequence[float],
              omega_r: float) -> list[float]:
    """(φ̈, θ̈, ψ̈) of eq. (9), rad/s², from the Euler rates (rad/s), (U2 [N], U3 [N], U4 [N·m])
    and the rotor speed sum Ω_r (rad/s); ``j_r`` = 0 drops the rotor gyroscopic term."""
    dphi, dth, dpsi = eta_dot
    u2, u3, u4 = u
    return [
        dth * dpsi * (ap.Iy - ap.Iz) / ap.Ix - j_r / ap.Ix * dth * omega_r + ap.l / ap.Ix * u2,
        dphi * dpsi * (ap.Iz - ap.Ix) / ap.Iy + j_r / ap.Iy * dphi * omega_r + ap.l / ap.Iy * u3,
        dphi * dth * (ap.Ix - ap.Iy) / ap.Iz + u4 / ap.Iz,
    ]


class OS4BenchPlant(PlantModel):
    """The OS4 bench (see the module docstring).

    :param initial_angles: (φ, θ, ψ) at release, rad.
    :param hold_s: the joint is clamped for this long, s.
    :param substeps: RK4 sub-steps per plant step.
    :param seed: IMU noise seed.
    :param imu_node: node ID of the IMU node (raw frames go to it).
    :param att_node: node ID of the attitude node (its IMU_EULER frames are awaited).
    :param motor_nodes: node IDs of the four motor modules, rotors 1..4.
    :param imu_div: plant steps per IMU raw sample.
    :param out_div: plant steps per IMU orientation output (a multiple of ``imu_div``).
    :param speed_loop: False: the encoders are not fed back (MOTOR_SPEED counts 0). For the
        paper's open-loop case use the motor module's ``OPEN_LOOP`` parameter instead (the
        static map of eq. 13; the encoders stay readable).
    :param imu_noise: False: no noise and no bias (ideal IMU).
    :param imu: :class:`IMUModel` fields (σ and biases; gyro rad/s, accelerometer mg,
        magnetometer mG), e.g. ``{gyro_sigma: 0.02}`` for a Monte-Carlo over the noise level;
        ignored when ``imu_noise`` is False.
    :param imu_fault: ``{"t": s, "kind": "sentinel" | "range"}``: from t on every IMU raw
        frame carries the no-data sentinel, or out-of-range counts.
    :param omega0: initial motor speed, rad/s (all four).
    :param airframe: :class:`OS4Params` fields.
    :param motor: :class:`~rigs.os4.motor.MotorParams` fields.
    :param native: step through the C kernel when it builds (default; False: always the
        Python step, which gives the same bits).
    """

    name = "os4_bench"

    def __init__(
        self,
        initial_angles: Sequence[float] = (0.0, 0.0, 0.0),
        hold_s: float = 0.5,
        substeps: int = 4,
        seed: int = 1,
        imu_node: int = 5,
        att_node: int = 6,
        motor_nodes: Sequence[int] = (1, 2, 3, 4),
        imu_div: int = 2,
        out_div: int = 10,
        speed_loop: bool = True,
        imu_noise: bool = True,
        imu_fault: Mapping[str, Any] | None = None,
        omega0: float = 0.0,
        airframe: Mapping[str, float] | None = None,
        motor: Mapping[str, float] | None = None,
        imu: Mapping[str, Any] | None = None,
        native: bool = True,
    ) -> None:
        try:
            self.ap = OS4Params(**dict(airframe or {}))
            self.mp = MotorParams(**dict(motor or {}))  # type: ignore[arg-type]
            imu_model = imu_model_from(imu)
        except TypeError as exc:
            raise ConfigError(f"os4_bench: {exc}") from exc
        if len(initial_angles) != 3 or not all(math.isfinite(a) for a in initial_angles):
            raise ConfigError("initial_angles must be three finite angles, rad")
        if len(motor_nodes) != 4:
            raise ConfigError("motor_nodes must name four nodes")
        check_substeps("os4_bench", substeps)
        if imu_div < 1 or out_div < 1 or out_div % imu_div:
            raise ConfigError("substeps, imu_div >= 1 and out_div a multiple of imu_div")
        if imu_fault is not None and imu_fault.get("kind") not in ("sentinel", "range"):
            raise ConfigError("imu_fault.kind must be sentinel or range")
        self.eta = [float(a) for a in initial_angles]
        self.eta_dot = [0.0, 0.0, 0.0]
        self.omega_m = [float(omega0)] * 4  # motor speeds, rad/s
        self.theta_m = [0.0] * 4  # motor angles, rad
        self.duty = [0] * 4
        self.hold_s = hold_s
        self.substeps = substeps
        self.imu_node, self.att_node = imu_node, att_node
        self.motor_nodes = tuple(motor_nodes)
        self.imu_div, self.out_div = imu_div, out_div
        self.speed_loop = speed_loop
        self.imu = imu_model if imu_noise else IMUModel(0.0, (0.0,) * 3, 0.0, (0.0,) * 3, 0.0)
        self.imu_fault = dict(imu_fault) if imu_fault is not None else None
        self.t = 0.0
        self._rng = np.random.default_rng(seed)
        self._last_count = [0] * 4
        ap, mp = self.ap, self.mp
        #: what :meth:`advance` hoists out of its loop (SI units), in ``plant_kernel.c``'s order:
        #: r b d τ load_coeff, Ix Iy Iz, Iy−Iz Iz−Ix Ix−Iy, J_r/Ix J_r/Iy, l/Ix l/Iy
        self._consts = (mp.r, mp.b, mp.d, mp.tau, mp.load_coeff, ap.Ix, ap.Iy, ap.Iz,
                        ap.Iy - ap.Iz, ap.Iz - ap.Ix, ap.Ix - ap.Iy, mp.J_r / ap.Ix,
                        mp.J_r / ap.Iy, ap.l / ap.Ix, ap.l / ap.Iy)
        self._kernel = void_function("rigs.os4", "plant_kernel.c", "os4_rk4") if native else None
        if self._kernel is not None:
            self._kx: Any = (ctypes.c_double * 14)()  # Any: its slices are floats
            self._kv = (ctypes.c_double * 4)()
            self._kc = (ctypes.c_double * 15)(*self._consts)

    # --- actuators ------------------------------------------------------------------------
    def actuator_keys(self) -> frozenset[tuple[str, int]]:
        return frozenset(("MOTOR_PWM", n) for n in self.motor_nodes)

    def barrier_frames(self) -> tuple[str, ...]:
        return ("IMU_EULER", "MOTOR_SETPOINT")

    def apply(self, frame: Frame) -> bool:
        if frame.name != "MOTOR_PWM" or frame.node not in self.motor_nodes:
            return False
        i = self.motor_nodes.index(frame.node)
        self.duty[i] = min(max(int(frame["duty"]), 0), self.mp.pwm_max)
        return True

    def actuator_lost(self, name: str, node: int) -> bool:
        """A motor module's PWM went silent: that motor's driver output goes to 0."""
        if name != "MOTOR_PWM" or node not in self.motor_nodes:
            return False
        self.duty[self.motor_nodes.index(node)] = 0
        return True

    # --- dynamics -------------------------------------------------------------------------
    @property
    def omega_prop(self) -> list[float]:
        """Propeller speeds Ω_i, rad/s."""
        return [w / self.mp.r for w in self.omega_m]

    def derivative(self, x: Sequence[float], volts: Sequence[float], held: bool) -> list[float]:
        """d/dt of x = [φ θ ψ φ̇ θ̇ ψ̇ ω_m1..4 θ_m1..4] (rad, rad/s), eq. (9) and (13)."""
        ap, mp = self.ap, self.mp
        wm = x[6:10]
        u2, u3, u4, om_r = rotor_inputs(mp, [w / mp.r for w in wm])
        dphi, dth, dpsi = x[3], x[4], x[5]
        if held:
            acc = [0.0, 0.0, 0.0]
            rates = [0.0, 0.0, 0.0]
        else:
            acc = eq9_accel(ap, mp.J_r, (dphi, dth, dpsi), (u2, u3, u4), om_r)
            rates = [dphi, dth, dpsi]
        dwm = [motor_derivative(mp, w, v) for w, v in zip(wm, volts, strict=True)]
        return [*rates, *acc, *dwm, *wm]

    def advance(self, dt_s: float) -> None:
        """RK4 over ``dt_s`` s of :meth:`derivative`, with ``substeps`` sub-steps.

        The derivative is inlined here with its constants hoisted out of the loop and the
        14-element state held in scalars: every floating-point operation is one
        :meth:`derivative` and the list form of RK4 do, in the same order, so the state is
        bit for bit the same (``tests/test_os4_plant.py`` compares both). Left out are only
        the stage states of φ θ ψ and θ_m, which no derivative reads. The calls and lists it
        saves were a third, then a tenth, of an in-process OS4 step.

        When ``plant_kernel.c`` builds (:mod:`hil.native`), the same loop runs there,
        operation for operation (the same bits; ``tests/test_native_kernels.py``): 39 µs in
        Python, 6 µs through the kernel per 4 sub-steps (2-vCPU EPYC, 2026-12-18).
        """
        mp = self.mp
        volts = [mp.v_bat * d / mp.pwm_max for d in self.duty]
        held = self.t < self.hold_s - 1e-12
        r, b, dd, tau, lc, ix, iy, iz, cx, cy, cz, gx, gy, lx, ly = self._consts
        km_tau = mp.k_m * tau
        v1, v2, v3, v4 = (v / km_tau for v in volts)  # motor_derivative's u / (k_m·τ)
        kern = self._kernel
        if kern is not None:
            x, kv = self._kx, self._kv
            x[0:3] = self.eta
            x[3:6] = self.eta_dot
            x[6:10] = self.omega_m
            x[10:14] = self.theta_m
            kv[0], kv[1], kv[2], kv[3] = v1, v2, v3, v4
            kern(x, self._kc, kv, ctypes.c_double(dt_s), self.substeps, 1 if held else 0)
            out = x[:]
            self.eta, self.eta_dot = out[0:3], out[3:6]
            self.omega_m, self.theta_m = out[6:10], out[10:14]
            self.t += dt_s
            return
        h = dt_s / self.substeps
        fabs = abs

        def f(dphi: float, dth: float, dpsi: float, w1: float, w2: float, w3: float,
              w4: float) -> tuple[float, float, float, float, float, float, float]:
            """:meth:`derivative` of the state's rates: (φ̈ θ̈ ψ̈, ω̇_m1..4)."""
            if held:
                a0 = a1 = a2 = 0.0
            else:
                p1, p2, p3, p4 = w1 / r, w2 / r, w3 / r, w4 / r  # rotor_inputs
                s1, s2, s3, s4 = p1 * p1, p2 * p2, p3 * p3, p4 * p4
                om_r = p2 + p4 - p1 - p3
                a0 = dth * dpsi * cx / ix - gx * dth * om_r + lx * (b * (s4 - s2))  # eq9_accel
                a1 = dphi * dpsi * cy / iy + gy * dphi * om_r + ly * (b * (s3 - s1))
                a2 = dphi * dth * cz / iz + dd * (s1 + s3 - s2 - s4) / iz
            return (a0, a1, a2,
                    -w1 / tau - lc * w1 * fabs(w1) + v1, -w2 / tau - lc * w2 * fabs(w2) + v2,
                    -w3 / tau - lc * w3 * fabs(w3) + v3, -w4 / tau - lc * w4 * fabs(w4) + v4)

        e0, e1, e2 = self.eta
        r0, r1, r2 = self.eta_dot
        w1, w2, w3, w4 = self.omega_m
        t1, t2, t3, t4 = self.theta_m
        hh, h6 = 0.5 * h, h / 6.0
        for _ in range(self.substeps):
            # stage 1 at x; d/dt(φ θ ψ) is the rates (0 while held), d/dt θ_m is ω_m
            a0, a1, a2, m1, m2, m3, m4 = f(r0, r1, r2, w1, w2, w3, w4)
            d0, d1, d2 = (0.0, 0.0, 0.0) if held else (r0, r1, r2)
            # stage 2 at x + h/2·k1
            q0, q1, q2 = r0 + hh * a0, r1 + hh * a1, r2 + hh * a2
            u1, u2, u3, u4 = w1 + hh * m1, w2 + hh * m2, w3 + hh * m3, w4 + hh * m4
            b0, b1, b2, n1, n2, n3, n4 = f(q0, q1, q2, u1, u2, u3, u4)
            g0, g1, g2 = (0.0, 0.0, 0.0) if held else (q0, q1, q2)
            # stage 3 at x + h/2·k2
            q0, q1, q2 = r0 + hh * b0, r1 + hh * b1, r2 + hh * b2
            y1, y2, y3, y4 = w1 + hh * n1, w2 + hh * n2, w3 + hh * n3, w4 + hh * n4
            c0, c1, c2, o1, o2, o3, o4 = f(q0, q1, q2, y1, y2, y3, y4)
            j0, j1, j2 = (0.0, 0.0, 0.0) if held else (q0, q1, q2)
            # stage 4 at x + h·k3
            q0, q1, q2 = r0 + h * c0, r1 + h * c1, r2 + h * c2
            z1, z2, z3, z4 = w1 + h * o1, w2 + h * o2, w3 + h * o3, w4 + h * o4
            k0, k1, k2, s1, s2, s3, s4 = f(q0, q1, q2, z1, z2, z3, z4)
            l0, l1, l2 = (0.0, 0.0, 0.0) if held else (q0, q1, q2)
            # x + h/6·(k1 + 2·k2 + 2·k3 + k4), component by component
            e0 = e0 + h6 * (d0 + 2 * g0 + 2 * j0 + l0)
            e1 = e1 + h6 * (d1 + 2 * g1 + 2 * j1 + l1)
            e2 = e2 + h6 * (d2 + 2 * g2 + 2 * j2 + l2)
            r0 = r0 + h6 * (a0 + 2 * b0 + 2 * c0 + k0)
            r1 = r1 + h6 * (a1 + 2 * b1 + 2 * c1 + k1)
            r2 = r2 + h6 * (a2 + 2 * b2 + 2 * c2 + k2)
            t1 = t1 + h6 * (w1 + 2 * u1 + 2 * y1 + z1)
            t2 = t2 + h6 * (w2 + 2 * u2 + 2 * y2 + z2)
            t3 = t3 + h6 * (w3 + 2 * u3 + 2 * y3 + z3)
            t4 = t4 + h6 * (w4 + 2 * u4 + 2 * y4 + z4)
            w1 = w1 + h6 * (m1 + 2 * n1 + 2 * o1 + s1)
            w2 = w2 + h6 * (m2 + 2 * n2 + 2 * o2 + s2)
            w3 = w3 + h6 * (m3 + 2 * n3 + 2 * o3 + s3)
            w4 = w4 + h6 * (m4 + 2 * n4 + 2 * o4 + s4)
        self.eta, self.eta_dot = [e0, e1, e2], [r0, r1, r2]
        self.omega_m, self.theta_m = [w1, w2, w3, w4], [t1, t2, t3, t4]
        self.t += dt_s

    # --- sensors --------------------------------------------------------------------------
    def imu_frames(self, step: int) -> list[SensorFrame]:
        """The three IMU raw frames of ``step`` (accel, mag, then gyro: the IMU ticks on it)."""
        im, rng = self.imu, self._rng
        rows = rotation_rows(*self.eta)  # once for both vectors
        f_b = rows_to_body(rows, GRAVITY_MG)  # specific force at rest on the joint, mg
        m_b = rows_to_body(rows, MAG_EARTH_MG)
        w_b = body_rates(self.eta, self.eta_dot)
        n = rng.standard_normal(9)
        acc = [f_b[i] + im.accel_bias[i] + im.accel_sigma * n[i] for i in range(3)]
        mag = [m_b[i] + im.mag_bias[i] + im.mag_sigma * n[3 + i] for i in range(3)]
        gyr = [(w_b[i] + im.gyro_bias[i] + im.gyro_sigma * n[6 + i]) / GYRO_LSB
               for i in range(3)]

        def q(v: float) -> int:
            return max(-32767, min(32767, round(v)))

        a, m, g = [q(v) for v in acc], [q(v) for v in mag], [q(v) for v in gyr]
        if self.imu_fault is not None and self.t >= float(self.imu_fault.get("t", 0.0)) - 1e-12:
            if self.imu_fault["kind"] == "sentinel":
                a = m = g = [SENTINEL] * 3
            else:
                a, m, g = [32000, -32000, 32000], [32000] * 3, [32767, 0, -32767]
        seq = step & 0xFFFF
        return [
            SensorFrame("IMU_ACCEL", self.imu_node, {"seq": seq, "x": a[0], "y": a[1],
                                                     "z": a[2]}),
            SensorFrame("IMU_MAG", self.imu_node, {"seq": seq, "x": m[0], "y": m[1], "z": m[2]}),
            SensorFrame("IMU_GYRO", self.imu_node, {"seq": seq, "x": g[0], "y": g[1],
                                                    "z": g[2]}),
        ]

    def speed_frames(self, step: int) -> list[SensorFrame]:
        """MOTOR_SPEED of the four encoders (counts over the last step)."""
        out = []
        for i, node in enumerate(self.motor_nodes):
            count = math.floor(self.theta_m[i] * self.mp.counts_per_rev / TWO_PI)
            delta = max(-32768, min(32767, count - self._last_count[i]))
            self._last_count[i] = count
            out.append(SensorFrame("MOTOR_SPEED", node, {
                "seq": step & 0xFFFF, "counts": delta if self.speed_loop else 0, "flags": 0}))
        return out

    def sample(self, step: int) -> list[SensorFrame]:
        imu = self.imu_frames(step) if step % self.imu_div == 0 else []
        return imu + self.speed_frames(step)

    def stages(self, step: int) -> list[tuple[list[SensorFrame], frozenset[tuple[str, int]]]]:
        """IMU raw → IMU_EULER (at output steps) → 4 MOTOR_SETPOINT → MOTOR_SPEED → MOTOR_PWM."""
        out: list[tuple[list[SensorFrame], frozenset[tuple[str, int]]]] = []
        imu = self.imu_frames(step) if step % self.imu_div == 0 else []
        if step % self.out_div == 0:
            out.append((imu, frozenset({("IMU_EULER", self.att_node)})))
            out.append(([], frozenset(("MOTOR_SETPOINT", n) for n in self.motor_nodes)))
        elif imu:
            out.append((imu, frozenset()))
        out.append((self.speed_frames(step), self.actuator_keys()))
        return out

    def truth(self) -> dict[str, float]:
        om = self.omega_prop
        u2, u3, u4, om_r = rotor_inputs(self.mp, om)
        p, q, r = body_rates(self.eta, self.eta_dot)
        row = {"phi": self.eta[0], "theta": self.eta[1], "psi": self.eta[2],
               "p": p, "q": q, "r": r}
        for i in range(4):
            row[f"Omega{i + 1}"] = om[i]
        for i in range(4):
            row[f"duty{i + 1}"] = float(self.duty[i])
        row.update({"U2": u2, "U3": u3, "U4": u4, "Omega_r": om_r})
        return row
