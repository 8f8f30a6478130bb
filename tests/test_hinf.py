"""ncfsyn against textbook cases with closed forms and an independent Hankel-norm route."""

from __future__ import annotations

import math

import control as ct
import numpy as np
import pytest

from controllers.hinf import ncfmargin, ncfsyn
from hil.errors import ConfigError, RealizationError

S = ct.tf("s")

# b_opt = ε_max closed forms: 1/s → 1/√2 (X = Z = 1); 1/(s+1) → X = Z = √2 − 1,
# γ² = 4 − 2√2 → ε = cos(π/8); 1/s² → X = Z = [[√2, 1], [1, √2]], ρ(XZ) = 3 + 2√2,
# γ² = 4 + 2√2 → ε = sin(π/8).
CASES = [
    (1 / S, 1 / math.sqrt(2.0)),
    (1 / (S + 1), math.cos(math.pi / 8)),
    (1 / S**2, math.sin(math.pi / 8)),
]


def _four_block_peak(g: ct.StateSpace, k: ct.StateSpace) -> float:
    """max over a frequency grid of σ̄([I; K](I + GK)⁻¹[I G]) (negative feedback)."""
    peak = 0.0
    p, m = g.noutputs, g.ninputs
    for w in np.logspace(-3, 3, 600):
        gj = np.atleast_2d(g(1j * w))
        kj = np.atleast_2d(k(1j * w))
        sj = np.linalg.inv(np.eye(p) + gj @ kj)
        blk = np.vstack([np.eye(p), kj]) @ sj @ np.hstack([np.eye(p), gj])
        peak = max(peak, float(np.linalg.svd(blk, compute_uv=False)[0]))
    assert m == kj.shape[0]
    return peak


@pytest.mark.parametrize(("g", "emax"), CASES)
@pytest.mark.parametrize("method", ["scipy", "slycot"])
def test_textbook_emax(g: ct.TransferFunction, emax: float, method: str) -> None:
    _k, info = ncfsyn(g, method=method)  # type: ignore[arg-type]
    assert info.emax == pytest.approx(emax, abs=1e-12)
    assert info.gamma_min == pytest.approx(1 / emax, abs=1e-11)
    assert info.gamma == pytest.approx(1.1 / emax)
    assert info.eps == pytest.approx(emax / 1.1)
    assert ncfmargin(g) == pytest.approx(emax, abs=1e-12)
    assert ncfmargin(g, method="hankel") == pytest.approx(emax, abs=1e-10)


@pytest.mark.parametrize(("g", "emax"), CASES)
def test_central_controller_achieves_gamma(g: ct.TransferFunction, emax: float) -> None:
    k, info = ncfsyn(g, factor=1.2)
    gs = ct.ss(g)
    assert np.max(ct.feedback(gs, k).poles().real) < 0
    peak = _four_block_peak(gs, k)
    assert peak <= info.gamma * (1 + 1e-9)
    assert peak >= 1 / emax * (1 - 1e-3)  # no controller beats γ_min


def test_random_mimo_riccati_vs_hankel() -> None:
    rng = np.random.default_rng(2024)
    for _ in range(5):
        g = ct.ss(rng.normal(size=(4, 4)), rng.normal(size=(4, 2)), rng.normal(size=(2, 4)),
                  0.3 * rng.normal(size=(2, 2)))
        e_r = ncfmargin(g)
        e_h = ncfmargin(g, method="hankel")
        assert e_r == pytest.approx(e_h, abs=1e-9)
        k, info = ncfsyn(g)
        assert np.max(ct.feedback(g, k).poles().real) < 0
        assert _four_block_peak(g, k) <= info.gamma * (1 + 1e-6)


def test_weights_and_controller_structure() -> None:
    g = ct.ss(1 / (S * (S + 2)))
    w1 = ct.ss((S + 1) / S)
    k, info = ncfsyn(g, w1, 2.0 * ct.ss([], [], [], [[1.0]]))
    assert info.Gs.nstates == 3
    assert k.nstates == info.Kinf.nstates + 1
    assert np.max(ct.feedback(g, k).poles().real) < 0


def test_bad_arguments() -> None:
    with pytest.raises(TypeError):
        ncfsyn(1 / S, fator=1.1)  # type: ignore[call-arg]
    with pytest.raises(TypeError):
        ncfmargin(1 / S, methd="hankel")  # type: ignore[call-arg]
    with pytest.raises(ConfigError, match="factor"):
        ncfsyn(1 / S, factor=1.0)
    with pytest.raises(ConfigError, match="method"):
        ncfsyn(1 / S, method="matlab")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="non-finite"):
        ncfsyn(ct.ss([[math.nan]], [[1.0]], [[1.0]], [[0.0]]))
    with pytest.raises(ConfigError, match="continuous"):
        ncfsyn(ct.ss([[0.5]], [[1.0]], [[1.0]], [[0.0]], 0.1))
    with pytest.raises(ConfigError, match="W1"):
        ncfsyn(1 / S, ct.ss(np.zeros((2, 2)), np.eye(2), np.eye(2), np.zeros((2, 2))))


def test_unstabilizable_shaped_plant_is_a_realization_error() -> None:
    # an uncontrollable imaginary-axis mode: no stabilizing Riccati solution
    g = ct.ss([[0.0, 1.0], [-1.0, 0.0]], [[0.0], [0.0]], [[1.0, 0.0]], [[0.0]])
    with pytest.raises(RealizationError):
        ncfsyn(g)
