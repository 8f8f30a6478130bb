"""The UGV roll designs of seed paper 000 (§4): H∞ loop shaping on two linear roll models.

Models (input ν, the roll torque of eq. (27), N·m; output φ, rad):

* **RFL** — robust feedback linearization (Franco et al. 2006) of ÿ = (M g r_w sinφ + ν)/I_xx
  with the paper's parameters T = I, R = I_xx, L = [M g r_w/I_xx, 0]: the law
  ν = α(φ) + β·ν_r, α = M g r_w(φ − sinφ), β = 1 makes the model exactly
  ẋ = A x + B ν_r with A = [[0, 1], [M g r_w/I_xx, 0]] = Aᶜ + Bᶜ R L, B = [0, 1/I_xx]ᵀ.
* **Jacobian** — the numerical Jacobian of the plant's own right-hand side about upright with
  the actuators at hover (:func:`rigs.ugv.plant.linearize_roll`), eq. (29).

Actuators (our deviation from the paper, which neglects them as "much faster"): both models
get the BLDC and servo lags 1/((τ_bl s + 1)(τ_s s + 1)) in series at the input. With τ_bl =
35 ms the BLDC corner (28.6 rad/s) is only ~5× the unstable pole (5.82 rad/s): a design on the
bare roll model reaches its margin with a 21 rad/s crossover, and the BLDC lag alone leaves
3.7° of phase margin there — the high-fidelity loop falls over (we ran it). With the lags in
the model the weight search and ncfsyn account for them.

As the paper notes (Remark 2(a)) both are the same linear system; they are built separately
here (one from the RFL algebra, one by differencing the simulated plant) and both go through the
weight search and ``ncfsyn``; they agree to the Jacobian's rounding (~1e-9). The two laws
then differ only in the outer loop: RFL adds α(φ), Jacobian does not.

Weights (the paper's procedure, Osinuga et al. 2012a, read as far as the paper states it):
post-compensator W2 = 50/(s + 50) fixed; pre-compensator W1 = k·∏(s+z_i)/∏(s+p_i) with real
corners, scalar (condition number k1 = 1), every corner in [w̄1, w_1] = [1e-2, 1e2] rad/s,
gradient |d|W1|/dlogω| ≤ g1 = 60 dB/dec on the paper's 150 log-spaced points of 1e-3..1e3
rad/s. Two readings of the objective (:data:`FORMS`), both by Nelder–Mead on the log corners
from a fixed start (:class:`WeightForm`):

* ``"margin"`` (shipped): maximize ε_max of the shaped plant (Lanzon 2005: the weights that
  maximize the robust stability margin within the designer's region) over a **4th-order** W1;
  the gradient bound is active (the four zeros at ~7.2 rad/s, three poles on w_1). b(Ps, C) =
  0.4465, ε_max = 0.488 against the paper's 0.4608; 2 % settling from 0.18 rad 1.505 s.
* ``"spread"`` (the earlier reading): maximize the loop-gain spread J = min_{ω≤ω_l}|Ps| /
  max_{ω≥ω_u}|Ps| (ω_l = 0.1, ω_u = 80 rad/s) subject to 1/γ ≥ ε̄ = 0.3 over a 2nd-order W1.
  The ε̄ constraint binds (b = 0.3023; 0.3024 on the model without the lags with a 2nd- or
  3rd-order W1), so this reading cannot give the paper's 0.4608, which lies above its ε̄;
  settling 4.19 s.

Why the margin reading: the paper's b (0.4608) is above its ε̄ (0.3), so its constraint was
not active; on our model the largest reachable ε_max within the bounds is 0.342 / 0.433 /
0.488 for a W1 of order 2 / 3 / 4 (b(Ps, C) 0.312 / 0.395 / 0.4465), so ≈ 0.46 needs an order
≥ 4 (the paper's is 8). Without the actuator lags (eq. (29) as the paper designs) a 2nd-order
W1 reaches ε_max 0.487 (b 0.445), but that controller keeps only b 0.09 and 13° of phase
margin on the model with the lags (rigs/ugv/README.md has the table). γ = 1.1·γ_min for the
central controller; b(Ps, C) is computed from its definition (appendix) on a dense grid.

Discretization: Tustin at the controller period (5 ms). Sign: u = K·(r − y) (negative
feedback), r = 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import control as ct
import numpy as np
import numpy.typing as npt

from controllers.hinf import NcfsynInfo, ncfmargin, ncfsyn
from controllers.minreal import evaluate_ss, to_ss
from hil.errors import ConfigError
from rigs.ugv.plant import TS, UGVParams, linearize_roll

__all__ = [
    "EPS_BAR",
    "FORMS",
    "MARGIN",
    "PAPER_B",
    "POST_RAD_S",
    "SPREAD",
    "TS",
    "Law",
    "UGVDesign",
    "WeightForm",
    "WeightSearch",
    "b_margin",
    "jacobian_model",
    "rfl_model",
    "search_weights",
    "ugv_design",
    "w1_of",
    "w1_text",
]

FloatArray = npt.NDArray[np.float64]
Law = Literal["rfl", "jacobian"]
Objective = Literal["margin", "spread"]

POST_RAD_S = 50.0
"""Post-compensator corner, rad/s (paper)."""
PAPER_B = 0.4608
"""The paper's b(Ps, C)."""
EPS_BAR = 0.3
"""Required robust stability margin ε̄ (paper)."""
W_LO, W_HI = 1e-2, 1e2  # corner bounds w̄1, w_1 (rad/s)
OMEGA_L, OMEGA_U = 0.1, 80.0  # low / high frequency regions (rad/s)
GRAD_MAX = 60.0  # dB/dec
FACTOR = 1.1
GRID = np.logspace(-3, 3, 150)


def actuator_lag(p: UGVParams | None = None) -> ct.TransferFunction:
    """The actuators' first-order lags in series, 1/((τ_bl s + 1)(τ_s s + 1)) (see the module
    docstring: our deviation from the paper, which neglects them)."""
    q = UGVParams() if p is None else p
    return ct.tf([1.0], np.polymul([q.tau_bl, 1.0], [q.tau_s, 1.0]))


def rfl_model(p: UGVParams | None = None, *, lag: bool = True) -> ct.StateSpace:
    """The RFL linear model, with the actuator lags unless ``lag=False`` (module docstring)."""
    q = UGVParams() if p is None else p
    ac = np.array([[0.0, 1.0], [0.0, 0.0]])
    bc = np.array([[0.0], [1.0 / q.I_xx]])
    r = q.I_xx
    ll = np.array([[q.M * q.g * q.r_w / q.I_xx, 0.0]])
    a = ac + bc @ (r * ll)
    roll = ct.ss(a, bc, [[1.0, 0.0]], [[0.0]])
    return ct.ss(ct.series(to_ss(actuator_lag(q)), roll)) if lag else roll


def jacobian_model(p: UGVParams | None = None, *, lag: bool = True) -> ct.StateSpace:
    """The Jacobian model from the plant's right-hand side, with the actuator lags unless
    ``lag=False`` (see the module docstring)."""
    q = UGVParams() if p is None else p
    a, b = linearize_roll(q)
    roll = ct.ss(a, b, [[1.0, 0.0]], [[0.0]])
    return ct.ss(ct.series(to_ss(actuator_lag(q)), roll)) if lag else roll


def w1_of(k: float, poles: Sequence[float], zeros: Sequence[float]) -> ct.TransferFunction:
    """W1 = k·∏(s + z_i)/∏(s + p_i) for real corners ``poles``, ``zeros`` (rad/s)."""
    num = k * np.poly([-z for z in zeros]) if len(zeros) else np.array([k])
    den = np.poly([-q for q in poles]) if len(poles) else np.array([1.0])
    return ct.tf(np.asarray(num, dtype=float), np.asarray(den, dtype=float))


def _resp(num: FloatArray, den: FloatArray, w: FloatArray) -> npt.NDArray[np.complex128]:
    s = 1j * w
    out: npt.NDArray[np.complex128] = np.polyval(num, s) / np.polyval(den, s)
    return out


def b_margin(ps: ct.StateSpace | ct.TransferFunction, c: ct.StateSpace | ct.TransferFunction,
             w: FloatArray | None = None) -> float:
    """b(Ps, C) = ‖[Ps; I](I + C·Ps)⁻¹[C I]‖∞⁻¹ for SISO, negative-feedback C (appendix, with
    C → −C), on a frequency grid (default 20000 points 1e-4..1e4 rad/s); 0 if unstable."""
    cl = ct.feedback(to_ss(ps), to_ss(c))
    if np.any(np.real(cl.poles()) >= 0):
        return 0.0
    ww = np.logspace(-4, 4, 20000) if w is None else w
    pr = evaluate_ss(to_ss(ps), 1j * ww).reshape(-1)
    cr = evaluate_ss(to_ss(c), 1j * ww).reshape(-1)
    g = np.sqrt((1 + np.abs(pr) ** 2) * (1 + np.abs(cr) ** 2)) / np.abs(1 + pr * cr)
    return float(1.0 / np.max(g))


@dataclass(frozen=True)
class WeightForm:
    """A reading of the weight search (module docstring): its objective, W1's poles held on
    the corner bounds (rad/s), the number of searched zeros, and the start (k, zeros...,
    searched poles...; rad/s)."""

    objective: Objective
    fixed_poles: tuple[float, ...]
    n_zeros: int
    start: tuple[float, ...]


MARGIN = WeightForm("margin", (W_HI, W_HI, W_HI), 4,
                    (29780.0, 7.468, 7.134, 7.147, 7.632, 3.731))
"""The shipped reading: maximize ε_max over a 4th-order W1 k·∏(s+z_i)/∏(s+p_i) within the
paper's bounds. Three poles end on the upper corner bound w_1 = 100 rad/s and are held there;
k, the four zeros and the fourth pole are searched (start order: k, z1..z4, p4). The start is
rounded from a free 9-parameter search (2026-12-17, from k = 982, poles (0.01, 100, 100, 100),
zeros (1.34, 0.5, 28.6, 55.6); 714 s wall on the loaded machine): ε_max 0.4880."""
SPREAD = WeightForm("spread", (W_LO,), 2, (874.0, 4.07, 4.0, 99.0))
"""The earlier reading (kept as an option): maximize the loop-gain spread J subject to
1/γ ≥ ε̄ with a 2nd-order W1 k(s+z1)(s+z2)/((s+p1)(s+p2)), p1 on w̄1; start (k, z1, z2, p2)
rounded from earlier searches (from (30, 1, 4, 60)). Ends on the ε̄ constraint: b = 0.3023."""
FORMS = {"margin": MARGIN, "spread": SPREAD}


@dataclass(frozen=True)
class WeightSearch:
    """Result of :func:`search_weights`: the objective, W1's gain, poles and zeros (rad/s),
    the spread J (dB), ε_max and 1/γ of the shaped plant, iterations and evaluations, max |dW1|
    gradient (dB/dec)."""

    objective: str
    k: float
    poles: tuple[float, ...]
    zeros: tuple[float, ...]
    spread_db: float
    emax: float
    eps: float
    iterations: int
    evaluations: int
    max_gradient_db_dec: float


def _siso_tf(g: ct.StateSpace) -> ct.TransferFunction:
    """``control.tf(g)`` as python-control computes it without slycot (``scipy.signal.ss2tf``):
    with slycot installed it takes ``tb04ad``, whose last bits differ, and the design with them
    (2026-12-18)."""
    import scipy.signal

    num, den = scipy.signal.ss2tf(g.A, g.B, g.C, g.D, input=0)
    return ct.TransferFunction([[num[0]]], [[den]], g.dt)


def _shaped_tf(g: ct.StateSpace, k: float, poles: Sequence[float], zeros: Sequence[float]
               ) -> tuple[FloatArray, FloatArray]:
    gt = _siso_tf(g)
    w1 = w1_of(k, poles, zeros)
    num = np.polymul(np.polymul(np.asarray(w1.num[0][0], dtype=float),
                                np.asarray(gt.num[0][0], dtype=float)), [POST_RAD_S])
    den = np.polymul(np.polymul(np.asarray(w1.den[0][0], dtype=float),
                                np.asarray(gt.den[0][0], dtype=float)), [1, POST_RAD_S])
    return np.asarray(num, dtype=np.float64), np.asarray(den, dtype=np.float64)


def _gradient_db_dec(k: float, poles: Sequence[float], zeros: Sequence[float]) -> float:
    w1 = w1_of(k, poles, zeros)
    mag_db = 20 * np.log10(np.abs(_resp(np.asarray(w1.num[0][0], dtype=float),
                                        np.asarray(w1.den[0][0], dtype=float), GRID)))
    return float(np.max(np.abs(np.diff(mag_db) / np.diff(np.log10(GRID)))))


def search_weights(g: ct.StateSpace, *, objective: Objective = "margin",
                   eps_bar: float = EPS_BAR, max_iter: int = 1) -> WeightSearch:
    """The systematic W1 search (module docstring) for the linear roll model ``g``."""
    from scipy.optimize import minimize
    from scipy.signal import tf2ss

    if objective not in FORMS:
        raise ConfigError(f"search_weights: objective must be one of {sorted(FORMS)}, "
                          f"got {objective!r}")
    form = FORMS[objective]
    lo_w, hi_w = GRID[GRID <= OMEGA_L], GRID[GRID >= OMEGA_U]
    evals = [0]
    nz = form.n_zeros

    def unpack(v: FloatArray) -> tuple[float, tuple[float, ...], tuple[float, ...]]:
        c = [float(10.0 ** x) for x in v[1:]]
        return float(10.0 ** v[0]), (*form.fixed_poles, *c[nz:]), tuple(c[:nz])

    def cost(v: FloatArray) -> float:
        evals[0] += 1
        k, poles, zeros = unpack(v)
        pen = 0.0
        for x in v[1:]:  # searched corners in [W_LO, W_HI]
            pen += max(0.0, math.log10(W_LO) - x) + max(0.0, x - math.log10(W_HI))
        if objective == "spread":  # lag: p1 < z1;  lead: z2 < p2
            if poles[0] >= zeros[0]:
                pen += math.log10(poles[0] / zeros[0]) + 0.1
            if zeros[1] >= poles[1]:
                pen += math.log10(zeros[1] / poles[1]) + 0.1
        else:
            pen += max(0.0, _gradient_db_dec(k, poles, zeros) - GRAD_MAX) / GRAD_MAX
        num, den = _shaped_tf(g, k, poles, zeros)
        try:
            emax = ncfmargin(ct.ss(*tf2ss(num, den)))
        except Exception:
            return 1e3 + pen
        if objective == "margin":
            return -emax + 100.0 * pen
        spread = (np.min(np.abs(_resp(num, den, lo_w)))
                  / np.max(np.abs(_resp(num, den, hi_w))))
        eps = emax / FACTOR
        if eps < eps_bar:
            pen += 10.0 * (eps_bar - eps) / eps_bar + 1.0
        return -20.0 * math.log10(spread) + 100.0 * pen

    v = np.array([math.log10(x) for x in form.start])
    best = cost(v)
    it = 0
    opts = ({"xatol": 1e-4, "fatol": 1e-6, "maxiter": 120} if objective == "spread"
            else {"xatol": 1e-4, "fatol": 1e-7, "maxiter": 160})
    for it in range(1, max_iter + 1):  # noqa: B007 - reported
        res = minimize(cost, v, method="Nelder-Mead", options=opts)
        v = np.asarray(res.x, dtype=float)
        if best - float(res.fun) < 1e-3:
            best = min(best, float(res.fun))
            break
        best = float(res.fun)
    k, poles, zeros = unpack(v)
    num, den = _shaped_tf(g, k, poles, zeros)
    emax = ncfmargin(ct.tf(num, den))  # (converted there: controllers.minreal.to_ss)
    spread = float(np.min(np.abs(_resp(num, den, lo_w))) / np.max(np.abs(_resp(num, den, hi_w))))
    return WeightSearch(objective=objective, k=k, poles=poles, zeros=zeros,
                        spread_db=20 * math.log10(spread), emax=emax, eps=emax / FACTOR,
                        iterations=it, evaluations=evals[0],
                        max_gradient_db_dec=_gradient_db_dec(k, poles, zeros))


@dataclass(frozen=True)
class UGVDesign:
    """One law's design: model G, weights W1, W2, the search, the controller K = W1·K∞·W2
    (negative feedback, ν in N·m for e = r − φ in rad), Kd (Tustin at Ts), ncfsyn's info
    and b(Ps, C)."""

    law: str
    Ts: float
    G: ct.StateSpace
    W1: ct.TransferFunction
    W2: ct.TransferFunction
    search: WeightSearch
    K: ct.StateSpace
    Kd: ct.StateSpace
    info: NcfsynInfo
    b: float


def ugv_design(law: Law = "rfl", *, params: UGVParams | None = None, Ts: float = TS,
               objective: Objective = "margin") -> UGVDesign:
    """The loop-shaping design of ``law`` ("rfl" or "jacobian") with the weight search's
    ``objective`` ("margin", shipped; "spread", the earlier reading: see the module
    docstring)."""
    if law not in ("rfl", "jacobian"):
        raise ConfigError(f"ugv_design: law must be 'rfl' or 'jacobian', got {law!r}")
    if not (math.isfinite(Ts) and Ts > 0):
        raise ConfigError(f"ugv_design: Ts must be finite and > 0, got {Ts!r}")
    g = rfl_model(params) if law == "rfl" else jacobian_model(params)
    s = search_weights(g, objective=objective)
    w1 = w1_of(s.k, s.poles, s.zeros)
    w2 = ct.tf([POST_RAD_S], [1.0, POST_RAD_S])
    k, info = ncfsyn(g, w1, w2, factor=FACTOR)
    b = b_margin(info.Gs, info.Kinf)
    kd = ct.sample_system(k, Ts, "tustin")
    return UGVDesign(law=law, Ts=Ts, G=g, W1=w1, W2=w2, search=s, K=k, Kd=kd, info=info, b=b)


def design_facts(d: UGVDesign) -> dict[str, Any]:
    """JSON facts of a design for the run report."""
    s = d.search
    return {
        "law": d.law, "b_Ps_C": d.b, "paper_b": PAPER_B, "eps_max": d.info.emax,
        "eps": d.info.eps, "gamma_min": d.info.gamma_min, "gamma": d.info.gamma,
        "W1": {"k": s.k, "poles": list(s.poles), "zeros": list(s.zeros),
               "form": "k·∏(s+z)/∏(s+p), rad/s", "text": w1_text(s.k, s.poles, s.zeros)},
        "W2": {"corner_rad_s": POST_RAD_S, "form": "50/(s+50)"},
        "search": {"objective": s.objective, "spread_db": s.spread_db, "eps_bar": EPS_BAR,
                   "iterations": s.iterations,
                   "evaluations": s.evaluations, "max_gradient_db_dec": s.max_gradient_db_dec,
                   "omega_l": OMEGA_L, "omega_u": OMEGA_U, "corner_bounds": [W_LO, W_HI]},
        "G": {"A": np.asarray(d.G.A).tolist(), "B": np.asarray(d.G.B).tolist()},
        "order": {"controller": int(d.K.nstates), "shaped_plant": int(d.info.Gs.nstates)},
        "Ts_s": d.Ts, "discretization": "tustin",
    }


def w1_text(k: float, poles: Sequence[float], zeros: Sequence[float]) -> str:
    """W1 as text, e.g. ``7248(s+0.017)(s+4.73)²/((s+0.01)(s+100)²)`` (4 significant digits)."""
    def factors(xs: Sequence[float]) -> str:
        out, seen = [], sorted(xs)
        i = 0
        while i < len(seen):
            j = i
            while j + 1 < len(seen) and abs(seen[j + 1] - seen[i]) <= 1e-3 * seen[i]:
                j += 1
            n = j - i + 1
            out.append(f"(s+{seen[i]:.4g})" + ("" if n == 1 else "²" if n == 2 else f"^{n}"))
            i = j + 1
        return "".join(out)
    return f"{k:.4g}{factors(zeros)}/({factors(poles)})"
