"""Analysis of the OS4 bench runs: angle recovery, rotor speeds, IMU estimate vs truth.

Per axis, from the release of the joint (``hold_s``): settling time into ``settle_band_rad``
around the setpoint (0), overshoot (largest excursion past 0, % of the initial angle), RMS angle
over the recovery; control effort as the RMS of the rotor speeds' deviation from their mean
(rad/s of propeller speed); the IMU node's IMU_EULER estimates (from the CAN log) against the
true angles at the instant they describe (sample step − the serial delay) and at the instant
they arrive. Writes ``timeseries.csv``, ``report.png``; :func:`comparison_table` makes the
PID-vs-LQ table from several runs' metrics.

Settling is given both ways: ``settling_s`` into the scenario's ``settle_band_rad`` (the checks)
and ``settling_2pct_s`` into ±2 % of the initial error (the papers' definition; ``band_2pct_rad``
is that band). Overshoot is the papers': the largest excursion past the setpoint, % of the
initial error. ``reference`` holds the float references of
:mod:`rigs.os4.float_reference` (the modelled rig and the paper's ideal loop), their
settling and the per-axis RMS of HIL minus each; the report draws them dashed on the angle
axes.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from hil.analysis import JobRunner, RunContext
from hil.analysis.metrics import rms
from hil.protocol.codec import BadFrame, Codec
from hil.rig.outputs import write_timeseries_csv
from rigs.os4.float_reference import IDEAL, RIG, os4_reference, settling_2pct

__all__ = ["CHECKS", "analyze", "comparison_table", "float_references", "paper_settling",
           "recovery_metrics"]

CHECKS = {
    "settle_rp_s": "largest roll/pitch settling time after release, s",
    "settle_yaw_s": "yaw settling time after release, s",
    "settle_band_rad": "settling band around the setpoint, rad",
    "overshoot_rp_pct": "largest roll/pitch overshoot, % of the initial angle",
    "imu_rms_rad": "largest RMS of the IMU estimate minus truth (at the sample instant), rad",
    "final_abs_rad": "largest |angle| over the last 0.5 s, rad",
    "imu_timeout_fault": "1: the attitude node must report an IMU timeout (fault) and cut thrust",
    "reference_rms_rad": "largest per-axis RMS of HIL minus the modelled float reference, rad",
}
AXES = ("phi", "theta", "psi")
LABELS = {"phi": "roll", "theta": "pitch", "psi": "yaw"}
Q13 = 1.0 / 8192.0


def _read_truth(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]} if rows else {}


def recovery_metrics(t: np.ndarray, y: np.ndarray, *, t0: float, band: float,
                     initial: float) -> dict[str, float | None]:
    """Settling (s after t0, None if never), overshoot (% of |initial|), RMS, for a recovery
    of ``y`` from ``initial`` to 0 starting at ``t0``."""
    m = t >= t0 - 1e-9
    tt, yy = t[m] - t0, y[m]
    outside = np.flatnonzero(np.abs(yy) > band)
    settle: float | None
    if outside.size == 0:
        settle = 0.0
    elif outside[-1] + 1 < yy.size:
        settle = float(tt[outside[-1] + 1])
    else:
        settle = None
    sign = 1.0 if initial >= 0 else -1.0
    over = max(0.0, float(np.max(-sign * yy))) if yy.size else 0.0
    return {"settling_s": settle, "overshoot_pct": 100.0 * over / abs(initial) if initial else 0.0,
            "rms_rad": rms(yy)}


def paper_settling(t: np.ndarray, y: np.ndarray, *, t0: float,
                   initial: float) -> dict[str, float | None]:
    """The papers' settling: 2 % of the initial error (s after ``t0``, None if never)."""
    if not initial:
        return {"settling_2pct_s": None, "band_2pct_rad": 0.0}
    return {"settling_2pct_s": settling_2pct(t, y, t0=t0, initial=initial),
            "band_2pct_rad": 0.02 * abs(initial)}


def _node_params(sc: Any, hold: float) -> dict[int, dict[str, float]]:
    """Node parameters the timeline sets before the release (``N<id>_<NAME>``, real values)."""
    out: dict[int, dict[str, float]] = {}
    for s in sc.timeline:
        if s.action != "param_set" or s.t > hold:
            continue
        for name, v in s.args.items():
            head, _, pname = str(name).partition("_")
            if head.startswith("N") and head[1:].isdigit() and pname:
                out.setdefault(int(head[1:]), {})[pname] = float(v)
    return out


_FIDELITIES = (("modelled", RIG), ("ideal", IDEAL))


def _reference(sc: Any, duration_s: float, kind: str) -> dict[str, np.ndarray]:
    """One float reference of ``sc`` over ``duration_s`` s (``kind``: modelled or ideal)."""
    pp = dict(sc.plant_params)
    params = _node_params(sc, float(pp.get("hold_s", 0.5)))
    return os4_reference(pp, params, duration_s=duration_s, period_s=sc.period_s,
                         fidelity=dict(_FIDELITIES)[kind], seed=int(pp.get("seed", 1)))


def prepare(sc: Any, jobs: JobRunner) -> dict[str, Any] | None:
    """Submit the float references of a run that records every step (they depend on the
    scenario alone), so ``hil run``'s second process computes them while the timeline runs;
    :func:`float_references` uses them when the run's duration is the one assumed here."""
    if dict(sc.plant_params).get("imu_fault") is not None:
        return None
    duration = round((sc.steps - 1) * sc.period_s, 9) + sc.period_s  # plant.csv's last t
    return {"duration_s": duration,
            "series": {kind: jobs.submit(_reference, sc, duration, kind)
                       for kind, _ in _FIDELITIES}}


def float_references(
    sc: Any, t: np.ndarray, truth: Mapping[str, np.ndarray], *, hold: float, band: float,
    init: Sequence[float], prepared: Mapping[str, Any] | None = None,
) -> tuple[dict[str, Any], dict[str, dict[str, np.ndarray]]] | None:
    """The run's float references (:func:`rigs.os4.float_reference.os4_reference`): the
    modelled rig (:data:`~rigs.os4.float_reference.RIG`) and the paper's ideal loop
    (:data:`~rigs.os4.float_reference.IDEAL`), their settling (2 % and ``band``), overshoot,
    and the RMS of HIL minus each per axis over the recovery (rad). None when the scenario is
    outside the reference (IMU faults). ``prepared``: what :func:`prepare` submitted (used
    when its duration is this run's)."""
    pp = dict(sc.plant_params)
    if pp.get("imu_fault") is not None:
        return None
    duration = float(t[-1]) + sc.period_s
    if prepared is not None and prepared["duration_s"] != duration:
        prepared = None  # the run stopped early: compute over its own duration
    metrics: dict[str, Any] = {}
    series: dict[str, dict[str, np.ndarray]] = {}
    after = t >= hold - 1e-9
    for kind, fid in _FIDELITIES:
        ref = (prepared["series"][kind].result() if prepared is not None
               else _reference(sc, duration, kind))
        series[kind] = ref
        axes: dict[str, Any] = {}
        diff: dict[str, float] = {}
        for ax, a0 in zip(AXES, init, strict=True):
            m = recovery_metrics(ref["t"], ref[ax], t0=hold, band=band,
                                 initial=a0 if a0 else 1.0)
            m.update(paper_settling(ref["t"], ref[ax], t0=hold, initial=a0))
            axes[LABELS[ax]] = m
            yr = np.interp(t[after], ref["t"], ref[ax])
            diff[LABELS[ax]] = rms(truth[ax][after] - yr)
        metrics[kind] = {"fidelity": asdict(fid), "axes": axes, "rms_diff_rad": diff}
    return metrics, series


def analyze(ctx: RunContext) -> dict[str, Any]:
    """Metrics, checks, time series and the report PNG of one OS4 run."""
    sc, out = ctx.scenario, ctx.out
    truth = _read_truth(out / "plant.csv")
    pp = dict(sc.plant_params)
    hold = float(pp.get("hold_s", 0.5))
    init = [float(a) for a in pp.get("initial_angles", (0.0, 0.0, 0.0))]
    band = float(sc.checks.get("settle_band_rad", 0.05))
    codec = Codec()
    est: dict[int, tuple[float, float, float, int]] = {}
    faults: list[dict[str, int]] = []
    for lf in ctx.frames:
        f = codec.decode(lf.message)
        if isinstance(f, BadFrame):
            continue
        if f.name == "IMU_EULER":
            k = lf.step + ((f["seq"] - lf.step) & 0xFF)  # the logger's step lags by one
            est[k] = (f["roll"] * Q13, f["pitch"] * Q13, f["yaw"] * Q13, f["flags"])
        elif f.name == "NODE_STATUS" and f["state"] == 3:
            faults.append({"node": f.node, "fault": f["fault"], "step": lf.step})
    metrics: dict[str, Any] = {"axes": {}, "checks": {}}
    if not truth:
        metrics["pass"] = False
        metrics["error"] = "no plant record"
        return metrics
    t = truth["t"]
    steps = truth["step"].astype(int)
    idx = {int(s): i for i, s in enumerate(steps)}
    delay = int(pp.get("imu_div", 2)) * 3  # the IMU's serial delay, raw samples → steps
    for ax, a0 in zip(AXES, init, strict=True):
        metrics["axes"][LABELS[ax]] = recovery_metrics(t, truth[ax], t0=hold, band=band,
                                                       initial=a0 if a0 else 1.0)
        metrics["axes"][LABELS[ax]].update(paper_settling(t, truth[ax], t0=hold, initial=a0))
    refs = float_references(sc, t, truth, hold=hold, band=band, init=init,
                            prepared=ctx.prepared)
    if refs is not None:
        metrics["reference"] = refs[0]
    omegas = np.vstack([truth[f"Omega{i}"] for i in range(1, 5)])
    after = t >= hold
    dev = omegas[:, after] - omegas[:, after].mean(axis=0)
    metrics["effort_rms_rad_s"] = rms(dev.ravel())
    metrics["effort_U_rms"] = {k: rms(truth[k][after]) for k in ("U2", "U3", "U4")}
    err_sample: list[list[float]] = [[], [], []]
    err_arrival: list[list[float]] = [[], [], []]
    est_t, est_v = [], []
    for k, (r, p, y, flags) in sorted(est.items()):
        if not flags & 4 or k - delay not in idx or k not in idx:
            continue
        est_t.append(k * sc.period_s)
        est_v.append((r, p, y))
        for i, ax in enumerate(AXES):
            d_s = (r, p, y)[i] - truth[ax][idx[k - delay]]
            d_a = (r, p, y)[i] - truth[ax][idx[k]]
            if i == 2:
                d_s = (d_s + math.pi) % (2 * math.pi) - math.pi
                d_a = (d_a + math.pi) % (2 * math.pi) - math.pi
            err_sample[i].append(d_s)
            err_arrival[i].append(d_a)
    metrics["imu"] = {
        "outputs": len(est_t),
        "rms_rad_at_sample": {LABELS[a]: rms(err_sample[i]) for i, a in enumerate(AXES)},
        "rms_rad_at_arrival": {LABELS[a]: rms(err_arrival[i]) for i, a in enumerate(AXES)},
        "delay_steps": delay,
    }
    last = t >= t[-1] - 0.5
    final = max(float(np.max(np.abs(truth[a][last]))) for a in AXES)
    metrics["final_abs_rad"] = final
    metrics["faults"] = faults

    def check(name: str, value: float | None, ok: bool) -> None:
        metrics["checks"][name] = {"value": value, "limit": sc.checks[name], "pass": bool(ok)}

    ax_m = metrics["axes"]
    for name in sc.checks:
        lim = sc.checks[name]
        if name == "settle_rp_s":
            vals = [ax_m[a]["settling_s"] for a in ("roll", "pitch")]
            v = None if None in vals else max(vals)
            check(name, v, v is not None and v <= lim)
        elif name == "settle_yaw_s":
            v = ax_m["yaw"]["settling_s"]
            check(name, v, v is not None and v <= lim)
        elif name == "settle_band_rad":
            check(name, band, True)
        elif name == "overshoot_rp_pct":
            v = max(ax_m[a]["overshoot_pct"] for a in ("roll", "pitch"))
            check(name, v, v <= lim)
        elif name == "imu_rms_rad":
            v = max(metrics["imu"]["rms_rad_at_sample"].values())
            check(name, v, bool(est_t) and v <= lim)
        elif name == "final_abs_rad":
            check(name, final, final <= lim)
        elif name == "reference_rms_rad":
            ref = metrics.get("reference")
            v = None if ref is None else max(ref["modelled"]["rms_diff_rad"].values())
            check(name, v, v is not None and v <= lim)
        elif name == "imu_timeout_fault":
            f6 = [f for f in faults if f["fault"] & 1]
            cut = bool(f6) and float(np.max(omegas[:, -1])) < 20.0
            check(name, float(bool(f6)), cut == bool(lim))
    metrics["pass"] = all(c["pass"] for c in metrics["checks"].values())
    from rigs.os4.design_report import design_report

    metrics["design"] = design_report(sc, ctx.results)
    ts = {"step": steps, "t": t, **{k: truth[k] for k in truth if k not in ("step", "t")}}
    write_timeseries_csv(out / "timeseries.csv", ts)
    ctx.jobs.call(_plot, out / "report.png", sc.name, t, truth, np.array(est_t),
                  np.array(est_v), hold, None if refs is None else refs[1])
    return metrics


def _plot(path: Path, title: str, t: np.ndarray, truth: Mapping[str, np.ndarray],
          et: np.ndarray, ev: np.ndarray, hold: float,
          refs: Mapping[str, Mapping[str, np.ndarray]] | None = None) -> None:
    """``report.png``: angles (truth, IMU estimate, float references; rad), propeller speeds
    (rad/s) and the IMU error (rad) against time (s); lines longer than 4 samples per pixel
    column are drawn as their per-column envelope (:func:`hil.rig.figures.envelope`)."""
    from hil.rig.figures import envelope, new_figure, save_png

    fig, axs = new_figure(3, (9, 9), margins={"left": 0.107, "right": 0.983, "bottom": 0.065,
                                               "top": 0.96, "hspace": 0.093})
    cols = 9 * _DPI

    def env(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return envelope(x, y, cols)

    for i, ax in enumerate(AXES):
        axs[0].plot(*env(t, truth[ax]), label=f"{LABELS[ax]} (truth)", color=f"C{i}")
        if et.size:
            axs[0].plot(et, ev[:, i], ".", ms=2, color=f"C{i}", label=f"{LABELS[ax]} (IMU)")
    for (kind, ref), ls in zip((refs or {}).items(), ("--", ":"), strict=False):
        for i, ax in enumerate(AXES):
            axs[0].plot(*env(ref["t"], ref[ax]), ls, lw=1, color=f"C{i}",
                        label=f"{LABELS[ax]} (float, {kind})")
    axs[0].axvline(hold, color="k", lw=0.5, ls=":")
    axs[0].set_ylabel("angle, rad")
    axs[0].legend(ncol=3, fontsize=7)
    axs[0].set_title(title)
    for i in range(1, 5):
        axs[1].plot(*env(t, truth[f"Omega{i}"]), label=f"Ω{i}")
    axs[1].set_ylabel("propeller speed, rad/s")
    axs[1].legend(ncol=4, fontsize=7)
    if et.size:
        for i, ax in enumerate(AXES):
            tr = np.interp(et, t, truth[ax])
            axs[2].plot(*env(et, ev[:, i] - tr), label=LABELS[ax])
    axs[2].set_ylabel("IMU − truth, rad")
    axs[2].set_xlabel("t, s")
    axs[2].legend(ncol=3, fontsize=7)
    save_png(fig, path, _DPI)


#: report.png's resolution (px per in)
_DPI = 90


def comparison_table(runs: Sequence[tuple[str, Mapping[str, Any]]]) -> str:
    """A Markdown table (settling, overshoot, RMS per axis; effort) of several runs' metrics."""
    head = ("| run | axis | settling s | overshoot % | RMS rad | effort rms rad/s |\n"
            "|---|---|---|---|---|---|")
    lines = [head]
    for name, m in runs:
        for axis in ("roll", "pitch", "yaw"):
            a = m["axes"][axis]
            s = "never" if a["settling_s"] is None else f"{a['settling_s']:.2f}"
            lines.append(f"| {name} | {axis} | {s} | {a['overshoot_pct']:.1f} | "
                         f"{a['rms_rad']:.3f} | {m['effort_rms_rad_s']:.1f} |")
    return "\n".join(lines)
