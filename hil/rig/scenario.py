"""Scenario files: YAML in, validated frozen values out, errors naming file, line and field.

A scenario names the plant, the nodes and their firmware, the rate, the bus, the timeline of
ground-station actions and the pass/fail checks. See ``rigs/os4/scenarios/os4_motor_step.yaml``.

Run settings are resolved by :func:`resolve_settings` with one precedence:
command line > environment (``HIL_BUS``, ``HIL_MAVLINK``, ``HIL_MODE``, ``HIL_PIN``,
``HIL_PARAM_ENCODING``, ``HIL_HOSTS``) > scenario > defaults. The gateway's own settings sit
in the scenario's ``gateway:`` mapping (``gateway: {param_encoding: bytewise}``).
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

import yaml

from hil.analysis import checks_for
from hil.errors import ConfigError
from hil.registry import rig_yaml
from hil.rig.hosting import check_hosted, host_groups, parse_hosts
from hil.rig.placement import parse_pin
from hil.rig.schema import (
    ACTION_ARGS,
    ACTION_VALUES,
    GATEWAY_FIELDS,
    NODE_FIELDS,
    PACING,
    PARAM_ENCODINGS,
    PLANT_FIELDS,
    TOP_FIELDS,
    Field,
    is_number,
)
from hil.yamltext import read_bounded_text, yaml_error

__all__ = [
    "ACTIONS",
    "PARAM_ENCODINGS",
    "NodeSpec",
    "RunSettings",
    "Scenario",
    "Step",
    "builtin_scenarios",
    "check_models",
    "load_scenario",
    "resolve_settings",
]


class _Map(dict[str, Any]):
    """A mapping that remembers the line of each key (1-based)."""

    lines: dict[str, int]
    line: int


#: Bounds of a scenario file: bytes (the shipped ones are under 3 KB; PyYAML's pure-Python
#: parser needs seconds for 40 KB of short tokens), nesting depth (PyYAML recurses per level),
#: and values once aliases are expanded (an "alias bomb" of a few hundred bytes otherwise
#: expands to billions of values).
MAX_BYTES = 32 * 1024
MAX_DEPTH = 32
MAX_NODES = 10_000
#: Bound of the JSON a plant's params or a node's options become on a child's command line.
MAX_ARG_BYTES = 16 * 1024
#: A scenario name names the run directory: one path component, no ``..``.
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


class _LimitError(yaml.MarkedYAMLError):
    """A scenario file past one of the loader's bounds."""


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader with bounded nesting depth and alias expansion."""

    _depth = 0

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node | None:
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                mark = self.peek_event().start_mark  # type: ignore[no-untyped-call]
                raise _LimitError(problem=f"nested deeper than {MAX_DEPTH} levels",
                                  problem_mark=mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def get_single_node(self) -> yaml.Node | None:
        node = super().get_single_node()
        if node is not None:
            _expanded_size(node, {}, set())
        return node


def _expanded_size(node: yaml.Node, memo: dict[int, int], open_: set[int]) -> int:
    """Nodes of ``node`` with every alias expanded; bounded by :data:`MAX_NODES`."""
    key = id(node)
    if key in memo:
        return memo[key]
    if key in open_:
        raise _LimitError(problem="an alias refers to the node that contains it",
                          problem_mark=node.start_mark)
    open_.add(key)
    n = 1
    if isinstance(node, yaml.SequenceNode):
        n += sum(_expanded_size(c, memo, open_) for c in node.value)
    elif isinstance(node, yaml.MappingNode):
        n += sum(_expanded_size(k, memo, open_) + _expanded_size(v, memo, open_)
                 for k, v in node.value)
    open_.discard(key)
    if n > MAX_NODES:
        raise _LimitError(problem=f"more than {MAX_NODES} values once aliases are expanded",
                          problem_mark=node.start_mark)
    memo[key] = n
    return n


def _construct_map(loader: _Loader, node: yaml.MappingNode) -> _Map:
    m = _Map()
    m.lines = {}
    m.line = node.start_mark.line + 1
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        if not isinstance(key, str):
            raise _LimitError(problem="keys must be strings", problem_mark=key_node.start_mark)
        m[key] = loader.construct_object(value_node, deep=True)
        m.lines[key] = key_node.start_mark.line + 1
    return m


_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_map)

#: timeline action → allowed argument keys (the schema's argument tables)
ACTIONS: dict[str, frozenset[str]] = {a: frozenset(args) for a, args in ACTION_ARGS.items()}


@dataclass(frozen=True)
class Step:
    """One timeline step: at simulated time ``t`` (s) do ``action`` with ``args``."""

    t: float
    action: str
    args: Any
    line: int = 0


@dataclass(frozen=True)
class NodeSpec:
    """An MCU node: ID, firmware name, firmware options, real-time pacing options."""

    id: int
    firmware: str
    options: Mapping[str, Any] = field(default_factory=dict)
    #: real time only: ``fifo`` (SCHED_FIFO priority 1..99), ``cpu`` (CPU to pin to),
    #: ``spin_margin_us`` (sleep-then-spin margin, µs); ``hil mcu`` options of the same names
    pacing: Mapping[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class Scenario:
    """A validated scenario."""

    name: str
    path: Path
    description: str
    rate_hz: float
    duration_s: float
    mode: str
    bus: str
    mavlink: str
    plant_model: str
    plant_params: Mapping[str, Any]
    nodes: tuple[NodeSpec, ...]
    timeline: tuple[Step, ...]
    checks: Mapping[str, float]
    plant_timeout_s: float = 5.0
    pin: str = ""  # CPU placement (hil.rig.placement); "" = not set in the scenario
    param_encoding: str = ""  # gateway.param_encoding; "" = not set in the scenario
    hosts: str = ""  # node hosts (hil.rig.hosting); "" = not set in the scenario

    @property
    def period_s(self) -> float:
        """Sample/tick period, s."""
        return 1.0 / self.rate_hz

    @property
    def steps(self) -> int:
        """Number of plant steps in the run."""
        return round(self.duration_s * self.rate_hz)


_KINDS: dict[str, type | tuple[type, ...]] = {
    "str": str, "enum": str, "int": int, "float": float, "bool": bool, "list": list,
    "str|int": (str, int),
}


class _Ctx:
    def __init__(self, path: Path) -> None:
        self.path = path

    def err(self, line: int, where: str, msg: str) -> ConfigError:
        return ConfigError(f"{self.path}:{line}: {where}: {msg}")

    def get(self, m: _Map, key: str, kind: type | tuple[type, ...], where: str,
            default: Any = ..., line: int | None = None) -> Any:
        if key not in m:
            if default is ...:
                raise self.err(line or m.line, where, f"missing required field {key!r}")
            return default
        v = m[key]
        if kind is float and isinstance(v, int) and not isinstance(v, bool):
            try:
                v = float(v)
            except OverflowError:
                raise self.err(m.lines[key], f"{where}{key}", "number out of range") from None
        if not isinstance(v, kind) or (isinstance(v, bool) and kind in (int, float)):
            name = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
            raise self.err(m.lines[key], f"{where}{key}", f"must be {name}, got {v!r}")
        return v


def _field(ctx: _Ctx, m: _Map, spec: Field, where: str, default: Any = ...) -> Any:
    """Field ``spec`` of mapping ``m``: present or defaulted, of its type and within its range
    (:mod:`hil.rig.schema`)."""
    kind = _KINDS.get(spec.kind, _Map)
    if default is ... and not spec.required:
        default = _Map() if kind is _Map else spec.default
    v = ctx.get(m, spec.key, kind, where, default=default)
    if spec.key in m and kind is not _Map:
        problem = spec.problem(v)
        if problem:
            raise ctx.err(m.lines[spec.key], f"{where}{spec.key}", problem)
    return v


def _shipped() -> dict[str, Traversable]:
    """Scenario name → file, from every rig's ``scenarios/`` (:func:`hil.registry.rig_yaml`)."""
    return rig_yaml("scenarios")


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped with hilgate (each rig's ``scenarios/*.yaml``)."""
    return sorted(_shipped())


def _locate(ref: str | Path) -> Path:
    if not str(ref).strip():
        raise ConfigError("scenario: empty name; give a file or a shipped name")
    p = Path(ref)
    if p.is_dir():
        raise ConfigError(f"scenario {str(ref)!r} is a directory, not a scenario file")
    if p.exists():
        if not p.is_file():
            raise ConfigError(f"scenario {str(ref)!r} is not a regular file")
        return p
    name = str(ref)
    name = name[:-5] if name.endswith(".yaml") else name
    res = _shipped().get(Path(name).name)
    if res is not None and res.is_file():
        return Path(str(res))
    raise ConfigError(
        f"scenario {ref!r} not found (a path, or one of: {', '.join(builtin_scenarios())})"
    )


def load_scenario(ref: str | Path) -> Scenario:
    """Load and validate a scenario by path or shipped name.

    :raises ConfigError: with ``file:line: field: problem``.
    """
    path = _locate(ref)
    ctx = _Ctx(path)
    doc = _parse(path)
    if not isinstance(doc, _Map):
        raise ConfigError(f"{path}:1: the scenario must be a mapping")
    for key in doc:
        if key not in TOP_FIELDS:
            raise ctx.err(doc.lines[key], key,
                          f"unknown field; known: {', '.join(sorted(TOP_FIELDS))}")
    T = TOP_FIELDS
    name = _field(ctx, doc, T["name"], "", default=path.stem)
    if not _NAME.fullmatch(name) or ".." in name:
        raise ctx.err(doc.lines.get("name", 1), "name",
                      f"must be 1-64 letters, digits, '_', '-' or '.' (it names the run "
                      f"directory), got {name!r}")
    rate = _field(ctx, doc, T["rate_hz"], "")
    duration = _field(ctx, doc, T["duration_s"], "")
    mode = _field(ctx, doc, T["mode"], "")
    plant = _field(ctx, doc, T["plant"], "")
    plant_model = _field(ctx, plant, PLANT_FIELDS["model"], "plant.")
    from hil.plants.base import known_plants  # name tables only; the modules load when used

    PLANTS = known_plants()

    if plant_model not in PLANTS:
        raise ctx.err(plant.lines["model"], "plant.model",
                      f"unknown plant model {plant_model!r}; known: {', '.join(sorted(PLANTS))}")
    for key in plant:
        if key not in ("model", "params"):
            raise ctx.err(plant.lines[key], f"plant.{key}", "unknown field; known: model, params")
    plant_params = _field(ctx, plant, PLANT_FIELDS["params"], "plant.")
    _bounded_json(ctx, plant_params, plant.lines.get("params", plant.line), "plant.params")
    nodes_raw = _field(ctx, doc, T["nodes"], "")
    nodes: list[NodeSpec] = []
    for i, n in enumerate(nodes_raw):
        if not isinstance(n, _Map):
            raise ctx.err(doc.lines["nodes"], f"nodes[{i}]", "must be a mapping")
        nid = _field(ctx, n, NODE_FIELDS["id"], f"nodes[{i}].")
        if any(x.id == nid for x in nodes):
            raise ctx.err(n.lines["id"], f"nodes[{i}].id", f"duplicate node id {nid}")
        fw = _field(ctx, n, NODE_FIELDS["firmware"], f"nodes[{i}].")
        from firmware_sim.runner import known_firmwares

        FIRMWARES = known_firmwares()

        if fw not in FIRMWARES:
            raise ctx.err(n.lines["firmware"], f"nodes[{i}].firmware",
                          f"unknown firmware {fw!r}; known: {', '.join(sorted(FIRMWARES))}")
        opts = {k: v for k, v in n.items() if k not in NODE_FIELDS}
        _bounded_json(ctx, opts, n.line, f"nodes[{i}] options")
        nodes.append(NodeSpec(nid, fw, opts, _pacing(ctx, n, f"nodes[{i}].")))
    if not nodes:
        raise ctx.err(doc.lines["nodes"], "nodes", "at least one node is required")
    steps: list[Step] = []
    for i, s in enumerate(_field(ctx, doc, T["timeline"], "")):
        where = f"timeline[{i}]"
        if not isinstance(s, _Map):
            raise ctx.err(doc.lines.get("timeline", 0), where, "must be a mapping")
        t = ctx.get(s, "t", float, f"{where}.")
        if not (math.isfinite(t) and 0 <= t <= duration):
            raise ctx.err(s.lines["t"], f"{where}.t", f"must be within 0..{duration} s, got {t}")
        acts = [k for k in s if k != "t"]
        if len(acts) != 1 or acts[0] not in ACTIONS:
            raise ctx.err(s.line, where,
                          f"needs exactly one action of: {', '.join(sorted(ACTIONS))}; got {acts}")
        act = acts[0]
        args = s[act]
        allowed = ACTIONS[act]
        if allowed:
            if not isinstance(args, _Map):
                raise ctx.err(s.lines[act], f"{where}.{act}", "must be a mapping")
            extra = set(args) - allowed
            if extra:
                raise ctx.err(s.lines[act], f"{where}.{act}",
                              f"unknown keys {sorted(extra)}; allowed: {sorted(allowed)}")
        _check_action(ctx, s, where, act, args, {n.id for n in nodes})
        if steps and t < steps[-1].t:
            raise ctx.err(s.lines["t"], f"{where}.t", "timeline must be in time order")
        steps.append(Step(t, act, _plain(args), s.line))
    checks_raw = _field(ctx, doc, T["checks"], "")
    checks: dict[str, float] = {}
    known = checks_for(plant_model)  # the plant family's analysis owns its check names
    for k in checks_raw:
        if k not in known:
            raise ctx.err(checks_raw.lines[k], f"checks.{k}",
                          f"unknown check; known: {', '.join(sorted(known))}")
        checks[k] = float(ctx.get(checks_raw, k, float, "checks."))
        if not math.isfinite(checks[k]):
            raise ctx.err(checks_raw.lines[k], f"checks.{k}", f"must be finite, got {checks[k]}")
    return Scenario(
        name=name,
        path=path,
        description=_field(ctx, doc, T["description"], ""),
        rate_hz=rate,
        duration_s=duration,
        mode=mode,
        bus=_field(ctx, doc, T["bus"], ""),
        mavlink=_field(ctx, doc, T["mavlink"], ""),
        pin=_setting(ctx, doc, "pin", parse_pin),
        hosts=_setting(ctx, doc, "hosts", lambda v: parse_hosts(v, [n.id for n in nodes])),
        plant_model=plant_model,
        plant_params=_plain(plant_params),
        nodes=tuple(nodes),
        timeline=tuple(steps),
        checks=checks,
        plant_timeout_s=float(_field(ctx, doc, T["plant_timeout_s"], "")),
        param_encoding=_gateway(ctx, doc),
    )


def _parse(path: Path) -> _Map:
    """Read and parse a scenario file within the loader's bounds.

    :raises ConfigError: one line, ``file:line: problem``.
    """
    text = read_bounded_text(path, MAX_BYTES, "a scenario")
    try:
        doc = yaml.load(text, Loader=_Loader)
    except RecursionError:
        raise ConfigError(f"{path}: nested too deeply") from None
    except yaml.YAMLError as exc:
        kind = "YAML" if isinstance(exc, _LimitError) else "YAML syntax"
        raise yaml_error(path, exc, kind) from None
    if not isinstance(doc, _Map):
        raise ConfigError(f"{path}:1: the scenario must be a mapping")
    return doc


def _bounded_json(ctx: _Ctx, value: Any, line: int, where: str) -> None:
    """Refuse values a child's command line cannot carry (non-finite, oversized)."""
    try:
        text = json.dumps(_plain(value), allow_nan=False)
    except (ValueError, TypeError) as exc:
        raise ctx.err(line, where, f"must hold finite numbers, strings, lists and mappings "
                      f"only ({exc})") from None
    if len(text) > MAX_ARG_BYTES:
        raise ctx.err(line, where, f"too large: {len(text)} bytes as JSON, at most "
                      f"{MAX_ARG_BYTES}")


def _check_action(ctx: _Ctx, s: _Map, where: str, act: str, args: Any,
                  node_ids: set[int]) -> None:
    """Each action's arguments: their types and ranges (the schema's argument tables), and what
    the schema cannot say alone (node IDs of this scenario, process roles, parameter lists)."""
    line = s.lines[act]
    w = f"{where}.{act}"
    if act in ACTION_VALUES:
        ok, msg = ACTION_VALUES[act]
        if not ok(args):
            raise ctx.err(line, w, f"{msg}, got {args!r}")
        return
    if act == "param_set":
        if not (isinstance(args, _Map) and args):
            raise ctx.err(line, w, f"must map NAME: value, got {args!r}")
        for k, v in args.items():
            if not (isinstance(k, str) and 0 < len(k) <= 16):
                raise ctx.err(line, w, f"parameter names have 1-16 characters, got {k!r}")
            if not is_number(v):
                raise ctx.err(args.lines.get(k, line), f"{w}.{k}",
                              f"must be a finite number, got {v!r}")
        return
    for key, spec in ACTION_ARGS[act].items():
        aline = args.lines.get(key, line)
        if key not in args:
            if spec.required:
                raise ctx.err(line, f"{w}.{key}", f"missing required argument ({spec.doc})")
            continue
        v = args[key]
        if spec.kind in ("int", "float"):
            what = "an integer" if spec.kind == "int" else "a number"
            if not is_number(v) or (spec.kind == "int" and not isinstance(v, int)):
                raise ctx.err(aline, f"{w}.{key}", f"must be {what} {spec.range_text()}, "
                              f"got {v!r}")
            problem = spec.problem(v)
            if problem:
                raise ctx.err(aline, f"{w}.{key}", problem)
        if key == "node" and v not in node_ids:
            raise ctx.err(aline, f"{w}.{key}", f"must be a node of this scenario "
                          f"({', '.join(map(str, sorted(node_ids)))}), got {v!r}")
    if act == "kill":
        roles = ["plant", "gateway", *(f"mcu{i}" for i in sorted(node_ids))]
        if args.get("process") not in roles:
            raise ctx.err(args.lines.get("process", line), f"{w}.process",
                          f"must be one of {', '.join(roles)}, got {args.get('process')!r}")
    elif act == "command":
        params = args.get("params", [])
        if not (isinstance(params, list) and len(params) <= 7 and all(map(is_number, params))):
            raise ctx.err(args.lines.get("params", line), f"{w}.params",
                          f"must be a list of up to 7 finite numbers, got {params!r}")


def _plain(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_plain(x) for x in v]
    return v


def _pacing(ctx: _Ctx, node: _Map, where: str) -> dict[str, int]:
    raw = _field(ctx, node, NODE_FIELDS["pacing"], where)
    out: dict[str, int] = {}
    for key in raw:
        if key not in PACING:
            raise ctx.err(raw.lines[key], f"{where}pacing.{key}",
                          f"unknown pacing option; known: {', '.join(PACING)}")
        out[key] = _field(ctx, raw, PACING[key], f"{where}pacing.")
    return out


def _gateway(ctx: _Ctx, doc: _Map) -> str:
    """The ``gateway:`` mapping; returns its ``param_encoding`` ("" when not set)."""
    gw = _field(ctx, doc, TOP_FIELDS["gateway"], "")
    for key in gw:
        if key not in GATEWAY_FIELDS:
            raise ctx.err(gw.lines[key], f"gateway.{key}", f"unknown gateway option; known: "
                          f"{', '.join(sorted(GATEWAY_FIELDS))}")
    return str(_field(ctx, gw, GATEWAY_FIELDS["param_encoding"], "gateway.", default=""))


def _setting(ctx: _Ctx, doc: _Map, key: str, check: Callable[[str], str]) -> str:
    """A run setting's scenario value, checked and normalized ("" when not set)."""
    if key not in doc:
        return ""
    v = _field(ctx, doc, TOP_FIELDS[key], "")
    try:
        return check(str(v))
    except ConfigError as exc:
        raise ctx.err(doc.lines[key], key, str(exc)) from None


@dataclass(frozen=True)
class RunSettings:
    """Resolved run settings (see the module docstring for the precedence)."""

    mode: str
    bus: str
    mavlink: str
    sources: Mapping[str, str]
    pin: str = "auto"  # CPU placement of the lockstep chain (hil.rig.placement)
    param_encoding: str = "c_cast"  # the gateway's integer parameters (PARAM_ENCODINGS)
    hosts: str = "off"  # which nodes share a host process (hil.rig.hosting)


def resolve_settings(
    scenario: Scenario,
    *,
    cli: Mapping[str, str | None],
    env: Mapping[str, str] | None = None,
    defaults: Mapping[str, str] | None = None,
) -> RunSettings:
    """CLI > environment > scenario > defaults, for ``mode``, ``bus``, ``mavlink``, ``pin``,
    ``param_encoding`` and ``hosts`` (environment ``HIL_<KEY>``, e.g. ``HIL_PARAM_ENCODING``).

    :param defaults: a command's own defaults (``hil up`` listens on 14550); a scenario value
        ``auto`` means "the default" and so does not override them.
    """
    env = os.environ if env is None else env
    defaults = {"mode": "lockstep", "bus": "auto", "mavlink": "auto", "pin": "auto",
                "param_encoding": "c_cast", "hosts": "off", **(defaults or {})}
    from_scenario = {"mode": scenario.mode, "bus": scenario.bus, "mavlink": scenario.mavlink,
                     "pin": scenario.pin, "param_encoding": scenario.param_encoding,
                     "hosts": scenario.hosts}
    out: dict[str, str] = {}
    sources: dict[str, str] = {}
    for key in defaults:
        for source, value in (
            ("command line", cli.get(key)),
            ("environment", env.get(f"HIL_{key.upper()}")),
            ("scenario", "" if from_scenario[key] == "auto" else from_scenario[key]),
            ("default", defaults[key]),
        ):
            if value:
                out[key], sources[key] = value, source
                break
    if out["mode"] not in ("lockstep", "realtime"):
        raise ConfigError(f"mode ({sources['mode']}): must be lockstep or realtime")
    if out["param_encoding"] not in PARAM_ENCODINGS:
        raise ConfigError(f"param_encoding ({sources['param_encoding']}): must be "
                          f"{' or '.join(PARAM_ENCODINGS)}, got {out['param_encoding']!r}")
    try:
        pin = parse_pin(out["pin"])
    except ConfigError as exc:
        raise ConfigError(f"pin ({sources['pin']}): {exc}") from None
    ids = [n.id for n in scenario.nodes]
    try:
        hosts = parse_hosts(out["hosts"], ids)
        check_hosted(host_groups(hosts, ids), mode=out["mode"], timeline=scenario.timeline,
                     where=str(scenario.path))
    except ConfigError as exc:
        raise ConfigError(f"hosts ({sources['hosts']}): {exc}") from None
    return RunSettings(out["mode"], out["bus"], out["mavlink"], sources, pin,
                       out["param_encoding"], hosts)


def check_models(sc: Scenario) -> None:
    """Build the plant and every node's firmware once (what ``hil run`` and ``hil sweep``
    check before anything starts), so bad parameters are one line now instead of a child's or a
    worker's log later.

    :raises ConfigError: ``plant.params: ...`` or ``nodes[i]: ...``.
    """
    from firmware_sim.runner import make_node
    from hil.plants.base import make_plant

    try:
        make_plant(sc.plant_model, sc.plant_params)
    except (ConfigError, ValueError, TypeError, ArithmeticError) as exc:
        raise ConfigError(f"plant.params: {exc}") from None
    for i, n in enumerate(sc.nodes):
        try:
            make_node(n.firmware, n.id, period_s=sc.period_s, options=dict(n.options))
        except (ConfigError, ValueError, TypeError, ArithmeticError) as exc:
            raise ConfigError(f"nodes[{i}]: {exc}") from None
