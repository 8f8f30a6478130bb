"""Analysis of a planar-quadrotor run: tracking before and after the payload switch, fixed point
against the float twin, the paper's figure analogues.

Position error e = √((x − x_d)² + (z − z_d)²) (m) against eq. (26) in doubles at trajectory time
t − T0. Before the switch (t = 20 s … switch, the paper's window): RMS and max, the checks.
After the switch: RMS and max, the largest |θ| (rad), the first time e passes 1 m, the share of
samples with a rotor command at 0 or T_max, whether the vehicle is tracking again at the end
(e < 0.5 m over the last 10 s) and the estimates at the end.

The float twin is :func:`rigs.planar_quad.sim.simulate` with the run's plant parameters, gains
and initial estimates: the same law in doubles on the same sensor words. Fixed − float: the
largest position difference (m), when, and before the switch; and where it comes from: the
estimate words' LSB, the integrators' LSB, and the median size of one adaptation step of the
float twin (an update below half an integrator LSB rounds to zero), before the switch.

Writes ``timeseries.csv`` (``t``, ``x``, ``z``, ``theta``, ``x_d``, ``z_d``, the thrusts
``T_L``, ``T_R`` and commands ``T_L_d``, ``T_R_d`` in N, the estimates ``a_out1``, ``a_out2``,
``a_in1``, ``a_in2`` as the node reported them, ``e``, and the float twin's ``x_float``,
``z_float``, ``theta_float``) and ``report.png`` (position, attitude, thrusts, estimates; fixed
point solid, float dashed).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from hil.analysis import JobRunner, RunContext
from hil.analysis.metrics import rms
from hil.protocol.codec import BadFrame, Codec
from hil.rig.outputs import write_timeseries_csv
from rigs.planar_quad.control import EST0, Gains, reference
from rigs.planar_quad.firmware import EST_TLM_FRAC, GAIN_PARAMS, as_stored

__all__ = ["CHECKS", "analyze", "fc_settings", "tracking_metrics"]

CHECKS = {
    "pre_rms_m": "position RMS before the switch (t = 20 s … switch), m",
    "pre_max_m": "largest position error before the switch, m",
    "post_rms_m": "position RMS after the switch (switch + 10 s … end), m",
    "post_max_m": "largest position error after the switch + 10 s, m",
    "fixed_float_pre_max_m": "largest |HIL (fixed point) − float twin| position before the "
                             "switch, m",
    "tracking_at_end": "1: the vehicle must track again at the end (e < 0.5 m over the last "
                       "10 s); 0: it must not (the printed gains after the switch)",
}
EST_NAMES = ("a_out1", "a_out2", "a_in1", "a_in2")
PRE_T0 = 20.0  # the paper's window starts at 20 s
LOST_M = 1.0
TRACK_M = 0.5  # "tracking again": within 5 % of the 10 m radius (a lost run is off by metres)


def _read_truth(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]} if rows else {}


def fc_settings(sc: Any) -> dict[str, Any]:
    """The flight controller's gains, initial estimates, T0 and word lengths as the scenario's
    timeline sets them (``param_set`` of ``N<fc>_<NAME>`` at any time), gains and estimates
    as the node stores them (:func:`~rigs.planar_quad.firmware.as_stored`)."""
    fc = next((n.id for n in sc.nodes if n.firmware == "pq_fc"), 3)
    over: dict[str, Any] = {}
    est = list(EST0)
    out: dict[str, Any] = {"t0_s": 0.0, "est_word": 16, "acc_word": 32, "ctrl": 0}
    for s in sc.timeline:
        if s.action != "param_set":
            continue
        for name, v in s.args.items():
            head, _, p = str(name).partition("_")
            if head != f"N{fc}":
                continue
            if p in GAIN_PARAMS:
                over[GAIN_PARAMS[p]] = float(v)
            elif p == "PROJ":
                over["proj"] = bool(v)
            elif p.startswith("EST") and p[3:].isdigit():
                est[int(p[3:]) - 1] = float(v)
            elif p == "T0":
                out["t0_s"] = float(v)
            elif p in ("EST_WORD", "ACC_WORD", "CTRL"):
                out[p.lower()] = int(v)
    out["gains"], out["est0"] = as_stored(Gains().with_overrides(over), est)
    return out


def tracking_metrics(t: np.ndarray, e: np.ndarray, theta: np.ndarray, switch: float | None,
                     sat: np.ndarray) -> dict[str, Any]:
    """Before/after-switch tracking figures of an error series ``e`` (m) at times ``t`` (s)."""
    end = float(t[-1]) if t.size else 0.0
    sw = end + 1.0 if switch is None else switch
    pre = (t >= PRE_T0) & (t < sw)
    out: dict[str, Any] = {"pre": {"window_s": [PRE_T0, min(sw, end)],
                                   "rms_m": rms(e[pre]) if pre.any() else None,
                                   "max_m": float(np.max(e[pre])) if pre.any() else None}}
    post = t >= sw
    if post.any():
        late = t >= sw + 10.0
        lost = np.flatnonzero(post & (e > LOST_M))
        last = t >= end - 10.0
        out["post"] = {
            "window_s": [sw, end],
            "rms_m": rms(e[post]), "max_m": float(np.max(e[post])),
            "rms_after_10s_m": rms(e[late]) if late.any() else None,
            "max_after_10s_m": float(np.max(e[late])) if late.any() else None,
            "max_abs_theta_rad": float(np.max(np.abs(theta[post]))),
            "lost_at_s": float(t[lost[0]]) if lost.size else None,
            "rotor_saturated_share": float(np.mean(sat[post])),
            "tracking_at_end": bool(np.max(e[last]) < TRACK_M),
        }
    return out


def _estimates(ctx: RunContext, fc: int, steps: np.ndarray) -> dict[str, np.ndarray]:
    """The PQ_EST estimates (SI) held from the sample they were computed at: the flight
    controller sends PQ_REF (with the sample's seq, unwrapped here) just before each PQ_EST."""
    codec = Codec()
    ks: list[int] = []
    vals: list[tuple[float, ...]] = []
    ref_id, est_id = 0x2D0 | fc, 0x2C0 | fc
    step: int | None = None
    for lf in ctx.frames:
        aid = lf.message.arbitration_id
        if aid not in (ref_id, est_id):
            continue
        f = codec.decode(lf.message)
        if isinstance(f, BadFrame):
            continue
        if f.name == "PQ_REF":
            seq = int(f["seq"])
            step = seq if step is None else step + ((seq - step) & 0xFFFF)
            continue
        if f.name != "PQ_EST" or step is None:
            continue
        ks.append(step)
        vals.append(tuple(f[n] / (1 << q) for n, q in zip(EST_NAMES, EST_TLM_FRAC,
                                                          strict=True)))
    out = {n: np.full(steps.size, np.nan) for n in EST_NAMES}
    if ks:
        idx = np.searchsorted(np.array(ks), steps, side="right") - 1
        arr = np.array(vals)
        ok = idx >= 0
        for i, n in enumerate(EST_NAMES):
            out[n][ok] = arr[idx[ok], i]
    return out


def _float_twin(sc: Any, duration_s: float) -> Any:
    """The float twin of scenario ``sc`` over ``duration_s`` s (same plant, gains, estimates
    and sensor words; :func:`rigs.planar_quad.sim.simulate`)."""
    from rigs.planar_quad.sim import simulate

    fcs = fc_settings(sc)
    return simulate(duration_s, sc.period_s, fixed=False, gains=fcs["gains"],
                    plant_params=dict(sc.plant_params), est0=fcs["est0"], t0_s=fcs["t0_s"])


def prepare(sc: Any, jobs: JobRunner) -> dict[str, Any]:
    """Submit the float twin of a run that records every step (it depends on the scenario
    alone), so ``hil run``'s second process computes it while the timeline runs."""
    duration = round((sc.steps - 1) * sc.period_s, 9)  # plant.csv's last t
    return {"duration_s": duration, "twin": jobs.submit(_float_twin, sc, duration)}


def analyze(ctx: RunContext) -> dict[str, Any]:
    """Metrics, checks, ``timeseries.csv`` and ``report.png`` of one run."""
    from rigs.planar_quad.fixed import formats

    sc, out = ctx.scenario, ctx.out
    truth = _read_truth(out / "plant.csv")
    metrics: dict[str, Any] = {"checks": {}}
    if not truth:
        metrics.update(error="no plant record", checks={}, **{"pass": False})
        return metrics
    pp = dict(sc.plant_params)
    switch = pp.get("switch_t", 150.0)
    fcs = fc_settings(sc)
    gains: Gains = fcs["gains"]
    fc = next((n.id for n in sc.nodes if n.firmware == "pq_fc"), 3)
    t, steps = truth["t"], truth["step"].astype(np.int64)
    ref = np.array([reference(v - fcs["t0_s"]) for v in t])
    e = np.hypot(truth["x"] - ref[:, 0], truth["z"] - ref[:, 3])
    t_max = float((pp.get("before") or {}).get("t_max", 80.0))  # N, the plant's command clamp
    sat = ((truth["T_L_cmd"] <= 0.0) | (truth["T_L_cmd"] >= t_max - 1e-6)
           | (truth["T_R_cmd"] <= 0.0) | (truth["T_R_cmd"] >= t_max - 1e-6))
    metrics["hil"] = tracking_metrics(t, e, truth["theta"], switch, sat)
    est = _estimates(ctx, fc, steps)
    metrics["hil"]["estimates_end"] = {n: float(est[n][-1]) for n in EST_NAMES}
    metrics["settings"] = {"gains": {k: getattr(gains, k) for k in (*GAIN_PARAMS.values(),
                                                                    "proj")},
                           "est0": list(fcs["est0"]), "t0_s": fcs["t0_s"],
                           "est_word": fcs["est_word"], "acc_word": fcs["acc_word"],
                           "ctrl": "float" if fcs["ctrl"] else "fixed",
                           "switch_t_s": switch, "rate_hz": 1.0 / sc.period_s}
    # the float twin, same plant, gains, estimates, sensor words
    duration = float(t[-1])
    prep = ctx.prepared
    flt = prep["twin"].result() if prep is not None and prep["duration_s"] == duration else \
        _float_twin(sc, duration)
    # simulate()'s row k is the state at (k+1)·dt; the HIL row for step k+1
    fx = np.interp(t, flt.t, flt.state[:, 0], left=truth["x"][0])
    fz = np.interp(t, flt.t, flt.state[:, 1], left=truth["z"][0])
    fth = np.interp(t, flt.t, flt.state[:, 2], left=truth["theta"][0])
    ef = np.hypot(fx - ref[:, 0], fz - ref[:, 3])
    fsat = np.zeros(flt.t.size, dtype=bool)
    fsat |= (flt.cmd[:, 0] <= 0) | (flt.cmd[:, 0] >= t_max - 1e-6)
    fsat |= (flt.cmd[:, 1] <= 0) | (flt.cmd[:, 1] >= t_max - 1e-6)
    metrics["float"] = tracking_metrics(t, ef, fth, switch, np.interp(t, flt.t, fsat) > 0.5)
    metrics["float"]["estimates_end"] = {n: float(flt.est[-1, i])
                                         for i, n in enumerate(EST_NAMES)}
    d = np.hypot(truth["x"] - fx, truth["z"] - fz)
    pre = t < (switch if switch is not None else math.inf)
    i_max = int(np.argmax(d))
    fmt = formats(fcs["est_word"], fcs["acc_word"])
    fpre = flt.t < (switch if switch is not None else math.inf)
    da = np.abs(np.diff(flt.est[fpre], axis=0))
    steps_med = [float(np.median(da[da[:, i] > 0, i])) if (da[:, i] > 0).any() else 0.0
                 for i in range(4)]
    metrics["fixed_vs_float"] = {
        "max_diff_m": float(d[i_max]), "max_diff_at_s": float(t[i_max]),
        "pre_switch_max_diff_m": float(np.max(d[pre])) if pre.any() else None,
        "pre_switch_rms_diff_m": rms(d[pre]) if pre.any() else None,
        "estimate_lsb": {n: fmt[f"est{i + 1}"].lsb for i, n in enumerate(EST_NAMES)},
        "estimate_format": {n: fmt[f"est{i + 1}"].name for i, n in enumerate(EST_NAMES)},
        "integrator_lsb": {n: fmt[f"int{i + 1}"].lsb for i, n in enumerate(EST_NAMES)},
        "adaptation_step_median": dict(zip(EST_NAMES, steps_med, strict=True)),
        "estimates_end_diff": {n: float(est[n][-1] - flt.est[-1, i])
                               for i, n in enumerate(EST_NAMES)},
    }
    values = {
        "pre_rms_m": metrics["hil"]["pre"]["rms_m"], "pre_max_m": metrics["hil"]["pre"]["max_m"],
        "post_rms_m": (metrics["hil"].get("post") or {}).get("rms_after_10s_m"),
        "post_max_m": (metrics["hil"].get("post") or {}).get("max_after_10s_m"),
        "fixed_float_pre_max_m": metrics["fixed_vs_float"]["pre_switch_max_diff_m"],
    }
    for name, lim in sc.checks.items():
        if name == "tracking_at_end":
            tr = (metrics["hil"].get("post") or {}).get("tracking_at_end")
            metrics["checks"][name] = {"value": None if tr is None else float(tr), "limit": lim,
                                       "pass": tr is not None and tr == bool(lim)}
            continue
        v = values.get(name)
        metrics["checks"][name] = {"value": v, "limit": lim,
                                   "pass": bool(v is not None and math.isfinite(v) and v <= lim)}
    metrics["pass"] = all(c["pass"] for c in metrics["checks"].values())
    ts: dict[str, np.ndarray] = {
        "t": t, "step": steps, "x": truth["x"], "z": truth["z"], "theta": truth["theta"],
        "x_d": ref[:, 0], "z_d": ref[:, 3], "T_L": truth["T_L"], "T_R": truth["T_R"],
        "T_L_d": truth["T_L_cmd"], "T_R_d": truth["T_R_cmd"], **est, "e": e,
        "x_float": fx, "z_float": fz, "theta_float": fth,
    }
    write_timeseries_csv(out / "timeseries.csv", ts)
    ctx.jobs.call(_plot, out / "report.png", sc.name, ts, flt.columns(), switch)
    return metrics


def _plot(path: Path, title: str, ts: Mapping[str, np.ndarray],
          fl: Mapping[str, np.ndarray], switch: float | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hil.rig.figures import envelope, save_png

    t, tf = ts["t"], fl["t"]
    fig, axs = plt.subplots(4, 1, figsize=(10, 12), sharex=True)
    cols = 10 * 80  # px across (10 in at 80 dpi): longer lines drawn as their envelope

    def env(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return envelope(x, y, cols)

    for i, k in enumerate(("x", "z")):
        axs[0].plot(*env(t, ts[k]), color=f"C{i}", lw=1, label=f"{k} (fixed point, HIL)")
        axs[0].plot(*env(tf, fl[k]), "--", color=f"C{i + 2}", lw=1, label=f"{k} (float twin)")
        axs[0].plot(*env(t, ts[f"{k}_d"]), ":", color="k", lw=0.8,
                    label=f"{k}_d" if i == 0 else None)
    axs[0].set_ylabel("position, m")
    axs[0].set_title(title)
    axs[1].plot(*env(t, ts["theta"]), lw=1, label="θ (fixed point, HIL)")
    axs[1].plot(*env(tf, fl["theta"]), "--", lw=1, label="θ (float twin)")
    axs[1].set_ylabel("attitude θ, rad")
    for i, k in enumerate(("T_L", "T_R")):
        axs[2].plot(*env(t, ts[k]), color=f"C{i}", lw=0.8, label=f"{k} (fixed point, HIL)")
        axs[2].plot(*env(tf, fl[k]), "--", color=f"C{i + 2}", lw=0.8, label=f"{k} (float twin)")
    axs[2].set_ylabel("rotor thrust, N")
    for i, k in enumerate(EST_NAMES):
        axs[3].plot(*env(t, ts[k]), color=f"C{i}", lw=1, label=f"{k} (fixed point, HIL)")
        axs[3].plot(*env(tf, fl[k]), "--", color=f"C{i}", lw=1, label=f"{k} (float twin)")
    axs[3].set_ylabel("estimates (SI)")
    axs[3].set_xlabel("t, s")
    lims = {0: 30.0, 1: 1.5, 2: 90.0, 3: 25.0}
    for i, ax in enumerate(axs):
        if switch is not None:
            ax.axvline(switch, color="r", lw=0.6, ls=":")
        lo, hi = ax.get_ylim()
        ax.set_ylim(max(lo, -lims[i]), min(hi, lims[i]))  # diverged runs: keep the scale
        ax.legend(ncol=4, fontsize=6, loc="upper left")
    fig.tight_layout()
    save_png(fig, path, 80)
    plt.close(fig)
