"""Analysis of the UGV scenarios: settling, disturbance rejection, limits, MSE, fixed vs float.

Sources: the plant's truth record (``plant.csv``, one row per sample k, the state at t_k) and
the scenario. Reference, run in this process (:func:`rigs.ugv.twin.run_twin`, the same
firmware and plant frame for frame): the **float twin** (the scenario's law, ``IMPL`` = 1: the
bus run minus the fixed-point effect). The other law runs in the other scenario
(``ugv_tri_rotor_rfl`` / ``ugv_tri_rotor_jacobian``); the README compares the two.

Output MSE (``mse``): the paper (Remark 2(a)) gives 16.9761 (RFL) and 18.0834 (Jacobian)
without a definition. Read here as the mean over the run's samples of the squared output error
in degrees², the output being the roll φ_v (eq. (29): "the output is φ_v"; reference 0) — our
reading, the one whose magnitude is closest to the paper's numbers (the mean in rad² is ~3300×
smaller). Beside it: the same for the measured output y = φ + d_out, the rad² mean, the sum.

Settling: the time after which |φ| stays within 2 % of the initial 0.18 rad (3.6 mrad) until
the output disturbance starts (10 s). Disturbance rejection: the largest |φ| during the output
pulse and 2 s after it, the largest |φ| in the actuator-disturbance window and 2 s after it,
and the largest |φ| in the last second. Limits: the largest rotor speed (rad/s) and |servo
angle| (rad) of the run.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from hil.analysis import JobRunner, RunContext, check_limits

__all__ = ["CHECKS", "analyze", "ctrl_of", "mse_readings", "settling_time"]

FloatArray = npt.NDArray[np.float64]

CHECKS = {
    "settle_s": "time after which |φ| stays within 2 % of 0.18 rad (before 10 s), s",
    "out_dist_peak_rad": "largest |φ| from the output disturbance's start to 2 s after its end",
    "act_dist_peak_rad": "largest |φ| from the actuator disturbances' start to 2 s after their "
                         "end, rad",
    "final_abs_rad": "largest |φ| over the last second, rad",
    "omega_max_rad_s": "largest rotor speed of the run, rad/s",
    "servo_max_rad": "largest |servo angle| of the run, rad",
    "fixed_vs_float_rad": "max |φ fixed-point bus run − φ float twin|, rad",
    "param_readback": "1: every param_set must read back over CAN",
}
BAND = 0.02


def ctrl_of(timeline: Any, node: int = 1) -> int:
    """The law the scenario selects (its last ``N<node>_CTRL`` param_set; default 0)."""
    ctrl = 0
    for s in timeline:
        if s.action == "param_set":
            for name, v in s.args.items():
                if str(name) == f"N{node}_CTRL":
                    ctrl = int(v)
    return ctrl


def settling_time(t: FloatArray, phi: FloatArray, phi0: float, t_end: float) -> float | None:
    """First time after which |φ| ≤ 2 %·|φ0| on [0, t_end) (None if never)."""
    m = t < t_end
    out = np.nonzero(np.abs(phi[m]) > BAND * abs(phi0))[0]
    if out.size == 0:
        return 0.0
    if out[-1] == int(np.sum(m)) - 1:
        return None
    return float(t[out[-1] + 1])


def mse_readings(y: FloatArray, phi: FloatArray) -> dict[str, float]:
    """The output MSE in the readings the module docstring lists."""
    deg = 180.0 / math.pi
    return {"mean_y_deg2": float(np.mean((y * deg) ** 2)),
            "mean_y_rad2": float(np.mean(y ** 2)),
            "mean_phi_deg2": float(np.mean((phi * deg) ** 2)),
            "sum_y_rad2": float(np.sum(y ** 2))}


def _read_truth(path: Path) -> dict[str, FloatArray]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def _window_peak(t: FloatArray, phi: FloatArray, t0: float, t1: float) -> float:
    m = (t >= t0) & (t < t1)
    return float(np.max(np.abs(phi[m]))) if m.any() else 0.0


def design_report(law: int) -> dict[str, Any]:
    """Both designs (b(Ps, C) beside the paper's, weights, realization), from the cache."""
    from hil.analysis.design import realization_line
    from rigs.ugv.realize import LAWS, controller_payload

    pl = controller_payload()
    out: dict[str, Any] = {"law_run": LAWS[law], "paper_b": 0.4608}
    lines = []
    for name in LAWS:
        d = pl[name]["design"]
        out[name] = d
        lines.append(f"{name}: b(Ps,C) {d['b_Ps_C']:.4f} (paper 0.4608), eps_max "
                     f"{d['eps_max']:.4f}, W1 = {d['W1']['text']}, W2 = 50/(s+50) "
                     f"(search objective {d['search']['objective']})")
    lines.append(realization_line(f"fixed point {LAWS[law]}", pl[LAWS[law]]["design"]
                                  ["realization"]))
    out["summary"] = lines
    return out


def _scenario_twin(sc: Any, n: int) -> Any:
    """The twin of scenario ``sc`` over ``n`` steps (fixed-point controller, float plant)."""
    from rigs.ugv.twin import run_twin

    return run_twin(dict(sc.plant_params), n, 1.0 / sc.rate_hz, ctrl=ctrl_of(sc.timeline),
                    impl=1)


def prepare(sc: Any, jobs: JobRunner) -> dict[str, Any]:
    """Submit the twin of a run that records every step (it depends on the scenario alone),
    so ``hil run``'s second process computes it while the timeline runs."""
    return {"steps": sc.steps, "twin": jobs.submit(_scenario_twin, sc, sc.steps)}


def analyze(ctx: RunContext) -> dict[str, Any]:
    """Time series, twins, metrics, checks and the figures (see the module docstring)."""
    sc, out, results = ctx.scenario, ctx.out, ctx.results
    truth = _read_truth(out / "plant.csv")
    n = min(len(truth.get("phi", [])), sc.steps)
    period = 1.0 / sc.rate_hz
    t: FloatArray = np.arange(n, dtype=np.float64) * period
    tr = {k: v[:n] for k, v in truth.items()}
    phi, y = tr["phi"], tr["y"]
    law = ctrl_of(sc.timeline)
    pp = dict(sc.plant_params)
    dist = dict(pp.get("disturbance", {}))
    prep = ctx.prepared
    twin = prep["twin"].result() if prep is not None and prep["steps"] == n else \
        _scenario_twin(sc, n)
    phi0 = float(pp.get("phi0", 0.18))
    o0, o1 = float(dist.get("out_t0", 10.0)), float(dist.get("out_t1", 12.0))
    a0, a1 = float(dist.get("act_t0", 15.0)), float(dist.get("act_t1", 17.0))
    settle = settling_time(t, phi, phi0, o0)
    fvf = float(np.max(np.abs(phi - twin["phi"]))) if n else math.nan
    om = np.column_stack([tr[f"omega{i}"] for i in (1, 2, 3)])
    th = np.column_stack([tr[f"theta{i}"] for i in (1, 2, 3)])
    readback = None
    if "param_set" in results:
        readback = all(abs(v["read_back"] - v["requested"]) <= 2.0 ** -8 * max(1.0, abs(
            v["requested"])) for v in results["param_set"].values())
    mse_run = mse_readings(y, phi)
    names = ("rfl", "jacobian")
    values: dict[str, float | None] = {
        "settle_s": settle,
        "out_dist_peak_rad": _window_peak(t, phi, o0, o1 + 2.0),
        "act_dist_peak_rad": _window_peak(t, phi, a0, a1 + 2.0),
        "final_abs_rad": _window_peak(t, phi, t[-1] - 1.0 if n else 0.0, math.inf),
        "omega_max_rad_s": float(np.max(om)) if n else None,
        "servo_max_rad": float(np.max(np.abs(th))) if n else None,
        "fixed_vs_float_rad": fvf if ctx.lockstep else 0.0,
        "param_readback": 1.0 if readback in (True, None) else 0.0,
    }
    checks = check_limits(values, sc.checks)
    sat = np.any(om >= 899.99, axis=1)
    metrics: dict[str, Any] = {
        "law": names[law],
        "mse": mse_run["mean_phi_deg2"],
        "mse_readings": mse_run,
        "mse_paper": {"rfl": 16.9761, "jacobian": 18.0834,
                      "note": "the other law's value is in the other scenario's metrics"},
        "settle_s": settle,
        "disturbances": {"output_peak_phi_rad": values["out_dist_peak_rad"],
                         "actuator_peak_phi_rad": values["act_dist_peak_rad"],
                         "final_abs_phi_rad": values["final_abs_rad"],
                         "max_abs_tau_gy_Nm": float(np.max(np.abs(tr["tau_gy"]))) if n else 0},
        "actuators": {"omega_max_rad_s": values["omega_max_rad_s"], "omega_limit_rad_s": 900.0,
                      "servo_max_abs_rad": values["servo_max_rad"], "servo_limit_rad": math.pi,
                      "omega_at_limit_s": float(np.sum(sat) * period)},
        "fixed_vs_float": {"max_phi_rad": fvf, "compared": "bus run (IMPL=0 fixed point) vs "
                           "in-process float twin (IMPL=1)" + ("" if ctx.lockstep else
                                                                "; real time: not checked")},
        "design": design_report(law),
        "checks": checks,
        "pass": all(c["pass"] for c in checks.values()),
    }
    _write_timeseries(out / "timeseries.csv", t, tr, twin["phi"])
    ctx.jobs.call(_plots, out, t, tr, twin, names[law])
    return metrics


def _write_timeseries(path: Path, t: FloatArray, tr: dict[str, FloatArray],
                      float_phi: FloatArray) -> None:
    cols = ["phi", "p", "y", "omega1", "omega2", "omega3", "theta1", "theta2", "theta3",
            "tau_gy"]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", *cols, "float_phi"])
        for k in range(t.size):
            w.writerow([f"{t[k]:.6f}", *(f"{tr[c][k]:.7g}" for c in cols),
                        f"{float_phi[k]:.7g}"])


def _plots(out: Path, t: FloatArray, tr: dict[str, FloatArray], twin: Any, law: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hil.rig.figures import envelope, save_png

    def env(x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        return envelope(x, y, 9 * 90)  # px across: longer lines drawn as their envelope

    dt = float(t[1] - t[0]) if t.size > 1 else 1.0
    fig, ax = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    series = (("angular acceleration (rad/s²)", np.gradient(tr["p"], dt),
               np.gradient(twin["p"], dt)),
              ("roll rate p (rad/s)", tr["p"], twin["p"]),
              ("roll φ (rad)", tr["phi"], twin["phi"]),
              ("gyroscopic torque (N·m)", tr["tau_gy"], twin["tau_gy"]))
    for a, (lab, yb, yf) in zip(ax, series, strict=True):
        a.plot(*env(t, yb), lw=1.1, label="bus, fixed point")
        a.plot(*env(twin.t, yf), lw=0.9, ls=":", label="float twin")
        a.set_ylabel(lab, fontsize=8)
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7, loc="upper right")
    ax[-1].set_xlabel("t (s)")
    fig.suptitle(f"Fig. 6 analogue ({law}): states and gyroscopic torque")
    fig.tight_layout()
    save_png(fig, out / "fig6_states.png", 90)
    plt.close(fig)
    fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for i in (1, 2, 3):
        ax[0].plot(*env(t, tr[f"omega{i}"]), lw=1.0, label=f"Ω{i} bus")
        ax[0].plot(*env(twin.t, twin[f"omega{i}"]), lw=0.8, ls=":", label=f"Ω{i} float")
        ax[1].plot(*env(t, tr[f"theta{i}"]), lw=1.0, label=f"θ{i} bus")
        ax[1].plot(*env(twin.t, twin[f"theta{i}"]), lw=0.8, ls=":", label=f"θ{i} float")
    ax[0].axhline(900.0, color="r", lw=0.8, ls="--", label="limit 900 rad/s")
    for s in (-math.pi, math.pi):
        ax[1].axhline(s, color="r", lw=0.8, ls="--")
    ax[0].set_ylabel("rotor speed (rad/s)")
    ax[1].set_ylabel("servo angle (rad)")
    ax[1].set_xlabel("t (s)")
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=6, ncol=4, loc="lower right")
    fig.suptitle(f"Fig. 7 analogue ({law}): actuator efforts and their limits")
    fig.tight_layout()
    save_png(fig, out / "fig7_actuators.png", 90)
    plt.close(fig)
