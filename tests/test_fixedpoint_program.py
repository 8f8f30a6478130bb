"""``quantize_statement`` on round-off terms: a coefficient far below one accumulator LSB
(what an eigen-decomposition leaves of a structural zero, down to subnormals ~1e-310) is
dropped and changes nothing else; it used to raise ``OverflowError`` (``log2(inf)``)."""

from __future__ import annotations

import pytest

from controllers.fixedpoint.program import FloatStatement, quantize_statement
from controllers.fixedpoint.qformat import QFormat

FORMATS = [QFormat(16, 12), QFormat(16, 10), QFormat(16, 8)]
NAMES = ["x0", "x1", "y"]


@pytest.mark.parametrize("tiny", [1e-300, 5e-310, -1e-320, 1e-30])
def test_a_round_off_term_is_dropped_and_changes_nothing_else(tiny: float) -> None:
    base = FloatStatement(2, ((0, 0.7312, "a"), (1, -0.0421, "b")))
    with_tiny = FloatStatement(2, (*base.terms, (1, tiny, "tiny")))
    want = quantize_statement(base, FORMATS, NAMES, coef_word=16, acc_word=32)
    got = quantize_statement(with_tiny, FORMATS, NAMES, coef_word=16, acc_word=32)
    assert got == want
    assert [t.coef for t in got.terms] and all(t.coef != 0 for t in got.terms)


def test_a_term_of_one_lsb_or_more_is_kept() -> None:
    st = FloatStatement(2, ((0, 0.7312, "a"), (1, 2.0 ** -20, "small")))
    got = quantize_statement(st, FORMATS, NAMES, coef_word=16, acc_word=32)
    assert len(got.terms) == 2
