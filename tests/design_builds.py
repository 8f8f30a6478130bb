"""A rig's controller payload built in fresh processes, one per BLAS thread mode (the default
count, one thread via threadpoolctl, the process pinned to one CPU), each with an empty design
cache: what ``tests/test_ugv_design_threads.py`` and ``tests/test_cmg_design_threads.py``
compare."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parent.parent

MODES = ("default", "one", "pinned")

# {payload}: the import of ``controller_payload``; {coefs}: an expression of the payload ``p``
# listing its integer coefficients
CODE = """
import hashlib, json, os, sys
mode = sys.argv[1]
if mode == "pinned":
    os.sched_setaffinity(0, {{min(os.sched_getaffinity(0))}})
from contextlib import nullcontext
import scipy.linalg
from threadpoolctl import threadpool_info, threadpool_limits
ctx = threadpool_limits(limits=1, user_api="blas") if mode == "one" else nullcontext()
with ctx:
    threads = max(d["num_threads"] for d in threadpool_info() if d["user_api"] == "blas")
    {payload}
    p = controller_payload()
ints = {coefs}
print(json.dumps({{"threads": threads,
                  "sha256": hashlib.sha256(json.dumps(p, sort_keys=True).encode()).hexdigest(),
                  "coefs": ints}}))
"""


def build_modes(tmp_path_factory: pytest.TempPathFactory, prefix: str, payload: str,
                coefs: str) -> dict[str, dict[str, object]]:
    """Per mode: the build's BLAS thread count, payload SHA-256 and integer coefficients.

    :param prefix: the temporary cache folders' name prefix.
    :param payload: the line importing ``controller_payload``.
    :param coefs: an expression of the payload ``p`` giving its integer coefficients.
    """
    code = CODE.format(payload=payload, coefs=coefs)
    return run_fresh(code, MODES, lambda mode: tmp_path_factory.mktemp(f"{prefix}_cache_{mode}"))


def run_fresh(code: str, modes: Sequence[str], cache_for: Callable[[str], Path]
              ) -> dict[str, dict[str, Any]]:
    """Run ``code`` once per mode (``sys.argv[1]``), each in a fresh process at once with the
    design cache ``cache_for(mode)`` and no BLAS thread settings from the environment; per
    mode, the JSON document its last output line holds."""
    procs = {}
    for mode in modes:
        env = {**os.environ, "PYTHONPATH": str(ROOT),
               "HILGATE_DESIGN_CACHE": str(cache_for(mode))}
        for var in ("HILGATE_DESIGN_BLAS_THREADS", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
            env.pop(var, None)
        procs[mode] = subprocess.Popen([sys.executable, "-c", code, mode], cwd=ROOT, env=env,
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                       text=True)
    out: dict[str, dict[str, Any]] = {}
    for mode, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=600)
        assert proc.returncode == 0, f"{mode}: {stderr[-800:]}"
        out[mode] = json.loads(stdout.strip().splitlines()[-1])
    return out
