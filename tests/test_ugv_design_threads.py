"""The UGV controller payload does not depend on the BLAS thread count or the CPU affinity.

Three cold builds, each a fresh process with its own empty design cache: the libraries' own
thread count (two OpenBLAS threads on the 2-vCPU machine), one thread (``threadpoolctl`` around
the build) and the process pinned to one CPU (``os.sched_setaffinity`` before numpy is loaded:
OpenBLAS then starts one thread). Before the fix the three gave different payloads (SHA-256
a0008b79 / fdbd9d11 / 55628fd7, 2026-12-17): a one-ulp difference in the Tustin step turned
into another balanced realization. ~10 s of CPU per build; the three run at once.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

CODE = """
import hashlib, json, os, sys
mode = sys.argv[1]
if mode == "pinned":
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
from contextlib import nullcontext
import scipy.linalg
from threadpoolctl import threadpool_info, threadpool_limits
ctx = threadpool_limits(limits=1, user_api="blas") if mode == "one" else nullcontext()
with ctx:
    threads = max(d["num_threads"] for d in threadpool_info() if d["user_api"] == "blas")
    from rigs.ugv.realize import controller_payload
    p = controller_payload()
ints = [[t[1] for st in p[law]["program"]["statements"] for t in st["terms"]] for law in p]
print(json.dumps({"threads": threads,
                  "sha256": hashlib.sha256(json.dumps(p, sort_keys=True).encode()).hexdigest(),
                  "coefs": ints}))
"""

MODES = ("default", "one", "pinned")


@pytest.fixture(scope="module")
def builds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, object]]:
    procs = {}
    for mode in MODES:
        cache = tmp_path_factory.mktemp(f"uD_cache_{mode}")
        env = {**os.environ, "PYTHONPATH": str(ROOT), "HILGATE_DESIGN_CACHE": str(cache)}
        env.pop("HILGATE_DESIGN_BLAS_THREADS", None)
        env.pop("OPENBLAS_NUM_THREADS", None)
        env.pop("OMP_NUM_THREADS", None)
        procs[mode] = subprocess.Popen([sys.executable, "-c", CODE, mode], cwd=ROOT, env=env,
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                       text=True)
    out: dict[str, dict[str, object]] = {}
    for mode, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=600)
        assert proc.returncode == 0, f"{mode}: {stderr[-800:]}"
        out[mode] = json.loads(stdout.strip().splitlines()[-1])
    return out


def test_the_modes_ran_with_the_thread_counts_they_claim(
        builds: dict[str, dict[str, object]]) -> None:
    assert builds["one"]["threads"] == 1 and builds["pinned"]["threads"] == 1
    cpus = len(os.sched_getaffinity(0))
    if cpus >= 2:  # else "default" is one thread too and the test compares less
        assert int(str(builds["default"]["threads"])) >= 2


def test_same_integer_coefficients_and_payload_for_every_thread_count(
        builds: dict[str, dict[str, object]]) -> None:
    ref = builds["one"]
    for mode in MODES:
        assert builds[mode]["coefs"] == ref["coefs"], f"{mode}: other Q-format integers"
        assert builds[mode]["sha256"] == ref["sha256"], f"{mode}: another payload"
