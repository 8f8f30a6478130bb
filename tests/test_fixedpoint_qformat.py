"""Q-format arithmetic: scalar (Python int) and vectorized (numpy int64) give the same bits."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers.fixedpoint import QFormat
from controllers.fixedpoint.qformat import (
    overflow_array,
    overflow_int,
    shift_round_array,
    shift_round_int,
)
from hil.errors import ParameterError

ints = st.integers(min_value=-(1 << 52), max_value=(1 << 52))
shifts = st.integers(min_value=-8, max_value=40)
modes = st.sampled_from(["floor", "nearest", "convergent"])


def _ref_round(x: int, s: int, mode: str) -> int:
    q = Fraction(x, 1 << s)
    fl = math.floor(q)
    rem = q - fl
    if mode == "floor":
        return fl
    if mode == "nearest":
        return fl + (1 if rem >= Fraction(1, 2) else 0)
    if rem > Fraction(1, 2) or (rem == Fraction(1, 2) and fl % 2):
        return fl + 1
    return fl


@settings(max_examples=300, deadline=None)
@given(st.lists(ints, min_size=1, max_size=20), shifts, modes)
def test_shift_round_scalar_vector_and_reference(xs: list[int], s: int, mode: str) -> None:
    scalar = [shift_round_int(x, s, mode) for x in xs]  # type: ignore[arg-type]
    vec = shift_round_array(np.array(xs, dtype=np.int64), s, mode)  # type: ignore[arg-type]
    assert scalar == vec.tolist()
    if s > 0:
        assert scalar == [_ref_round(x, s, mode) for x in xs]
    else:
        assert scalar == [x << -s for x in xs]


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.integers(min_value=-(1 << 61), max_value=(1 << 61)), min_size=1, max_size=20),
    st.integers(min_value=2, max_value=40),
    st.booleans(),
    st.sampled_from(["saturate", "wrap"]),
)
def test_overflow_scalar_vector(xs: list[int], word: int, signed: bool, mode: str) -> None:
    f = QFormat(word, 0, signed)
    scalar = [f.fit(x, mode) for x in xs]  # type: ignore[arg-type]
    assert scalar == f.fit_array(np.array(xs, dtype=np.int64), mode).tolist()  # type: ignore[arg-type]
    for x, y in zip(xs, scalar, strict=True):
        assert f.contains(y)
        if mode == "wrap":
            assert (x - y) % (1 << word) == 0


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.floats(min_value=-4.0, max_value=4.0, allow_nan=False, allow_subnormal=False),
        min_size=1,
        max_size=20,
    ),
    st.integers(min_value=2, max_value=32),
    st.integers(min_value=-4, max_value=30),
    modes,
)
def test_quantize_scalar_vector(vals: list[float], word: int, frac: int, mode: str) -> None:
    f = QFormat(word, frac)
    scalar = [f.quantize(v, mode) for v in vals]  # type: ignore[arg-type]
    assert scalar == f.quantize_array(vals, mode).tolist()  # type: ignore[arg-type]
    for v, r in zip(vals, scalar, strict=True):
        if f.min_value <= v <= f.max_value:
            assert abs(f.to_float(r) - v) <= f.lsb


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(-32768, 32767), st.integers(-32768, 32767)), min_size=1, max_size=20
    ),
    modes,
    st.sampled_from(["saturate", "wrap"]),
)
def test_mul_scalar_vector_int16_widened(pairs: list[tuple[int, int]], mode: str, ovf: str) -> None:
    q15 = QFormat(16, 15)
    a = np.array([p[0] for p in pairs], dtype=np.int16)  # int16 input: must be widened
    b = np.array([p[1] for p in pairs], dtype=np.int16)
    vec = q15.mul_array(a, q15, b, q15, mode, ovf)  # type: ignore[arg-type]
    scalar = [q15.mul(x, q15, y, q15, mode, ovf) for x, y in pairs]  # type: ignore[arg-type]
    assert vec.tolist() == scalar


def test_known_values() -> None:
    assert QFormat(16, 15).name == "Q0.15"
    assert QFormat(32, 12).name == "Q19.12"
    assert QFormat(8, 8, signed=False).name == "UQ0.8"
    assert shift_round_int(5, 1, "nearest") == 3
    assert shift_round_int(-5, 1, "nearest") == -2
    assert shift_round_int(5, 1, "convergent") == 2
    assert shift_round_int(7, 1, "convergent") == 4
    assert shift_round_int(-5, 1, "floor") == -3
    assert overflow_int(40000, -32768, 32767, "wrap") == 40000 - 65536
    assert overflow_array(np.array([40000]), -32768, 32767, "saturate").tolist() == [32767]
    assert QFormat(16, 15).quantize(1.0) == 32767
    assert QFormat(16, 15).quantize(1.0, overflow="wrap") == -32768


def test_for_range_and_headroom() -> None:
    f = QFormat.for_range(3.0, 16)
    assert f.max_value >= 3.0 and f.max_value < 6.0
    assert f.headroom_bits(3.0) >= 0
    assert QFormat.for_range(0.0, 16).frac == 15


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(word=0, frac=0),
        dict(word=65, frac=0),
        dict(word=1, frac=0),
        dict(word=16, frac=200),
        dict(word=16.0, frac=3),
        dict(word=16, frac=3, signed=1),
    ],
)
def test_invalid_formats(kwargs: dict[str, object]) -> None:
    with pytest.raises(ParameterError):
        QFormat(**kwargs)  # type: ignore[arg-type]


def test_nan_inf_refused() -> None:
    f = QFormat(16, 15)
    for v in (math.nan, math.inf, -math.inf):
        with pytest.raises(ParameterError):
            f.quantize(v)
    with pytest.raises(ParameterError):
        f.quantize_array([0.1, math.nan])


def test_frozen() -> None:
    f = QFormat(16, 15)
    with pytest.raises(AttributeError):
        f.word = 8  # type: ignore[misc]
