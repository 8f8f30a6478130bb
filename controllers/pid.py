"""Integer PID speed regulator, as a 16-bit MCU (PIC16F876 class) would compute it.

Word sizes follow the target: data (setpoint, measurement, error, gains) are 16-bit signed,
products and the accumulator are 32-bit signed and saturate instead of wrapping, the output is
the PWM duty in counts. Gains are raw integers in Q(``frac_bits``): the real gain is
``raw / 2**frac_bits`` (e.g. Q3.12 for the default ``frac_bits=12``).

Units: ``setpoint`` and ``measurement`` are encoder counts per sample period; the output is PWM
duty counts (``out_min`` .. ``out_max``, 10-bit by default).

One step, exactly (every intermediate is an integer; ``>>`` is an arithmetic shift, i.e. floor):

1. ``e = sat16(sp - y)``
2. ``p = kp * e``                                 (16x16 -> 32 bit)
3. ``i' = clamp(sat32(i + ki * e), -i_lim, i_lim)``  (candidate integrator, Q(frac) duty)
4. ``dr = sat32(-kd * sat16(y - y_prev))``          (derivative on measurement: no setpoint kick)
   ``d = d + ((dr - d) >> d_shift)``               (first-order filter, pole 1 - 2**-d_shift)
5. ``acc = sat32(p + i' + d)``
6. ``u = sat32(acc + 2**(frac-1)) >> frac``        (round half up)
7. ``out = clamp(u, out_min, out_max)``
8. anti-windup by clamping (conditional integration): the integrator keeps its old value when
   the output saturated and the error pushes further into saturation; otherwise ``i = i'``.

Python ints are used on purpose (no numpy scalars in the per-tick path: measured 8x slower).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hil.errors import ParameterError

INT16_MIN = -(1 << 15)
INT16_MAX = (1 << 15) - 1
INT32_MIN = -(1 << 31)
INT32_MAX = (1 << 31) - 1

__all__ = ["INT16_MAX", "INT16_MIN", "INT32_MAX", "INT32_MIN", "FloatPID", "IntPID", "PIDGains"]


def sat16(x: int) -> int:
    """Saturate to int16."""
    return INT16_MIN if x < INT16_MIN else INT16_MAX if x > INT16_MAX else x


def sat32(x: int) -> int:
    """Saturate to int32."""
    return INT32_MIN if x < INT32_MIN else INT32_MAX if x > INT32_MAX else x


@dataclass(frozen=True)
class PIDGains:
    """PID gains as raw Q(frac_bits) int16 values.

    ``kp`` in duty counts per (count/period) of error, ``ki`` in duty counts per count of
    error per tick, ``kd`` in duty counts per (count/period) change per tick; each is
    ``raw / 2**frac_bits``.
    """

    kp: int
    ki: int
    kd: int
    frac_bits: int = 12

    def __post_init__(self) -> None:
        if not 1 <= self.frac_bits <= 15:
            raise ParameterError(f"frac_bits must be 1..15, got {self.frac_bits}")
        for name in ("kp", "ki", "kd"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool):
                raise ParameterError(f"{name} must be an int (raw Q{self.frac_bits}), got {v!r}")
            if not INT16_MIN <= v <= INT16_MAX:
                raise ParameterError(
                    f"{name}={v} does not fit int16 (Q{15 - self.frac_bits}.{self.frac_bits})"
                )

    @classmethod
    def from_float(cls, kp: float, ki: float, kd: float, *, frac_bits: int = 12) -> PIDGains:
        """Quantize real gains to Q(frac_bits), rounding to nearest; refuses NaN/inf/overflow."""
        raws = []
        for name, v in (("kp", kp), ("ki", ki), ("kd", kd)):
            if not math.isfinite(v):
                raise ParameterError(f"{name} must be finite, got {v}")
            raw = round(v * (1 << frac_bits))
            if not INT16_MIN <= raw <= INT16_MAX:
                lim = INT16_MAX / (1 << frac_bits)
                raise ParameterError(
                    f"{name}={v} exceeds the Q{15 - frac_bits}.{frac_bits} range ±{lim:.4g}"
                )
            raws.append(raw)
        return cls(raws[0], raws[1], raws[2], frac_bits)

    def as_float(self) -> tuple[float, float, float]:
        """The real gains (kp, ki, kd) these raw values stand for."""
        s = 1.0 / (1 << self.frac_bits)
        return self.kp * s, self.ki * s, self.kd * s


class IntPID:
    """Integer PID with saturation, clamping anti-windup and a filtered derivative.

    :param gains: raw Q-format gains.
    :param out_min: lowest output, duty counts.
    :param out_max: highest output, duty counts (1023 for 10-bit PWM).
    :param i_limit: integrator bound in output counts (the accumulator holds it in Q(frac)).
    :param d_shift: derivative filter shift; 0 disables filtering.
    """

    __slots__ = (
        "_d",
        "_e_prev",
        "_half",
        "_i",
        "_i_lim",
        "_primed",
        "_y_prev",
        "d_shift",
        "frac",
        "kd",
        "ki",
        "kp",
        "out_max",
        "out_min",
    )

    def __init__(
        self,
        gains: PIDGains,
        *,
        out_min: int = 0,
        out_max: int = 1023,
        i_limit: int = 1023,
        d_shift: int = 2,
    ) -> None:
        if out_min >= out_max:
            raise ParameterError(f"out_min ({out_min}) must be < out_max ({out_max})")
        if not 0 <= d_shift <= 15:
            raise ParameterError(f"d_shift must be 0..15, got {d_shift}")
        self.frac = gains.frac_bits
        self._half = 1 << (self.frac - 1)
        self.kp, self.ki, self.kd = gains.kp, gains.ki, gains.kd
        self.out_min, self.out_max = out_min, out_max
        self.d_shift = d_shift
        self._i_lim = 0
        self.set_i_limit(i_limit)
        self._i = 0
        self._d = 0
        self._y_prev = 0
        self._e_prev = 0
        self._primed = False

    @property
    def gains(self) -> PIDGains:
        """The gains in use."""
        return PIDGains(self.kp, self.ki, self.kd, self.frac)

    @property
    def integrator(self) -> int:
        """Integrator state, Q(frac) duty counts (int32)."""
        return self._i

    def set_i_limit(self, i_limit: int) -> None:
        """Set the integrator bound (output counts, >= 0)."""
        if i_limit < 0:
            raise ParameterError(f"i_limit must be >= 0, got {i_limit}")
        self._i_lim = min(i_limit << self.frac, INT32_MAX)
        self._i = max(-self._i_lim, min(self._i_lim, getattr(self, "_i", 0)))

    def set_gains(self, gains: PIDGains) -> None:
        """Change gains bumplessly: the integrator absorbs the proportional jump.

        With the last error ``e``, the output before and after the change is the same to within
        one LSB of rounding: ``i += (kp_old - kp_new) * e``.
        """
        if gains.frac_bits != self.frac:
            raise ParameterError("set_gains cannot change the Q format")
        if self._primed:
            self._i = max(
                -self._i_lim,
                min(self._i_lim, sat32(self._i + (self.kp - gains.kp) * self._e_prev)),
            )
        self.kp, self.ki, self.kd = gains.kp, gains.ki, gains.kd

    def reset(self) -> None:
        """Zero the states (integrator, derivative filter, history)."""
        self._i = 0
        self._d = 0
        self._primed = False

    def step(self, setpoint: int, measurement: int) -> int:
        """One control step; returns the duty in counts."""
        e = setpoint - measurement
        e = INT16_MIN if e < INT16_MIN else INT16_MAX if e > INT16_MAX else e
        if not self._primed:
            self._y_prev = measurement
            self._primed = True
        p = self.kp * e
        ic = self._i + self.ki * e
        lim = self._i_lim
        ic = -lim if ic < -lim else lim if ic > lim else ic
        dy = measurement - self._y_prev
        dy = INT16_MIN if dy < INT16_MIN else INT16_MAX if dy > INT16_MAX else dy
        dr = -self.kd * dy
        d = self._d + ((dr - self._d) >> self.d_shift) if self.d_shift else dr
        d = INT32_MIN if d < INT32_MIN else INT32_MAX if d > INT32_MAX else d
        self._d = d
        acc = p + ic + d
        acc = INT32_MIN if acc < INT32_MIN else INT32_MAX if acc > INT32_MAX else acc
        r = acc + self._half
        r = INT32_MAX if r > INT32_MAX else r
        u = r >> self.frac
        if u > self.out_max:
            out = self.out_max
            if e <= 0:
                self._i = ic
        elif u < self.out_min:
            out = self.out_min
            if e >= 0:
                self._i = ic
        else:
            out = u
            self._i = ic
        self._y_prev = measurement
        self._e_prev = e
        return out


class FloatPID:
    """The same PID in floating point: the reference the fixed-point one is compared to.

    Gains are real (not raw); same structure, limits and anti-windup as :class:`IntPID`.
    """

    def __init__(
        self,
        kp: float,
        ki: float,
        kd: float,
        *,
        out_min: float = 0.0,
        out_max: float = 1023.0,
        i_limit: float = 1023.0,
        d_shift: int = 2,
    ) -> None:
        self.kp, self.ki, self.kd = kp, ki, kd
        self.out_min, self.out_max, self.i_limit = out_min, out_max, i_limit
        self.alpha = 1.0 / (1 << d_shift) if d_shift else 1.0
        self.reset()

    def reset(self) -> None:
        """Zero the states."""
        self._i = 0.0
        self._d = 0.0
        self._y_prev: float | None = None

    def step(self, setpoint: float, measurement: float) -> float:
        """One control step; returns the (unrounded) duty in counts."""
        e = setpoint - measurement
        if self._y_prev is None:
            self._y_prev = measurement
        ic = min(self.i_limit, max(-self.i_limit, self._i + self.ki * e))
        dr = -self.kd * (measurement - self._y_prev)
        self._d += self.alpha * (dr - self._d)
        u = self.kp * e + ic + self._d
        out = min(self.out_max, max(self.out_min, u))
        if (u > self.out_max and e > 0) or (u < self.out_min and e < 0):
            pass
        else:
            self._i = ic
        self._y_prev = measurement
        return out
