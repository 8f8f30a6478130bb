"""One OS4 propulsion group: DC motor + gearbox + propeller (Bouabdallah et al., eq. 12–14).

The low-inductance DC motor, with the propeller load reflected through the gearbox, gives
eq. (13) of the OS4 paper:

    dω_m/dt = -ω_m/τ - d/(η·r³·J_t)·ω_m² + u/(k_m·τ),      τ = R·J_t/k_m²

ω_m motor speed (rad/s), u armature voltage (V), propeller speed Ω = ω_m/r (rad/s). Linearized
at ω0 (eq. 14): dω_m/dt = -A·ω_m + B·u + C with A = 1/τ + 2·d·ω0/(η·r³·J_t),
B = 1/(k_m·τ), C = d·ω0²/(η·r³·J_t).

The paper does not give the motor's constants; **every default below is an assumption (A)**
chosen for a 25 g motor, 6 g gearbox and 6 g propeller at 12 V, except J_r and d, which are the
OS4 proxies of reference.md (S). Sensor: a quadrature encoder on the motor shaft, counts
accumulated over each sample period (quantized exactly: the angle is integrated and floored, so
the quantization error never accumulates). Actuator: 10-bit PWM duty → mean voltage.
"""

from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

from hil.errors import ConfigError
from hil.native import void_function
from hil.plants.base import PlantModel, SensorFrame, check_substeps
from hil.protocol.codec import Frame

__all__ = ["MotorParams", "OS4MotorPlant", "motor_derivative"]

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class MotorParams:
    """Propulsion-group constants (SI). Defaults: assumptions (A) unless marked (S).

    The derived constants (:attr:`J_t`, :attr:`tau`, :attr:`load_coeff`) are computed once
    per instance (``cached_property``; the same expression, so the same bits): the plant's and
    the float reference's RK4 read them at every derivative.
    """

    R: float = 0.6  # armature resistance, Ω (A)
    k_m: float = 5.2e-3  # torque / back-EMF constant, N·m/A = V·s/rad (A)
    J_m: float = 4.0e-7  # motor rotor inertia, kg·m² (A)
    J_r: float = 6.0e-5  # propeller inertia, kg·m² (S, OS4 proxy)
    d: float = 7.5e-7  # propeller drag factor, N·m·s² (S, OS4 proxy)
    b: float = 3.13e-5  # propeller thrust factor, N·s² (S, OS4 proxy)
    r: float = 4.0  # gearbox reduction ratio (A)
    eta: float = 0.9  # gearbox efficiency (A)
    v_bat: float = 12.0  # supply voltage, V (A)
    pwm_bits: int = 10  # PWM resolution, bits
    counts_per_rev: int = 512  # encoder counts per motor revolution (128 lines × 4) (A)

    def __post_init__(self) -> None:
        for name in ("R", "k_m", "J_m", "J_r", "r", "eta", "v_bat"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"motor parameter {name} must be finite and > 0, got {v}")
        if not (0 < self.eta <= 1):
            raise ConfigError(f"motor parameter eta must be in (0, 1], got {self.eta}")
        if self.d < 0 or self.b < 0:
            raise ConfigError("motor parameters d and b must be >= 0")
        if not 1 <= self.pwm_bits <= 16 or self.counts_per_rev <= 0:
            raise ConfigError("pwm_bits must be 1..16 and counts_per_rev > 0")

    @cached_property
    def J_t(self) -> float:
        """Total inertia seen by the motor shaft, kg·m² (propeller reflected through the gear)."""
        return self.J_m + self.J_r / (self.eta * self.r * self.r)

    @cached_property
    def tau(self) -> float:
        """Motor time constant τ = R·J_t/k_m², s."""
        return self.R * self.J_t / (self.k_m * self.k_m)

    @cached_property
    def load_coeff(self) -> float:
        """d/(η·r³·J_t), 1/rad: the quadratic propeller-load coefficient of eq. (13)."""
        return self.d / (self.eta * self.r**3 * self.J_t)

    @cached_property
    def pwm_max(self) -> int:
        """Largest duty, counts (computed once: the plants read it at every PWM frame)."""
        return (1 << self.pwm_bits) - 1

    def linearized(self, omega0: float) -> tuple[float, float, float]:
        """(A, B, C) of eq. (14) at motor speed ``omega0`` rad/s."""
        a = 1.0 / self.tau + 2.0 * self.load_coeff * omega0
        b = 1.0 / (self.k_m * self.tau)
        c = self.load_coeff * omega0 * omega0
        return a, b, c

    def counts_per_tick(self, omega_m: float, period_s: float) -> float:
        """Motor speed (rad/s) in encoder counts per sample period."""
        return omega_m * period_s * self.counts_per_rev / TWO_PI


def motor_derivative(p: MotorParams, omega: float, u: float) -> float:
    """dω_m/dt of eq. (13), rad/s², for voltage ``u`` V (a motor that can't run backwards)."""
    return -omega / p.tau - p.load_coeff * omega * abs(omega) + u / (p.k_m * p.tau)


class OS4MotorPlant(PlantModel):
    """The propulsion group of motor module ``node``, integrated with RK4 sub-steps.

    :param node: node ID of the motor module driving it.
    :param substeps: RK4 sub-steps per sample period.
    :param params: motor constants (a :class:`MotorParams` or a mapping of its fields).
    :param omega0: initial motor speed, rad/s.
    :param native: step through the C kernel (``motor_kernel.c``) when it builds (default;
        False: always the Python step, which gives the same bits).
    """

    name = "os4_motor"

    def __init__(
        self,
        node: int = 1,
        substeps: int = 4,
        params: MotorParams | dict[str, Any] | None = None,
        omega0: float = 0.0,
        native: bool = True,
    ) -> None:
        if isinstance(params, dict):
            try:
                params = MotorParams(**params)
            except TypeError as exc:
                raise ConfigError(f"os4_motor params: {exc}") from exc
        self.p = params or MotorParams()
        check_substeps("os4_motor", substeps)
        self.node = node
        self.substeps = substeps
        self.omega = float(omega0)  # motor speed, rad/s
        self.theta = 0.0  # motor angle, rad
        self.duty = 0  # held PWM duty, counts
        self.voltage_override: float | None = None  # float reference only: unquantized drive
        self._last_count = 0
        self._kernel = void_function("rigs.os4", "motor_kernel.c", "motor_rk4") if native \
            else None
        #: the kernel's state [ω_m, θ_m, drive, dt] and constants [τ, load_coeff] (of
        #: ``_kernel_p``: rebuilt when :attr:`p` is replaced)
        self._kx: Any = (ctypes.c_double * 4)()  # Any: its items are floats
        self._kc: Any = None
        self._kernel_p: MotorParams | None = None

    def actuator_keys(self) -> frozenset[tuple[str, int]]:
        return frozenset({("MOTOR_PWM", self.node)})

    def apply(self, frame: Frame) -> bool:
        if frame.name != "MOTOR_PWM" or frame.node != self.node:
            return False
        self.duty = min(max(int(frame["duty"]), 0), self.p.pwm_max)
        return True

    def actuator_lost(self, name: str, node: int) -> bool:
        """The PWM input went silent: the H-bridge output goes to 0 (duty 0)."""
        if name != "MOTOR_PWM" or node != self.node:
            return False
        self.duty = 0
        return True

    @property
    def voltage(self) -> float:
        """Armature voltage from the held duty (or the reference's override), V."""
        if self.voltage_override is not None:
            return self.voltage_override
        return self.p.v_bat * self.duty / self.p.pwm_max

    def advance(self, dt_s: float) -> None:
        """RK4 of eq. (13) over ``dt_s`` s in :attr:`substeps` sub-steps, the voltage held.

        ``motor_derivative`` is inlined at each stage with its constants hoisted: the same
        expression on the same operands in the same order, so the same bits (a test compares
        it with the stage-by-stage form). When ``motor_kernel.c`` builds (:mod:`hil.native`)
        the loop runs there, operation for operation (``tests/test_native_kernels.py``).
        """
        p, u = self.p, self.voltage
        tau, lc, drive = p.tau, p.load_coeff, u / (p.k_m * p.tau)
        kern = self._kernel
        if kern is not None:
            if self._kernel_p is not p:
                self._kc, self._kernel_p = (ctypes.c_double * 2)(tau, lc), p
            x = self._kx
            x[0], x[1], x[2], x[3] = self.omega, self.theta, drive, dt_s
            kern(x, self._kc, self.substeps)
            self.omega, self.theta = x[0], x[1]
            return
        h = dt_s / self.substeps
        w, th = self.omega, self.theta
        hh, h6 = 0.5 * h, h / 6.0
        fabs = abs
        for _ in range(self.substeps):
            k1 = -w / tau - lc * w * fabs(w) + drive
            x = w + hh * k1
            k2 = -x / tau - lc * x * fabs(x) + drive
            x = w + hh * k2
            k3 = -x / tau - lc * x * fabs(x) + drive
            x = w + h * k3
            k4 = -x / tau - lc * x * fabs(x) + drive
            # θ integrates ω exactly along the same RK4 stages (Simpson on ω)
            th += h * (w + h6 * (k1 + k2 + k3))
            w += h6 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        self.omega, self.theta = w, th

    def sample(self, step: int) -> list[SensorFrame]:
        count = math.floor(self.theta * self.p.counts_per_rev / TWO_PI)
        delta = count - self._last_count
        self._last_count = count
        delta = max(-32768, min(32767, delta))
        return [SensorFrame("MOTOR_SPEED", self.node, {"seq": step & 0xFFFF, "counts": delta,
                                                       "flags": 0})]

    def truth(self) -> dict[str, float]:
        return {
            "omega_m": self.omega,
            "omega_prop": self.omega / self.p.r,
            "voltage": self.voltage,
            "thrust": self.p.b * (self.omega / self.p.r) ** 2,
        }
