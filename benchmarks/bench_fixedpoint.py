"""Fixed-point toolchain benchmarks; prints JSON (medians of several repetitions).

python benchmarks/bench_fixedpoint.py
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np


def _median_ns(fn: Callable[[], None], n_inner: int, reps: int = 7) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter_ns()
        fn()
        times.append((time.perf_counter_ns() - t0) / n_inner)
    return statistics.median(times)


def bench_pid(n: int = 20_000) -> dict[str, Any]:
    from controllers.fixedpoint import FixedPID
    from controllers.pid import FloatPID, IntPID, PIDGains

    rng = np.random.default_rng(0)
    sp = [int(v) for v in rng.integers(0, 1000, n)]
    ys = [int(v) for v in rng.integers(0, 1000, n)]
    spf = [float(v) for v in sp]
    yf = [float(v) for v in ys]
    fixed = FixedPID(2000, 30, 9000, frac=12)
    intpid = IntPID(PIDGains(2000, 30, 9000, 12))
    twin = fixed.twin()
    flt = FloatPID(2000 / 4096, 30 / 4096, 9000 / 4096)

    def run_int(c: Any, a: list[int], b: list[int]) -> Callable[[], None]:
        def f() -> None:
            step = c.step
            for x, y in zip(a, b, strict=True):
                step(x, y)

        return f

    res = {
        "fixedpid_step_ns": _median_ns(run_int(fixed, sp, ys), n),
        "intpid_step_ns": _median_ns(run_int(intpid, sp, ys), n),
        "float_twin_step_ns": _median_ns(run_int(twin, spf, yf), n),  # type: ignore[arg-type]
        "floatpid_step_ns": _median_ns(run_int(flt, spf, yf), n),  # type: ignore[arg-type]
    }
    res["fixed_over_float_twin"] = res["fixedpid_step_ns"] / res["float_twin_step_ns"]
    res["intpid_over_floatpid"] = res["intpid_step_ns"] / res["floatpid_step_ns"]
    return res


def bench_fxpmath(n: int = 200) -> dict[str, Any]:
    """The same PID arithmetic (Q3.12 data, Q19.12 accumulator, saturating) in fxpmath."""
    try:
        from fxpmath import Fxp
    except ImportError:
        return {"fxpmath": "not installed"}
    from controllers.fixedpoint import FixedPID

    rng = np.random.default_rng(0)
    sp = [int(v) for v in rng.integers(0, 1000, n)]
    ys = [int(v) for v in rng.integers(0, 1000, n)]
    d16 = dict(signed=True, n_word=16, n_frac=0, overflow="saturate", rounding="floor")
    a32 = dict(signed=True, n_word=32, n_frac=12, overflow="saturate", rounding="floor")
    kp, ki, kd = (
        Fxp(2000 / 4096, **{**d16, "n_frac": 12}),
        Fxp(30 / 4096, **{**d16, "n_frac": 12}),
        Fxp(9000 / 4096, **{**d16, "n_frac": 12}),
    )

    def run() -> None:
        i = Fxp(0, **a32)
        d = Fxp(0, **a32)
        y_prev = ys[0]
        for s, y in zip(sp, ys, strict=True):
            e = Fxp(s - y, **d16)
            p = Fxp(kp * e, **a32)
            ic = Fxp(i + ki * e, **a32)
            dr = Fxp(-(kd * Fxp(y - y_prev, **d16)), **a32)
            d = Fxp(d + (dr - d) * 0.25, **a32)
            acc = Fxp(p + ic + d, **a32)
            u = int(Fxp(acc + 0.5, **{**a32, "n_frac": 0}).get_val())
            if 0 <= u <= 1023:
                i = ic
            y_prev = y
        return None

    fx_ns = _median_ns(run, n, reps=3)
    fixed = FixedPID(2000, 30, 9000, frac=12)

    def run_fixed() -> None:
        for s, y in zip(sp, ys, strict=True):
            fixed.step(s, y)

    ours = _median_ns(run_fixed, n, reps=25)
    return {"fxpmath_pid_step_ns": fx_ns, "fixedpid_step_ns": ours, "speedup": fx_ns / ours}


def bench_ss8(n: int = 2000, batch: int = 1000) -> dict[str, Any]:
    import control

    from controllers.fixedpoint import discretize, state_space

    w = 2 * np.pi * 40.0
    poles = [w * np.exp(1j * np.pi * (0.5 + (2 * k + 1) / 16)) for k in range(8)]
    real = state_space(discretize(control.tf([w**8], np.real(np.poly(poles))), 0.001, "tustin"))
    rng = np.random.default_rng(0)
    u = [int(v) for v in rng.integers(-32768, 32768, n)]

    def run() -> None:
        step = real.step
        for v in u:
            step(v)

    scalar = _median_ns(run, n, reps=5)
    ub = rng.integers(-32768, 32768, size=(batch, 200))

    def run_vec() -> None:
        real.simulate(ub)

    vec = _median_ns(run_vec, batch * 200, reps=5)
    return {
        "order": real.order,
        "kind": real.kind,
        "scalar_ns_per_step": scalar,
        "vectorized_ns_per_step": vec,
        "vectorized_batch": batch,
    }


def main() -> None:
    """Run all benchmarks and print one JSON object."""
    out = {"pid": bench_pid(), "fxpmath": bench_fxpmath(), "state_space_order8": bench_ss8()}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
