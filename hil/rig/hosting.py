"""Node placement of a lockstep run: one process per node (the default), or node hosts.

A node host (``hil mcu-host``, :mod:`firmware_sim.host`) runs several nodes in one process,
each with its own firmware object, bus connection and frames; it saves the per-process
wake-ups of a multi-node rig on a machine with few CPUs. The ``hosts`` setting
(``--hosts`` > ``HIL_HOSTS`` > scenario ``hosts:`` > default ``off``) says which nodes share
a host:

``off``
    every node in its own ``hil mcu`` process (the HIL mode, the default);
``N``
    the nodes, in the scenario's order, in ``N`` host processes of as equal sizes as can be
    (``1``: all in one);
``1+2+3,4+5``
    these groups of node IDs each in one host; a node in no group has its own process.

What cannot work hosted is refused (:func:`check_hosted`): real-time mode (a host is
lockstep only), and a timeline ``kill`` or ``expect_fault`` of a hosted node (a SIGKILL of its
process would take the host's other nodes along).
``hil run --inprocess`` refuses hosts asked for on the command line or in the environment
(:func:`hil.rig.inprocess.check_inprocess`); a scenario's ``hosts:`` is moot there, as its
``pin:`` is.

Hosts are named ``mcuhost1``, ``mcuhost2``...: the processes' roles (their logs
``mcuhost<K>.log``), stopped with the nodes before the plant (``hil.rig.orchestrator``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from hil.errors import ConfigError

if TYPE_CHECKING:
    from hil.rig.procs import ProcessGroup
    from hil.rig.scenario import NodeSpec, Scenario, Step

__all__ = ["HOST_ROLE", "check_hosted", "host_argv", "host_groups", "hosts_text", "node_role",
           "parse_hosts", "placement_dict", "start_hosts"]

#: role of the K-th host process (K from 1)
HOST_ROLE = "mcuhost{}"

Groups = tuple[tuple[int, ...], ...]


def host_groups(value: str, node_ids: Sequence[int]) -> Groups:
    """The node IDs of each host process, in host order (``()`` for ``off``).

    :param value: a ``hosts`` setting (see the module doc).
    :param node_ids: the scenario's nodes, in its order.
    :raises ConfigError: malformed, more hosts than nodes, or a node ID not in the scenario
        or in two groups.
    """
    v = str(value).strip().lower()
    if v in ("off", ""):
        return ()
    ids = list(node_ids)
    if v.isdigit():
        n = int(v)
        if not 1 <= n <= len(ids):
            raise ConfigError(f"hosts {value!r}: between 1 and the {len(ids)} node(s)")
        size, extra = divmod(len(ids), n)
        out, at = [], 0
        for k in range(n):
            step = size + (k < extra)
            out.append(tuple(ids[at:at + step]))
            at += step
        return tuple(out)
    groups: list[tuple[int, ...]] = []
    seen: set[int] = set()
    for part in v.split(","):
        members = part.split("+")
        if not all(m.strip().isdigit() for m in members):
            raise ConfigError(f"hosts {value!r}: off, a number of hosts, or groups of node "
                              "IDs like 1+2+3,4+5")
        group = tuple(int(m) for m in members)
        for nid in group:
            if nid not in ids:
                raise ConfigError(f"hosts {value!r}: node {nid} is not a node of the "
                                  f"scenario ({', '.join(map(str, ids))})")
            if nid in seen:
                raise ConfigError(f"hosts {value!r}: node {nid} is in two hosts")
            seen.add(nid)
        groups.append(group)
    return tuple(groups)


def parse_hosts(value: str, node_ids: Sequence[int]) -> str:
    """A ``hosts`` setting checked against the scenario's nodes, normalized (``off``, ``N``
    or ``1+2,3``).

    :raises ConfigError: as :func:`host_groups`.
    """
    v = str(value).strip().lower()
    host_groups(v, node_ids)
    return "off" if v in ("off", "") else v.replace(" ", "")


def check_hosted(groups: Groups, *, mode: str, timeline: Sequence[Step], where: str) -> None:
    """Refuse what cannot run with these hosts (see the module doc).

    :param where: the scenario file (starts the timeline's errors).
    :raises ConfigError: one line naming the step, or the mode.
    """
    if not groups:
        return
    if mode != "lockstep":
        raise ConfigError(f"hosts: node hosts run lockstep only (mode {mode}); set hosts off")
    hosted = {nid for g in groups for nid in g}
    roles = {f"mcu{nid}" for nid in hosted}
    for s in timeline:
        if s.action == "kill" and s.args.get("process") in roles:
            raise ConfigError(f"{where}:{s.line}: kill {s.args['process']}: that node is "
                              "hosted (a SIGKILL would end its host's other nodes too); "
                              "leave it out of hosts")
        if s.action == "expect_fault" and s.args.get("node", 1) in hosted:
            raise ConfigError(f"{where}:{s.line}: expect_fault of node {s.args.get('node', 1)}:"
                              " that node is hosted; leave it out of hosts")


def host_argv(nodes: Sequence[NodeSpec], *, bus: str, rate_hz: float, plant_timeout_s: float,
              store_dir: Path) -> list[str]:
    """``hil mcu-host`` arguments for ``nodes`` (what each node's ``hil mcu --lockstep``
    would get: bus, rate, plant timeout, options, its store ``eeprom_node<ID>.json``)."""
    argv = ["mcu-host", "--bus", bus, "--rate", repr(rate_hz), "--plant-timeout",
            repr(plant_timeout_s), "--store-dir", str(store_dir)]
    for n in nodes:
        argv += ["--node", f"{n.firmware}:{n.id}"]
        if n.options:
            argv += ["--options", f"{n.id}={json.dumps(dict(n.options))}"]
    return argv


def node_role(groups: Groups, node_id: int) -> str:
    """The role of the process node ``node_id`` runs in: ``mcuN``, or its host's."""
    for k, group in enumerate(groups, 1):
        if node_id in group:
            return HOST_ROLE.format(k)
    return f"mcu{node_id}"


def start_hosts(procs: ProcessGroup, sc: Scenario, groups: Groups, bus: str, out: Path) \
        -> list[int | None]:
    """Start one ``hil mcu-host`` per group (logs ``mcuhost<K>.log`` in ``out``, the stores
    there too); their PIDs."""
    pids = []
    for k, group in enumerate(groups, 1):
        argv = host_argv([n for n in sc.nodes if n.id in group], bus=bus, rate_hz=sc.rate_hz,
                         plant_timeout_s=sc.plant_timeout_s, store_dir=out)
        pids.append(procs.start(HOST_ROLE.format(k), argv, out / f"{HOST_ROLE.format(k)}.log").pid)
    return pids


def hosts_text(groups: Groups) -> str:
    """For the console: ``; mcuhost1 hosts node(s) 1, 2, 3`` per host ("" with none)."""
    return "".join(f"; {HOST_ROLE.format(k)} hosts node(s) {', '.join(map(str, g))}"
                   for k, g in enumerate(groups, 1))


def placement_dict(value: str, groups: Groups, node_ids: Sequence[int]) -> dict[str, object]:
    """For metrics.json: the setting, each host's nodes, the nodes in their own process."""
    hosted = {nid for g in groups for nid in g}
    return {"hosts": value,
            "host_processes": {HOST_ROLE.format(k): list(g) for k, g in enumerate(groups, 1)},
            "own_process": [f"mcu{n}" for n in node_ids if n not in hosted]}
