"""The CMG controller payload does not depend on the BLAS thread count or the CPU affinity, and
its integer program does not move under one-ulp changes of the discretized controller.

Threads: three cold builds, each a fresh process with its own empty design cache (the
libraries' own thread count, i.e. two OpenBLAS threads on the 2-vCPU machine; one thread by
``threadpoolctl``; the process pinned to one CPU before numpy loads). Before the fix they agreed
by luck (c56cbebb..., 2026-12-17), but the realization was fragile: see the next test.

One ulp: every entry of ``K2d``'s A and B (in counts) moved by −1, 0 or +1 ulp at random, four
times. The toolchain's modal form of the old build changed 40-45 of ~60 integers (terms
appearing and vanishing, coefficients by up to 1e8 counts: the integrators' eigenbasis
rotated, eigenvector signs flipped, round-off couplings of 1e-16 kept as terms; 2026-12-17);
the canonical block-modal coordinates (:func:`rigs.cmg.firmware.canonical_coordinates`) change
none, and their float coefficients move by < 1e-3 of a coefficient LSB (measured ~8e-4).
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from design_builds import MODES, build_modes


@pytest.fixture(scope="module")
def builds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, object]]:
    return build_modes(
        tmp_path_factory, "cD", "from rigs.cmg.firmware import controller_payload",
        '[t[1] for st in p["program"]["statements"] for t in st["terms"]]')


def test_the_modes_ran_with_the_thread_counts_they_claim(
        builds: dict[str, dict[str, object]]) -> None:
    assert builds["one"]["threads"] == 1 and builds["pinned"]["threads"] == 1
    if len(os.sched_getaffinity(0)) >= 2:  # else "default" is one thread too
        assert int(str(builds["default"]["threads"])) >= 2


def test_same_program_and_payload_for_every_thread_count(
        builds: dict[str, dict[str, object]]) -> None:
    ref = builds["one"]
    for mode in MODES:
        assert builds[mode]["coefs"] == ref["coefs"], f"{mode}: other Q-format integers"
        assert builds[mode]["sha256"] == ref["sha256"], f"{mode}: another payload"


def _terms(real: object) -> dict[str, tuple[int, int]]:
    prog = real.program  # type: ignore[attr-defined]
    return {t.name: (t.coef, t.rshift) for st in prog.statements for t in st.terms}


def _floats(real: object) -> dict[str, float]:
    graph = real.graph  # type: ignore[attr-defined]
    return {nm: w for st in graph.statements for _, w, nm in st.terms}


def test_one_ulp_changes_of_k2d_leave_the_integer_program_unchanged() -> None:
    import control as ct

    from rigs.cmg.design import controller_in_counts
    from rigs.cmg.firmware import canonical_coordinates, canonical_counts, hinf_design, realize

    _, _, u = canonical_counts()
    k = controller_in_counts(hinf_design().K2d)
    a, b = np.asarray(k.A, dtype=float), np.asarray(k.B, dtype=float)
    ref = realize(canonical_coordinates(k, u)[0], u)
    ref_terms, ref_floats = _terms(ref), _floats(ref)
    rng = np.random.default_rng(2)
    for _ in range(4):
        moved = []
        for m in (a, b):
            step = rng.integers(-1, 2, m.shape)
            moved.append(np.where(step > 0, np.nextafter(m, np.inf),
                                  np.where(step < 0, np.nextafter(m, -np.inf), m)))
        assert not np.array_equal(moved[0], a)
        real = realize(canonical_coordinates(ct.ss(moved[0], moved[1], k.C, k.D, k.dt), u)[0], u)
        assert _terms(real) == ref_terms
        fl = _floats(real)
        assert fl.keys() == ref_floats.keys()
        lsb_moves = [abs(fl[n] - w) / abs(w) * 2.0**23 for n, w in ref_floats.items() if w]
        assert max(lsb_moves) < 1e-2  # coefficient LSBs (24-bit coefficients)
