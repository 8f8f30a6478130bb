"""Per-plant analysis of a finished run: time series, reference, metrics, checks, plots.

Each plant family has a module here with ``CHECKS`` (check name → meaning, for the scenario
loader) and ``analyze(ctx) -> dict`` returning the metrics document (with ``checks`` and
``pass``). The table maps plant models to modules, imported only when needed.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

from hil.errors import ConfigError
from hil.outputs import LoggedFrame
from hil.scenario import Scenario

__all__ = ["ANALYZERS", "RunContext", "analyzer_for", "checks_for"]

ANALYZERS: dict[str, str] = {
    "os4_motor": "hil.analysis.motor",
    "cmg_ecp750": "hil.analysis.cmg",
    "os4_bench": "hil.analysis.os4",
}


@dataclass
class RunContext:
    """What an analyzer gets: the scenario, the logged frames, the run directory, the
    orchestrator's results (GCS answers, faults...) and the mode."""

    scenario: Scenario
    frames: list[LoggedFrame]
    out: Path
    results: dict[str, Any] = field(default_factory=dict)
    lockstep: bool = True


def analyzer_for(plant_model: str) -> ModuleType:
    """The analysis module of ``plant_model``.

    :raises ConfigError: no analyzer for that model.
    """
    try:
        return importlib.import_module(ANALYZERS[plant_model])
    except KeyError:
        raise ConfigError(f"no analysis for plant model {plant_model!r}") from None


def checks_for(plant_model: str) -> dict[str, str]:
    """Check names a scenario of ``plant_model`` may use (empty if the model has none)."""
    if plant_model not in ANALYZERS:
        return {}
    checks: dict[str, str] = analyzer_for(plant_model).CHECKS
    return checks
