"""Linear realizations: step == simulate bit for bit, no overflow for bounded inputs, refusals."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import control
import numpy as np
import pytest

from controllers.fixedpoint import (
    LinearRealization,
    OverflowRefusal,
    QFormat,
    UnstableRefusal,
    df1,
    df2t,
    discretize,
    sos,
    state_space,
)
from hil.errors import ParameterError, RealizationError

BUILDERS: dict[str, Callable[..., LinearRealization]] = {
    "df1": df1,
    "df2t": df2t,
    "sos": sos,
    "ss": state_space,
}


def _lp(order: int = 4, fc: float = 40.0, dt: float = 0.001) -> control.TransferFunction:
    w = 2 * np.pi * fc
    poles = [w * np.exp(1j * np.pi * (0.5 + (2 * k + 1) / (2 * order))) for k in range(order)]
    return discretize(control.tf([w**order], np.real(np.poly(poles))), dt, "tustin")


@pytest.mark.parametrize("rounding", ["floor", "nearest", "convergent"])
@pytest.mark.parametrize("kind", sorted(BUILDERS))
def test_step_equals_simulate(kind: str, rounding: str) -> None:
    real = BUILDERS[kind](_lp(), rounding=rounding)
    rng = np.random.default_rng(42)
    u = rng.integers(-32768, 32768, size=(4, 150))
    y = real.simulate(u)
    for r in range(u.shape[0]):
        real.reset()
        assert [real.step(int(v)) for v in u[r]] == y[r].tolist()


@pytest.mark.parametrize("kind", sorted(BUILDERS))
def test_worst_case_input_does_not_saturate(kind: str) -> None:
    """The L1-chosen formats hold the worst-case bounded input (sign of the impulse response)."""
    real = BUILDERS[kind](_lp())
    h = real.simulate_float(np.r_[1.0, np.zeros(599)])
    fin = real.in_format
    u = np.where(h[::-1] >= 0, fin.max_raw, fin.min_raw)
    wrapped = BUILDERS[kind](_lp(), overflow="wrap")
    # no overflow happened iff saturating and wrapping arithmetic agree
    assert np.array_equal(real.simulate(u), wrapped.simulate(u))
    assert np.array_equal(real.simulate(-u - 1), wrapped.simulate(-u - 1))
    assert real.min_headroom() >= 0


@pytest.mark.parametrize("kind", sorted(BUILDERS))
def test_accuracy(kind: str) -> None:
    real = BUILDERS[kind](_lp(2), word=16)
    from controllers.fixedpoint import error_stats

    u = 0.5 * np.sin(np.arange(800) * 0.02)
    es = error_stats(real, u)
    assert es.rms_lsb < 64, es


def test_sos_beats_direct_form_for_high_order() -> None:
    from controllers.fixedpoint import error_stats

    d = _lp(6, fc=20.0)
    u = 0.5 * np.sin(np.arange(1500) * 0.01)
    e_sos = error_stats(sos(d), u).rms_lsb
    try:
        e_df = error_stats(df2t(d), u).rms_lsb
    except RealizationError:
        e_df = math.inf
    assert e_sos < e_df


def test_unstable_after_quantization_refused() -> None:
    # a narrow resonator: poles at r=0.9995 near z=1 in direct form with 8-bit coefficients
    r, th = 0.9995, 0.01
    den = [1.0, -2 * r * math.cos(th), r * r]
    with pytest.raises(UnstableRefusal, match=r"a1|a2"):
        df2t(([1.0 - r, 0.0, 0.0], den), coef_word=8, acc_word=32)


def test_fixed_output_format_overflow_refused() -> None:
    d = ([10.0], [1.0, -0.5])  # DC gain 20
    with pytest.raises(OverflowRefusal, match="bits short"):
        df1(d, out_format=QFormat(16, 15))
    real = df1(d, out_format=QFormat(16, 15), allow_saturation=True)
    assert real.out_format == QFormat(16, 15)


def test_marginal_design_needs_ranges() -> None:
    pi = ([0.1, -0.09], [1.0, -1.0])  # PI: pole at z=1
    with pytest.raises(RealizationError, match="simulated ranges"):
        df1(pi)
    u = 0.5 * np.ones(200)
    real = df1(pi, ranges="sim", u_sim=u, guard_bits=1)
    assert real.order == 2


def test_nan_and_kwargs_refused() -> None:
    with pytest.raises(ParameterError):
        df1(([1.0, math.nan], [1.0, 0.5]))
    with pytest.raises(TypeError):
        df1(([1.0], [1.0, 0.5]), wordlength=16)
    with pytest.raises(TypeError):
        state_space(_lp(), bogus=True)
    with pytest.raises(ParameterError):
        df1(control.tf([1.0], [1.0, 1.0]))  # continuous
    with pytest.raises(ParameterError):
        df1(([1.0], [1.0, 0.5]), rounding="up")


def test_state_space_forms_and_mimo() -> None:
    d = _lp(4)
    forms: dict[str, Any] = {f: state_space(d, form=f) for f in ("modal", "balanced", "given")}
    auto = state_space(d)
    from controllers.fixedpoint import pole_zero_report

    best = min(pole_zero_report(r).max_pole_shift for r in forms.values() if "given" not in r.kind)
    assert pole_zero_report(auto).max_pole_shift <= best + 1e-15
    rng = np.random.default_rng(5)
    a = np.diag([0.9, 0.5, -0.3]) + 0.01 * rng.standard_normal((3, 3))
    sys = control.ss(
        a, rng.standard_normal((3, 2)) * 0.1, rng.standard_normal((2, 3)), np.zeros((2, 2)), True
    )
    m = state_space(sys)
    u = rng.integers(-30000, 30000, size=(100, 2))
    y = m.simulate(u)
    m.reset()
    assert [m.step_vec(list(map(int, row))) for row in u] == y.tolist()


def test_order_12_state_space() -> None:
    d = _lp(12, fc=30.0)
    real = state_space(d, word=16, acc_word=40)
    assert real.order == 12
    from controllers.fixedpoint import pole_zero_report

    assert pole_zero_report(real).stable
