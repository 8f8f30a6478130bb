"""Cold design builds with the BLAS libraries' own thread count, one thread, and pinned, in one run.

Each build is a fresh ``python -c`` process with an empty design cache
(``HILGATE_DESIGN_CACHE`` = a new temporary folder) that builds one shipped design
(``controller_payload()`` of the UGV or CMG rig) in one of three modes, alternating:
``default_threads`` (``HILGATE_DESIGN_BLAS_THREADS`` = 0: OpenBLAS's own count, one thread per
core), ``one_thread`` (= 1, ``threadpoolctl``) and ``pinned`` (the process's CPU affinity set
to one CPU before it starts, as a node pinned by the placement: OpenBLAS then starts one
thread). Measured: wall (monotonic) and CPU (user + system, ``RUSAGE_CHILDREN``) of the
process, import included, the payload's SHA-256 and the SHA-256 of its integer programs only
(the Q-format coefficients the firmware runs). Medians over ``--repeat``. (The UGV build runs
on one BLAS thread whatever the mode since 2026-12-17: :mod:`rigs.ugv.realize`.)

``--ulp-trials N`` adds, in this process, N one-ulp perturbations of the CMG's ``K2d`` (in
counts: every entry of A and B moved by −1, 0 or +1 ulp at random, seed ``--seed``) through
the old build (the toolchain's ``form="modal"`` on ``K2d`` as it is) and the shipped one
(:func:`rigs.cmg.firmware.canonical_coordinates`, ``form="given"``): per trial, the integer
terms changed, added or dropped, the largest change of a coefficient that kept its shift, and
(shipped build) the largest move of a float coefficient in coefficient LSBs.

Usage::

    python benchmarks/bench_design_threads.py [--repeat 3] [--designs ugv,cmg] [--ulp-trials 0]
        [--seed 2] [--out f.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from hil.bench.report import cpu_model, emit_json

ROOT = Path(__file__).resolve().parent.parent
DESIGNS = {"ugv": "rigs.ugv.realize", "cmg": "rigs.cmg.firmware"}
CODE = ("import hashlib, json, importlib; m = importlib.import_module({mod!r}); "
        "p = m.controller_payload(); "
        "progs = [v['program'] for v in p.values() if isinstance(v, dict) and 'program' in v] "
        "if 'program' not in p else [p['program']]; "
        "h = lambda x: hashlib.sha256(json.dumps(x, sort_keys=True).encode()).hexdigest(); "
        "print(h(p), h(progs))")
MODES = (("default_threads", 0, False), ("one_thread", 1, False), ("pinned", 0, True))


def _pin_to_one_cpu() -> None:
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def build_once(design: str, threads: int, pinned: bool = False) -> dict[str, Any]:
    """One cold build of ``design`` with ``threads`` BLAS threads (0: no limit), the process
    pinned to one CPU if ``pinned``."""
    folder = Path(tempfile.mkdtemp(prefix="sp_design_"))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HILGATE_DESIGN_CACHE": str(folder),
           "HILGATE_DESIGN_BLAS_THREADS": str(threads)}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    try:
        proc = subprocess.run([sys.executable, "-c", CODE.format(mod=DESIGNS[design])],
                              cwd=ROOT, env=env, capture_output=True, text=True, timeout=900,
                              preexec_fn=_pin_to_one_cpu if pinned else None)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    wall = time.monotonic() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if proc.returncode != 0:
        return {"error": proc.stderr[-400:]}
    payload_sha, program_sha = proc.stdout.split()[-2:]
    return {"wall_s": round(wall, 3), "cpu_s": round(cpu, 3), "sha256": payload_sha,
            "program_sha256": program_sha}


def _terms(real: Any) -> dict[str, tuple[int, int]]:
    return {t.name: (t.coef, t.rshift) for st in real.program.statements for t in st.terms}


def _compare(ref: Any, real: Any) -> dict[str, Any]:
    a, b = _terms(ref), _terms(real)
    names = set(a) | set(b)
    same_shift = [abs(a[n][0] - b[n][0]) for n in set(a) & set(b) if a[n][1] == b[n][1]]
    fa = {nm: w for st in ref.graph.statements for _, w, nm in st.terms}
    fb = {nm: w for st in real.graph.statements for _, w, nm in st.terms}
    moves = [abs(fb[n] - w) / abs(w) * 2.0**23 for n, w in fa.items() if w and n in fb]
    return {"terms": len(b), "terms_ref": len(a),
            "changed": sum(a.get(n) != b.get(n) for n in names),
            "added_or_dropped": len(set(a) ^ set(b)),
            "max_coef_change_same_shift": max(same_shift, default=0),
            "max_float_move_lsb": max(moves, default=0.0)}


def ulp_trials(trials: int, seed: int) -> dict[str, Any]:
    """One-ulp perturbations of the CMG's ``K2d`` through the old and the shipped build."""
    import control as ct
    import numpy as np

    from controllers.fixedpoint import QFormat, state_space
    from rigs.cmg.design import controller_in_counts
    from rigs.cmg.firmware import canonical_coordinates, canonical_counts, hinf_design, realize

    _, _, u = canonical_counts()
    k = controller_in_counts(hinf_design().K2d)

    def old(sys_: Any) -> Any:
        return state_space(sys_, form="modal", word=24, coef_word=24, acc_word=62,
                           in_format=QFormat(24, 0), out_format=QFormat(16, 0), ranges="sim",
                           u_sim=u, guard_bits=1)

    def new(sys_: Any) -> Any:
        return realize(canonical_coordinates(sys_, u)[0], u)

    builds = {"toolchain_modal": old, "canonical": new}
    refs = {name: f(k) for name, f in builds.items()}
    rng = np.random.default_rng(seed)
    out: dict[str, list[dict[str, Any]]] = {name: [] for name in builds}
    for _ in range(trials):
        mats = []
        for m in (np.asarray(k.A, dtype=float), np.asarray(k.B, dtype=float)):
            step = rng.integers(-1, 2, m.shape)
            mats.append(np.where(step > 0, np.nextafter(m, np.inf),
                                 np.where(step < 0, np.nextafter(m, -np.inf), m)))
        moved = ct.ss(mats[0], mats[1], k.C, k.D, k.dt)
        for name, f in builds.items():
            try:
                out[name].append(_compare(refs[name], f(moved)))
            except (ArithmeticError, ValueError) as exc:  # the old build can fail outright
                out[name].append({"error": f"{type(exc).__name__}: {exc}"})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--repeat", type=int, default=3, help="builds per design and mode")
    ap.add_argument("--designs", default="ugv", help="comma-separated: ugv, cmg")
    ap.add_argument("--ulp-trials", type=int, default=0, help="CMG one-ulp trials (0: none)")
    ap.add_argument("--seed", type=int, default=2, help="seed of the one-ulp trials")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    a = ap.parse_args(argv)
    names = [n for n in a.designs.split(",") if n]
    if a.repeat < 0 or a.ulp_trials < 0 or any(n not in DESIGNS for n in names):
        ap.error(f"--repeat >= 0, --ulp-trials >= 0 and --designs from {sorted(DESIGNS)}")
    doc: dict[str, Any] = {
        "benchmark": "bench_design_threads",
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()), "cpu_model": cpu_model(),
        "cpus": os.cpu_count(), "python": platform.python_version(),
        "loadavg_before": os.getloadavg(), "repeat": a.repeat, "designs": {}}
    for name in names if a.repeat else []:
        runs: dict[str, list[dict[str, Any]]] = {mode: [] for mode, _, _ in MODES}
        for _ in range(a.repeat):
            for mode, threads, pinned in MODES:
                r = build_once(name, threads, pinned)
                print(f"{name} {mode}: {json.dumps(r)}", file=sys.stderr, flush=True)
                runs[mode].append(r)
        out: dict[str, Any] = {}
        for mode, rs in runs.items():
            ok = [r for r in rs if "error" not in r]
            out[mode] = {
                "runs_ok": len(ok),
                "wall_s": round(statistics.median(r["wall_s"] for r in ok), 3) if ok else None,
                "cpu_s": round(statistics.median(r["cpu_s"] for r in ok), 3) if ok else None,
                "errors": [r["error"] for r in rs if "error" in r]}
        digests = {r["sha256"] for rs in runs.values() for r in rs if "sha256" in r}
        programs = {r["program_sha256"] for rs in runs.values() for r in rs if "sha256" in r}
        out["same_payload"] = len(digests) == 1
        out["same_programs"] = len(programs) == 1
        out["payload_sha256"] = {mode: sorted({r["sha256"][:8] for r in rs if "sha256" in r})
                                 for mode, rs in runs.items()}
        doc["designs"][name] = out
    if a.ulp_trials:
        doc["cmg_one_ulp"] = ulp_trials(a.ulp_trials, a.seed)
    doc["loadavg_after"] = os.getloadavg()
    return emit_json(doc, a.out, indent=1)


if __name__ == "__main__":
    sys.exit(main())
