"""The UGV's parameters, bus constants and the control allocation's linear system, in plain
Python (no numpy).

The nodes (``ugv_balance``, ``ugv_arm``) need these at start; they import this module, not
:mod:`rigs.ugv.plant` (numpy and the dynamics), which re-exports every name here. The
allocation's conditions are explained at :func:`rigs.ugv.plant.allocation`, which solves
:func:`allocation_system` in floats (numpy); :func:`allocation_exact` solves the same system
in exact rational arithmetic, from which the balance controller rounds its integer constants
(the same integers: ``tests/test_ugv_nodes.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from fractions import Fraction

from hil.errors import ConfigError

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
    "UGVParams",
    "allocation_exact",
    "allocation_system",
    "wrench_rows",
]

CTRL_NODE = 1
"""Node ID of the balance controller."""
TS = 0.005
"""Controller period, s (200 Hz: the scenarios' rate and the designs' sample time)."""
ARM_NODES = (2, 3, 4)
"""Node IDs of the three arm (ESC + servo) nodes, rotors 1, 2, 3."""

Q_PHI = 16  # UGV_ATT phi, p: Q16 rad, rad/s
Q_OMEGA = 4  # Ω: Q4 rad/s
Q_SERVO = 12  # θ: Q12 rad
Q_VBL = 4  # V_bl: Q4
Q_VS = 1  # V_s: Q1
CHI1_BIAS = 150_000.0
"""Rotor 1's sin component Ω1²·sinθ1 held by the allocation, rad²/s² (A; see
:func:`allocation`)."""


@dataclass(frozen=True)
class UGVParams:
    """The vehicle's parameters, SI units (the P/A table with their meanings is in the
    docstring of :mod:`rigs.ugv.plant`)."""

    tau_bl: float = 0.035
    k_bl: float = 10.81
    tau_s: float = 0.018
    k_s: float = 0.02
    omega_max: float = 900.0
    F_z: float = 5.0
    M: float = 5.1
    r_w: float = 0.25
    l_arm: float = 0.20
    I_xx: float = 0.369
    k_f: float = 1e-5
    k_t: float = 2e-7
    I_p: float = 3e-5
    servo_max: float = math.pi
    g: float = 9.81

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"UGVParams.{f.name}: must be finite and > 0, got {v!r}")

    @property
    def a_gravity(self) -> float:
        """M·g·r_w / I_xx, 1/s² (the square of the open-loop roll pole)."""
        return self.M * self.g * self.r_w / self.I_xx

    @property
    def pole(self) -> float:
        """Open-loop roll pole √(M·g·r_w/I_xx), rad/s (5.82 with the A values)."""
        return math.sqrt(self.a_gravity)


LABELS: dict[str, str] = {
    "tau_bl": "P", "k_bl": "P", "tau_s": "P", "k_s": "P", "omega_max": "P", "F_z": "P",
    "M": "A", "r_w": "A", "l_arm": "A", "I_xx": "A", "k_f": "A", "k_t": "A", "I_p": "A",
    "servo_max": "A", "g": "A",
}
"""(P) paper / (A) assumed, per :class:`UGVParams` field."""


def wrench_rows(p: UGVParams) -> list[list[float]]:
    """The 6×6 map χ → [F_x, F_y, F_z, τ_x, τ_y, τ_z] (N, N·m) of eqs. (9), (11), (12):
    ``[k_f H_f; k_f H_t − k_t H_f]`` (the torques about the contact point, without gravity and
    gyroscopic terms), as rows of floats (:func:`rigs.ugv.plant.wrench_matrix` is its array)."""
    s3 = math.sqrt(3.0) / 2.0
    a = p.r_w - p.l_arm / 2.0
    b = p.r_w / 2.0 - p.l_arm
    hf = [[-1.0, 0.5, 0.5, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, -1.0, -1.0, -1.0],
          [0.0, -s3, s3, 0.0, 0.0, 0.0]]
    ht = [[0.0, 0.0, 0.0, p.l_arm + p.r_w, a, a], [-p.l_arm - p.r_w, b, b, 0.0, 0.0, 0.0],
          [0.0, 0.0, 0.0, 0.0, s3 * p.l_arm, -s3 * p.l_arm]]
    forces = [[p.k_f * v for v in row] for row in hf]
    torques = [[p.k_f * t - p.k_t * f for t, f in zip(rt, rf, strict=True)]
               for rt, rf in zip(ht, hf, strict=True)]
    return forces + torques


def allocation_system(p: UGVParams) -> tuple[list[list[float]], list[float], list[float]]:
    """The allocation's 6 conditions on χ as ``rows · χ = rhs``: (rows, rhs of χ0, rhs of g).

    Rows: F_x, F_z, τ_z, τ_x of :func:`wrench_rows`, χ1 = :data:`CHI1_BIAS`, χ4 = χ5 + χ6
    (:func:`rigs.ugv.plant.allocation` gives the reasons); χ0 is the hover solution (F_z, the
    bias), g the solution per N·m of τ_x.
    """
    w = wrench_rows(p)
    rows = [w[0], w[2], w[5], w[3], [1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0, -1.0, -1.0]]
    return rows, [0.0, p.F_z, 0.0, 0.0, CHI1_BIAS, 0.0], [0.0, 0.0, 0.0, 1.0, 0.0, 0.0]


def _solve_exact(rows: list[list[float]], rhs: list[float]) -> list[Fraction]:
    """``rows · x = rhs`` in exact rationals (Gauss–Jordan with the first non-zero pivot).

    :raises ConfigError: the system is singular.
    """
    n = len(rows)
    m = [[Fraction(v) for v in row] + [Fraction(r)] for row, r in zip(rows, rhs, strict=True)]
    for col in range(n):
        piv = next((r for r in range(col, n) if m[r][col] != 0), None)
        if piv is None:
            raise ConfigError("UGV allocation: the conditions are singular for these parameters")
        m[col], m[piv] = m[piv], m[col]
        pr = m[col]
        inv = 1 / pr[col]
        pr[:] = [v * inv for v in pr]
        for r in range(n):
            if r != col and m[r][col] != 0:
                f = m[r][col]
                m[r] = [v - f * pv for v, pv in zip(m[r], pr, strict=True)]
    return [row[n] for row in m]


def allocation_exact(p: UGVParams) -> tuple[list[Fraction], list[Fraction]]:
    """(χ0, g) of :func:`allocation_system` solved exactly (rad²/s², rad²/s² per N·m).

    The exact solution of the same float coefficients: it differs from the float solve of
    :func:`rigs.ugv.plant.allocation` by its rounding errors only (~1e-11 relative).
    """
    rows, rhs0, rhs_g = allocation_system(p)
    return _solve_exact(rows, rhs0), _solve_exact(rows, rhs_g)
