"""The balance controller's fixed-point realization (the toolchain's) and its design cache.

Units on the MCU: the controller input is the roll error e = 0 − φ_meas in UGV_ATT counts
(Q16 rad, :data:`rigs.ugv.plant.Q_PHI`), its output the roll torque command ν in Q12 N·m
(:data:`Q_TAU`). ``K_counts = 2^12 · Kd · 2^-16``. The realization: the toolchain's scaled
state space in **balanced** coordinates (``form="balanced"``; the shipped W1 has a triple pole
at 100 rad/s, and the modal form that ``"auto"`` picks for its smaller pole shift is
ill-conditioned there: its zeros moved by 1.44 and the fixed-point loop fell over in the twin,
2026-12-17; balanced: pole and zero shifts ~1e-3, roll within 1.6e-4 rad of the float twin),
24-bit states and coefficients, 62-bit accumulators, input
Q23.0, output Q15.0 (saturating at ±8 N·m: the linear law asks ~100 N·m for the doubled
excitation, far beyond the rotors' ~4.9 N·m, so the output saturates by design), ranges from
a float closed-loop run of the linear design (0.18 rad initial roll, then the 0.13 rad output
pulse) times 2 (:func:`range_excitation`), one guard bit.

Both laws' programs, their float matrices (the float twin) and the design facts are one cache
entry (:func:`controller_payload`, :mod:`controllers.cache`): a node starts without
python-control, scipy or numpy (numpy is imported here only when the design is built).
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING, Any

from controllers.cache import cached_design

if TYPE_CHECKING:
    import control as ct
    import numpy as np
    import numpy.typing as npt

    from controllers.fixedpoint.realizations import LinearRealization
    from rigs.ugv.design import UGVDesign

__all__ = ["DESIGN_MODULES", "LAWS", "Q_TAU", "build_fixed", "controller_in_counts",
           "controller_payload", "designs", "range_excitation"]

Q_TAU = 12
"""ν (roll torque command) is Q12 N·m on the MCU."""
LAWS = ("rfl", "jacobian")
"""CTRL = 0 → "rfl", 1 → "jacobian"."""

DESIGN_MODULES = (
    "rigs.ugv.design", "rigs.ugv.realize", "rigs.ugv.plant", "rigs.ugv.params",
    "controllers.hinf", "controllers.minreal", "controllers.fixedpoint.statespace",
    "controllers.fixedpoint.program", "controllers.fixedpoint.intprogram",
    "controllers.fixedpoint.linear", "controllers.fixedpoint.realizations",
    "controllers.fixedpoint.qformat", "controllers.fixedpoint.analysis",
)


@functools.cache
def designs() -> dict[str, UGVDesign]:
    """Both laws' designs (computed once per process; seconds: the weight search)."""
    from rigs.ugv.design import ugv_design

    return {law: ugv_design(law) for law in LAWS}  # type: ignore[arg-type]


def controller_in_counts(kd: ct.StateSpace) -> ct.StateSpace:
    """``Kd`` (rad → N·m) in MCU counts (Q16 rad → Q12 N·m), same dt."""
    import control as ct
    import numpy as np

    from rigs.ugv.params import Q_PHI

    si, so = 2.0 ** -Q_PHI, 2.0 ** Q_TAU
    a, b, c, d = (np.asarray(m, dtype=float) for m in (kd.A, kd.B, kd.C, kd.D))
    return ct.ss(a, b * si, so * c, so * d * si, kd.dt)


def range_excitation(d: UGVDesign, seconds: float = 14.0) -> npt.NDArray[np.float64]:
    """Controller inputs (counts) of the linear closed loop: ZOH plant (roll model with the
    actuator lags), Tustin controller, φ(0) = 0.18 rad (the least-norm state), then a
    0.13 rad half-sine output pulse over 10–12 s; times 2."""
    import control as ct
    import numpy as np

    from rigs.ugv.design import actuator_lag, rfl_model
    from rigs.ugv.params import Q_PHI

    roll = ct.series(ct.ss(actuator_lag()), rfl_model(lag=False))  # lag states first
    gd = ct.sample_system(ct.ss(roll), d.Ts, "zoh")
    ag, bg, cg = (np.asarray(m, dtype=float) for m in (gd.A, gd.B, gd.C))
    kd = d.Kd
    ak, bk, ck, dk = (np.asarray(m, dtype=float) for m in (kd.A, kd.B, kd.C, kd.D))
    x = np.linalg.lstsq(cg, [0.18], rcond=None)[0]  # roll 0.18 rad (least-norm state)
    xk = np.zeros(ak.shape[0])
    n = round(seconds / d.Ts)
    e = np.zeros(n)
    for k in range(n):
        t = k * d.Ts
        dist = 0.13 * math.sin(math.pi * (t - 10.0) / 2.0) if 10.0 <= t < 12.0 else 0.0
        y = float((cg @ x)[0]) + dist
        e[k] = -y
        u = ck @ xk + dk[:, 0] * e[k]
        xk = ak @ xk + bk[:, 0] * e[k]
        x = ag @ x + bg[:, 0] * float(u[0])
    out: npt.NDArray[np.float64] = (2.0 * e * 2.0**Q_PHI).reshape(-1, 1)
    return out


def build_fixed(law: str) -> LinearRealization:
    """The toolchain realization of ``law``'s controller (module docstring)."""
    from controllers.fixedpoint import QFormat, state_space

    d = designs()[law]
    return state_space(controller_in_counts(d.Kd), form="balanced", word=24, coef_word=24,
                       acc_word=62, in_format=QFormat(24, 0), out_format=QFormat(16, 0),
                       ranges="sim", u_sim=range_excitation(d), guard_bits=1,
                       allow_saturation=True)


def _build_payload() -> dict[str, Any]:
    import numpy as np

    from controllers.fixedpoint.analysis import realization_facts
    from controllers.fixedpoint.program_io import program_to_dict
    from rigs.ugv.design import design_facts

    out: dict[str, Any] = {}
    for law in LAWS:
        d = designs()[law]
        real = build_fixed(law)
        k = controller_in_counts(d.Kd)
        mats = {n: np.asarray(getattr(k, n), dtype=float).tolist() for n in ("A", "B", "C", "D")}
        facts = design_facts(d)
        facts["realization"] = realization_facts(real)
        out[law] = {"kind": real.kind, "program": program_to_dict(real.program), "kd": mats,
                    "design": facts}
    return out


@functools.cache
def controller_payload() -> dict[str, Any]:
    """Both laws' fixed-point programs, float matrices and design facts, from the cache."""
    from rigs.ugv.params import TS

    res = cached_design("ugv_hinf", {"Ts": TS}, DESIGN_MODULES, _build_payload)
    payload: dict[str, Any] = res.payload
    return payload
