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

Usage::

    python benchmarks/bench_design_threads.py [--repeat 3] [--designs ugv,cmg] [--out f.json]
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--repeat", type=int, default=3, help="builds per design and mode")
    ap.add_argument("--designs", default="ugv", help="comma-separated: ugv, cmg")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    a = ap.parse_args(argv)
    names = a.designs.split(",")
    if a.repeat < 1 or any(n not in DESIGNS for n in names):
        ap.error(f"--repeat >= 1 and --designs from {sorted(DESIGNS)}")
    doc: dict[str, Any] = {
        "benchmark": "bench_design_threads",
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()), "cpu_model": cpu_model(),
        "cpus": os.cpu_count(), "python": platform.python_version(),
        "loadavg_before": os.getloadavg(), "repeat": a.repeat, "designs": {}}
    for name in names:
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
    doc["loadavg_after"] = os.getloadavg()
    return emit_json(doc, a.out, indent=1)


if __name__ == "__main__":
    sys.exit(main())
