"""Q-format value types and exact integer arithmetic.

A :class:`QFormat` describes how a raw integer stands for a real number: a raw value ``r`` in
a format with ``frac`` fraction bits means ``r * 2**-frac``. The word is ``word`` bits,
two's complement when ``signed``. ``QFormat(16, 15)`` is Q0.15 (Q15), ``QFormat(32, 12)`` is
Q19.12; ``frac`` may be negative (coarser than integers) or exceed ``word`` (tiny values).

Every operation exists twice and gives the same bits:

* a scalar path on Python ints (the per-tick path; numpy scalars are several times slower);
* a vectorized path on ``numpy.int64`` arrays, for analysis and batch simulation. NumPy 2
  keeps ``np.int16 * int`` in int16 and wraps silently, so every array is widened to int64
  first and the caller must keep intermediates below 2**62 (the realizations check this).

NumPy is imported by the vectorized functions only, when first called: a firmware node that
runs the scalar path (``hil mcu``) starts without it (``tests/test_startup_imports.py``).

Rounding modes, for a right shift by ``s`` bits (``s > 0``):

* ``"floor"``: arithmetic shift, toward -inf (what ``>>`` does on a two's-complement MCU);
* ``"nearest"``: add half an LSB then floor: round half up (toward +inf), as
  :class:`controllers.pid.IntPID` does;
* ``"convergent"``: round half to even (no bias on average).

Overflow modes: ``"saturate"`` clamps to the word; ``"wrap"`` keeps the low ``word`` bits, as
two's-complement hardware without saturation does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, get_args

from hil.errors import ParameterError

if TYPE_CHECKING:  # the vectorized path imports numpy when it runs
    import numpy as np
    import numpy.typing as npt

    IntArray = npt.NDArray[np.int64]
    """int64 arrays of raw values (a type for annotations: import it under TYPE_CHECKING)."""

__all__ = [
    "OVERFLOW_MODES",
    "ROUNDING_MODES",
    "Overflow",
    "QFormat",
    "Rounding",
    "check_overflow_mode",
    "check_rounding_mode",
    "overflow_array",
    "overflow_int",
    "shift_round_array",
    "shift_round_int",
]

Rounding = Literal["floor", "nearest", "convergent"]
Overflow = Literal["saturate", "wrap"]
ROUNDING_MODES: tuple[str, ...] = get_args(Rounding)
OVERFLOW_MODES: tuple[str, ...] = get_args(Overflow)


def check_rounding_mode(mode: str) -> Rounding:
    """Return ``mode`` if it is a rounding mode, else raise :class:`ParameterError`."""
    if mode not in ROUNDING_MODES:
        raise ParameterError(f"rounding must be one of {ROUNDING_MODES}, got {mode!r}")
    return mode  # type: ignore[return-value]


def check_overflow_mode(mode: str) -> Overflow:
    """Return ``mode`` if it is an overflow mode, else raise :class:`ParameterError`."""
    if mode not in OVERFLOW_MODES:
        raise ParameterError(f"overflow must be one of {OVERFLOW_MODES}, got {mode!r}")
    return mode  # type: ignore[return-value]


def shift_round_int(x: int, s: int, rounding: Rounding) -> int:
    """Divide ``x`` by ``2**s`` with ``rounding`` (``s >= 0``; ``s < 0`` multiplies exactly)."""
    if s <= 0:
        return x << -s
    if rounding == "floor":
        return x >> s
    half = 1 << (s - 1)
    if rounding == "nearest":
        return (x + half) >> s
    q = x >> s
    r = x & ((1 << s) - 1)
    if r > half or (r == half and q & 1):
        q += 1
    return q


def shift_round_array(x: IntArray, s: int, rounding: Rounding) -> IntArray:
    """Vectorized :func:`shift_round_int` on int64 arrays (same bits)."""
    import numpy as np

    x = np.asarray(x, dtype=np.int64)
    if s <= 0:
        return x * np.int64(1 << -s)
    if rounding == "floor":
        return x >> np.int64(s)
    half = np.int64(1 << (s - 1))
    if rounding == "nearest":
        return (x + half) >> np.int64(s)
    q = x >> np.int64(s)
    r = x & np.int64((1 << s) - 1)
    up = (r > half) | ((r == half) & ((q & np.int64(1)) == 1))
    return np.asarray(q + up.astype(np.int64), dtype=np.int64)


def overflow_int(x: int, lo: int, hi: int, overflow: Overflow) -> int:
    """Bring ``x`` into ``[lo, hi]`` (a full two's-complement or unsigned word range)."""
    if lo <= x <= hi:
        return x
    if overflow == "saturate":
        return lo if x < lo else hi
    span = hi - lo + 1
    return (x - lo) % span + lo


def overflow_array(x: IntArray, lo: int, hi: int, overflow: Overflow) -> IntArray:
    """Vectorized :func:`overflow_int` on int64 arrays (same bits)."""
    import numpy as np

    x = np.asarray(x, dtype=np.int64)
    if overflow == "saturate":
        return np.asarray(np.clip(x, lo, hi), dtype=np.int64)
    span = hi - lo + 1
    if span >= 1 << 63:
        return x
    return (x - np.int64(lo)) % np.int64(span) + np.int64(lo)


@dataclass(frozen=True)
class QFormat:
    """A fixed-point number format: ``word`` bits, ``frac`` fraction bits, signedness.

    :param word: word length in bits, 1..64.
    :param frac: fraction bits: the LSB weighs ``2**-frac``; -64..128.
    :param signed: two's complement if true, unsigned otherwise.
    :raises ParameterError: for an invalid combination.

    >>> q15 = QFormat(16, 15)
    >>> q15.name, q15.min_raw, q15.max_raw
    ('Q0.15', -32768, 32767)
    >>> q15.quantize(0.5), q15.to_float(16384)
    (16384, 0.5)
    """

    word: int
    frac: int
    signed: bool = True

    def __post_init__(self) -> None:
        for name in ("word", "frac"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool):
                raise ParameterError(f"QFormat.{name} must be an int, got {v!r}")
        if not isinstance(self.signed, bool):
            raise ParameterError(f"QFormat.signed must be a bool, got {self.signed!r}")
        if not 1 <= self.word <= 64:
            raise ParameterError(f"QFormat.word must be 1..64 bits, got {self.word}")
        if self.signed and self.word < 2:
            raise ParameterError("a signed QFormat needs at least 2 bits")
        if not -64 <= self.frac <= 128:
            raise ParameterError(f"QFormat.frac must be -64..128, got {self.frac}")

    # -- derived properties ------------------------------------------------------------
    @property
    def int_bits(self) -> int:
        """Integer bits, excluding the sign bit (may be negative)."""
        return self.word - self.frac - (1 if self.signed else 0)

    @property
    def name(self) -> str:
        """``Qm.n`` (signed) or ``UQm.n`` (unsigned) notation."""
        return f"{'' if self.signed else 'U'}Q{self.int_bits}.{self.frac}"

    @property
    def min_raw(self) -> int:
        """Lowest raw value."""
        return -(1 << (self.word - 1)) if self.signed else 0

    @property
    def max_raw(self) -> int:
        """Highest raw value."""
        return (1 << (self.word - 1)) - 1 if self.signed else (1 << self.word) - 1

    @property
    def lsb(self) -> float:
        """Weight of one LSB (real units)."""
        return math.ldexp(1.0, -self.frac)

    @property
    def min_value(self) -> float:
        """Lowest representable real value."""
        return math.ldexp(float(self.min_raw), -self.frac)

    @property
    def max_value(self) -> float:
        """Highest representable real value."""
        return math.ldexp(float(self.max_raw), -self.frac)

    @classmethod
    def for_range(
        cls, bound: float, word: int, *, signed: bool = True, guard_bits: int = 0
    ) -> QFormat:
        """The format of ``word`` bits with the most fraction bits that holds ``±bound``.

        :param bound: largest magnitude to represent (real units, finite, >= 0).
        :param guard_bits: extra integer bits of headroom beyond the bound.
        """
        if not math.isfinite(bound) or bound < 0:
            raise ParameterError(f"bound must be finite and >= 0, got {bound}")
        top = (1 << (word - 1)) - 1 if signed else (1 << word) - 1
        if bound == 0.0:
            frac = word - (1 if signed else 0)
        else:
            frac = math.floor(math.log2(top / bound))
            while math.ldexp(float(top), -frac) < bound:
                frac -= 1
            while math.ldexp(float(top), -(frac + 1)) >= bound:
                frac += 1
        return cls(word, max(-64, min(128, frac - guard_bits)), signed)

    def headroom_bits(self, bound: float) -> float:
        """log2(max_value / bound): bits to spare above ``bound`` (inf for bound 0)."""
        if bound <= 0:
            return math.inf
        return math.log2(self.max_value / bound)

    # -- scalar path (Python ints) ---------------------------------------------------------
    def contains(self, raw: int) -> bool:
        """True when ``raw`` fits the word."""
        return self.min_raw <= raw <= self.max_raw

    def fit(self, raw: int, overflow: Overflow = "saturate") -> int:
        """Bring an exact integer into the word by saturation or wrap-around."""
        return overflow_int(raw, self.min_raw, self.max_raw, overflow)

    def quantize(
        self, value: float, rounding: Rounding = "nearest", overflow: Overflow = "saturate"
    ) -> int:
        """Raw integer for a real ``value`` (exact on the binary expansion of the float).

        :raises ParameterError: if ``value`` is NaN or infinite.
        """
        if not math.isfinite(value):
            raise ParameterError(f"cannot quantize non-finite value {value}")
        num, den = float(value).as_integer_ratio()  # den is a power of two
        s = den.bit_length() - 1 - self.frac
        raw = shift_round_int(num, s, rounding) if s >= 0 else num << -s
        return self.fit(raw, overflow)

    def to_float(self, raw: int) -> float:
        """Real value of a raw integer."""
        return math.ldexp(float(raw), -self.frac)

    def convert(
        self,
        raw: int,
        src: QFormat,
        rounding: Rounding = "nearest",
        overflow: Overflow = "saturate",
    ) -> int:
        """Re-express ``raw`` (in ``src``) in this format."""
        return self.fit(shift_round_int(raw, src.frac - self.frac, rounding), overflow)

    def add(self, a: int, b: int, overflow: Overflow = "saturate") -> int:
        """``a + b`` with both in this format."""
        return self.fit(a + b, overflow)

    def mul(
        self,
        a: int,
        fa: QFormat,
        b: int,
        fb: QFormat,
        rounding: Rounding = "nearest",
        overflow: Overflow = "saturate",
    ) -> int:
        """``a * b`` (in ``fa`` and ``fb``) rounded into this format."""
        return self.fit(shift_round_int(a * b, fa.frac + fb.frac - self.frac, rounding), overflow)

    # -- vectorized path (numpy int64) ---------------------------------------------------------
    def fit_array(self, raw: npt.ArrayLike, overflow: Overflow = "saturate") -> IntArray:
        """Vectorized :meth:`fit`."""
        import numpy as np

        return overflow_array(np.asarray(raw, dtype=np.int64), self.min_raw, self.max_raw, overflow)

    def quantize_array(
        self,
        values: npt.ArrayLike,
        rounding: Rounding = "nearest",
        overflow: Overflow = "saturate",
    ) -> IntArray:
        """Vectorized :meth:`quantize` (same bits for normal floats, |value * 2**frac| < 2**52)."""
        import numpy as np

        v = np.asarray(values, dtype=np.float64)
        if not np.all(np.isfinite(v)):
            raise ParameterError("cannot quantize non-finite values")
        scaled = np.ldexp(v, self.frac)
        fl = np.floor(scaled)
        rem = scaled - fl
        if rounding == "floor":
            r = fl
        elif rounding == "nearest":
            r = fl + (rem >= 0.5)
        else:
            odd = np.mod(fl, 2.0) == 1.0
            r = fl + ((rem > 0.5) | ((rem == 0.5) & odd))
        r = np.clip(r, float(self.min_raw) - 1.0, float(self.max_raw) + 1.0)
        return self.fit_array(r.astype(np.int64), overflow)

    def to_float_array(self, raw: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Vectorized :meth:`to_float`."""
        import numpy as np

        return np.ldexp(np.asarray(raw, dtype=np.float64), -self.frac)

    def convert_array(
        self,
        raw: npt.ArrayLike,
        src: QFormat,
        rounding: Rounding = "nearest",
        overflow: Overflow = "saturate",
    ) -> IntArray:
        """Vectorized :meth:`convert`."""
        import numpy as np

        x = shift_round_array(np.asarray(raw, dtype=np.int64), src.frac - self.frac, rounding)
        return self.fit_array(x, overflow)

    def add_array(
        self, a: npt.ArrayLike, b: npt.ArrayLike, overflow: Overflow = "saturate"
    ) -> IntArray:
        """Vectorized :meth:`add`."""
        import numpy as np

        return self.fit_array(
            np.asarray(a, dtype=np.int64) + np.asarray(b, dtype=np.int64), overflow
        )

    def mul_array(
        self,
        a: npt.ArrayLike,
        fa: QFormat,
        b: npt.ArrayLike,
        fb: QFormat,
        rounding: Rounding = "nearest",
        overflow: Overflow = "saturate",
    ) -> IntArray:
        """Vectorized :meth:`mul`; the product must stay below 2**63 (word sum <= 63)."""
        import numpy as np

        if fa.word + fb.word > 63:
            raise ParameterError(f"{fa.name} x {fb.name} products do not fit int64")
        p = np.asarray(a, dtype=np.int64) * np.asarray(b, dtype=np.int64)
        return self.fit_array(
            shift_round_array(p, fa.frac + fb.frac - self.frac, rounding), overflow
        )
