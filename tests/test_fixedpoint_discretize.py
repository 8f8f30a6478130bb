"""Discretization wrappers: invariants (prewarp, step invariance), dt convention, bad input."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from controllers.fixedpoint import as_tf, discretize, parse_tf
from hil.errors import ParameterError

DT = 0.001


def _plant() -> control.TransferFunction:
    return control.tf([400.0], [1.0, 8.0, 400.0])


def test_prewarp_matches_at_frequency() -> None:
    w = 150.0
    sd = discretize(_plant(), DT, "tustin", prewarp_frequency=w)
    assert sd.dt == DT
    hc = complex(_plant()(1j * w))
    hd = complex(sd(np.exp(1j * w * DT)))
    assert abs(hd - hc) < 1e-9 * abs(hc)
    plain = discretize(_plant(), DT, "tustin")
    assert abs(complex(plain(np.exp(1j * w * DT))) - hc) > 1e-6 * abs(hc)


def test_zoh_step_invariance() -> None:
    sd = discretize(_plant(), DT, "zoh")
    n = 300
    t = np.arange(n) * DT
    _, yc = control.step_response(_plant(), t)
    _, yd = control.step_response(sd, t)
    assert np.allclose(np.ravel(yd), np.ravel(yc), atol=1e-9)


@pytest.mark.parametrize("method", ["zoh", "foh", "tustin", "matched"])
def test_dc_gain_preserved(method: str) -> None:
    sd = discretize(_plant(), DT, method)  # type: ignore[arg-type]
    assert math.isclose(float(np.real(sd.dcgain())), 1.0, rel_tol=1e-9)


def test_state_space_kept() -> None:
    sd = discretize(control.ss(_plant()), DT, "zoh")
    assert isinstance(sd, control.StateSpace) and sd.dt == DT


def test_discrete_passthrough_and_mismatch() -> None:
    sd = discretize(_plant(), DT, "zoh")
    assert discretize(sd, DT) is sd
    with pytest.raises(ParameterError):
        discretize(sd, 2 * DT)


@pytest.mark.parametrize("dt", [0.0, -1.0, math.nan, math.inf])
def test_bad_dt(dt: float) -> None:
    with pytest.raises(ParameterError):
        discretize(_plant(), dt)


def test_bad_method_and_prewarp() -> None:
    with pytest.raises(ParameterError):
        discretize(_plant(), DT, "euler")  # type: ignore[arg-type]
    with pytest.raises(ParameterError):
        discretize(_plant(), DT, "zoh", prewarp_frequency=10.0)
    with pytest.raises(ParameterError):
        discretize(_plant(), DT, "tustin", prewarp_frequency=math.pi / DT)


def test_nan_refused() -> None:
    with pytest.raises(ParameterError):
        as_tf([1.0, math.nan], [1.0, 2.0])
    with pytest.raises(ParameterError):
        parse_tf("1 nan; 1 2")


def test_parse_tf_and_kwargs() -> None:
    assert parse_tf("1, 2; 1 3 4") == ([1.0, 2.0], [1.0, 3.0, 4.0])
    with pytest.raises(ParameterError):
        parse_tf("1 2")
    with pytest.raises(TypeError):
        as_tf([1.0], [1.0, 1.0], bogus=1)
