"""The UGV controller payload does not depend on the BLAS thread count or the CPU affinity.

Three cold builds, each a fresh process with its own empty design cache: the libraries' own
thread count (two OpenBLAS threads on the 2-vCPU machine), one thread (``threadpoolctl`` around
the build) and the process pinned to one CPU (``os.sched_setaffinity`` before numpy is loaded:
OpenBLAS then starts one thread). Before the fix the three gave different payloads (SHA-256
a0008b79 / fdbd9d11 / 55628fd7, 2026-12-17): a one-ulp difference in the Tustin step turned
into another balanced realization. ~10 s of CPU per build; the three run at once.
"""

from __future__ import annotations

import os

import pytest
from design_builds import MODES, build_modes


@pytest.fixture(scope="module")
def builds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, object]]:
    return build_modes(
        tmp_path_factory, "uD", "from rigs.ugv.realize import controller_payload",
        '[[t[1] for st in p[law]["program"]["statements"] for t in st["terms"]] for law in p]')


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
