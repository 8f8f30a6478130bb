"""The balance controller's fixed-point realization (the toolchain's) and its design cache.

Units on the MCU: the controller input is the roll error e = 0 − φ_meas in UGV_ATT counts
(Q16 rad, :data:`rigs.ugv.plant.Q_PHI`), its output the roll torque command ν in Q12 N·m
(:data:`Q_TAU`). ``K_counts = 2^12 · Kd · 2^-16``. The realization: the toolchain's scaled
state space (``form="given"``) in the **canonical balanced coordinates** of ``K_counts``
truncated to its Hankel singular values σ ≥ :data:`TRUNCATE_RTOL`·σ₁
(:func:`controllers.minreal.balanced_ss`): the 14-state K = W1·K∞·W2 is numerically
non-minimal (σ₁₀..σ₁₄ = 4.6e-7, 2.5e-7, 2e-9, 4e-10, ~1e-13 of σ₁: near pole-zero
cancellations), its Gramians in the design's coordinates have condition 1e18-1e21, and the
toolchain's own balancing of all 14 states (``form="balanced"``) put round-off noise into the
weak directions: a one-ulp change of Kd (another BLAS thread count) gave another realization
(190 of 225 integer coefficients different, pole shifts 0.7-1.1e-3, and a one-thread build
that missed the tracking bound; 2026-12-17). Truncated to 9 states: pole shift ~1e-7, the
transfer function within :func:`reduction_error` (~1e-6 relative) of the full design. 24-bit
states and coefficients, 62-bit accumulators, input Q23.0, output Q15.0 (saturating at
±8 N·m: the linear law asks ~100 N·m for the doubled excitation, far beyond the rotors'
~4.9 N·m, so the output saturates by design), ranges from a float closed-loop run of the
linear design (0.18 rad initial roll, then the 0.13 rad output pulse) times 2
(:func:`range_excitation`), one guard bit.

The whole build runs with **one BLAS thread** (``threadpoolctl``), whatever the process's
thread count or CPU affinity (and ``HILGATE_DESIGN_BLAS_THREADS``): OpenBLAS's results differ
in the last bits with its thread count (Tustin's solve on the 14-state controller: Kd differed
by 1e-19 relative), and the float parts of the payload (the twin's matrices, the design facts)
must be bit-identical for every process that builds it (issue 16). So the payload does not
depend on the thread count and the cache key need not hold it.

Both laws' programs, their float matrices (the float twin) and the design facts are one cache
entry (:func:`controller_payload`, :mod:`controllers.cache`): a node starts without
python-control, scipy or numpy (numpy is imported here only when the design is built).
"""

from __future__ import annotations

import functools
import math
from contextlib import AbstractContextManager
from typing import TYPE_CHECKING, Any

from controllers.cache import cached_design

if TYPE_CHECKING:
    import control as ct
    import numpy as np
    import numpy.typing as npt

    from controllers.fixedpoint.realizations import LinearRealization
    from rigs.ugv.design import UGVDesign

__all__ = ["DESIGN_MODULES", "LAWS", "Q_TAU", "TRUNCATE_RTOL", "balanced_counts", "build_fixed",
           "controller_in_counts", "controller_payload", "designs", "range_excitation",
           "reduction_error", "tie_margin"]

Q_TAU = 12
"""ν (roll torque command) is Q12 N·m on the MCU."""
LAWS = ("rfl", "jacobian")
"""CTRL = 0 → "rfl", 1 → "jacobian"."""
TRUNCATE_RTOL = 1e-6
"""Balanced truncation of the realization: states with σ < 1e-6·σ₁ are dropped (module
docstring; 5 of 14 for the shipped design)."""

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

    with _one_blas_thread():
        return {law: ugv_design(law) for law in LAWS}  # type: ignore[arg-type]


def _one_blas_thread() -> AbstractContextManager[object]:
    """A context running OpenBLAS (numpy's and scipy's) on one thread (module docstring)."""
    import scipy.linalg  # noqa: F401  (load scipy's OpenBLAS before limiting its pool)
    from threadpoolctl import threadpool_limits

    limit: AbstractContextManager[object] = threadpool_limits(limits=1, user_api="blas")
    return limit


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


def balanced_counts(kd: ct.StateSpace) -> tuple[ct.StateSpace, npt.NDArray[np.float64]]:
    """``Kd`` in counts (:func:`controller_in_counts`) in canonical balanced coordinates,
    truncated at :data:`TRUNCATE_RTOL`, and its kept Hankel singular values."""
    from controllers.minreal import balanced_ss

    return balanced_ss(controller_in_counts(kd), truncate_rtol=TRUNCATE_RTOL)


def reduction_error(full: ct.StateSpace, reduced: ct.StateSpace, n: int = 2000) -> float:
    """max_ω |full − reduced| / max_ω |full| on ``n`` log-spaced frequencies up to Nyquist
    (discrete systems, same dt; SISO)."""
    import numpy as np

    from controllers.minreal import evaluate_ss

    w = np.logspace(-3, 0, n) * math.pi / float(full.dt)
    z = np.exp(1j * w * float(full.dt))
    rf = evaluate_ss(full, z).reshape(-1)
    rr = evaluate_ss(reduced, z).reshape(-1)
    return float(np.max(np.abs(rf - rr)) / np.max(np.abs(rf)))


def tie_margin(real: LinearRealization) -> float:
    """The smallest distance, in coefficient LSBs, of a design coefficient (scaled to its
    integer) from a rounding tie (0.5 is the most, 0 a tie); power-of-2 coefficients are exact
    and skipped. A last-bit change of the float coefficients (relative ~1e-16, i.e. ~1e-9 LSB
    at 24 bits) cannot flip an integer whose margin is larger than that change."""
    floats = {nm: w for st in real.graph.statements for _, w, nm in st.terms}
    best = 0.5
    for st in real.program.statements:
        for t in st.terms:
            w = floats.get(t.name, 0.0)
            if w == 0.0 or abs(t.coef) <= 1 or math.frexp(abs(w))[0] == 0.5:
                continue
            e = round(math.log2(abs(t.coef) / abs(w)))
            v = math.ldexp(w, e)
            best = min(best, 0.5 - abs(v - round(v)))
    return best


def build_fixed(law: str) -> LinearRealization:
    """The toolchain realization of ``law``'s controller (module docstring)."""
    from controllers.fixedpoint import QFormat, state_space

    d = designs()[law]
    kb, _ = balanced_counts(d.Kd)
    return state_space(kb, form="given", word=24, coef_word=24,
                       acc_word=62, in_format=QFormat(24, 0), out_format=QFormat(16, 0),
                       ranges="sim", u_sim=range_excitation(d), guard_bits=1,
                       allow_saturation=True)


def _build_payload() -> dict[str, Any]:
    """Both laws' payload, computed with one BLAS thread (module docstring)."""
    with _one_blas_thread():
        return _payload()


def _payload() -> dict[str, Any]:
    import numpy as np

    from controllers.fixedpoint.analysis import realization_facts
    from controllers.fixedpoint.program_io import program_to_dict
    from rigs.ugv.design import design_facts

    out: dict[str, Any] = {}
    for law in LAWS:
        d = designs()[law]
        real = build_fixed(law)
        k = controller_in_counts(d.Kd)
        kb, hsv = balanced_counts(d.Kd)
        mats = {n: np.asarray(getattr(k, n), dtype=float).tolist() for n in ("A", "B", "C", "D")}
        facts = design_facts(d)
        facts["realization"] = realization_facts(real)
        facts["realization"]["balanced_truncation"] = {
            "rtol": TRUNCATE_RTOL, "states_kept": int(kb.nstates), "states_full": int(k.nstates),
            "hsv_kept_rel": [float(v / hsv[0]) for v in hsv],
            "tf_error_rel": reduction_error(k, kb)}
        facts["realization"]["min_tie_distance_lsb"] = tie_margin(real)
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
