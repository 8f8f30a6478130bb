"""Steps through the C kernels (:mod:`hil.native`) against the Python steps, in one run:
µs per step for the CMG plant (``CMGBusPlant.advance``, 2 RK4 sub-steps, the scenario's
4.42 ms), the OS4 bench (``OS4BenchPlant.advance``, 4 sub-steps of the 1 ms step), one OS4
propulsion group (``OS4MotorPlant.advance``, 4 sub-steps of 1 ms) and the CMG's H∞ program
(``ProgramRunner.step_vec``, 11 states, inputs inside their formats), each as the median of
``--repeat`` timed blocks of ``--steps`` steps, alternating the two. Each block also checks
that both gave the same state, bit for bit (``same_state``).

The JSON has the CPU model, the core count, the load average before and after, the UTC date,
whether the kernels loaded, and every sample.

Usage::

    python benchmarks/bench_kernels.py [--repeat 7] [--steps 5000] [--out kernels.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from hil.bench.report import cpu_model

Made = tuple[Callable[[], None], Callable[[], list[str]], bool]


def _cmg(native: bool) -> Made:
    from rigs.cmg.plant_io import CMGBusPlant

    p = CMGBusPlant(brakes=0, state=[0.0] * 7 + [41.9])
    if not native:
        p.plant._kernel = None
    p.dac3, p.dac4 = 1200, 9000

    def step() -> None:
        p.advance(0.00442)

    return step, lambda: [v.hex() for v in p.plant.state_values], p.plant._kernel is not None


def _os4(native: bool) -> Made:
    from rigs.os4.plant import OS4BenchPlant

    p = OS4BenchPlant(initial_angles=(0.2, -0.1, 0.05), hold_s=0.0, omega0=300.0,
                      native=native)
    p.duty = [400, 420, 380, 410]

    def step() -> None:
        p.advance(0.001)

    return (step, lambda: [v.hex() for v in (*p.eta, *p.eta_dot, *p.omega_m, *p.theta_m)],
            p._kernel is not None)


def _motor(native: bool) -> Made:
    from rigs.os4.motor import OS4MotorPlant

    p = OS4MotorPlant(substeps=4, omega0=300.0, native=native)
    k = [0]

    def step() -> None:
        k[0] += 1
        if k[0] % 100 == 0:  # a new duty every 100 steps, as speed steps come
            p.duty = (k[0] * 37) % 1024
        p.advance(0.001)

    return step, lambda: [p.omega.hex(), p.theta.hex()], p._kernel is not None


def _cmg_program(native: bool) -> Made:
    from controllers.fixedpoint.native import runner
    from controllers.fixedpoint.program_io import program_from_dict
    from rigs.cmg.firmware import controller_payload

    r = runner(program_from_dict(controller_payload()["program"]), native=native)
    k = [0]

    def step() -> None:
        k[0] += 1
        i = k[0]
        r.step_vec([(i * 37) % 2001 - 1000, (i * 53) % 2001 - 1000, (i * 11) % 401 - 200,
                    (i * 7) % 401 - 200])

    def state() -> list[str]:
        return [str(v) for v in r.states()]

    return step, state, r._kernel is not None


PLANTS = {"cmg_ecp750": _cmg, "os4_bench": _os4, "os4_motor": _motor,
          "cmg_hinf_program": _cmg_program}


def bench(repeat: int, steps: int) -> dict[str, Any]:
    """Time every plant both ways (see the module docstring)."""
    out: dict[str, Any] = {}
    for name, make in PLANTS.items():
        samples: dict[str, list[float]] = {"python": [], "native": []}
        same = True
        loaded = True
        for r in range(repeat):
            order = ("python", "native") if r % 2 == 0 else ("native", "python")
            states = {}
            for mode in order:
                step, state, has_kernel = make(mode == "native")
                if mode == "native":
                    loaded = loaded and has_kernel
                t0 = time.perf_counter()
                for _ in range(steps):
                    step()
                samples[mode].append((time.perf_counter() - t0) / steps * 1e6)
                states[mode] = state()
            same = same and states["python"] == states["native"]
        py, nat = statistics.median(samples["python"]), statistics.median(samples["native"])
        out[name] = {"python_us_per_step": round(py, 2), "native_us_per_step": round(nat, 2),
                     "speedup": round(py / nat, 2), "same_state": same,
                     "kernel_loaded": loaded,
                     "samples_us": {k: [round(v, 2) for v in vs] for k, vs in samples.items()}}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    if a.repeat < 1 or a.steps < 1:
        ap.error("--repeat and --steps must be >= 1")
    doc: dict[str, Any] = {
        "benchmark": "bench_kernels",
        "date_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "cpu_model": cpu_model(), "cpus": os.cpu_count(), "python": platform.python_version(),
        "loadavg_before": list(os.getloadavg()), "repeat": a.repeat, "steps": a.steps,
    }
    doc["plants"] = bench(a.repeat, a.steps)
    doc["loadavg_after"] = list(os.getloadavg())
    text = json.dumps(doc, indent=1)
    if a.out is not None:
        a.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
