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
from collections.abc import Callable

import control as ct
import numpy as np
import numpy.typing as npt
import scipy.linalg as sla

from hil.errors import ConfigError

__all__ = ["balanced_ss", "evaluate_ss", "minreal_ss", "modal_ss", "single_linkage", "to_ss"]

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
    cands += [np.eye(k)[:, i] for i in range(k)]  # the unit vectors complete any basis
    return _gram_schmidt(cands, k, "balanced_ss: a cluster", keep=1e-3, passes=1)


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


def _mode_clusters(ev: npt.NDArray[np.complex128], rtol: float) -> list[list[int]]:
    """Eigenvalue indices grouped by single linkage (|λᵢ − λⱼ| ≤ rtol·max(1, |λᵢ|, |λⱼ|))."""
    return single_linkage(ev.size, lambda i, j: bool(
        abs(ev[i] - ev[j]) <= rtol * max(1.0, abs(ev[i]), abs(ev[j]))))


def single_linkage(n: int, close: Callable[[int, int], bool]) -> list[list[int]]:
    """Indices ``0..n-1`` grouped by single linkage of ``close(i, j)`` (asked for i < j): each
    group ascending, the groups in the order of their first index."""
    label = list(range(n))

    def find(i: int) -> int:
        while label[i] != i:
            label[i] = label[label[i]]
            i = label[i]
        return i

    for i in range(n):
        for j in range(i + 1, n):
            if close(i, j):
                label[find(i)] = find(j)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    return list(groups.values())


def _gram_schmidt(cands: list[FloatArray], k: int, what: str, *, keep: float = 1e-6,
                  passes: int = 2) -> FloatArray:
    """Orthonormal basis (k columns) by Gram–Schmidt over ``cands`` in order, a candidate
    taken when its residual is above ``keep`` of its norm (positive projections: signs fixed);
    ``passes`` orthogonalizations per candidate (twice is enough: Kahan–Parlett).

    :raises ConfigError: the candidates span fewer than ``k`` dimensions (``what`` says whose).
    """
    basis: list[FloatArray] = []
    for v in cands:
        scale = float(np.linalg.norm(v))
        if scale == 0.0:
            continue
        r = v / scale
        for _ in range(passes):
            for q in basis:
                r = r - (q @ r) * q
        norm = float(np.linalg.norm(r))
        if norm > keep:
            basis.append(r / norm)
        if len(basis) == k:
            return np.column_stack(basis)
    raise ConfigError(f"{what}: its B columns do not fix a basis")


def _significant(rows: FloatArray, rtol: float = 1e-6) -> list[FloatArray]:
    """The rows of ``rows`` whose norm is above ``rtol`` of the largest (noise rows skipped)."""
    norms = np.linalg.norm(rows, axis=1)
    top = float(np.max(norms)) if norms.size else 0.0
    return [rows[i] for i in range(rows.shape[0]) if top > 0.0 and norms[i] > rtol * top]


def modal_ss(sys: ct.StateSpace, *, cluster_rtol: float = 1e-2, repeat_rtol: float = 1e-9,
             noise_rtol: float = 1e-10) -> tuple[ct.StateSpace, dict[str, object]]:
    """The **canonical** real block-modal realization of ``sys`` and its facts.

    A modal realization is unique only up to each mode's scale and sign, the phase of a
    complex mode, the order of the modes and any basis inside a repeated eigenvalue; an
    eigensolver fixes those by its own rules, which are not continuous in the data (a
    one-ulp change of ``A`` rotates the eigenvectors of a repeated eigenvalue arbitrarily and
    flips signs). Here they are fixed by the system itself:

    * eigenvalues within ``cluster_rtol`` (relative) of each other form one **cluster**, a
      real block in an orthonormal basis of its invariant subspace (ordered Schur vectors):
      near-coincident poles have ill-conditioned eigenvectors (a nearly cancelled mode's
      output coefficient is then a small difference of large ones, and moves by ~1e-7 of
      itself for a one-ulp change); their common subspace is well conditioned. A cluster
      whose eigenvalues agree within
      ``repeat_rtol`` is a repeated eigenvalue: its block is λ̄·I exactly, λ̄ the mean
      rounded to 2⁻⁴⁰ (an integrator stays exactly 1). Clusters must be real (closed under
      conjugation, real eigenvalues; a complex pair clustered with others is refused);
    * a lone complex pair σ ± jω (ω > 0) is the block [[σ, ω], [−ω, σ]];
    * modes are ordered by |λ| descending, then Re λ, then Im λ (keys rounded to 1e-9);
    * a lone real mode has a unit-norm eigenvector, signed so that its first significant B
      entry (else C entry) is positive; a complex pair (eigenvector of norm √2) is rotated so
      that its first significant B column (else C row) is (β, 0), β > 0;
    * a cluster's basis is orthonormal (in the input's coordinates): Gram–Schmidt of its
      significant B columns, then its C rows, then (distinct poles) their Krylov images
      (:func:`_gram_schmidt`);
    * entries of B, C and D below ``noise_rtol`` of their matrix's largest are round-off of
      structural zeros (decoupled channels) and set to 0; A is exactly block diagonal.

    So the result does not depend on the last bits of the input, nor on an orthogonal change
    of its coordinates (a general similarity changes the scale of the modes and the metric a
    cluster is orthonormal in).

    :returns: ``(system, facts)``; facts: ``blocks`` (kind and eigenvalues of each block in
        order), ``noise_gap`` (the smallest kept entry over the largest zeroed one, relative
        to their matrix: how clear the zeroing rule was; inf when nothing was zeroed).
    :raises ConfigError: not a StateSpace, bad tolerances, an unsupported cluster, or an
        entry between ``noise_rtol`` and 1e3·``noise_rtol`` (ambiguous noise).
    """
    if not isinstance(sys, ct.StateSpace):
        raise ConfigError(f"modal_ss: expected a control.StateSpace, got {type(sys).__name__}")
    for name, v in (("cluster_rtol", cluster_rtol), ("repeat_rtol", repeat_rtol),
                    ("noise_rtol", noise_rtol)):
        if not (math.isfinite(v) and 0.0 < v < 1.0):
            raise ConfigError(f"modal_ss: {name} must be in (0, 1), got {v!r}")
    a, b, c, d = (np.asarray(m, dtype=float) for m in (sys.A, sys.B, sys.C, sys.D))
    n = a.shape[0]
    ev, vec = np.linalg.eig(a)
    modes: list[tuple[str, list[int]]] = []
    for grp in _mode_clusters(ev, cluster_rtol):
        lam = ev[grp]
        conj_closed = all(np.min(np.abs(lam - np.conj(x))) <= 1e-12 * max(1.0, abs(x))
                          or abs(x.imag) <= repeat_rtol * max(1.0, abs(x)) for x in lam)
        if len(grp) == 1 and abs(lam[0].imag) > repeat_rtol * max(1.0, abs(lam[0])):
            if lam[0].imag > 0:
                modes.append(("complex", grp))
            continue  # the conjugate is the other half of the same pair
        if len(grp) == 1:
            modes.append(("real", grp))
        elif not conj_closed or np.any(np.abs(lam.imag) > repeat_rtol * np.maximum(1.0, abs(lam))):
            raise ConfigError("modal_ss: a cluster holding complex eigenvalues is not "
                              f"supported ({np.round(lam, 6).tolist()})")
        else:
            spread = float(np.max(np.abs(lam - lam.mean())))
            kind = "repeated" if spread <= repeat_rtol * max(1.0, abs(lam.mean())) else "cluster"
            modes.append((kind, grp))

    def key(m: tuple[str, list[int]]) -> tuple[float, float, float]:
        rho = complex(np.mean(ev[m[1]]))
        rho = complex(rho.real, abs(rho.imag))
        return (-round(abs(rho) * 1e9), -round(rho.real * 1e9), -round(rho.imag * 1e9))

    modes.sort(key=key)
    cols: list[FloatArray] = []
    spans: list[tuple[str, int, int, list[complex]]] = []
    for kind, grp in modes:
        i0 = len(cols)
        if kind == "real":
            vr: FloatArray = np.asarray(vec[:, grp[0]].real, dtype=float)
            cols.append(vr / float(np.linalg.norm(vr)))
        elif kind == "complex":
            vc = vec[:, grp[0]] * (math.sqrt(2.0) / float(np.linalg.norm(vec[:, grp[0]])))
            cols += [np.asarray(vc.real, dtype=float), np.asarray(vc.imag, dtype=float)]
        else:
            members = ev[grp]

            def pick(re: float, im: float, members: npt.NDArray[np.complex128] = members) -> bool:
                x = complex(re, im)
                return bool(np.min(np.abs(members - x)) <= np.min(np.abs(ev - x)))

            _, z, sdim = sla.schur(a, output="real", sort=pick)
            if sdim != len(grp):
                raise ConfigError("modal_ss: the ordered Schur form did not isolate a cluster")
            cols += [z[:, k] for k in range(sdim)]
        spans.append((kind, i0, len(cols), [complex(x) for x in ev[grp]]))
    t = np.column_stack(cols) if cols else np.zeros((0, 0))
    ti = np.linalg.inv(t) if n else t
    a0, b0, c0 = ti @ a @ t, ti @ b, c @ t
    ar = np.zeros((n, n))
    p, pinv = np.eye(n), np.eye(n)
    for kind, i, j, eig in spans:
        blk = a0[i:j, i:j]
        brow, ccol = _significant(b0[i:j, :].T), _significant(c0[:, i:j])
        if kind == "real":  # unit-norm eigenvector (the sign: below)
            ar[i, i] = blk[0, 0]
        elif kind == "complex":  # rotated so that its first significant B column is (β, 0)
            ref = brow[0] if brow else ccol[0]
            phi = math.atan2(float(ref[1]), float(ref[0]))
            rot = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
            p[i:j, i:j], pinv[i:j, i:j] = rot, rot.T
            sig, om = float(np.mean(np.diag(blk))), 0.5 * float(blk[0, 1] - blk[1, 0])
            ar[i:j, i:j] = [[sig, om], [-om, sig]]
        else:  # orthonormal: Gram–Schmidt of the block's B columns, then their Krylov images
            k = j - i
            lbar = float(np.mean(np.diag(blk)))
            cands: list[FloatArray] = [*brow, *ccol]
            bk, ck = list(brow), list(ccol)
            for _ in range(k - 1 if kind == "cluster" else 0):
                bk, ck = [blk @ v for v in bk], [blk.T @ v for v in ck]
                cands += bk + ck
            where = [complex(round(x.real, 6), round(x.imag, 6)) for x in eig]
            vv = _gram_schmidt(cands, k, f"modal_ss: cluster {where}")
            vi = vv.T
            p[i:j, i:j], pinv[i:j, i:j] = vv, vi
            if kind == "repeated":
                ar[i:j, i:j] = round(lbar * 2.0**40) / 2.0**40 * np.eye(k)
            else:
                ar[i:j, i:j] = vi @ blk @ vv
    br, cr, dr = pinv @ b0, c0 @ p, d.copy()
    for kind, i, _, _ in spans:  # a real mode's sign: first significant B (else C) entry > 0
        if kind == "real":
            row = _significant(br[i:i + 1, :].T)
            lead = float(row[0][0]) if row else float(_significant(cr[:, i:i + 1])[0][0])
            if lead < 0:
                br[i, :] *= -1.0
                cr[:, i] *= -1.0
    gap = math.inf
    for m in (br, cr, dr):
        top = float(np.max(np.abs(m))) if m.size else 0.0
        if top == 0.0:
            continue
        rel = np.abs(m) / top
        small, kept = rel[(rel > 0) & (rel <= noise_rtol)], rel[rel > noise_rtol]
        if np.any(kept < 1e3 * noise_rtol):
            raise ConfigError(f"modal_ss: an entry {float(np.min(kept)):.3g} of its matrix's "
                              "largest is neither round-off nor clearly significant")
        if small.size:
            gap = min(gap, float(np.min(kept)) / float(np.max(small)))
        m[rel <= noise_rtol] = 0.0
    facts: dict[str, object] = {
        "blocks": [{"kind": kind, "eig": [[x.real, x.imag] for x in lam]}
                   for kind, _, _, lam in spans],
        "noise_gap": gap}
    return ct.ss(ar, br, cr, dr, sys.dt), facts


def to_ss(sys: ct.StateSpace | ct.TransferFunction) -> ct.StateSpace:
    """A state space; a transfer function converted by scipy (``tf2ss(method="scipy")``),
    never by slycot's ``td04ad``, which python-control takes when slycot is installed and
    whose last bits differ (see :func:`evaluate_ss`)."""
    if isinstance(sys, ct.TransferFunction):
        return ct.tf2ss(sys, method="scipy")
    return sys


def evaluate_ss(sys: ct.StateSpace, points: npt.ArrayLike) -> npt.NDArray[np.complex128]:
    """``C (x·I − A)⁻¹ B + D`` at each complex ``x`` of ``points`` (s or z), shape
    ``(len(points), outputs, inputs)``, with numpy alone.

    ``sys(x)`` of python-control takes slycot's ``tb05ad`` when slycot is installed and numpy
    otherwise, and the two differ beyond the last bits on ill-conditioned realizations (a UGV
    reduction error read 1.1e-4 with slycot, 3.2e-7 without, 2026-12-18): what a design
    reports must not depend on an optional package.
    """
    a = np.asarray(sys.A, dtype=float)
    b, c, d = (np.asarray(m, dtype=float) for m in (sys.B, sys.C, sys.D))
    x = np.atleast_1d(np.asarray(points, dtype=complex))
    if a.shape[0] == 0:
        return np.broadcast_to(d.astype(complex), (x.size, *d.shape)).copy()
    eye = np.eye(a.shape[0])
    sol = np.linalg.solve(x[:, None, None] * eye - a, np.broadcast_to(b, (x.size, *b.shape)))
    out: npt.NDArray[np.complex128] = c @ sol + d
    return out

