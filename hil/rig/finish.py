"""A run's directory from what the run produced (shared by the multi-process rig,
:mod:`hil.rig.orchestrator`, and the in-process mode, :mod:`hil.rig.inprocess`).

:func:`finish_run` writes ``can.log``, ``rig.dbc``, the inputs (``scenario.yaml``,
``params.json``), the rig's analysis (``timeseries.csv``, the figures, the metrics),
``run.mcap`` and ``metrics.json``. With ``hil run``'s second process
(:class:`hil.rig.sidejobs.SideJobs`), :func:`start_side_jobs` hands it what depends on the
scenario alone when the rig comes up, and the figures go there as the analysis draws them.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.analysis import InlineJobs, JobRunner, RunContext, analyzer_for
from hil.rig.outputs import LoggedFrame, write_can_log, write_json
from hil.rig.scenario import Scenario

if TYPE_CHECKING:
    from hil.rig.sidejobs import SideJobs

__all__ = ["RunResult", "SideStart", "finish_run", "start_side_jobs", "write_mcap",
           "write_rig_dbc", "write_run_inputs"]


@dataclass
class RunResult:
    """What a run produced."""

    out_dir: Path
    passed: bool
    metrics: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class SideStart:
    """What :func:`start_side_jobs` handed the side process when the rig came up."""

    rig_dbc: bool = False  #: ``rig.dbc`` was sent
    prepared: Any = None  #: what the analysis module's ``prepare`` returned


def finish_run(sc: Scenario, out: Path, frames: list[LoggedFrame], results: dict[str, Any],
               *, lockstep: bool, wall0: float, jobs: SideJobs | None = None,
               side: SideStart = SideStart()) -> RunResult:
    """Write the run directory from what a run produced: ``can.log``, ``rig.dbc``, the inputs,
    the rig's analysis (``timeseries.csv``, ``report.png``...), ``run.mcap``, ``metrics.json``.
    Shared by the multi-process rig and the in-process mode (:mod:`hil.rig.inprocess`).

    :param wall0: monotonic s when the run started (for ``total_wall_s``).
    :param jobs: a second process for ``rig.dbc`` and the figures (``hil run``), which
        writes them while this one writes the rest. None: all here.
    :param side: what :func:`start_side_jobs` already sent it (``RunContext.prepared``).
    """
    runner: JobRunner = jobs if jobs is not None else InlineJobs()
    if not side.rig_dbc:
        runner.call(write_rig_dbc, sc, out / "rig.dbc")
    write_run_inputs(sc, out, results)
    # the analysis first: it hands the figures to the second process, which draws them while
    # this one writes can.log (the analysis reads the frames, not the file); can.log is
    # written even when the analysis fails
    try:
        metrics = analyzer_for(sc.plant_model).analyze(
            RunContext(sc, frames, out, results, lockstep, jobs=runner, prepared=side.prepared))
    finally:
        write_can_log(out / "can.log", frames)
    metrics["run"] = {k: v for k, v in results.items() if k != "params"}
    metrics["run"]["frames_logged"] = len(frames)
    metrics["run"]["total_wall_s"] = time.monotonic() - wall0
    metrics["run"]["params_fetched"] = len(results.get("params", {}))
    pacing = {}
    for n in sc.nodes:  # real time: each MCU's tick lateness and overruns (written at exit)
        f = out / f"mcu{n.id}_pacing.json"
        if f.exists():
            pacing[f"node{n.id}"] = json.loads(f.read_text())
    if pacing:
        metrics["run"]["mcu_pacing"] = pacing
    metrics["run"]["mcap"] = write_mcap(out, metrics["run"].get("tlog_epoch_us"))
    if jobs is not None:
        jobs.finish()
    write_json(out / "metrics.json", metrics)
    return RunResult(out, bool(metrics["pass"]), metrics)


def write_run_inputs(sc: Scenario, out: Path, results: Mapping[str, Any]) -> None:
    """What ``hil report`` needs besides the logs: ``scenario.yaml`` (a copy of the scenario
    file that ran) and ``params.json`` (the parameters the ground station fetched at the
    start, in their units)."""
    if sc.path.is_file() and not (out / "scenario.yaml").exists():
        shutil.copyfile(sc.path, out / "scenario.yaml")
    write_json(out / "params.json", dict(results.get("params", {})))


def start_side_jobs(sc: Scenario, out: Path, jobs: SideJobs | None) -> SideStart:
    """Once the rig is up, hand the side process what depends on the scenario alone, so it is
    done while the timeline runs: ``rig.dbc``, and whatever the rig's analysis module submits
    in its optional ``prepare(scenario, jobs)`` (a float reference). No side process (or a
    real-time run, whose paced processes get the CPUs to themselves): nothing,
    :func:`finish_run` does it after the timeline."""
    if jobs is None:
        return SideStart()
    jobs.call(write_rig_dbc, sc, out / "rig.dbc")
    prepare = getattr(analyzer_for(sc.plant_model), "prepare", None)
    return SideStart(True, prepare(sc, jobs) if prepare is not None else None)


def write_rig_dbc(sc: Scenario, path: Path) -> None:
    """``rig.dbc``: the protocol expanded to the scenario's node IDs (stock tools decode
    ``can.log`` with it, no mask); per-tick frames carry the tick period as their cycle time."""
    from hil.protocol.rigdbc import cached_rig_dbc_text

    nodes = {n.id: n.firmware for n in sc.nodes}
    path.write_text(cached_rig_dbc_text(nodes, period_ms=1000.0 / sc.rate_hz),
                    encoding="utf-8")


def write_mcap(out: Path, tlog_epoch_us: int | None = None) -> dict[str, Any]:
    """``run.mcap`` from the run directory's logs; what was written and how long it took.
    ``tlog_epoch_us`` (lockstep: ``run.tlog_epoch_us``) puts the MAVLink channels on can.log's
    time base."""
    from hil.artifacts.mcapfile import write_run_mcap

    t0 = time.monotonic()
    s = write_run_mcap(out, tlog_epoch_us=tlog_epoch_us)
    return {"file": s.path.name, "can_frames": s.can_frames, "can_bad": s.can_bad,
            "mavlink": s.mavlink, "plant_rows": s.plant_rows, "write_s": time.monotonic() - t0}
