"""Per-plant analysis of a finished run: time series, reference, metrics, checks, plots.

Each plant family has an analysis module in its rig with ``CHECKS`` (check name → meaning, for
the scenario loader) and ``analyze(ctx) -> dict`` returning the metrics document (with
``checks`` and ``pass``). The table maps plant models to modules, imported only when needed.
This package imports no rig and, at run time, nothing of :mod:`hil.rig` (which imports it).
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Protocol

from hil.errors import ConfigError
from hil.registry import plugin_table

if TYPE_CHECKING:  # types only: the rig layer (scenario, outputs) imports this one, not back
    from hil.rig.outputs import LoggedFrame
    from hil.rig.scenario import Scenario

__all__ = ["ANALYZERS", "InlineJobs", "JobResult", "JobRunner", "RunContext", "analyzer_for",
           "check_limits", "checks_for", "known_analyzers"]

# Plant model → analysis module of the shipped rigs; third-party rigs add theirs through the
# ``hilgate.rigs`` entry points.
ANALYZERS: dict[str, str] = {
    "os4_motor": "rigs.os4.motor_analysis",
    "cmg_ecp750": "rigs.cmg.analysis",
    "os4_bench": "rigs.os4.analysis",
    "planar_quad": "rigs.planar_quad.analysis",
    "ugv_tri_rotor": "rigs.ugv.analysis",
}


class JobRunner(Protocol):
    """Where an analysis sends a call that writes a file nothing else in the run reads (a
    figure): :class:`InlineJobs`, or ``hil run``'s second process
    (:class:`hil.rig.sidejobs.SideJobs`)."""

    def call(self, fn: Callable[..., object], *args: Any) -> None:
        """Run ``fn(*args)`` (a module-level function) now or later, before the run directory
        is complete."""

    def submit(self, fn: Callable[..., Any], *args: Any) -> JobResult:
        """Run ``fn(*args)`` now or in the background; its value from ``.result()``."""


class JobResult(Protocol):
    """A submitted job's outcome."""

    def result(self) -> Any:
        """The return value (raises what the job raised)."""


class _Done:
    def __init__(self, value: Any) -> None:
        self._value = value

    def result(self) -> Any:
        return self._value


class InlineJobs:
    """Runs each job at once, in this process (``hil report``, sweeps, benchmarks)."""

    def call(self, fn: Callable[..., object], *args: Any) -> None:
        """``fn(*args)``, its exceptions propagating."""
        fn(*args)

    def submit(self, fn: Callable[..., Any], *args: Any) -> JobResult:
        """``fn(*args)`` now; its value from ``.result()``."""
        return _Done(fn(*args))


@dataclass
class RunContext:
    """What an analyzer gets: the scenario, the logged frames, the run directory, the
    orchestrator's results (GCS answers, faults...), the mode, and where figure writers go
    (``jobs.call(plot_function, *args)``: the same file whichever process draws it)."""

    scenario: Scenario
    frames: list[LoggedFrame]
    out: Path
    results: dict[str, Any] = field(default_factory=dict)
    lockstep: bool = True
    jobs: JobRunner = field(default_factory=InlineJobs)
    #: what the analysis module's ``prepare(scenario, jobs)`` returned when the rig came up
    #: (``hil run`` with its second process); None otherwise, and the analysis computes it all
    prepared: Any = None


def known_analyzers() -> dict[str, str]:
    """:data:`ANALYZERS` and the analyses of the third-party rigs."""
    return {**plugin_table("ANALYZERS"), **ANALYZERS}


def analyzer_for(plant_model: str) -> ModuleType:
    """The analysis module of ``plant_model``.

    :raises ConfigError: no analyzer for that model.
    """
    try:
        return importlib.import_module(known_analyzers()[plant_model])
    except KeyError:
        raise ConfigError(f"no analysis for plant model {plant_model!r}") from None


def checks_for(plant_model: str) -> dict[str, str]:
    """Check names a scenario of ``plant_model`` may use (empty if the model has none)."""
    if plant_model not in known_analyzers():
        return {}
    checks: dict[str, str] = analyzer_for(plant_model).CHECKS
    return checks


def check_limits(values: Mapping[str, float | None], limits: Mapping[str, float], *,
                 at_least: Collection[str] = ("param_readback",)) -> dict[str, dict[str, Any]]:
    """The scenario's checks against a run's values: ``{name: {value, limit, pass}}``.

    A check passes when its value is at most the limit (at least, for the names in
    ``at_least``); a missing or NaN value fails.
    """
    out: dict[str, dict[str, Any]] = {}
    for name, limit in limits.items():
        v = values.get(name)
        ok = v is not None and not math.isnan(v) and (v >= limit if name in at_least
                                                      else v <= limit)
        out[name] = {"value": v, "limit": limit, "pass": bool(ok)}
    return out
