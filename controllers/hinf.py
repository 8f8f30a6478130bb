"""McFarlane–Glover H∞ loop-shaping design (normalized coprime factor robust stabilization).

python-control has no ``ncfsyn``; this module builds it from two algebraic Riccati equations
(Skogestad & Postlethwaite, *Multivariable Feedback Control*, 2nd ed., §9.4). For a shaped plant
``Gs = (A, B, C, D)`` with ``S = I + DᵀD``, ``R = I + DDᵀ`` and ``Ar = A − B S⁻¹ Dᵀ C``::

    Ar Z + Z Arᵀ − Z Cᵀ R⁻¹ C Z + B S⁻¹ Bᵀ = 0        (filter Riccati)
    Arᵀ X + X Ar − X B S⁻¹ Bᵀ X + Cᵀ R⁻¹ C = 0        (control Riccati)
    γ_min = √(1 + ρ(XZ)) = 1/ε_max,    ε_max = √(1 − ‖[Ñ M̃]‖²_H)

and, for γ > γ_min, with ``F = −S⁻¹(DᵀC + BᵀX)`` and ``L = (1 − γ²)I + XZ``, the central
controller (positive-feedback form, ``u = K₊ y``)::

    K₊ = [ A + BF + γ²(Lᵀ)⁻¹ZCᵀ(C + DF) | γ²(Lᵀ)⁻¹ZCᵀ ]
         [ BᵀX                          | −Dᵀ         ]

Sign convention here: every controller this module returns is for **negative feedback**, as
``control.feedback(G, K)`` assumes: ``u = −K y`` (or ``u = K (r − y)``); that is ``K = −K₊``.
"""

from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass
from typing import Literal

import control as ct
import numpy as np
import numpy.typing as npt
import scipy.linalg as sla

from hil.errors import ConfigError, RealizationError

from .minreal import minreal_ss, to_ss

__all__ = ["NcfsynInfo", "ncfmargin", "ncfsyn"]

FloatArray = npt.NDArray[np.float64]
Method = Literal["scipy", "slycot"]


@dataclass(frozen=True)
class NcfsynInfo:
    """Results of :func:`ncfsyn` besides the controller.

    Attributes
    ----------
    gamma_min : float
        Optimal robust-stabilization level γ_min = 1/ε_max for the shaped plant.
    emax : float
        Maximum normalized-coprime-factor stability margin ε_max = 1/γ_min.
    gamma : float
        The γ used for the central controller, ``factor·γ_min``.
    eps : float
        The design margin ε = 1/γ guaranteed by the central controller.
    Gs : control.StateSpace
        The shaped plant W2·G·W1 as used (after the optional minimal realization).
    Kinf : control.StateSpace
        The central controller of ``Gs`` (negative-feedback convention).
    X, Z : ndarray
        Stabilizing solutions of the control and filter Riccati equations.
    """

    gamma_min: float
    emax: float
    gamma: float
    eps: float
    Gs: ct.StateSpace
    Kinf: ct.StateSpace
    X: FloatArray
    Z: FloatArray


def _as_ss(sys: object, name: str) -> ct.StateSpace:
    if isinstance(sys, ct.TransferFunction):
        sys = to_ss(sys)
    if not isinstance(sys, ct.StateSpace):
        raise ConfigError(f"{name}: expected a control.StateSpace or TransferFunction, "
                          f"got {type(sys).__name__}")
    if not sys.isctime(strict=False) or (sys.dt not in (0, None)):
        raise ConfigError(f"{name}: must be a continuous-time system (dt=0)")
    for m in (sys.A, sys.B, sys.C, sys.D):
        if not np.all(np.isfinite(np.asarray(m, dtype=float))):
            raise ConfigError(f"{name}: has non-finite (NaN or inf) entries")
    return sys


def _care(a: FloatArray, b: FloatArray, q: FloatArray, r: FloatArray, method: Method,
          what: str) -> FloatArray:
    """Stabilizing solution of ``aᵀX + Xa − X b r⁻¹ bᵀ X + q = 0``."""
    try:
        if method == "scipy":
            x = sla.solve_continuous_are(a, b, q, r)
        else:
            x, _, _ = ct.care(a, b, q, r, method="slycot")
    except (np.linalg.LinAlgError, ValueError, ArithmeticError) as exc:
        raise RealizationError(
            f"ncfsyn: the {what} Riccati equation has no stabilizing solution ({exc}); the "
            "shaped plant must be stabilizable and detectable: remove uncontrollable or "
            "unobservable imaginary-axis modes first (minreal_tol=...)") from exc
    xs: FloatArray = np.asarray(x, dtype=float)
    return 0.5 * (xs + xs.T)


def _riccati(gs: ct.StateSpace, method: Method) -> tuple[FloatArray, FloatArray, FloatArray,
                                                         FloatArray]:
    a, b, c, d = (np.asarray(m, dtype=float) for m in (gs.A, gs.B, gs.C, gs.D))
    s = np.eye(b.shape[1]) + d.T @ d
    r = np.eye(c.shape[0]) + d @ d.T
    ar = a - b @ np.linalg.solve(s, d.T @ c)
    # filter: ar Z + Z arᵀ − Z Cᵀ R⁻¹ C Z + B S⁻¹ Bᵀ = 0  (dual CARE)
    z = _care(ar.T, c.T, b @ np.linalg.solve(s, b.T), r, method, "filter")
    x = _care(ar, b, c.T @ np.linalg.solve(r, c), s, method, "control")
    return x, z, s, r


def _check_method(method: str) -> Method:
    if method == "scipy":
        return "scipy"
    if method == "slycot":
        if importlib.util.find_spec("slycot") is None:
            raise ConfigError("method='slycot' needs the slycot package (pip install slycot); "
                              "the default method='scipy' needs nothing more")
        return "slycot"
    raise ConfigError(f"unknown method {method!r} (use 'scipy' or 'slycot')")


def ncfmargin(
    G: ct.StateSpace | ct.TransferFunction,
    *,
    method: Literal["riccati", "hankel"] = "riccati",
) -> float:
    """Maximum normalized-coprime-factor stability margin ε_max of a continuous plant.

    ``method="riccati"``: ε_max = 1/√(1 + ρ(XZ)). ``method="hankel"``: ε_max =
    √(1 − ‖[Ñ M̃]‖²_H), with the normalized left coprime factors built from the filter Riccati
    solution alone and the Hankel norm from their Gramians — an independent check on the
    control Riccati equation. Both need a stabilizable, detectable realization.
    """
    gs = _as_ss(G, "ncfmargin: G")
    if method == "riccati":
        x, z, _, _ = _riccati(gs, "scipy")
        return 1.0 / math.sqrt(1.0 + float(np.max(np.abs(np.linalg.eigvals(x @ z)))))
    if method != "hankel":
        raise ConfigError(f"ncfmargin: unknown method {method!r} (use 'riccati' or 'hankel')")
    a, b, c, d = (np.asarray(m, dtype=float) for m in (gs.A, gs.B, gs.C, gs.D))
    s = np.eye(b.shape[1]) + d.T @ d
    r = np.eye(c.shape[0]) + d @ d.T
    ar = a - b @ np.linalg.solve(s, d.T @ c)
    z = _care(ar.T, c.T, b @ np.linalg.solve(s, b.T), r, "scipy", "filter")
    h = -(b @ d.T + z @ c.T) @ np.linalg.inv(r)
    r_isqrt = np.linalg.inv(sla.sqrtm(r).real)
    a_nm = a + h @ c
    b_nm = np.hstack([b + h @ d, h])
    c_nm = r_isqrt @ c
    p = sla.solve_continuous_lyapunov(a_nm, -b_nm @ b_nm.T)
    q = sla.solve_continuous_lyapunov(a_nm.T, -c_nm.T @ c_nm)
    hankel2 = float(np.max(np.real(np.linalg.eigvals(p @ q))))
    if hankel2 >= 1.0:
        raise RealizationError(f"ncfmargin: Hankel norm² {hankel2} >= 1: factors not normalized")
    return math.sqrt(1.0 - hankel2)


def ncfsyn(
    G: ct.StateSpace | ct.TransferFunction,
    W1: ct.StateSpace | ct.TransferFunction | None = None,
    W2: ct.StateSpace | ct.TransferFunction | None = None,
    *,
    factor: float = 1.1,
    method: Method = "scipy",
    minreal_tol: float | None = None,
) -> tuple[ct.StateSpace, NcfsynInfo]:
    """Glover–McFarlane H∞ loop-shaping controller.

    Parameters
    ----------
    G : StateSpace or TransferFunction
        Continuous-time plant, p outputs × m inputs.
    W1 : StateSpace or TransferFunction, optional
        Pre-compensator (at the plant input, m × m); identity if omitted.
    W2 : StateSpace or TransferFunction, optional
        Post-compensator (at the plant output, p × p); identity if omitted.
    factor : float, default 1.1
        γ = factor·γ_min; must be > 1 (the central formula is singular at γ = γ_min).
    method : {"scipy", "slycot"}
        Riccati solver: ``scipy.linalg.solve_continuous_are`` or slycot via ``control.care``
        (slycot is not a dependency of hilgate: install it to use ``"slycot"``).
    minreal_tol : float, optional
        If given, the shaped plant Gs = W2·G·W1 is reduced to a minimal realization
        (:func:`controllers.minreal.minreal_ss`, numpy/scipy only) with this tolerance
        before the Riccati equations (needed when a weight cancels plant poles on the
        imaginary axis, e.g. a notch on a nutation mode).

    Returns
    -------
    K : StateSpace
        The final controller ``W1·K∞·W2`` for negative feedback (``u = −K y``), continuous.
    info : NcfsynInfo
        γ_min, ε_max, γ, ε, the shaped plant, K∞ and the Riccati solutions.

    Raises
    ------
    ConfigError
        Bad arguments: non-finite entries, discrete systems, ``factor <= 1``, unknown method.
    RealizationError
        A Riccati equation has no stabilizing solution.
    TypeError
        Unknown keyword arguments.
    """
    meth = _check_method(method)
    f = float(factor)
    if not math.isfinite(f) or f <= 1.0:
        raise ConfigError(f"ncfsyn: factor must be finite and > 1, got {factor!r}")
    g = _as_ss(G, "ncfsyn: G")
    w1 = ct.ss([], [], [], np.eye(g.ninputs)) if W1 is None else _as_ss(W1, "ncfsyn: W1")
    w2 = ct.ss([], [], [], np.eye(g.noutputs)) if W2 is None else _as_ss(W2, "ncfsyn: W2")
    if w1.noutputs != g.ninputs or w1.ninputs != g.ninputs:
        raise ConfigError(f"ncfsyn: W1 must be {g.ninputs}x{g.ninputs}")
    if w2.noutputs != g.noutputs or w2.ninputs != g.noutputs:
        raise ConfigError(f"ncfsyn: W2 must be {g.noutputs}x{g.noutputs}")
    gs = ct.series(w1, g, w2)
    if minreal_tol is not None:
        tol = float(minreal_tol)
        if not math.isfinite(tol) or tol <= 0.0:
            raise ConfigError(f"ncfsyn: minreal_tol must be finite and > 0, got {minreal_tol!r}")
        gs = minreal_ss(gs, tol)
    x, z, s, _ = _riccati(gs, meth)
    rho = float(np.max(np.abs(np.linalg.eigvals(x @ z))))
    gamma_min = math.sqrt(1.0 + rho)
    gamma = f * gamma_min
    a, b, c, d = (np.asarray(m, dtype=float) for m in (gs.A, gs.B, gs.C, gs.D))
    n = a.shape[0]
    ff = -np.linalg.solve(s, d.T @ c + b.T @ x)
    ll = (1.0 - gamma**2) * np.eye(n) + x @ z
    lzc = gamma**2 * np.linalg.solve(ll.T, z @ c.T)
    ak = a + b @ ff + lzc @ (c + d @ ff)
    # negative-feedback convention: K = −K₊
    kinf = ct.ss(ak, lzc, -(b.T @ x), d.T)
    k = ct.series(w2, kinf, w1)
    if not np.all(np.isfinite(k.A)):
        raise RealizationError("ncfsyn: the controller has non-finite entries")
    info = NcfsynInfo(gamma_min=gamma_min, emax=1.0 / gamma_min, gamma=gamma, eps=1.0 / gamma,
                      Gs=gs, Kinf=kinf, X=x, Z=z)
    return k, info
