"""Analysis of the OS4 motor-module scenarios: speed step responses against the float loop."""

from __future__ import annotations

from typing import Any

from hil.analysis import JobRunner, RunContext
from hil.rig.outputs import build_timeseries, evaluate, write_report_png, write_timeseries_csv

__all__ = ["CHECKS", "analyze"]

CHECKS = {
    "settle_time_s": "largest settling time after a setpoint step, s",
    "settle_band_counts": "settling band around the setpoint, counts/tick",
    "overshoot_pct": "largest overshoot, % of the step",
    "sse_counts": "largest steady-state error, counts/tick",
    "vs_reference_rms_counts": "largest RMS difference from the float reference, counts/tick",
    "param_readback": "1: every param_set must read back over CAN",
}


def prepare(sc: Any, jobs: JobRunner) -> dict[str, Any]:
    """Submit the float reference of a lockstep run (it depends on the scenario alone: the
    setpoints land at the steps the timeline names), so ``hil run``'s second process computes
    it while the timeline runs (0.08 s of the command's critical path, 2-vCPU EPYC,
    2026-12-17)."""
    from rigs.os4.reference import motor_reference

    return {"ref": jobs.submit(motor_reference, sc, sc.nodes[0].id)}


def analyze(ctx: RunContext) -> dict[str, Any]:
    """Time series, float reference, step metrics, checks and the report PNG."""
    # the reference imports the firmware and python-control (seconds): only a finished run
    # needs it, not the scenario loader that reads CHECKS
    from rigs.os4.design_report import design_report
    from rigs.os4.reference import motor_reference

    sc, out, results = ctx.scenario, ctx.out, ctx.results
    node = sc.nodes[0].id
    ts = build_timeseries(ctx.frames, sc.period_s, node, out / "plant.csv")
    write_timeseries_csv(out / "timeseries.csv", ts)
    schedule = None
    if not ctx.lockstep:  # compare the loop against the instants the setpoints really arrived
        sp = ts["setpoint"]
        schedule = [(int(ts["step"][i]), int(sp[i])) for i in range(len(sp))
                    if i == 0 or sp[i] != sp[i - 1]]
    prep = ctx.prepared
    if ctx.lockstep and isinstance(prep, dict) and "ref" in prep:
        ref = prep["ref"].result()
    else:
        ref = motor_reference(sc, node, schedule=schedule)
    readback = None
    if "param_set" in results:
        readback = all(abs(v["read_back"] - v["requested"]) <= 2.0 ** -9 * max(1, abs(
            v["requested"])) for v in results["param_set"].values())
    metrics = evaluate(sc, ts, ref, readback_ok=readback)
    metrics["design"] = design_report(sc, results)
    ctx.jobs.call(write_report_png, out / "report.png", sc, ts, ref, metrics)
    return metrics
