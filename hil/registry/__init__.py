"""Where the core finds rigs: the shipped rig packages and third-party ones, by name only.

A rig is a package holding one bench: plant model(s), firmware, gateway extension, controller
design, analysis, its ``*.dbc`` frame family and its ``scenarios/*.yaml`` (``rigs/<name>/`` in
this repository). The core never imports a rig by a Python ``import``: the name tables hold
``"module:Class"`` strings (:data:`firmware_sim.runner.FIRMWARES`,
:data:`hil.plants.base.PLANTS`, :data:`gateway.extensions.EXTENSIONS`,
:data:`hil.analysis.ANALYZERS`) and are resolved with :mod:`importlib` when a name is asked
for, as python-can's ``BACKENDS`` table is. :data:`SHIPPED_RIGS` names the shipped packages
whose DBC files and scenarios are merged.

A third-party rig, shipped as its own distribution, registers its package in the
``hilgate.rigs`` entry-point group::

    [project.entry-points."hilgate.rigs"]
    ugv = "hilgate_ugv"

and puts its manifest in that package's ``__init__`` (strings only, nothing imported)::

    FIRMWARES = {"ugv_drive": "hilgate_ugv.firmware:DriveNode"}
    PLANTS = {"ugv": "hilgate_ugv.plant:UGVPlant"}
    ANALYZERS = {"ugv": "hilgate_ugv.analysis"}

Its ``*.dbc`` files (package root) and ``scenarios/*.yaml`` are found like the shipped ones.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.resources
import inspect
from collections.abc import Mapping
from functools import cache
from importlib.resources.abc import Traversable
from typing import Any

from hil.errors import ConfigError

__all__ = [
    "ENTRY_POINT_GROUP",
    "SHIPPED_RIGS",
    "check_switches",
    "plugin_rigs",
    "plugin_table",
    "rig_files",
    "rig_packages",
    "rig_yaml",
]

#: The rig packages shipped with hilgate, in merge order.
SHIPPED_RIGS: tuple[str, ...] = ("rigs.cmg", "rigs.os4", "rigs.planar_quad", "rigs.ugv")

#: Entry-point group of third-party rigs: ``name = "package"``.
ENTRY_POINT_GROUP = "hilgate.rigs"


@cache
def plugin_rigs() -> tuple[str, ...]:
    """Packages of the rigs registered in :data:`ENTRY_POINT_GROUP`, by entry-point name."""
    eps = sorted(importlib.metadata.entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name)
    return tuple(dict.fromkeys(e.value for e in eps if e.value not in SHIPPED_RIGS))


def rig_packages() -> tuple[str, ...]:
    """Every rig package: the shipped ones, then the third-party ones."""
    return SHIPPED_RIGS + plugin_rigs()


def plugin_table(table: str) -> dict[str, str]:
    """The entries of manifest table ``table`` (``FIRMWARES``, ``PLANTS``, ``ANALYZERS``,
    ``EXTENSIONS``) of
    every third-party rig; imports only those rigs' ``__init__`` modules.

    :raises ConfigError: a rig's table is not a mapping of strings.
    """
    out: dict[str, str] = {}
    for pkg in plugin_rigs():
        entries = getattr(importlib.import_module(pkg), table, {})
        if not isinstance(entries, dict) or not all(
                isinstance(k, str) and isinstance(v, str) for k, v in entries.items()):
            raise ConfigError(f"rig {pkg}: {table} must map names to 'module:Class' strings")
        out.update(entries)
    return out


def rig_files(suffix: str, sub: str = "") -> list[tuple[str, Traversable]]:
    """``(file name, file)`` of every file ending in ``suffix`` in folder ``sub`` of each rig
    package (shipped first, then third-party), sorted by name within a rig; rigs that are not
    installed are skipped."""
    out: list[tuple[str, Traversable]] = []
    for pkg in rig_packages():
        try:
            root = importlib.resources.files(pkg)
        except ModuleNotFoundError:
            continue  # not part of this build
        folder = root.joinpath(sub) if sub else root
        if not folder.is_dir():
            continue
        out += sorted(((p.name, p) for p in folder.iterdir() if p.name.endswith(suffix)),
                      key=lambda item: item[0])
    return out


def rig_yaml(sub: str) -> dict[str, Traversable]:
    """Name → file of every ``*.yaml`` in folder ``sub`` of each rig (``scenarios``,
    ``sweeps``): the name is the file's stem, and the first rig to ship a name wins."""
    out: dict[str, Traversable] = {}
    for fname, res in rig_files(".yaml", sub):
        out.setdefault(fname[:-5], res)
    return out


def check_switches(what: str, cls: type, kwargs: Mapping[str, Any]) -> None:
    """Refuse a non-boolean value for a constructor parameter of ``cls`` annotated ``bool``
    (a plant's ``native``, ``speed_loop``, ``imu_noise``; a firmware option): in Python any
    value is true or false, so a scenario's ``"off"`` or ``0.5`` would silently mean true.
    Plants and firmwares found through the name tables are built from scenario values with
    this check first (:func:`hil.plants.base.make_plant`, :func:`firmware_sim.runner.make_node`).

    :param what: how the error names the thing built (``plant os4_motor``, ``firmware x``).
    :raises ConfigError: the parameter and the value given.
    """
    try:
        params = inspect.signature(cls).parameters
    except (TypeError, ValueError):  # no signature to read: the constructor checks
        return
    for key, value in kwargs.items():
        p = params.get(key)
        if p is not None and p.annotation in ("bool", bool) and not isinstance(value, bool):
            raise ConfigError(f"{what}: {key} must be true or false, got {value!r}")
