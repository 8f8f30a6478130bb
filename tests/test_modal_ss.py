"""controllers.minreal.modal_ss: the canonical block-modal realization does not depend on the
coordinates it is computed from (the freedom of a modal form is fixed by the system), keeps the
transfer function, and refuses what it cannot make canonical."""

from __future__ import annotations

import control as ct
import numpy as np
import pytest

from controllers.minreal import modal_ss
from hil.errors import ConfigError


def _tf_error(a: ct.StateSpace, b: ct.StateSpace) -> float:
    w = np.exp(1j * np.linspace(1e-3, np.pi, 300))
    ra, rb = np.asarray(a(w)), np.asarray(b(w))
    return float(np.max(np.abs(ra - rb)) / np.max(np.abs(ra)))


def _system() -> ct.StateSpace:
    """Two integrators (a repeated eigenvalue 1), a complex pair, a cluster of two close real
    poles (0.9154 / 0.9153, one nearly unobservable) and a lone real pole; 2 in, 2 out; the
    channels decoupled (structural zeros in B and C)."""
    a = np.zeros((7, 7))
    a[0, 0] = a[1, 1] = 1.0
    a[2:4, 2:4] = [[0.97, 0.03], [-0.03, 0.97]]
    a[4:6, 4:6] = [[0.9154, 0.0], [0.0, 0.9153]]
    a[6, 6] = 0.88
    b = np.array([[1.0, 0], [0, 2.0], [0, 0.5], [0, -0.3], [0, 1.0], [0, 1.0], [0.7, 0]])
    c = np.array([[3.0, 0, 0, 0, 0, 0, -1.0], [0, 1.5, 2.0, 0.4, 1.0, -0.99999, 0]])
    return ct.ss(a, b, c, np.array([[0.1, 0], [0, 0.2]]), 0.01)


def _moved(s: ct.StateSpace, rng: np.random.Generator, orthogonal: bool = True
           ) -> ct.StateSpace:
    """``s`` in other coordinates: a random orthogonal (else general) similarity."""
    n = s.nstates
    t = rng.standard_normal((n, n)) + 3.0 * np.eye(n)
    if orthogonal:
        t = np.linalg.qr(t)[0]
    ti = np.linalg.inv(t)
    return ct.ss(ti @ s.A @ t, ti @ s.B, s.C @ t, s.D, s.dt)


@pytest.mark.parametrize("seed", range(6))
def test_same_realization_from_rotated_coordinates(seed: int) -> None:
    s = _system()
    ref, facts = modal_ss(s)
    kinds = [blk["kind"] for blk in facts["blocks"]]  # type: ignore[attr-defined]
    assert kinds == ["repeated", "complex", "cluster", "real"]
    again, _ = modal_ss(_moved(s, np.random.default_rng(seed)))
    assert _tf_error(s, again) < 1e-9
    for name in ("A", "B", "C", "D"):
        x, y = np.asarray(getattr(ref, name)), np.asarray(getattr(again, name))
        np.testing.assert_allclose(y, x, atol=1e-8 * float(np.max(np.abs(x))))
    a = np.asarray(again.A)
    assert a[0, 0] == 1.0 and a[1, 1] == 1.0 and a[0, 1] == 0.0  # integrators exactly
    # structural zeros: round-off of the similarity is set to exactly 0
    assert np.asarray(again.B)[0, 1] == 0.0 and np.asarray(again.C)[0, 2] == 0.0


def test_one_ulp_changes_move_the_realization_by_round_off() -> None:
    """One-ulp changes of every entry of A (in mixed coordinates): the realization moves by
    ~1e-13 of its entries, no sign flip, no rotation of the integrators' basis."""
    rng = np.random.default_rng(5)
    s = _moved(_system(), rng, orthogonal=False)
    ref, _ = modal_ss(s)
    for _ in range(4):
        a = np.asarray(s.A).copy()
        step = rng.integers(-1, 2, a.shape)
        a = np.where(step > 0, np.nextafter(a, np.inf),
                     np.where(step < 0, np.nextafter(a, -np.inf), a))
        again, _ = modal_ss(ct.ss(a, s.B, s.C, s.D, s.dt))
        for name in ("A", "B", "C"):
            x, y = np.asarray(getattr(ref, name)), np.asarray(getattr(again, name))
            assert float(np.max(np.abs(y - x))) <= 1e-10 * float(np.max(np.abs(x)))


def test_rules_of_the_canonical_form() -> None:
    m, _ = modal_ss(_system())
    a, b = np.asarray(m.A), np.asarray(m.B)
    # complex pair: rotation form, first significant B column rotated to (beta, 0)
    assert a[2, 3] == pytest.approx(0.03) and a[3, 2] == pytest.approx(-0.03)
    assert b[2, 1] > 0 and b[3, 1] == 0.0
    # cluster: its orthonormal basis starts on its B column
    assert b[4, 1] > 0 and b[5, 1] == 0.0
    # lone real mode and integrators: first significant B entry positive
    assert b[6, 0] > 0 and b[0, 0] > 0 and b[1, 1] > 0
    assert np.count_nonzero(a) == 2 + 4 + 4 + 1  # exactly block diagonal


@pytest.mark.parametrize("bad", ["type", "rtol", "complex_cluster"])
def test_refuses_what_it_cannot_make_canonical(bad: str) -> None:
    with pytest.raises(ConfigError):
        if bad == "type":
            modal_ss(ct.tf([1], [1, 0.5], 0.01))
        elif bad == "rtol":
            modal_ss(_system(), cluster_rtol=0.0)
        else:  # two complex pairs 1e-3 apart: one cluster holding complex eigenvalues
            a = np.zeros((4, 4))
            a[0:2, 0:2] = [[0.9, 0.1], [-0.1, 0.9]]
            a[2:4, 2:4] = [[0.9, 0.1005], [-0.1005, 0.9]]
            modal_ss(ct.ss(a, np.ones((4, 1)), np.ones((1, 4)), 0.0, 0.01))
