"""Minimal realization of a state-space system, in numpy/scipy alone (no slycot).

``control.minreal`` of a ``StateSpace`` needs slycot's ``tb01pd``; this module does the same
job with the orthogonal staircase (Rosenbrock/Van Dooren) reduction that ``tb01pd`` uses:

1. the controllable part: orthogonal similarity transformations bring ``(A, B)`` to
   staircase form, one SVD per step; a step's rank is the number of singular values above
   ``tol`` times the scale of ``[A B]``; the uncontrollable block is dropped;
2. the observable part: the same on the dual ``(Aᵀ, Cᵀ)`` of what is left.

Orthogonal transformations keep the reduction backward stable; the transfer function of the
result equals the input's to round-off (a test checks it at many frequencies).

:func:`balanced_ss` gives a stable system's **canonical** balanced realization: coordinates in
which both Gramians equal diag(σ) (the Hankel singular values, descending), with the remaining
freedom of a balanced realization fixed by a rule (each state's sign; a rotation inside a
cluster of near-equal σ), so the result does not depend on the coordinates it was computed
from. That is what makes it robust to last-bit noise: two realizations of the same controller
that differ in the last bits (another BLAS thread count, another summation order) give
balanced matrices that differ in the last bits too, not a different sign or rotation.
"""

from __future__ import annotations

import math

import control as ct
import numpy as np
import numpy.typing as npt
import scipy.linalg as sla

from hil.errors import ConfigError

__all__ = ["balanced_ss", "minreal_ss"]

FloatArray = npt.NDArray[np.float64]


def _controllable(a: FloatArray, b: FloatArray, c: FloatArray, tol: float
                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Controllable part of ``(a, b, c)`` by the staircase algorithm (orthogonal steps)."""
    n = a.shape[0]
    if n == 0:
        return a, b, c
    scale = max(float(np.linalg.norm(np.hstack([a, b]), 2)), 1.0)
    a, b, c = a.copy(), b.copy(), c.copy()
    done = 0          # states already in the controllable staircase
    block = b         # the part of B (or of A's last column block) still to reduce
    while done < n:
        sub = block[done:, :]
        if sub.size == 0:
            break
        u, s, _ = np.linalg.svd(sub)
        rank = int(np.sum(s > tol * scale))
        if rank == 0:
            break
        t = np.eye(n)
        t[done:, done:] = u          # rows done: rotated so the first `rank` carry the rank
        a = t.T @ a @ t
        b = t.T @ b
        c = c @ t
        block = a[:, done:done + rank]
        done += rank
    return a[:done, :done], b[:done, :], c[:, :done]


def minreal_ss(sys: ct.StateSpace, tol: float) -> ct.StateSpace:
    """Minimal realization of ``sys``: its uncontrollable and unobservable parts removed.

    :param sys: a state-space system (continuous or discrete).
    :param tol: rank tolerance relative to the scale of ``[A B]`` (and ``[Aᵀ Cᵀ]``); finite
        and > 0 (``control.minreal``'s ``tol`` has the same role).
    :returns: a ``control.StateSpace`` with the same ``dt``, D unchanged.
    :raises ConfigError: ``tol`` is not finite and > 0, or ``sys`` is not a StateSpace.
    """
    if not isinstance(sys, ct.StateSpace):
        raise ConfigError(f"minreal_ss: expected a control.StateSpace, got {type(sys).__name__}")
    t = float(tol)
    if not math.isfinite(t) or t <= 0.0:
        raise ConfigError(f"minreal_ss: tol must be finite and > 0, got {tol!r}")
    a, b, c, d = (np.asarray(m, dtype=float) for m in (sys.A, sys.B, sys.C, sys.D))
    a, b, c = _controllable(a, b, c, t)
    at, ct_, bt = _controllable(a.T, c.T, b.T, t)
    a, b, c = at.T, bt.T, ct_.T
    return ct.ss(a, b, c, d, sys.dt)


_PASSES = 3
"""Square-root balancing passes (the first may be approximate: see :func:`_balance_pass`)."""


def _gramian_factor(w: FloatArray) -> FloatArray:
    """L with L Lᵀ = w for a symmetric positive semidefinite Gramian (negative round-off
    eigenvalues clipped to 0)."""
    ev, vec = np.linalg.eigh(0.5 * (w + w.T))
    out: FloatArray = vec * np.sqrt(np.clip(ev, 0.0, None))
    return out


def _krylov_factor(a: FloatArray, b: FloatArray) -> FloatArray:
    """L with L Lᵀ = Σₖ aᵏ b bᵀ aᵏᵀ (the discrete Gramian), without forming the Gramian.

    Squared Smith iteration: L ← [L, aᵏ L], aᵏ ← (aᵏ)², each step compressed to n columns by
    a QR factorization, until aᵏ L is below round-off. The factor's condition is the square
    root of the Gramian's, so directions a Gramian of condition 1e20 loses to round-off keep
    ~7 digits here (the UGV controller's Gramians in the design's coordinates: 1e18-1e21).
    """
    lf = b.copy()
    ak = a.copy()
    for _ in range(64):
        step = ak @ lf
        if float(np.linalg.norm(step)) <= 1e-18 * float(np.linalg.norm(lf)):
            break
        full = np.hstack([lf, step])
        _, rr = np.linalg.qr(full.T, mode="reduced")
        lf = rr.T
        ak = ak @ ak
    else:
        raise ConfigError("balanced_ss: the Gramian series did not converge (poles on |z| = 1?)")
    return np.asarray(lf, dtype=float)


def _balance_pass(a: FloatArray, b: FloatArray, c: FloatArray, discrete: bool
                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """One square-root balancing step: ``(T, T⁻¹, σ)`` with x = T z (Laub et al. 1987)."""
    if discrete:
        lc, lo = _krylov_factor(a, b), _krylov_factor(a.T, c.T)
    else:
        wc = sla.solve_continuous_lyapunov(a, -b @ b.T)
        wo = sla.solve_continuous_lyapunov(a.T, -c.T @ c)
        lc, lo = _gramian_factor(wc), _gramian_factor(wo)
    u, sv, vt = np.linalg.svd(lo.T @ lc)
    if not (sv.size and sv[0] > 0.0 and np.all(np.isfinite(sv))):
        raise ConfigError("balanced_ss: the Gramians are zero or not finite")
    # a σ below the Gramians' resolution (their condition in these coordinates can exceed
    # 1/eps) is floored: this pass is then approximate and the next pass refines it
    isq = 1.0 / np.sqrt(np.maximum(sv, 1e-15 * sv[0]))
    t = (lc @ vt.T) * isq
    ti = (u * isq).T @ lo.T
    return t, ti, sv


def _cluster_basis(a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
    """An orthogonal basis Q of a cluster's coordinates fixed by the system itself: Gram–Schmidt
    (positive diagonal) of the cluster's Krylov vectors b, a b, a² b, ... then cᵀ, aᵀcᵀ, ..."""
    k = a.shape[0]
    cands: list[FloatArray] = []
    for start, mat in ((b, a), (c.T, a.T)):
        for j in range(start.shape[1]):
            v = start[:, j]
            for _ in range(k):
                cands.append(v)
                v = mat @ v
    cands += [np.eye(k)[:, i] for i in range(k)]
    basis: list[FloatArray] = []
    for v in cands:
        scale = float(np.linalg.norm(v))
        if scale == 0.0:
            continue
        r = v / scale
        for q in basis:
            r = r - (q @ r) * q
        norm = float(np.linalg.norm(r))
        if norm > 1e-3:
            basis.append(r / norm)
        if len(basis) == k:
            break
    return np.column_stack(basis)


def balanced_ss(sys: ct.StateSpace, *, cluster_rtol: float = 1e-3,
                truncate_rtol: float | None = None) -> tuple[ct.StateSpace, FloatArray]:
    """The canonical balanced realization of a stable ``sys`` and its Hankel singular values σ
    (descending), optionally truncated.

    Computed by square-root balancing after an exact power-of-2 diagonal scaling of ``A``
    (``scipy.linalg.matrix_balance``), then again on the result (:data:`_PASSES` in all: each
    pass works on the nearly balanced output of the one before, whose Gramians are better
    conditioned, and refines it). With ``truncate_rtol`` the states whose σ is below
    ``truncate_rtol·σ₁`` after the first pass are dropped before the refining passes
    (balanced truncation: the transfer function moves by at most 2·Σσ_dropped in H∞ norm);
    those are the directions a Gramian of condition ~1/eps cannot resolve, so their
    coordinates would be round-off noise. Without it a σ below 1e-12·σ₁ is refused.

    The balanced realization is unique only up to each state's sign, and up to a rotation
    inside a group of equal σ; here σ within ``cluster_rtol`` (relative) of their neighbour
    form one cluster, whose coordinates are fixed by :func:`_cluster_basis`, and every state's
    sign makes its ``B`` entry (column 0, else its ``C`` entry, row 0) positive. A cluster's
    Gramian block is then σ·I only to the spread of its σ (within ``cluster_rtol``).

    :param sys: a stable (|z| < 1 or Re s < 0) state-space system.
    :param cluster_rtol: the relative gap below which neighbouring σ are one cluster.
    :param truncate_rtol: drop the states with σ < ``truncate_rtol·σ₁`` (None: keep all).
    :returns: ``(balanced system, σ of the kept states)`` with the same ``dt`` and ``D``.
    :raises ConfigError: not a StateSpace, unstable, bad tolerances, or (without
        ``truncate_rtol``) not minimal.
    """
    if not isinstance(sys, ct.StateSpace):
        raise ConfigError(f"balanced_ss: expected a control.StateSpace, got {type(sys).__name__}")
    for name, v in (("cluster_rtol", cluster_rtol), ("truncate_rtol", truncate_rtol)):
        if v is not None and not (math.isfinite(v) and 0.0 <= v < 1.0):
            raise ConfigError(f"balanced_ss: {name} must be in [0, 1), got {v!r}")
    a, b, c, d = (np.asarray(m, dtype=float) for m in (sys.A, sys.B, sys.C, sys.D))
    n = a.shape[0]
    discrete = bool(sys.isdtime(strict=True))
    if n == 0:
        return ct.ss(a, b, c, d, sys.dt), np.zeros(0)
    ev = np.linalg.eigvals(a)
    if (np.max(np.abs(ev)) >= 1.0) if discrete else (np.max(ev.real) >= 0.0):
        raise ConfigError("balanced_ss: the system must be stable (its Gramians must exist)")
    _, (scale, _) = sla.matrix_balance(a, permute=False, separate=True)
    t_all = np.diag(scale)
    ti_all = np.diag(1.0 / scale)
    sv = np.zeros(0)
    for k in range(_PASSES):
        ak, bk, ck = ti_all @ a @ t_all, ti_all @ b, c @ t_all
        t, ti, sv = _balance_pass(ak, bk, ck, discrete)
        if k == 0 and truncate_rtol is not None:
            keep = max(1, int(np.sum(sv > truncate_rtol * sv[0])))
            t, ti, sv = t[:, :keep], ti[:keep, :], sv[:keep]
        t_all, ti_all = t_all @ t, ti @ ti_all
    if sv[-1] <= 1e-12 * sv[0]:
        raise ConfigError("balanced_ss: the system is not minimal (a Hankel singular value is "
                          f"{sv[-1] / sv[0]:.2e} of the largest): pass truncate_rtol or reduce "
                          "it with minreal_ss first")
    ab, bb, cb = ti_all @ a @ t_all, ti_all @ b, c @ t_all
    r = ab.shape[0]
    p = np.eye(r)
    i = 0
    while i < r:  # clusters of near-equal σ, then signs
        j = i + 1
        while j < r and sv[j - 1] - sv[j] <= cluster_rtol * sv[j - 1]:
            j += 1
        if j - i > 1:
            p[i:j, i:j] = _cluster_basis(ab[i:j, i:j], bb[i:j, :], cb[:, i:j])
        i = j
    ab, bb, cb = p.T @ ab @ p, p.T @ bb, cb @ p
    bscale = float(np.max(np.abs(bb))) if bb.size else 0.0
    for k in range(r):
        ref = bb[k, 0] if bb.shape[1] and abs(bb[k, 0]) > 1e-9 * bscale else cb[0, k]
        if ref < 0:
            ab[k, :] *= -1.0
            ab[:, k] *= -1.0
            bb[k, :] *= -1.0
            cb[:, k] *= -1.0
    return ct.ss(ab, bb, cb, d, sys.dt), np.asarray(sv, dtype=float)
