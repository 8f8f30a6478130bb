"""The UGV designs: the two linear models, the weight search's result, b(Ps, C), the discrete
closed loop and the fixed-point program against its float matrices (from the design cache)."""

from __future__ import annotations

import math

import control as ct
import numpy as np
import pytest

from controllers.fixedpoint.program import ProgramRunner
from controllers.fixedpoint.program_io import program_from_dict
from rigs.ugv.design import EPS_BAR, W_HI, W_LO, b_margin, jacobian_model, rfl_model
from rigs.ugv.plant import TS, UGVParams
from rigs.ugv.realize import LAWS, controller_payload

P = UGVParams()


def test_rfl_and_jacobian_models_coincide_and_match_eq_29() -> None:
    r, j = rfl_model(lag=False), jacobian_model(lag=False)
    want = np.array([[0.0, 1.0], [P.M * P.g * P.r_w / P.I_xx, 0.0]])
    assert np.asarray(r.A) == pytest.approx(want)
    assert np.asarray(j.A) == pytest.approx(want, abs=1e-6)
    assert np.asarray(r.B) == pytest.approx(np.asarray(j.B))
    rl, jl = rfl_model(), jacobian_model()
    assert rl.nstates == 4
    w = np.logspace(-2, 3, 50)
    fr, fj = (np.asarray(m(1j * w)).reshape(-1) for m in (rl, jl))
    assert np.max(np.abs(fr - fj) / np.abs(fr)) < 1e-6
    # DC gain of the lagged model: −1/(M g r_w) (an unstable static gain)
    assert float(np.real(ct.dcgain(rl))) == pytest.approx(-1.0 / (P.M * P.g * P.r_w))


def test_b_margin_of_known_loops() -> None:
    assert b_margin(ct.tf([1], [1, 0]), ct.tf([1], [1])) == pytest.approx(1 / math.sqrt(2),
                                                                          rel=1e-6)
    assert b_margin(ct.tf([1], [1, -1]), ct.tf([0.5], [1])) == 0.0  # closed loop unstable


@pytest.mark.parametrize("law", LAWS)
def test_design_facts_meet_the_procedure(law: str) -> None:
    d = controller_payload()[law]["design"]
    assert d["search"]["objective"] == "margin"
    assert d["b_Ps_C"] >= EPS_BAR * (1 - 1e-6) and d["b_Ps_C"] >= d["eps"] * (1 - 1e-6)
    assert d["eps"] == pytest.approx(d["eps_max"] / 1.1)
    # the margin reading on the model with the actuator lags: 0.4465 against the paper's 0.4608
    assert d["paper_b"] == 0.4608 and 0.43 <= d["b_Ps_C"] <= 0.4608
    w = d["W1"]
    assert len(w["poles"]) == len(w["zeros"]) == 4
    for c in (*w["poles"], *w["zeros"]):
        assert W_LO * (1 - 1e-9) <= c <= W_HI * (1 + 1e-6)
    assert d["search"]["max_gradient_db_dec"] <= 60.0
    assert d["W2"]["corner_rad_s"] == 50.0
    other = controller_payload()[LAWS[1 - LAWS.index(law)]]["design"]
    assert d["b_Ps_C"] == pytest.approx(other["b_Ps_C"], abs=1e-6)


def test_loop_margins_on_the_lagged_model() -> None:
    """The shipped controller on the roll model with the actuator lags (the loop the rig
    closes): phase margin >= 45 deg (b(Ps, C) = 0.45 guarantees >= 2 asin(b) = 53 deg for the
    shaped loop), and its slowest closed-loop pole faster than 3 rad/s (settling)."""
    k = controller_payload()["rfl"]["kd"]
    kd = ct.ss(*(np.asarray(k[n]) for n in "ABCD"), TS)
    g = ct.sample_system(rfl_model(), TS, "zoh")
    g_counts = ct.ss(g.A, g.B, np.asarray(g.C) * 65536 / 4096, g.D, TS)
    _, pm, _, _, _, _ = ct.stability_margins(ct.series(g_counts, kd))
    assert pm >= 45.0
    poles = ct.feedback(g_counts, kd).poles()
    slowest = float(np.min(-np.log(np.abs(poles)) / TS))
    assert slowest > 3.0


def test_search_refuses_an_unknown_objective() -> None:
    from hil.errors import ConfigError
    from rigs.ugv.design import search_weights, w1_text

    with pytest.raises(ConfigError, match="objective"):
        search_weights(rfl_model(), objective="fast")  # type: ignore[arg-type]
    assert w1_text(2.0, (100.0, 100.0, 3.5), (7.0,)) == "2(s+7)/((s+3.5)(s+100)²)"


@pytest.mark.parametrize("law", LAWS)
def test_discrete_closed_loop_is_stable_with_the_actuator_lags(law: str) -> None:
    k = controller_payload()[law]["kd"]
    kc = ct.ss(*(np.asarray(k[n]) for n in "ABCD"), TS)
    gd = ct.sample_system(rfl_model(), TS, "zoh")
    g_counts = ct.ss(gd.A, gd.B, np.asarray(gd.C) * 65536 / 4096, gd.D, TS)  # Q12 N·m → Q16
    cl = ct.feedback(g_counts, kc)
    assert np.max(np.abs(cl.poles())) < 1.0


@pytest.mark.parametrize("law", LAWS)
def test_fixed_point_program_tracks_its_float_matrices(law: str) -> None:
    pl = controller_payload()[law]
    prog = ProgramRunner(program_from_dict(pl["program"]), pl["kind"])
    a, b, c, d = (np.asarray(pl["kd"][n], dtype=float) for n in "ABCD")
    x = np.zeros(a.shape[0])
    t = np.arange(2000) * TS
    e = np.round(0.01 * 65536 * np.sin(2 * np.pi * 0.5 * t) * np.exp(-t))  # 10 mrad, counts
    worst = 0.0
    for ek in e:
        yf = float((c @ x + d[:, 0] * ek)[0])
        x = a @ x + b[:, 0] * ek
        yq = prog.step_vec([int(ek)])[0]
        worst = max(worst, abs(yq - yf))
    assert worst < 8.0  # Q12 N·m counts: < 2 mN·m (0.04 % of the 4.7 N·m authority)
    r = pl["design"]["realization"]
    # canonical balanced coordinates truncated at σ >= 1e-6·σ₁ (rigs/ugv/realize.py): 9 of the
    # 14 states, the transfer function within 3.2e-7 (relative) of the full design, pole shift
    # 7.3e-8 (2026-12-17; the toolchain's 14-state balanced form moved them by ~1e-3)
    assert pl["kind"] == "state_space[given]"
    assert r["max_pole_shift"] < 1e-5 and r["in_format"] == "Q23.0"
    bt = r["balanced_truncation"]
    assert (bt["states_full"], bt["states_kept"]) == (14, 9)
    assert bt["tf_error_rel"] < 1e-5


def test_spread_reading_binds_on_eps_bar() -> None:
    """The earlier reading (maximize the loop-gain spread subject to 1/γ ≥ ε̄) ends on its
    constraint, so it cannot give the paper's 0.4608: b(Ps, C) = ε̄·(1 + ~1 %). (~3 s of CPU.)"""
    from rigs.ugv.design import ugv_design

    d = ugv_design("rfl", objective="spread")
    assert d.search.objective == "spread" and len(d.search.zeros) == 2
    assert d.search.eps == pytest.approx(EPS_BAR, rel=1e-3)
    assert d.b == pytest.approx(0.3023, abs=1e-3)
    assert d.b < controller_payload()["rfl"]["design"]["b_Ps_C"]


def test_realization_coordinates_survive_last_bit_noise() -> None:
    """The conditioning behind the thread-count invariance (tests/test_ugv_design_threads.py):
    one-ulp changes of the 14-state Kd (what another BLAS thread count did to the Tustin step)
    move the canonical balanced, truncated realization by < 1e-9 of its largest entry. The
    toolchain's 14-state balancing, used before, gave other coordinates (190 of 225 integers
    different, 2026-12-17)."""
    from controllers.minreal import balanced_ss
    from rigs.ugv.realize import TRUNCATE_RTOL

    k = controller_payload()["rfl"]["kd"]
    a, b, c, d = (np.asarray(k[n], dtype=float) for n in "ABCD")
    ref, sv = balanced_ss(ct.ss(a, b, c, d, TS), truncate_rtol=TRUNCATE_RTOL)
    assert ref.nstates == 9 and sv[-1] / sv[0] > TRUNCATE_RTOL
    rng = np.random.default_rng(16)
    for _ in range(3):
        def ulp(m: np.ndarray) -> np.ndarray:
            return m + rng.choice([-1.0, 0.0, 1.0], m.shape) * np.spacing(m)
        got, _ = balanced_ss(ct.ss(ulp(a), ulp(b), ulp(c), d, TS), truncate_rtol=TRUNCATE_RTOL)
        for name in ("A", "B", "C"):
            x, y = np.asarray(getattr(ref, name)), np.asarray(getattr(got, name))
            assert np.max(np.abs(x - y)) < 1e-9 * np.max(np.abs(x)), name
