"""Analysis of the ECP 750 CMG scenario: tracking, rotor speed, efforts, disturbance rejection.

Sources: the plant's truth record (``plant.csv``: one row per step k, the state at t_k; its
``dac``/``T`` columns are the inputs held over step k−1) and the CAN log (``CMG_DAC`` frames:
the node's commands per sample, by their ``seq``). References:

* **float twin** — the same firmware (:class:`rigs.cmg.firmware.CMGController`) and
  plant (:class:`rigs.cmg.plant_io.CMGBusPlant`) run in this process, frame for frame as the
  lockstep rig runs them (codec round trip included), with ``CTRL`` = 1 (float H∞) and the
  scenario's parameter schedule: the bus run minus the fixed-point effect. With ``CTRL`` = 0 it
  reproduces a lockstep bus run bit for bit (tests/test_cmg_bus.py checks this).
* **paper procedure** — :func:`rigs.cmg.sim.simulate_procedure` (floats, the paper's
  schedule; its references start at the measured angles but its controller acts on absolute
  counts, and its speed PI is the float Tustin one), drawn for orientation.

Metrics per reference step (θ1 at the REF1 write, θ2 at the REF2 write): overshoot (% of the
step), 5 % and 2 % settling time (s; the paper states no band), and for the whole H∞ phase the
RMS tracking error (rad); control
effort RMS (N·m) and saturation time (s) per motor; peak gimbal deviation in each disturbance
pulse; the DAC jump at the switch; fixed vs float: max |θ_bus − θ_float twin| (rad) over the
H∞ phase.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from hil.analysis import JobRunner, RunContext, check_limits
from hil.protocol.codec import BadFrame, Codec

__all__ = [
    "CHECKS", "TwinRun", "analyze", "param_schedule", "process_period", "run_twin",
    "step_metrics",
]

FloatArray = npt.NDArray[np.float64]

CHECKS = {
    "overshoot_pct": "largest overshoot of a θ1/θ2 reference step, % of the step",
    "settle_time_s": "largest 5 % settling time after a reference step, s",
    "rms_error_rad": "largest RMS tracking error, H∞ phase minus 5 s after each step and 4 s "
                     "after each disturbance pulse, rad",
    "dist_peak_rad": "largest gimbal deviation during a disturbance pulse, rad",
    "fixed_vs_float_rad": "max |θ fixed-point bus run − θ float twin| over the H∞ phase, rad",
    "switch_jump_dac": "largest DAC jump at the switch to H∞, counts",
    "rotor_rpm_err": "|rotor speed − 400 rpm| at the switch, rpm",
    "param_readback": "1: every param_set must read back over CAN",
}

_SETTLE_BAND = 0.05


@dataclass
class TwinRun:
    """An in-process run: per step k (state at t_k) θ1, θ2 (rad), ω4 (rpm), the DAC commands
    the node sent for sample k, the node's mode."""

    t: FloatArray
    theta1: FloatArray
    theta2: FloatArray
    rpm: FloatArray
    dac3: FloatArray
    dac4: FloatArray
    mode: FloatArray


def process_period(rate_hz: float) -> float:
    """The sample period (s) the rig's processes run at for a scenario rate (the orchestrator
    passes ``--rate`` with full precision, ``repr``)."""
    return 1.0 / rate_hz


def param_schedule(timeline: Sequence[Any], node: int, rate_hz: float) -> dict[int, dict[str,
                                                                                       float]]:
    """``{step: {NAME: real value}}`` of the scenario's param_set actions for ``node``."""
    out: dict[int, dict[str, float]] = {}
    prefix = f"N{node}_"
    for s in timeline:
        if s.action != "param_set":
            continue
        for name, v in s.args.items():
            if str(name).startswith(prefix):
                out.setdefault(round(s.t * rate_hz), {})[str(name)[len(prefix):]] = float(v)
    return out


def run_twin(plant_params: Mapping[str, Any], schedule: Mapping[int, Mapping[str, float]],
             steps: int, period_s: float, *, ctrl: int, node: int = 1) -> TwinRun:
    """Run firmware + plant in process as the lockstep rig does (see the module docstring).

    ``schedule`` values are real (MAVLink) values, converted to raw as the gateway does.
    """
    from firmware_sim.eeprom import ParamStore
    from firmware_sim.node import NodeCommand
    from rigs.cmg.firmware import CMGController
    from rigs.cmg.plant_io import CMGBusPlant

    codec = Codec()
    fw = CMGController(node, ParamStore(CMGController.table()), period_s)
    store = fw.params

    def write(name: str, value: float) -> None:
        i = store.index(name)
        d = store.table[i]
        raw = round(value * (1 << d.frac_bits)) if d.frac_bits > 0 else round(value)
        if store.write(i, raw) == 0:
            fw.on_param_changed(d)

    write("CTRL", ctrl)
    plant = CMGBusPlant(**{**dict(plant_params), "node": node})
    fw.receive(codec.encode("NODE_CMD", node, command=NodeCommand.ARM, seq=1, arg=0))
    fw.service()
    fw.tx.clear()
    fw.tx_last.clear()
    rows = np.zeros((steps, 7))
    k_rpm = 60.0 / (2.0 * math.pi)
    for k in range(steps):
        for name, v in schedule.get(k, {}).items():
            if name != "CTRL":
                write(name, v)
        for sf in plant.sample(k):
            fw.receive(codec.encode(sf.name, sf.node, **sf.signals))
        fw.service()
        fw.tick()
        for m in fw.tx_last:
            f = codec.decode(m)
            if not isinstance(f, BadFrame):
                plant.apply(f)
        fw.tx.clear()
        fw.tx_last.clear()
        x = plant.plant.state
        rows[k] = (k * period_s, x[0], x[1], x[7] * k_rpm, plant.dac3, plant.dac4, int(fw.mode))
        plant.advance(period_s)
    c = rows.T
    return TwinRun(c[0], c[1], c[2], c[3], c[4], c[5], c[6])


def step_metrics(t: FloatArray, y: FloatArray, t0: float, y_before: float, target: float,
                 t_end: float) -> dict[str, float | None]:
    """Overshoot (% of the step), 5 % and 2 % settling times (s; None if never), over
    [t0, t_end). The paper (seed 001) states no settling band or time — only "adequate
    without too much overshoot" for its Fig. 6 — so the 5 % band is this analysis's choice
    and the 2 % one is given beside it (the usual textbook band, the OS4 one)."""
    m = (t >= t0) & (t < t_end)
    tt, yy = t[m], y[m]
    step = target - y_before
    if abs(step) < 1e-9 or tt.size == 0:
        return {"overshoot_pct": None, "settle_time_s": None, "settle_time_2pct_s": None,
                "step_rad": step}
    s = np.sign(step)
    over = max(0.0, float(np.max(s * (yy - target))) / abs(step) * 100.0)

    def settle(band: float) -> float | None:
        idx = np.nonzero(np.abs(yy - target) > band * abs(step))[0]
        if idx.size == 0:
            return 0.0
        if idx[-1] == yy.size - 1:
            return None
        return float(tt[idx[-1] + 1] - t0)

    return {"overshoot_pct": over, "settle_time_s": settle(_SETTLE_BAND),
            "settle_time_2pct_s": settle(0.02), "step_rad": step}


def _read_truth(path: Path) -> dict[str, FloatArray]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def _dac_from_log(ctx: RunContext, node: int, n: int) -> tuple[FloatArray, FloatArray,
                                                               FloatArray]:
    """DAC3, DAC4 and flags per step from the CMG_DAC frames (seq unwrapped modulo 2^16)."""
    codec = Codec()
    d3, d4, fl = np.zeros(n), np.zeros(n), np.zeros(n)
    step = -1
    for lf in ctx.frames:
        f = codec.decode(lf.message)
        if isinstance(f, BadFrame) or f.name != "CMG_DAC" or f.node != node:
            continue
        seq = f["seq"]
        base = max(step, 0)
        k = base + ((seq - base) & 0xFFFF)
        if k - base > 0x8000:
            k -= 0x10000
        step = max(step, k)
        if 0 <= k < n:
            d3[k], d4[k], fl[k] = f["dac3"], f["dac4"], f["flags"]
    return d3, d4, fl


def design_report() -> dict[str, Any]:
    """The controller that ran (from the design cache, no synthesis): ε_max, ε, γ, orders,
    removed poles, Ts, prewarp and the fixed-point realization, with summary lines."""
    from hil.analysis.design import realization_line
    from rigs.cmg.firmware import controller_payload

    d = dict(controller_payload()["design"])
    o = d["order"]
    removed = ", ".join(f"{re:.4g}{im:+.4g}j" for re, im in d["removed_poles"]) or "none"
    d["summary"] = [
        f"H∞ loop shaping: ε_max {d['eps_max']:.4f}, ε {d['eps']:.4f}, γ_min "
        f"{d['gamma_min']:.4f}, γ {d['gamma']:.4f}",
        f"orders: controller {o['controller']}, shaped plant {o['shaped_plant']} (of "
        f"{o['shaped_plant_full']}; removed poles {removed} rad/s)",
        f"Ts {d['Ts_s'] * 1e3:.3f} ms, {d['discretization']} prewarped at "
        f"{d['prewarp_rad_s']:.4f} rad/s",
        realization_line("fixed point K2d", d["realization"]),
    ]
    return d


def _scenario_twin(sc: Any, n: int) -> TwinRun:
    """The float twin of scenario ``sc`` over ``n`` steps (what :func:`analyze` compares)."""
    node = int(sc.plant_params.get("node", sc.nodes[0].id))
    sched = param_schedule(sc.timeline, node, sc.rate_hz)
    return run_twin(sc.plant_params, sched, n, process_period(sc.rate_hz), ctrl=1, node=node)


def prepare(sc: Any, jobs: JobRunner) -> dict[str, Any]:
    """Submit the float twin of a run that records every step (it depends on the scenario
    alone), so ``hil run``'s second process computes it while the timeline runs."""
    return {"steps": sc.steps, "twin": jobs.submit(_scenario_twin, sc, sc.steps)}


def analyze(ctx: RunContext) -> dict[str, Any]:
    """Time series, float twin, metrics, checks and the report PNGs (see the module doc)."""
    from rigs.cmg.firmware import REF_FRAC
    from rigs.cmg.plant import CMGParams

    sc, out, results = ctx.scenario, ctx.out, ctx.results
    node = int(sc.plant_params.get("node", sc.nodes[0].id))
    truth = _read_truth(out / "plant.csv")
    n = min(len(truth.get("t", [])), sc.steps)
    # the processes run at the rate the orchestrator passes them (``--rate f"{rate:g}"``, 6
    # significant digits: 226.244 Hz, Ts = 4.420007 ms); the twin must use the same period
    period = process_period(sc.rate_hz)
    t: FloatArray = np.arange(n, dtype=np.float64) * period
    th1: FloatArray = truth["theta1"][:n]
    th2: FloatArray = truth["theta2"][:n]
    rpm: FloatArray = truth["omega4"][:n] * 60.0 / (2.0 * math.pi)
    d3, d4, flags = _dac_from_log(ctx, node, n)
    hinf = (flags.astype(int) & 4) != 0
    p = CMGParams()
    sched = param_schedule(sc.timeline, node, sc.rate_hz)
    prep = ctx.prepared
    twin = prep["twin"].result() if prep is not None and prep["steps"] == n else \
        _scenario_twin(sc, n)
    # reference steps from the schedule (REF1/REF2 writes), in rad
    q = 1.0 / (1 << REF_FRAC)
    ref_steps: list[tuple[int, float, float]] = []  # (axis, t, target)
    for k in sorted(sched):
        for name, v in sched[k].items():
            if name in ("REF1", "REF2"):
                ref_steps.append((1 if name == "REF1" else 2, k * period,
                                  round(v / q) * q))
    k_sw = int(np.argmax(hinf)) if hinf.any() else n
    t_sw = k_sw * period
    r1, r2 = np.full(n, np.nan), np.full(n, np.nan)
    if k_sw < n:
        r1[k_sw:], r2[k_sw:] = th1[k_sw], th2[k_sw]
    for axis, ts, target in ref_steps:
        (r1 if axis == 1 else r2)[t >= ts - 1e-9] = target
    steps_doc = []
    for i, (axis, ts, target) in enumerate(ref_steps):
        y = th1 if axis == 1 else th2
        k0 = min(n - 1, round(ts / period))
        nxt = [s[1] for s in ref_steps[i + 1:] if s[0] == axis]
        t_end = min([sc.duration_s, *nxt, ts + 8.0])
        sm = step_metrics(t, y, ts, float(y[k0]), target, t_end)
        steps_doc.append({"axis": axis, "t": ts, "target_rad": target, **sm})
    rms_err = []
    settle_excl = np.zeros(n, dtype=bool)
    for _, ts, _ in ref_steps:
        settle_excl |= (t >= ts) & (t < ts + 5.0)
    for dd in sc.plant_params.get("disturbance", []):  # disturbance rejection is scored apart
        settle_excl |= (t >= float(dd["t"])) & (t < float(dd["t"]) + float(dd["duration"]) + 4.0)
    mask = hinf & ~settle_excl & np.isfinite(r1)
    for y, r in ((th1, r1), (th2, r2)):
        rms_err.append(float(np.sqrt(np.mean((y[mask] - r[mask]) ** 2))) if mask.any()
                       else math.nan)
    dists = []
    for dd in sc.plant_params.get("disturbance", []):
        t0, dur = float(dd["t"]), float(dd["duration"])
        m = (t >= t0) & (t < t0 + dur + 3.0)
        k0 = min(n - 1, round(t0 / period))
        if m.any():
            dev = max(float(np.max(np.abs(th1[m] - th1[k0]))),
                      float(np.max(np.abs(th2[m] - th2[k0]))))
            dists.append({"t": t0, "duration": dur, "torque": dd["torque"], "peak_dev_rad": dev})
    eff = {}
    for name, dac, ku in (("motor2_T3", d3, p.k_u3), ("motor1_T4", d4, p.k_u4)):
        eff[name] = {
            "rms_Nm_hinf": float(np.sqrt(np.mean((dac[hinf] * ku) ** 2))) if hinf.any() else 0.0,
            "max_abs_Nm": float(np.max(np.abs(dac)) * ku) if n else 0.0,
            "saturation_s": float(np.sum(np.abs(dac) >= 32767) * period),
            "saturation_s_hinf": float(np.sum((np.abs(dac) >= 32767) & hinf) * period),
        }
    jump = max(abs(d3[k_sw] - d3[k_sw - 1]), abs(d4[k_sw] - d4[k_sw - 1])) if 0 < k_sw < n \
        else math.nan
    rpm_sw = float(rpm[k_sw]) if k_sw < n else math.nan
    hm = hinf[: len(twin.t)]
    fvf = max(float(np.max(np.abs(th1[hm] - twin.theta1[hm]))),
              float(np.max(np.abs(th2[hm] - twin.theta2[hm])))) if hm.any() else math.nan
    fvf_dac = float(np.max(np.abs(np.column_stack([d3 - twin.dac3, d4 - twin.dac4])[hm]))) \
        if hm.any() else math.nan
    readback = None
    if "param_set" in results:
        readback = all(abs(v["read_back"] - v["requested"]) <= 2.0 ** -15 * max(1.0, abs(
            v["requested"])) for v in results["param_set"].values())
    overs: list[float] = [s["overshoot_pct"] for s in steps_doc if s["overshoot_pct"] is not None]
    settles: list[float | None] = [s["settle_time_s"] for s in steps_doc]
    values: dict[str, float | None] = {
        "overshoot_pct": max(overs) if overs else None,
        "settle_time_s": None if any(s is None for s in settles) or not settles
        else max(s for s in settles if s is not None),
        "rms_error_rad": max(rms_err) if rms_err else None,
        "dist_peak_rad": max((d["peak_dev_rad"] for d in dists), default=0.0),
        "fixed_vs_float_rad": fvf if ctx.lockstep else 0.0,
        "switch_jump_dac": jump,
        "rotor_rpm_err": abs(rpm_sw - 400.0),
        "param_readback": 1.0 if readback in (True, None) else 0.0,
    }
    checks = check_limits(values, sc.checks)
    metrics: dict[str, Any] = {
        "steps": steps_doc,
        "rms_error_rad": {"theta1": rms_err[0], "theta2": rms_err[1]},
        "disturbances": dists,
        "control_effort": eff,
        "switch": {"t_s": t_sw, "dac_jump_counts": jump, "rotor_rpm": rpm_sw},
        "fixed_vs_float": {"max_theta_rad": fvf, "max_dac_counts": fvf_dac,
                           "compared": "bus run (CTRL=0 fixed) vs in-process float twin "
                                       "(CTRL=1)" + ("" if ctx.lockstep else
                                                     "; real time: timing differs, not checked")},
        "rotor_rpm": {"min_hinf": float(np.min(rpm[hinf])) if hinf.any() else None,
                      "max_hinf": float(np.max(rpm[hinf])) if hinf.any() else None},
        # eq. (5) at the mean rotor speed under H∞, and at the 400 rpm the notch is designed
        # for (hil sweep cmg_rotor_speed: where the notch stops matching the nutation)
        "nutation": _nutation(rpm[hinf] if hinf.any() else rpm),
        "design": design_report(),
        "checks": checks,
        "pass": all(c["pass"] for c in checks.values()),
    }
    _write_timeseries(out / "timeseries.csv", t, th1, th2, r1, r2, rpm, d3, d4, hinf, twin)
    ctx.jobs.call(_plots, out, t, th1, th2, r1, r2, rpm, d3, d4, twin, dists, p, t_sw)
    return metrics


def _nutation(rpm: FloatArray) -> dict[str, float | None]:
    """Nutation frequency (eq. 5), Hz, at the mean of ``rpm`` and at the design's 400 rpm."""
    from rigs.cmg.plant import RPM, nutation_frequency

    mean = float(np.mean(rpm)) if len(rpm) else math.nan
    hz = 1.0 / (2.0 * math.pi)
    return {"hz": nutation_frequency(mean * RPM) * hz if math.isfinite(mean) else None,
            "design_hz": nutation_frequency(400.0 * RPM) * hz}


def _write_timeseries(path: Path, t: FloatArray, th1: FloatArray, th2: FloatArray,
                      r1: FloatArray, r2: FloatArray, rpm: FloatArray, d3: FloatArray,
                      d4: FloatArray, hinf: npt.NDArray[np.bool_], twin: TwinRun) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "theta1", "theta2", "ref1", "ref2", "rpm", "dac3", "dac4", "hinf",
                    "float_theta1", "float_theta2"])
        for k in range(t.size):
            w.writerow([f"{t[k]:.6f}", f"{th1[k]:.7g}", f"{th2[k]:.7g}", f"{r1[k]:.7g}",
                        f"{r2[k]:.7g}", f"{rpm[k]:.6g}", int(d3[k]), int(d4[k]), int(hinf[k]),
                        f"{twin.theta1[k]:.7g}", f"{twin.theta2[k]:.7g}"])


def _plots(out: Path, t: FloatArray, th1: FloatArray, th2: FloatArray, r1: FloatArray,
           r2: FloatArray, rpm: FloatArray, d3: FloatArray, d4: FloatArray, twin: TwinRun,
           dists: list[dict[str, Any]], p: Any, t_sw: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hil.rig.figures import envelope, save_png
    from rigs.cmg.sim import simulate_procedure

    def env(x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        return envelope(x, y, 9 * 90)  # px across: longer lines drawn as their envelope

    paper = simulate_procedure()
    fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for a, y, r, yf, yp, lab in ((ax[0], th1, r1, twin.theta1, paper.theta[:, 0], "θ1"),
                                 (ax[1], th2, r2, twin.theta2, paper.theta[:, 1], "θ2")):
        a.plot(*env(t, r), "k--", lw=1, label="reference")
        a.plot(*env(t, y), lw=1.2, label="bus, fixed point")
        a.plot(*env(twin.t, yf), lw=0.9, ls=":", label="float twin")
        a.plot(*env(paper.t, yp), lw=0.6, alpha=0.6, label="paper procedure (sim)")
        a.set_ylabel(f"{lab} (rad)")
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7, loc="best")
    ax[1].set_xlabel("t (s)")
    fig.suptitle(f"Fig. 6a analogue: tracking (H∞ from {t_sw:.2f} s)")
    fig.tight_layout()
    save_png(fig, out / "fig6_tracking.png", 90)
    plt.close(fig)
    fig, a = plt.subplots(figsize=(9, 3.5))
    a.plot(*env(t, rpm), label="bus, fixed point")
    a.plot(*env(twin.t, twin.rpm), ls=":", label="float twin")
    a.set_ylabel("rotor speed (rpm)")
    a.set_xlabel("t (s)")
    a.grid(True, alpha=0.3)
    a.legend(fontsize=7)
    fig.suptitle("Fig. 6b analogue: rotor speed ω4")
    fig.tight_layout()
    save_png(fig, out / "fig6b_rotor_speed.png", 90)
    plt.close(fig)
    fig, ax = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    ax[0].plot(*env(t, d4 * p.k_u4), label="bus, fixed point")
    ax[0].plot(*env(twin.t, twin.dac4 * p.k_u4), ls=":", label="float twin")
    ax[0].set_ylabel("T4 motor 1 (N·m)")
    ax[1].plot(*env(t, d3 * p.k_u3), label="bus, fixed point")
    ax[1].plot(*env(twin.t, twin.dac3 * p.k_u3), ls=":", label="float twin")
    ax[1].set_ylabel("T3 motor 2 (N·m)")
    ax[1].set_xlabel("t (s)")
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle("Fig. 7 analogue: control efforts")
    fig.tight_layout()
    save_png(fig, out / "fig7_efforts.png", 90)
    plt.close(fig)
    if dists:
        t0 = min(d["t"] for d in dists) - 1.0
        t1 = max(d["t"] + d["duration"] for d in dists) + 4.0
        m = (t >= t0) & (t <= t1)
        fig, ax = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
        ax[0].plot(*env(t[m], th1[m]), label="θ1 bus")
        ax[0].plot(*env(t[m], twin.theta1[m]), ls=":", label="θ1 float")
        ax[0].plot(*env(t[m], th2[m]), label="θ2 bus")
        ax[0].plot(*env(t[m], twin.theta2[m]), ls=":", label="θ2 float")
        ax[0].set_ylabel("gimbal angle (rad)")
        ax[1].plot(*env(t[m], rpm[m]), label="bus")
        ax[1].plot(*env(t[m], twin.rpm[m]), ls=":", label="float")
        ax[1].set_ylabel("rotor speed (rpm)")
        ax[1].set_xlabel("t (s)")
        for d in dists:
            for a in ax:
                a.axvspan(d["t"], d["t"] + d["duration"], color="0.85")
        for a in ax:
            a.grid(True, alpha=0.3)
            a.legend(fontsize=7)
        fig.suptitle("Fig. 8 analogue: disturbance rejection")
        fig.tight_layout()
        save_png(fig, out / "fig8_disturbance.png", 90)
        plt.close(fig)
