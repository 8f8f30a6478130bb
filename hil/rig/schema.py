"""The scenario schema: every field a scenario file may hold, with its type, unit, default and
allowed range, in one table the loader validates against and the reference is generated from.

:mod:`hil.rig.scenario` checks each field with :meth:`Field.check`; ``hil docs scenario``
(:mod:`hil.rig.schema_doc`) writes ``docs/scenario_reference.md`` from the same tables, and a
test compares the file with a fresh rendering, so the reference cannot drift from the loader.
Plant parameters, node options and check names belong to each rig; the reference lists them
from the rigs' own tables (constructor signatures, ``CHECKS``), not from here.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

__all__ = [
    "ACTION_ARGS",
    "ACTION_DOCS",
    "ACTION_VALUES",
    "GATEWAY_FIELDS",
    "NODE_FIELDS",
    "PACING",
    "PARAM_ENCODINGS",
    "PLANT_FIELDS",
    "TOP_FIELDS",
    "Field",
    "action_arg",
    "is_number",
]


def is_number(v: Any) -> bool:
    """A finite int or float that is not a bool."""
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class Field:
    """One scenario field.

    :param kind: ``str``, ``int``, ``float`` (an int is accepted), ``bool``, ``mapping``,
        ``list``, ``str|int`` or ``enum`` (one of ``choices``).
    :param default: the value when the field is absent; ``...`` = required.
    :param lo, hi: the allowed range (inclusive unless ``lo_open``) for numbers; for ``str``
        the length bounds.
    :param env: the environment variable that overrides it (run settings only).
    :param cli: the command-line option that overrides it.
    """

    key: str
    kind: str
    doc: str
    unit: str = ""
    default: Any = ...
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    choices: tuple[str, ...] = ()
    env: str = ""
    cli: str = ""

    @property
    def required(self) -> bool:
        """The field must be present."""
        return self.default is ...

    def range_text(self) -> str:
        """The allowed values in words, as the loader's errors and the reference say them."""
        if self.choices:
            return " or ".join(self.choices)
        if self.lo is None and self.hi is None:
            return ""
        unit = f" {self.unit}" if self.unit and self.kind != "str" else ""
        lo, hi = _num(self.lo), _num(self.hi)
        if self.lo_open:
            return f"> {lo} and <= {hi}{unit}"
        return f"{lo}..{hi}{unit}"

    def problem(self, v: Any) -> str | None:
        """Why ``v`` is not an allowed value of this field (type aside), or None."""
        if self.choices:
            return None if v in self.choices else f"must be {self.range_text()}, got {v!r}"
        if self.kind in ("int", "float"):
            ok = math.isfinite(v) and (self.lo is None or (v > self.lo if self.lo_open
                                                           else v >= self.lo)) \
                and (self.hi is None or v <= self.hi)
            return None if ok else f"must be {self.range_text()}, got {v}"
        if self.kind == "str" and self.lo is not None and self.hi is not None:
            ok = self.lo <= len(v) <= self.hi
            return None if ok else f"must have {self.lo:g}-{self.hi:g} characters, got {v!r}"
        return None


def _num(x: float | None) -> str:
    """A bound as people write it: integers in full (``1000000``), others with ``%g``."""
    if x is None:
        return "∞"
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


def _f(*args: Any, **kw: Any) -> tuple[str, Field]:
    f = Field(*args, **kw)
    return f.key, f


#: Top-level fields, in the order the reference lists them.
TOP_FIELDS: Mapping[str, Field] = dict([
    _f("name", "str", "Names the run directory (`runs/NAME-TIME/`): 1-64 letters, digits, "
       "`_`, `-` or `.`, starting with a letter or digit, no `..`.", default="the file's stem"),
    _f("description", "str", "One line shown by `hil list`.", default=""),
    _f("mode", "enum", "`lockstep`: the plant steps only when every actuator frame of the "
       "step arrived (deterministic, as fast as the machine goes); `realtime`: every process "
       "paces itself on the monotonic clock.", default="lockstep",
       choices=("lockstep", "realtime"), env="HIL_MODE", cli="--lockstep / --realtime"),
    _f("rate_hz", "float", "Plant sample rate = the MCU tick rate.", unit="Hz", default=1000.0,
       lo=1.0, hi=20000.0),
    _f("duration_s", "float", "Simulated time of the run.", unit="s", lo=0.0, hi=86400.0,
       lo_open=True),
    _f("bus", "str", "Bus connection string (`docs/hardware.md`), or `mesh` (a fresh "
       "hub-less hilmesh channel), `hub`, `relay`, `auto` (socketcan:vcan0 if present, else "
       "mesh).", default="auto", env="HIL_BUS", cli="--bus"),
    _f("mavlink", "str", "The gateway's MAVLink endpoint (`udpin:`, `udpout:`, `tcp:`, "
       "`tcpin:`, serial device); `auto` = `udpin:127.0.0.1:FREE` (a free port) for `hil "
       "run`, `udpin:127.0.0.1:14550` for `hil up`.", default="auto", env="HIL_MAVLINK",
       cli="--mavlink"),
    _f("pin", "str|int", "Lockstep CPU placement: `auto` (plant and MCUs share the last CPU), "
       "`off`, or a CPU number.", default="auto", env="HIL_PIN", cli="--pin"),
    _f("hosts", "str|int", "Lockstep node placement: `off` (one process per node), `N` (the "
       "nodes in N host processes, in order) or groups of node IDs (`1+2+3,4+5`: each group "
       "in one process, the other nodes alone); see `hil.rig.hosting`.", default="off",
       env="HIL_HOSTS", cli="--hosts"),
    _f("plant_timeout_s", "float", "Lockstep: wall seconds of plant silence after which the "
       "nodes fail safe (outputs to their safe value, FAULT on the bus).", unit="s",
       default=5.0, lo=0.05, hi=600.0),
    _f("plant", "mapping", "The plant process: `model` and `params` (below)."),
    _f("nodes", "list", "The MCU nodes, one process each unless `hosts` says otherwise (below); at "
       "least one."),
    _f("timeline", "list", "Ground-station actions at simulated times, in time order (below).",
       default=[]),
    _f("gateway", "mapping", "Options of the gateway process (below).", default={}),
    _f("checks", "mapping", "Pass/fail limits: check name → finite number. The names belong "
       "to the plant model's analysis (listed per model below); a failed check makes "
       "`hil run` exit 1.", default={}),
])

#: How the gateway serves integer parameters (``hil gateway --param-encoding``): ``c_cast``
#: (ArduPilot's: MAVProxy, QGroundControl) or ``bytewise`` (PX4's: MAVSDK).
PARAM_ENCODINGS = ("c_cast", "bytewise")

#: ``gateway:`` fields.
GATEWAY_FIELDS: Mapping[str, Field] = dict([
    _f("param_encoding", "enum", "How integer parameters go over MAVLink: `c_cast` "
       "(ArduPilot's: MAVProxy, QGroundControl) or `bytewise` (PX4's: MAVSDK); advertised in "
       "AUTOPILOT_VERSION.", default="c_cast", choices=PARAM_ENCODINGS,
       env="HIL_PARAM_ENCODING", cli="--param-encoding"),
])

#: ``plant:`` fields.
PLANT_FIELDS: Mapping[str, Field] = dict([
    _f("model", "str", "A plant model name (listed below)."),
    _f("params", "mapping", "Keyword arguments of the model (listed per model below), plus "
       "`actuator_timeout_periods` for every model (below).", default={}),
    _f("actuator_timeout_periods", "int", "Real time: missing sample periods after which an "
       "actuator input that stopped updating is cut to its safe state, as a motor driver does "
       "on signal loss (0 = hold forever). Given inside `params`.", unit="periods",
       default=50, lo=0, hi=1_000_000),
])

#: ``nodes[i]:`` fields; any other key is a firmware option (listed per firmware below).
NODE_FIELDS: Mapping[str, Field] = dict([
    _f("id", "int", "Node ID: the low 4 bits of its CAN IDs; unique in the scenario.",
       lo=1, hi=15),
    _f("firmware", "str", "A firmware name (listed below)."),
    _f("pacing", "mapping", "Real time only: the node process's pacing (below).", default={}),
])

#: ``nodes[i].pacing:`` fields (``hil mcu`` options of the same names).
PACING: Mapping[str, Field] = dict([
    _f("fifo", "int", "SCHED_FIFO priority of the node process (needs CAP_SYS_NICE).",
       default="not set", lo=1, hi=99),
    _f("cpu", "int", "CPU to pin the node process to.", default="not set", lo=0, hi=4095),
    _f("spin_margin_us", "int", "Sleep until this long before each deadline, then spin.",
       unit="µs", default="not set", lo=0, hi=100_000),
])

#: Timeline action → its arguments. An action with no argument table takes a scalar or list
#: (described in :data:`ACTION_DOCS`).
ACTION_ARGS: Mapping[str, Mapping[str, Field]] = {
    "param_read": {},
    "param_set": {},
    "arm": {},
    "motor_test": dict([
        _f("node", "int", "Node ID of the scenario.", default=1),
        _f("percent", "float", "Speed setpoint, percent of the node's full scale "
           "(MAV_CMD_DO_MOTOR_TEST, throttle type percent).", unit="%", lo=0.0, hi=100.0),
        _f("timeout_s", "float", "MAV_CMD_DO_MOTOR_TEST param 4: how long the test runs "
           "(0 = until the next one).", unit="s", default=0.0, lo=0.0, hi=3600.0),
    ]),
    "kill": dict([
        _f("process", "str", "Fault injection: SIGKILL this process: `plant`, `gateway` or "
           "`mcuN` (N a node ID)."),
    ]),
    "expect_fault": dict([
        _f("node", "int", "Node ID of the scenario.", default=1),
        _f("within_s", "float", "Deadline for the node's FAULT state to reach the ground "
           "station, wall-clock seconds from this step.", unit="s", default=2.0, lo=0.0, hi=3600.0),
    ]),
    "command": dict([
        _f("command", "int", "MAV_CMD number of a COMMAND_LONG.", lo=0, hi=65535),
        _f("params", "list", "param1.. of the command: up to 7 finite numbers.", default=[]),
        _f("expect", "int", "The MAV_RESULT the COMMAND_ACK must carry (0 = ACCEPTED).",
           default=0, lo=0, hi=255),
    ]),
}

#: What each action does and the shape of its value.
ACTION_DOCS: Mapping[str, str] = {
    "param_read": "A list of parameter names (1-16 characters each) to read with "
                  "PARAM_REQUEST_READ; the values go to `metrics.json` (`params_read`).",
    "param_set": "A mapping `NAME: value` (finite numbers) set with PARAM_SET; the value the "
                 "node holds (nearest in its Q format) is read back.",
    "arm": "`true` arms every node (MAV_CMD_COMPONENT_ARM_DISARM), `false` disarms.",
    "motor_test": "MAV_CMD_DO_MOTOR_TEST to one node (arguments below).",
    "kill": "SIGKILL one process, to test the failsafes (arguments below).",
    "expect_fault": "Wait until a node reports FAULT; the run fails if it does not in time.",
    "command": "Any COMMAND_LONG, checked against the expected MAV_RESULT.",
}

#: Validators of scalar/list action values (no argument table), for the loader.
ACTION_VALUES: Mapping[str, tuple[Callable[[Any], bool], str]] = {
    "param_read": (lambda v: isinstance(v, list) and bool(v) and all(
        isinstance(x, str) and 0 < len(x) <= 16 for x in v),
        "must be a list of parameter names (1-16 characters)"),
    "arm": (lambda v: isinstance(v, bool), "must be true or false"),
}


def action_arg(action: str, args: Mapping[str, Any], key: str) -> Any:
    """The value of argument ``key`` of a validated timeline ``action``, or its schema default
    (the orchestrator reads arguments through this, so a default lives in one place)."""
    spec = ACTION_ARGS[action][key]
    if key in args:
        return args[key]
    if spec.required:
        raise KeyError(f"{action}.{key} is required")
    return spec.default
