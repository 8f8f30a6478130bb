"""Toolchain PID: bit-exact with controllers.pid.IntPID (>= 100k random vectors), vectorized."""

from __future__ import annotations

import random

import numpy as np
import pytest

from controllers.fixedpoint import FixedPID
from controllers.pid import IntPID, PIDGains
from hil.errors import ParameterError


def test_bit_exact_with_intpid_100k() -> None:
    rng = random.Random(2024)
    n_vec = 0
    for _ in range(200):
        g = PIDGains(
            rng.randint(-32768, 32767),
            rng.randint(-32768, 32767),
            rng.randint(-32768, 32767),
            rng.randint(1, 15),
        )
        lo = rng.randint(-3000, 0)
        ref = IntPID(
            g,
            out_min=lo,
            out_max=rng.randint(lo + 1, 3000),
            i_limit=rng.randint(0, 70000),
            d_shift=rng.randint(0, 15),
        )
        fx = FixedPID.from_intpid(ref)
        span = rng.choice([8, 1100, 40000, 70000])
        for k in range(520):
            sp, y = rng.randint(-span, span), rng.randint(-span, span)
            assert fx.step(sp, y) == ref.step(sp, y)
            n_vec += 1
            if k in (130, 390):
                g2 = PIDGains(
                    rng.randint(-32768, 32767),
                    rng.randint(-32768, 32767),
                    rng.randint(-32768, 32767),
                    g.frac_bits,
                )
                ref.set_gains(g2)
                fx.set_gains(g2.kp, g2.ki, g2.kd)
            if k == 260:
                ref.reset()
                fx.reset()
            assert fx.integrator == ref.integrator
    assert n_vec >= 100_000


@pytest.mark.parametrize("aw", ["clamping", "backcalc"])
def test_vectorized_equals_scalar(aw: str) -> None:
    rng = np.random.default_rng(1)
    pid = FixedPID(
        3000,
        200,
        4000,
        frac=10,
        out_min=-500,
        out_max=500,
        i_limit=300,
        d_shift=3,
        anti_windup=aw,
        kb=512,
    )
    sp = rng.integers(-5000, 5000, size=(50, 200))
    y = rng.integers(-5000, 5000, size=(50, 200))
    out = pid.simulate(sp, y)
    for r in range(0, 50, 7):
        pid.reset()
        assert [pid.step(int(a), int(b)) for a, b in zip(sp[r], y[r], strict=True)] == out[
            r
        ].tolist()


def test_backcalc_limits_windup() -> None:
    clamp = FixedPID(1024, 100, 0, frac=10, out_min=0, out_max=100, i_limit=100000 >> 10, d_shift=0)
    back = FixedPID(
        1024,
        100,
        0,
        frac=10,
        out_min=0,
        out_max=100,
        i_limit=100000 >> 10,
        d_shift=0,
        anti_windup="backcalc",
        kb=1024,
    )
    for _ in range(200):
        clamp.step(1000, 0)
        back.step(1000, 0)
    # back-calculation drives i to out - p (bounded by i_lim); clamping freezes it
    assert back.integrator == -back.i_lim
    assert clamp.integrator == 0


def test_bumpless_gain_change() -> None:
    pid = FixedPID(2048, 20, 0, frac=12, out_min=-2000, out_max=2000, i_limit=2000, d_shift=0)
    for _ in range(50):
        before = pid.step(300, 100)
    pid.set_gains(8192, 20, 0)
    pid2 = FixedPID(8192, 20, 0, frac=12, out_min=-2000, out_max=2000, i_limit=2000, d_shift=0)
    after = pid.step(300, 100)
    assert abs(after - before) <= 2
    assert abs(pid2.step(300, 100) - before) > 100


def test_from_continuous_and_twin() -> None:
    pid = FixedPID.from_continuous(
        2.0, 50.0, 0.001, dt=0.001, tf=0.003, out_min=-1000, out_max=1000
    )
    assert pid.d_shift == 2
    twin = pid.twin()
    diffs = [abs(pid.step(100, k // 10) - twin.step(100.0, float(k // 10))) for k in range(500)]
    assert max(diffs) <= 2


def test_bad_parameters() -> None:
    with pytest.raises(TypeError):
        FixedPID(1, 1, 1, gain=3)
    with pytest.raises(ParameterError):
        FixedPID(70000, 1, 1)
    with pytest.raises(ParameterError):
        FixedPID(1, 1, 1, out_min=5, out_max=5)
    with pytest.raises(ParameterError):
        FixedPID(1, 1, 1, anti_windup="none")
    with pytest.raises(ParameterError):
        FixedPID.from_continuous(float("nan"), 1.0, 0.0, dt=0.001)
    with pytest.raises(ParameterError, match="bits"):
        FixedPID.from_continuous(100.0, 1.0, 0.0, dt=0.001, frac=12)
