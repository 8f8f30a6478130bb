"""The contract between a plant process and a plant model.

A model owns its physics (states, fixed-step integration) and its I/O mapping: which actuator
frames drive it, which sensor frames it produces each sample. The plant process
(:mod:`hil.plants.runner`) owns the bus, the pacing and the lockstep barrier.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from hil.errors import ConfigError
from hil.protocol.codec import Frame
from hil.registry import check_switches, plugin_table

__all__ = [
    "MAX_SUBSTEPS", "PLANTS", "PlantModel", "SensorFrame", "check_substeps", "known_plants",
    "make_plant",
]


@dataclass(frozen=True)
class SensorFrame:
    """A sensor frame to send: DBC name, node ID, raw signals."""

    name: str
    node: int
    signals: Mapping[str, int]


class PlantModel(ABC):
    """A continuous plant sampled every ``period_s``.

    Subclasses set :attr:`name` and implement the four hooks.
    """

    name: ClassVar[str] = ""

    @abstractmethod
    def actuator_keys(self) -> frozenset[tuple[str, int]]:
        """The (frame name, node) pairs the lockstep barrier waits for each step."""

    @abstractmethod
    def apply(self, frame: Frame) -> bool:
        """Take an actuator frame; return False when the frame is not for this model."""

    @abstractmethod
    def advance(self, dt_s: float) -> None:
        """Integrate the dynamics over ``dt_s`` seconds with the held inputs."""

    @abstractmethod
    def sample(self, step: int) -> list[SensorFrame]:
        """The sensor frames for sample ``step`` (quantized, as the sensors give them)."""

    @abstractmethod
    def truth(self) -> dict[str, float]:
        """The true signals (SI units) for the time-series record."""

    def stages(self, step: int) -> list[tuple[list[SensorFrame], frozenset[tuple[str, int]]]]:
        """Lockstep: the frames of sample ``step`` in stages, each with the frames to wait for
        (matched on their ``seq`` signal = step, modulo its width) before the next stage.

        The default is one stage: all sensor frames, then every actuator frame. A cascade of
        nodes (IMU → attitude controller → motor modules) stays deterministic with zero delay
        by staging: send the IMU frame, wait for the attitude setpoints; send the speed frames,
        wait for the PWM frames.
        """
        return [(self.sample(step), self.actuator_keys())]

    def barrier_frames(self) -> tuple[str, ...]:
        """Names of frames :meth:`stages` waits on that are not actuator frames (the plant's
        bus filter lets them through)."""
        return ()

    #: Real time: missing sample periods after which an actuator input that stopped updating
    #: is lost (:meth:`actuator_lost`), as a motor driver or ESC cuts its output on signal
    #: loss. A plant parameter (``actuator_timeout_periods`` in a scenario's ``plant.params``,
    #: taken by :func:`make_plant`); 50 periods = 50 ms at 1 kHz, the motor module's own
    #: sensor watchdog. 0 disables it (hold the last input forever).
    actuator_timeout_periods: int = 50

    def actuator_lost(self, name: str, node: int) -> bool:
        """Real time: actuator frame ``name`` of ``node`` stopped updating: put that input in
        its safe state (no drive). Returns False when the model keeps holding the last value
        (the default, for models without a safe state)."""
        return False


#: Integration substeps per plant step: more than this is no model any rig needs, and a huge
#: count (``substeps: 1e12``) would stall the plant in one step, deaf to SIGTERM.
MAX_SUBSTEPS = 1000


def check_substeps(model: str, substeps: object) -> int:
    """``substeps`` as an integer 1..:data:`MAX_SUBSTEPS`.

    :raises ConfigError: anything else.
    """
    if (not isinstance(substeps, int) or isinstance(substeps, bool)
            or not 1 <= substeps <= MAX_SUBSTEPS):
        raise ConfigError(f"{model}: substeps must be an integer 1..{MAX_SUBSTEPS}, got "
                          f"{substeps!r}")
    return substeps


# Model name → (module, class) of the shipped rigs, imported only when asked for (as python-can's
# BACKENDS table). Third-party rigs add theirs through the ``hilgate.rigs`` entry points.
PLANTS: dict[str, tuple[str, str]] = {
    "os4_motor": ("rigs.os4.motor", "OS4MotorPlant"),
    "cmg_ecp750": ("rigs.cmg.plant_io", "CMGBusPlant"),
    "os4_bench": ("rigs.os4.plant", "OS4BenchPlant"),
    "planar_quad": ("rigs.planar_quad.plant", "PlanarQuadPlant"),
    "ugv_tri_rotor": ("rigs.ugv.plant", "UGVPlant"),
}


def _split(target: str) -> tuple[str, str]:
    module, _, cls = target.partition(":")
    return module, cls


def known_plants() -> dict[str, tuple[str, str]]:
    """:data:`PLANTS` and the plant models of the third-party rigs."""
    extra = {k: _split(v) for k, v in plugin_table("PLANTS").items()}
    return {**extra, **PLANTS}


def make_plant(name: str, params: Mapping[str, Any] | None = None) -> PlantModel:
    """Build the plant model ``name`` with keyword parameters from a scenario.

    ``actuator_timeout_periods`` (every model; see :attr:`PlantModel.actuator_timeout_periods`)
    is taken here, the rest go to the model's constructor.

    :raises ConfigError: unknown model or unknown/invalid parameter.
    """
    table = known_plants()
    try:
        module, cls_name = table[name]
    except KeyError:
        raise ConfigError(
            f"unknown plant model {name!r}; known: {', '.join(sorted(table))}"
        ) from None
    cls = getattr(importlib.import_module(module), cls_name)
    kwargs = dict(params or {})
    timeout = kwargs.pop("actuator_timeout_periods", PlantModel.actuator_timeout_periods)
    if isinstance(timeout, bool) or not isinstance(timeout, int) or not 0 <= timeout <= 10**6:
        raise ConfigError(f"plant {name}: actuator_timeout_periods must be an integer "
                          f"0..1000000 (sample periods; 0 = never), got {timeout!r}")
    check_switches(f"plant {name}", cls, kwargs)
    try:
        plant = cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"plant {name}: {exc}") from exc
    assert isinstance(plant, PlantModel)
    plant.actuator_timeout_periods = timeout
    return plant
