"""Minimal realization in numpy/scipy (controllers.minreal) against SLICOT's tb01pd."""

from __future__ import annotations

import math

import control as ct
import numpy as np
import pytest

from controllers.minreal import balanced_ss, evaluate_ss, minreal_ss
from hil.errors import ConfigError


def _hidden_modes(rng: np.random.Generator, n: int, n_unc: int, n_unobs: int, m: int, p: int
                  ) -> ct.StateSpace:
    """A minimal n-state system plus uncontrollable and unobservable modes, rotated."""
    s = ct.rss(n, p, m)
    k = n + n_unc + n_unobs
    a = np.zeros((k, k))
    a[:n, :n] = s.A
    a[n:, n:] = -np.diag(rng.uniform(0.5, 3.0, n_unc + n_unobs))
    b = np.zeros((k, m))
    b[:n] = s.B
    b[n + n_unc:] = rng.standard_normal((n_unobs, m))      # controllable, not observed
    c = np.zeros((p, k))
    c[:, :n] = s.C
    c[:, n:n + n_unc] = rng.standard_normal((p, n_unc))    # observed, not controllable
    t = np.linalg.qr(rng.standard_normal((k, k)))[0]
    return ct.ss(t.T @ a @ t, t.T @ b, c @ t, s.D)


def _tf_error(a: ct.StateSpace, b: ct.StateSpace) -> float:
    w = 1j * np.logspace(-2, 3, 120)
    ra, rb = np.asarray(a(w)), np.asarray(b(w))
    return float(np.max(np.abs(ra - rb)) / max(1.0, float(np.max(np.abs(ra)))))


@pytest.mark.parametrize("seed", range(40))
def test_removes_exactly_the_hidden_modes(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, n_unc, n_unobs = (int(v) for v in rng.integers(1, 4, size=3))
    m, p = (int(v) for v in rng.integers(1, 3, size=2))
    s = _hidden_modes(rng, n, n_unc, n_unobs, m, p)
    r = minreal_ss(s, 1e-8)
    assert r.nstates == ct.minreal(s, tol=1e-8, verbose=False).nstates  # SLICOT tb01pd
    assert r.nstates <= n
    assert _tf_error(s, r) < 1e-8
    np.testing.assert_array_equal(r.D, s.D)


def test_cmg_shaped_plant_matches_slicot() -> None:
    """The CMG notch cancels the nutation pair: both reductions drop the same two states."""
    from rigs.cmg.design import OMEGA_RPM, RPM, cmg_weights, linearize, nutation_frequency

    om = OMEGA_RPM * RPM
    w1, w2 = cmg_weights(nutation_frequency(om))
    gs = ct.series(w1, linearize(om), w2)
    ours = minreal_ss(gs, 1e-6)
    ref = ct.minreal(gs, tol=1e-6, verbose=False)
    assert gs.nstates - ours.nstates == 2
    assert ours.nstates == ref.nstates
    assert _tf_error(ref, ours) < 1e-8
    np.testing.assert_allclose(np.sort_complex(ours.poles()), np.sort_complex(ref.poles()),
                               atol=1e-6)


def test_minimal_system_unchanged_and_discrete_kept() -> None:
    s = ct.ss([[0.9, 0.1], [0.0, 0.5]], [[0.0], [1.0]], [[1.0, 0.0]], [[0.0]], 0.01)
    r = minreal_ss(s, 1e-9)
    assert r.nstates == 2 and r.dt == 0.01
    assert _tf_error(s, r) < 1e-12


@pytest.mark.parametrize("tol", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_tolerance_refused(tol: float) -> None:
    with pytest.raises(ConfigError):
        minreal_ss(ct.ss([[-1.0]], [[1.0]], [[1.0]], [[0.0]]), tol)


def test_not_a_state_space_refused() -> None:
    with pytest.raises(ConfigError):
        minreal_ss(ct.tf([1], [1, 1]), 1e-6)  # type: ignore[arg-type]


def _stable_discrete(rng: np.random.Generator, n: int, m: int = 1, p: int = 1) -> ct.StateSpace:
    """A random stable discrete system (real poles in ±0.9, then a random similarity)."""
    t = rng.standard_normal((n, n)) + 3.0 * np.eye(n)
    a = t @ np.diag(rng.uniform(-0.9, 0.9, n)) @ np.linalg.inv(t)
    return ct.ss(a, rng.standard_normal((n, m)), rng.standard_normal((p, n)),
                 rng.standard_normal((p, m)), 0.01)


def _gramians(s: ct.StateSpace) -> tuple[np.ndarray, np.ndarray]:
    import scipy.linalg as sla

    a, b, c = (np.asarray(x) for x in (s.A, s.B, s.C))
    return (sla.solve_discrete_lyapunov(a, b @ b.T), sla.solve_discrete_lyapunov(a.T, c.T @ c))


@pytest.mark.parametrize("seed", range(12))
def test_balanced_is_balanced_and_canonical(seed: int) -> None:
    """Both Gramians are diag(σ); and the result does not depend on the coordinates it was
    computed from (a random similarity of the input gives the same matrices to round-off),
    which is what keeps it stable against last-bit noise."""
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(2, 7))
    s = _stable_discrete(rng, n)
    bal, sv = balanced_ss(s)
    assert bal.nstates == n and bal.dt == 0.01 and np.all(np.diff(sv) <= 0)
    wc, wo = _gramians(bal)
    np.testing.assert_allclose(wc, np.diag(sv), atol=1e-9 * sv[0])
    np.testing.assert_allclose(wo, np.diag(sv), atol=1e-9 * sv[0])
    assert _tf_error(s, bal) < 1e-9
    t = rng.standard_normal((n, n)) + 2.0 * np.eye(n)
    ti = np.linalg.inv(t)
    moved = ct.ss(ti @ s.A @ t, ti @ s.B, s.C @ t, s.D, s.dt)
    again, sv2 = balanced_ss(moved)
    np.testing.assert_allclose(sv2, sv, rtol=1e-9)
    for name in ("A", "B", "C"):
        x, y = np.asarray(getattr(bal, name)), np.asarray(getattr(again, name))
        np.testing.assert_allclose(y, x, atol=1e-7 * float(np.max(np.abs(x))))
    assert np.all(np.asarray(bal.B)[:, 0] > 0)  # the sign rule


def test_equal_hankel_singular_values_get_one_basis() -> None:
    """An all-pass system has every σ = 1: any rotation is balanced; the cluster rule picks
    one, the same from rotated inputs."""
    rng = np.random.default_rng(7)
    # discrete all-pass (z·0.5 − 1)(z·0.3 − 1)/((z − 0.5)(z − 0.3)), as a state space
    ap = ct.ss(ct.tf(np.polymul([0.5, -1.0], [0.3, -1.0]), np.polymul([1, -0.5], [1, -0.3]),
                     0.01))
    bal, sv = balanced_ss(ap)
    np.testing.assert_allclose(sv, [1.0, 1.0], rtol=1e-9)
    for _ in range(5):
        t = rng.standard_normal((2, 2)) + 2.0 * np.eye(2)
        ti = np.linalg.inv(t)
        again, _ = balanced_ss(ct.ss(ti @ ap.A @ t, ti @ ap.B, ap.C @ t, ap.D, ap.dt))
        np.testing.assert_allclose(np.asarray(again.A), np.asarray(bal.A), atol=1e-9)
        np.testing.assert_allclose(np.asarray(again.B), np.asarray(bal.B), atol=1e-9)
    assert abs(float(np.asarray(bal.B)[1, 0])) < 1e-12  # B = [β, 0] inside the cluster


def test_truncation_drops_weak_states_within_the_bound() -> None:
    rng = np.random.default_rng(3)
    s = _stable_discrete(rng, 4)
    # a nearly cancelled mode: pole 0.2 with residue 1e-6
    a = np.zeros((5, 5))
    a[:4, :4] = s.A
    a[4, 4] = 0.2
    b = np.vstack([s.B, [[1e-3]]])
    c = np.hstack([s.C, [[1e-3]]])
    weak = ct.ss(a, b, c, s.D, s.dt)
    with pytest.raises(ConfigError, match="not minimal"):
        balanced_ss(ct.ss(a, np.vstack([s.B, [[0.0]]]), c, s.D, s.dt))
    full_sv = balanced_ss(weak)[1]
    assert full_sv[-1] < 1e-4 * full_sv[-2]  # the weak mode is the smallest σ by far
    red, sv = balanced_ss(weak, truncate_rtol=math.sqrt(full_sv[-1] * full_sv[-2]) / full_sv[0])
    assert red.nstates == 4 and sv.size == 4
    w = np.exp(1j * np.linspace(1e-3, np.pi, 400))
    err = np.max(np.abs(np.asarray(weak(w)).ravel() - np.asarray(red(w)).ravel()))
    assert err <= 2.0 * full_sv[-1] * (1 + 1e-6) + 1e-12


@pytest.mark.parametrize("bad", ["unstable", "rtol", "type"])
def test_balanced_refuses_bad_input(bad: str) -> None:
    with pytest.raises(ConfigError):
        if bad == "unstable":
            balanced_ss(ct.ss([[1.2]], [[1.0]], [[1.0]], [[0.0]], 0.01))
        elif bad == "rtol":
            balanced_ss(ct.ss([[0.5]], [[1.0]], [[1.0]], [[0.0]], 0.01), truncate_rtol=2.0)
        else:
            balanced_ss(ct.tf([1], [1, 0.5], 0.01))


def test_evaluate_ss_is_the_transfer_function() -> None:
    """C (xI − A)⁻¹ B + D at s and z points: a second-order system against its own transfer
    function's polynomials, a static gain, and a pole (numpy's solve refuses it)."""
    a = np.array([[0.0, 1.0], [-2.0, -3.0]])  # poles -1, -2
    sys = ct.ss(a, [[0.0], [1.0]], [[4.0, 1.0]], [[0.5]])
    x = np.array([0j, 1j, 2.0 + 3.0j, -0.5 + 0.1j])
    got = evaluate_ss(sys, x)
    assert got.shape == (4, 1, 1)
    want = (x + 4.0) / (x**2 + 3.0 * x + 2.0) + 0.5
    assert np.allclose(got[:, 0, 0], want, rtol=1e-13, atol=0)
    static = evaluate_ss(ct.ss([], [], [], [[2.0, -1.0]]), [0j, 5j])
    assert static.shape == (2, 1, 2) and np.all(static == [[2.0, -1.0]])
    with pytest.raises(np.linalg.LinAlgError):
        evaluate_ss(sys, [-1.0 + 0j])  # exactly a pole
