"""The ECP Model 750's constants and parameters: plain floats, nothing heavy imported.

The CMG controller node (``hil mcu --firmware cmg_controller``) needs the encoder gains and the
sample period at start; it imports this module, not :mod:`rigs.cmg.plant` (numpy and the
dynamics), which re-exports every name here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hil.errors import ConfigError

__all__ = ["DAC_MAX_COUNTS", "RPM", "TS", "CMGParams", "finite_value"]

RPM = 2.0 * math.pi / 60.0
"""One revolution per minute in rad/s."""

TS = 4.42e-3
"""ECP executive sample period, s (reference.md: S for another ECP model, A for the 750)."""

DAC_MAX_COUNTS = 32767
"""DAC full scale, counts (assumption A: 16-bit signed, ±10 V ≡ ±32767; not given in the paper)."""


def finite_value(name: str, value: float) -> float:
    """``value`` as a float; :class:`ConfigError` naming ``name`` if it is NaN or infinite."""
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(f"{name}: must be finite, got {value!r}")
    return v


@dataclass(frozen=True)
class CMGParams:
    """Inertias of the ECP Model 750 (paper 001 / Parks 1999), kg·m², and sensor/actuator gains.

    ``I_X, J_X, K_X`` are the principal moments of body X about its local x, y, z axes.
    ``k_e1..k_e4`` are encoder gains in counts/rad; ``k_u3, k_u4`` DAC-to-torque gains in
    N·m per DAC count (motor 2 on gimbal 3, motor 1 on the rotor).
    """

    K_A: float = 0.0667
    I_B: float = 0.0119
    J_B: float = 0.0178
    K_B: float = 0.0297
    I_C: float = 0.0092
    J_C: float = 0.0229
    K_C: float = 0.0221
    I_D: float = 0.0148
    J_D: float = 0.027
    k_e1: float = 2547.0 * 32.0
    k_e2: float = 2547.0 * 32.0
    k_e3: float = 3883.0 * 32.0
    k_e4: float = 1061.0 * 32.0
    k_u3: float = 9.0874e-5
    k_u4: float = 1.0772e-5

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            v = finite_value(name, value)
            if v <= 0.0:
                raise ConfigError(f"CMGParams.{name}: must be > 0, got {value!r}")
