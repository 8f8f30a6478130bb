"""The ECP Model 750 CMG designs of seed paper 001: H∞ loop shaping and the rotor-speed loop.

Plant: eq. (5) linearized at Ω (states [θ2 θ1 ω3 ω2 ω1], inputs [T4 T3] in N·m, outputs
[θ2 θ1] in rad), see :func:`rigs.cmg.plant.linearize`.

Weights (paper §4, typos corrected per reference.md): ``W1 = (1/s)·I2`` at the plant input,
``W2 = 2·V(0)⁻¹·V(s)`` at the output, ``V = diag(1, (s² + ω_nut²)/((s + 10)(s + 20)))``, so
``W2(0) = 2·I``. The shaped plant ``Gs = W2·G·W1`` has 2 + 5 + 2 = 9 states; the notch zeros of
V22 cancel the nutation poles ±jω_nut exactly, so the minimal realization removes that pair and
leaves a minimal 7-state realization (channel θ2: 1/s³; channel θ1: 1/s², (s+10), (s+20)),
on which ε_max = 0.16910 and, at γ = 1.1·γ_min, ε = 0.15373 (paper: 0.1691, 0.1537).

Nutation frequency: ω_nut = 0.477357·Ω (rad/s) with the paper's inertias, i.e. ±j19.9955 at
Ω = 400 rpm, the speed the paper runs at and the one used here. The paper's printed
"(0, 0, 0, ±j18.8086)" is what this model gives at Ω ≈ 376.3 rpm (18.8086/0.477357 rad/s); we
read it as a value computed at a different (measured or earlier) rotor speed, and do not use it.

Closed loop: all poles of ``feedback(G, K)`` are in the open left half-plane except the
nutation pair, which the notch leaves exactly where it was (a hidden, uncontrollable-and-
unobservable mode on the imaginary axis at the design speed, as the paper discusses). Any
gimbal damping makes it strictly stable; a rotor slower than the design speed makes it very
slightly unstable in the frictionless linear model (Re ≈ +4e-5 s⁻¹ at 376 rpm, a time
constant of hours), faster makes it slightly damped.

Discretization: Tustin at Ts = 4.42 ms with prewarping at ω_nut, so the discrete notch zeros
land exactly on the ZOH-discretized nutation poles ``exp(±jω_nut·Ts)`` (the cancellation stays
exact in discrete time; plain Tustin would shift the notch by 0.03 %).

Sign convention: every controller here is for negative feedback, ``u = K·(r − y)``.

Reference injection: in the one-degree-of-freedom form ``u = K·(r − y)`` the type-3 θ2 loop
(W1·G has 1/s³) overshoots a step by ~100 % (θ1: ~58 %). The design also gives the standard
loop-shaping implementation (Skogestad & Postlethwaite §9.4.3), ``u = W1·(K∞(0)W2(0)·r −
K∞W2·y)``: the reference reaches the plant through the integrators and the static gain only,
with the same feedback loop (same stability margin), and overshoots by ~9 % (θ2) and ~5 % (θ1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import control as ct
import numpy as np
import numpy.typing as npt

from controllers.hinf import Method, NcfsynInfo, ncfsyn
from controllers.minreal import evaluate_ss, to_ss
from hil.errors import ConfigError
from rigs.cmg.plant import RPM, TS, CMGParams, DACModel, linearize, nutation_frequency

__all__ = [
    "OMEGA_RPM",
    "TS",
    "CMGHinfDesign",
    "DiscreteController",
    "RotorSpeedPI",
    "cmg_hinf_design",
    "cmg_weights",
    "controller_in_counts",
    "rotor_speed_pi",
]

FloatArray = npt.NDArray[np.float64]

OMEGA_RPM = 400.0
"""Rotor operating speed, rpm (paper)."""



def _pos_finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v) or v <= 0.0:
        raise ConfigError(f"{name}: must be finite and > 0, got {value!r}")
    return v


def _dc_gain(sys: ct.StateSpace) -> np.ndarray:
    """``C (0·I − A)⁻¹ B + D``, real part (:func:`controllers.minreal.evaluate_ss`): with slycot
    installed ``control.dcgain`` takes slycot's ``tb05ad``, whose last bits differ, and the
    whole design with them (the payload came out two ways, with and without slycot,
    2026-12-18)."""
    return np.asarray(evaluate_ss(sys, [0j])[0].real, dtype=float)


def cmg_weights(omega_nut: float) -> tuple[ct.StateSpace, ct.StateSpace]:
    """The paper's weights (W1, W2) for a nutation frequency ``omega_nut`` in rad/s.

    ``W1 = (1/s)·I2`` (2 states), ``W2 = 2·V(0)⁻¹·V(s)`` (2 states), both continuous, 2×2.
    """
    wn = _pos_finite("omega_nut", omega_nut)
    w1 = ct.ss(np.zeros((2, 2)), np.eye(2), np.eye(2), np.zeros((2, 2)))
    # V22(s)/V22(0) = (200/wn²)(s² + wn²)/((s+10)(s+20)); times 2
    k = 2.0 * 200.0 / wn**2
    v22 = ct.tf([k, 0.0, k * wn**2], [1.0, 30.0, 200.0])
    w2 = ct.append(ct.ss([], [], [], [[2.0]]), to_ss(v22))
    return w1, w2


@dataclass(frozen=True)
class CMGHinfDesign:
    """The H∞ loop-shaping design (see the module docstring).

    Attributes
    ----------
    omega : float
        Rotor speed the plant is linearized at, rad/s.
    omega_nut : float
        Nutation frequency at ``omega``, rad/s.
    Ts : float
        Sample period of ``Kd``, s.
    G : StateSpace
        The linear plant of eq. (5).
    W1, W2 : StateSpace
        Input and output weights.
    Gs_full : StateSpace
        W2·G·W1 as built (9 states).
    Gs : StateSpace
        Its minimal realization (7 states), on which the Riccati equations are solved.
    removed_poles : ndarray
        Poles of ``Gs_full`` that the reduction removed (the nutation pair ±jω_nut).
    K : StateSpace
        Final continuous controller W1·K∞·W2, inputs e = r − y = [e_θ2 e_θ1] (rad), outputs
        [T4 T3] (N·m), negative feedback.
    Kd : StateSpace
        ``K`` discretized at ``Ts`` (Tustin, prewarped at ``omega_nut``).
    K2 : StateSpace
        Two-input-vector form ``u = W1·(K∞(0)W2(0)·r − K∞W2·y)``: inputs [r_θ2 r_θ1 y_θ2 y_θ1]
        (rad), outputs [T4 T3] (N·m); the same feedback part as ``K``.
    K2d : StateSpace
        ``K2`` discretized like ``Kd``.
    info : NcfsynInfo
        γ_min, ε_max, γ, ε, K∞ and the Riccati solutions.
    """

    omega: float
    omega_nut: float
    Ts: float
    G: ct.StateSpace
    W1: ct.StateSpace
    W2: ct.StateSpace
    Gs_full: ct.StateSpace
    Gs: ct.StateSpace
    removed_poles: FloatArray
    K: ct.StateSpace
    Kd: ct.StateSpace
    K2: ct.StateSpace
    K2d: ct.StateSpace
    info: NcfsynInfo


def _removed(full: FloatArray, kept: FloatArray, tol: float) -> FloatArray:
    rest = list(full)
    for p in kept:
        i = int(np.argmin([abs(p - q) for q in rest]))
        if abs(rest[i] - p) < tol:
            rest.pop(i)
    return np.array(rest)


def cmg_hinf_design(
    omega_rad_s: float = OMEGA_RPM * RPM,
    *,
    params: CMGParams | None = None,
    factor: float = 1.1,
    Ts: float = TS,
    method: Method = "scipy",
    minreal_tol: float = 1e-6,
    prewarp: bool = True,
) -> CMGHinfDesign:
    """The paper's H∞ loop-shaping controller for the CMG.

    Parameters
    ----------
    omega_rad_s : float
        Rotor speed for the linearization and the notch, rad/s (default 400 rpm).
    params : CMGParams, optional
        Plant inertias (the paper's by default).
    factor : float
        γ = factor·γ_min (paper: ε is 10 % below ε_max → 1.1).
    Ts : float
        Sample period for ``Kd``, s.
    method : {"scipy", "slycot"}
        Riccati solver.
    minreal_tol : float
        Rank tolerance of the shaped plant's minimal realization (``minreal_ss``).
    prewarp : bool
        Prewarp the Tustin map at ω_nut (keeps the notch on the nutation poles).
    """
    om = _pos_finite("omega_rad_s", omega_rad_s)
    ts = _pos_finite("Ts", Ts)
    wn = nutation_frequency(om, params)
    g = linearize(om, params)
    w1, w2 = cmg_weights(wn)
    gs_full = ct.series(w1, g, w2)
    k, info = ncfsyn(g, w1, w2, factor=factor, method=method, minreal_tol=minreal_tol)
    removed = _removed(np.asarray(gs_full.poles()), np.asarray(info.Gs.poles()), 1e-3)
    pw = wn if prewarp else None
    kd = ct.sample_system(k, ts, "tustin", prewarp_frequency=pw)
    ky = ct.series(w2, info.Kinf)
    kr = ct.ss([], [], [], _dc_gain(ky))
    diff = ct.ss([], [], [], np.hstack([np.eye(2), -np.eye(2)]))
    k2 = ct.series(ct.append(kr, ky), diff, w1)
    k2d = ct.sample_system(k2, ts, "tustin", prewarp_frequency=pw)
    return CMGHinfDesign(omega=om, omega_nut=wn, Ts=ts, G=g, W1=w1, W2=w2, Gs_full=gs_full,
                         Gs=info.Gs, removed_poles=removed, K=k, Kd=kd, K2=k2, K2d=k2d,
                         info=info)


class DiscreteController:
    """A discrete state-space controller run in floats: ``x⁺ = A x + B e``, ``u = C x + D e``.

    :meth:`update` computes the output for the current input, then advances the state (the
    ``u[k]`` for ``e[k]`` ordering of python-control's discrete systems).
    """

    def __init__(self, sys: ct.StateSpace) -> None:
        if not sys.isdtime(strict=True):
            raise ConfigError("DiscreteController: need a discrete-time system (dt > 0)")
        self.A = np.asarray(sys.A, dtype=float)
        self.B = np.asarray(sys.B, dtype=float)
        self.C = np.asarray(sys.C, dtype=float)
        self.D = np.asarray(sys.D, dtype=float)
        self.x = np.zeros(self.A.shape[0])

    def reset(self) -> None:
        """Zero the state (with e = 0 the output is then 0: a bumpless start)."""
        self.x[:] = 0.0

    def update(self, e: npt.ArrayLike) -> FloatArray:
        """One sample: output ``u[k]`` for input ``e[k]``; then the state advances."""
        ev = np.asarray(e, dtype=float)
        if not np.all(np.isfinite(ev)):
            raise ConfigError(f"DiscreteController.update: non-finite input {ev!r}")
        u: FloatArray = self.C @ self.x + self.D @ ev
        self.x = self.A @ self.x + self.B @ ev
        return u


@dataclass(frozen=True)
class RotorSpeedPI:
    """Rotor-speed PI loop ``T4 = kp·e + ki·∫e``, e = Ω_ref − ω4, with the DAC saturation.

    Attributes
    ----------
    kp : float
        Proportional gain, N·m/(rad/s).
    ki : float
        Integral gain, N·m/rad.
    Ts : float
        Sample period, s.
    omega_ref : float
        Speed set-point, rad/s.
    torque_limit : float
        |T4| limit from the DAC, N·m.
    C : TransferFunction
        Continuous PI, rad/s → N·m.
    Cd : TransferFunction
        Tustin discretization at ``Ts`` (what :meth:`make_loop` runs, plus anti-windup).
    """

    kp: float
    ki: float
    Ts: float
    omega_ref: float
    torque_limit: float
    C: ct.TransferFunction
    Cd: ct.TransferFunction

    def make_loop(self) -> PISpeedLoop:
        """A fresh stateful loop running ``Cd`` with clamping anti-windup."""
        return PISpeedLoop(self)


class PISpeedLoop:
    """Discrete PI (Tustin integrator) with clamping anti-windup, in floats.

    ``i[k] = i[k-1] + ki·Ts/2·(e[k] + e[k-1])``, ``T = sat(kp·e[k] + i[k])``; the integrator
    keeps its previous value when the output is saturated and e pushes further into it.
    """

    def __init__(self, design: RotorSpeedPI) -> None:
        self.d = design
        self.i = 0.0
        self.e_prev = 0.0

    def reset(self) -> None:
        """Zero the integrator and the error memory."""
        self.i = 0.0
        self.e_prev = 0.0

    def update(self, omega_meas: float) -> float:
        """Torque command T4 (N·m) for the measured rotor speed (rad/s)."""
        w = float(omega_meas)
        if not math.isfinite(w):
            raise ConfigError(f"PISpeedLoop.update: non-finite speed {omega_meas!r}")
        d = self.d
        e = d.omega_ref - w
        i_new = self.i + 0.5 * d.ki * d.Ts * (e + self.e_prev)
        u = d.kp * e + i_new
        lim = d.torque_limit
        if u > lim:
            u = lim
            if e < 0.0:
                self.i = i_new
        elif u < -lim:
            u = -lim
            if e > 0.0:
                self.i = i_new
        else:
            self.i = i_new
        self.e_prev = e
        return u


def rotor_speed_pi(
    omega_ref: float = OMEGA_RPM * RPM,
    *,
    params: CMGParams | None = None,
    dac: DACModel | None = None,
    bandwidth: float = 2.0,
    damping: float = 1.0,
    Ts: float = TS,
) -> RotorSpeedPI:
    """PI speed loop for the rotor (T4) by pole placement on ``J_D·dω4/dt = T4``.

    With gimbals 1 and 2 braked the rotor sees J_D alone (M34 = 0); the closed loop
    ``J_D s² + kp s + ki`` gets ``s² + 2ζω_b s + ω_b²``: ``kp = 2ζω_b·J_D``, ``ki = ω_b²·J_D``.
    From rest, the DAC limit (0.353 N·m under assumption A) saturates the loop for about
    Ω·J_D/T_max ≈ 3.2 s; with ω_b = 2 rad/s, ζ = 1 the rotor is within 0.1 % of 400 rpm after
    about 6 s, well inside the paper's 15 s spin-up.

    Parameters
    ----------
    omega_ref : float
        Speed set-point, rad/s.
    params, dac : optional
        Plant and DAC models (paper / assumption A by default).
    bandwidth : float
        ω_b, rad/s.
    damping : float
        ζ.
    Ts : float
        Sample period, s.
    """
    p = CMGParams() if params is None else params
    dm = DACModel(p.k_u3, p.k_u4) if dac is None else dac
    wr = _pos_finite("omega_ref", omega_ref)
    wb = _pos_finite("bandwidth", bandwidth)
    z = _pos_finite("damping", damping)
    ts = _pos_finite("Ts", Ts)
    kp = 2.0 * z * wb * p.J_D
    ki = wb * wb * p.J_D
    c = ct.tf([kp, ki], [1.0, 0.0])
    cd = ct.sample_system(c, ts, "tustin")
    return RotorSpeedPI(kp=kp, ki=ki, Ts=ts, omega_ref=wr, torque_limit=dm.torque_limits[1],
                        C=c, Cd=cd)


def controller_in_counts(sys: ct.StateSpace, params: CMGParams | None = None) -> ct.StateSpace:
    """Rescale a CMG H∞ controller (``Kd``, ``K2d``, ``K`` or ``K2``) to the MCU's units.

    Inputs become encoder counts (θ2 at k_e2, θ1 at k_e1 counts/rad; for the 4-input ``K2``
    forms, [r_θ2 r_θ1 y_θ2 y_θ1] all in counts), outputs DAC counts [motor 1 (T4), motor 2 (T3)]
    (unrounded, unsaturated): ``K_counts = diag(1/k_u4, 1/k_u3)·K·diag(1/k_e)``. Same dt.
    """
    p = CMGParams() if params is None else params
    if sys.noutputs != 2 or sys.ninputs not in (2, 4):
        raise ConfigError("controller_in_counts: expected a 2-output, 2- or 4-input controller")
    ke = [1.0 / p.k_e2, 1.0 / p.k_e1] * (sys.ninputs // 2)
    si = np.diag(ke)
    so = np.diag([1.0 / p.k_u4, 1.0 / p.k_u3])
    a, b, c, d = (np.asarray(m, dtype=float) for m in (sys.A, sys.B, sys.C, sys.D))
    return ct.ss(a, b @ si, so @ c, so @ d @ si, sys.dt)
