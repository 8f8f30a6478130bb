"""The integer PID against an exact rational reference of its specification."""

from __future__ import annotations

import random
from fractions import Fraction
from math import floor

import pytest

from controllers.pid import FloatPID, IntPID, PIDGains
from hil.errors import ParameterError


def _clamp(x: int, lo: int, hi: int) -> int:
    return max(lo, min(hi, x))


class RationalPID:
    """The docstring's algorithm with exact rationals: gains are Fractions raw/2^frac, the
    accumulator is kept as a rational number of output counts; rounding and the derivative
    filter's floor are written as floor() of exact quotients, never as shifts."""

    def __init__(self, g: PIDGains, out_min: int, out_max: int, i_limit: int, d_shift: int):
        s = Fraction(1, 2**g.frac_bits)
        self.kp, self.ki, self.kd = g.kp * s, g.ki * s, g.kd * s
        self.lsb = s
        self.out_min, self.out_max = out_min, out_max
        self.i_lim = Fraction(i_limit)
        self.d_shift = d_shift
        self.i = Fraction(0)
        self.d = Fraction(0)
        self.y_prev: int | None = None
        self.lim32 = (Fraction(-(2**31)) * s, Fraction(2**31 - 1) * s)

    def sat32(self, x: Fraction) -> Fraction:
        return max(self.lim32[0], min(self.lim32[1], x))

    def step(self, sp: int, y: int) -> int:
        e = _clamp(sp - y, -32768, 32767)
        if self.y_prev is None:
            self.y_prev = y
        p = self.kp * e
        ic = max(-self.i_lim, min(self.i_lim, self.sat32(self.i + self.ki * e)))
        dy = _clamp(y - self.y_prev, -32768, 32767)
        dr = -self.kd * dy
        if self.d_shift:
            # d + floor((dr - d) / 2^shift) in LSB units
            step_lsb = floor((dr - self.d) / self.lsb / 2**self.d_shift)
            d = self.d + step_lsb * self.lsb
        else:
            d = dr
        self.d = self.sat32(d)
        acc = self.sat32(p + ic + self.d)
        u = floor(min(acc + Fraction(1, 2), self.lim32[1]))  # round half up, sat32
        if u > self.out_max:
            out = self.out_max
            if e <= 0:
                self.i = ic
        elif u < self.out_min:
            out = self.out_min
            if e >= 0:
                self.i = ic
        else:
            out = u
            self.i = ic
        self.y_prev = y
        return out


@pytest.mark.parametrize("seed", range(6))
def test_matches_rational_reference(seed: int) -> None:
    rng = random.Random(seed)
    frac = rng.choice([8, 10, 12])
    g = PIDGains(rng.randint(0, 32767), rng.randint(0, 2000), rng.randint(0, 8000), frac)
    kw = dict(out_min=rng.choice([0, -1023]), out_max=1023, i_limit=rng.randint(0, 1023),
              d_shift=rng.randint(0, 4))
    a, b = IntPID(g, **kw), RationalPID(g, **kw)  # type: ignore[arg-type]
    sp, y = 0, 0
    for k in range(4000):
        if k % 200 == 0:
            sp = rng.randint(-200, 200)
        y = _clamp(y + rng.randint(-20, 20), -40000, 40000) if k % 7 else rng.randint(-40000, 40000)
        assert a.step(sp, y) == b.step(sp, y), f"step {k}"
        assert Fraction(a.integrator, 2**frac) == b.i


def test_saturation_and_clamping_anti_windup() -> None:
    g = PIDGains.from_float(4.0, 0.5, 0.0, frac_bits=10)
    pid = IntPID(g, out_min=0, out_max=1023, i_limit=1023)
    for _ in range(1000):  # huge error: output saturates, integrator must not wind up
        assert pid.step(30000, 0) == 1023
    i_sat = pid.integrator
    assert i_sat < 1023 << 10  # it stopped integrating once saturated
    # error reverses: output leaves saturation at once (no windup to unwind)
    out = pid.step(0, 100)
    assert out == 0 or out < 1023


def test_bumpless_gain_change() -> None:
    pid = IntPID(PIDGains.from_float(2.0, 0.1, 0.0, frac_bits=10), out_max=1023)
    for _ in range(200):
        pid.step(60, 50)
    before = pid.step(60, 50)
    pid.set_gains(PIDGains.from_float(6.0, 0.1, 0.0, frac_bits=10))
    after = pid.step(60, 50)
    # same error: only the integral's one-step growth separates them (ki*e = 1 count)
    assert abs(after - before) <= 2


def test_gain_validation() -> None:
    with pytest.raises(ParameterError):
        PIDGains(40000, 0, 0)
    with pytest.raises(ParameterError):
        PIDGains.from_float(float("nan"), 0, 0)
    with pytest.raises(ParameterError, match="range"):
        PIDGains.from_float(100.0, 0, 0, frac_bits=12)
    assert PIDGains.from_float(10.0, 0.145, 0.0, frac_bits=10).as_float()[1] == 148 / 1024


def test_float_pid_tracks_integer_pid() -> None:
    g = PIDGains.from_float(10.0, 0.145, 0.5, frac_bits=10)
    ip = IntPID(g, d_shift=2)
    fp = FloatPID(*g.as_float(), d_shift=2)
    y = 0.0
    worst = 0.0
    for k in range(2000):
        sp = 60 if k > 100 else 0
        u_i = ip.step(sp, round(y))
        u_f = fp.step(sp, round(y))
        worst = max(worst, abs(u_i - u_f))
        y += 0.05 * (0.125 * u_i - y)
    assert worst <= 2.0  # rounding of the output and the filter: a couple of LSB
