"""A node host: several firmware nodes in one process, in lockstep (``hil mcu-host``).

Why: on a 2-vCPU machine a six-node lockstep rig spends most of its CPU on process wake-ups
(every plant step wakes each node process) and on the per-process frame handling around the
firmware, not in the firmware. A host runs several :class:`firmware_sim.runner.NodeRunner`
in one loop, so one wake-up serves every node whose frames are waiting.

Each hosted node is still what its own ``hil mcu --lockstep`` process is: its own firmware
object and parameter store (:func:`firmware_sim.runner.make_node`), its **own bus
connection** (:func:`hil.bus.connection.open_bus` of the same connection string, with the
node's own filters), its own frames, and the same loop body
(:meth:`~firmware_sim.runner.NodeRunner.lockstep_poll`: the plant-liveness watchdog, the idle
NODE_STATUS before the plant is seen, the stats callback). The host only multiplexes:

* it waits with :mod:`selectors` on every bus's descriptor at once (a bus without one gets
  a reader thread and a pipe, :func:`hil.bus.wakeable.with_descriptor`);
* a readable bus is drained frame by frame into its node, at most :data:`BATCH` frames per
  pass so that one flooded bus does not starve the others (a bus left with frames is served
  again at once, without waiting);
* a node whose bus stayed silent for :data:`~firmware_sim.runner.LOCKSTEP_POLL_S` gets the
  idle poll its own process gets when its receive times out (the watchdog's check).

Several nodes in one process can order their handling of frames differently from several
processes; in lockstep that does not change what any node computes (every node sees its own
frames in the bus's order, and the plant's barrier waits for every actuator frame of a step),
so ``timeseries.csv``, ``plant.csv`` and each node's frames in ``can.log`` are those of the
one-process-per-node run (``tests/test_node_host.py``).

Stopping: SIGTERM/SIGINT, or the parent gone (each runner's :class:`hil.lifeline.ParentWatch`)
ends the loop for every node; then each node drives its outputs safe and sends its final
NODE_STATUS (:meth:`~firmware_sim.runner.NodeRunner.stop_safe`), in node order, before any
bus is closed. Lockstep only: a real-time node paces itself on its own deadlines.
"""

from __future__ import annotations

import json
import logging
import selectors
import signal
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware_sim.runner import (
    LOCKSTEP_POLL_S,
    NodeRunner,
    known_firmwares,
    make_node,
    write_atomic,
)
from hil.bus.connection import open_bus
from hil.bus.wakeable import with_descriptor
from hil.errors import ConfigError

__all__ = ["BATCH", "HostedSpec", "NodeHost", "main_host", "parse_host_nodes"]

log = logging.getLogger(__name__)

#: most frames taken from one bus before the next bus is served (fairness under a flood)
BATCH = 64


@dataclass(frozen=True)
class HostedSpec:
    """One hosted node: firmware name, CAN node ID (1..15), parameter store file, options."""

    firmware: str
    node_id: int
    store: Path | None = None
    options: Mapping[str, Any] = field(default_factory=dict)


def parse_host_nodes(texts: Sequence[str], options: Mapping[int, Mapping[str, Any]],
                     store_dir: Path | None) -> list[HostedSpec]:
    """``hil mcu-host``'s ``--node FIRMWARE:ID`` values as specs; each node's store is
    ``store_dir/eeprom_node<ID>.json`` (as ``hil run`` names them), its options
    ``options[ID]``.

    :raises ConfigError: a malformed value, an ID outside 1..15, a duplicate ID, an unknown
        firmware, or options for a node not hosted.
    """
    table = known_firmwares()
    specs: list[HostedSpec] = []
    for text in texts:
        fw, sep, nid = text.rpartition(":")
        if not sep or not nid.strip().isdigit():
            raise ConfigError(f"--node {text!r}: must be FIRMWARE:ID (e.g. motor_module:1)")
        node_id = int(nid)
        if not 1 <= node_id <= 15:
            raise ConfigError(f"--node {text!r}: the node ID must be 1..15")
        if fw not in table:
            raise ConfigError(f"--node {text!r}: unknown firmware {fw!r}; known: "
                              f"{', '.join(sorted(table))}")
        if any(s.node_id == node_id for s in specs):
            raise ConfigError(f"--node {text!r}: node {node_id} is hosted twice")
        store = None if store_dir is None else store_dir / f"eeprom_node{node_id}.json"
        specs.append(HostedSpec(fw, node_id, store, dict(options.get(node_id, {}))))
    extra = sorted(set(options) - {s.node_id for s in specs})
    if extra:
        raise ConfigError(f"--options for node(s) {', '.join(map(str, extra))}, not hosted")
    return specs


class NodeHost:
    """Several lockstep :class:`NodeRunner` in one loop (see the module doc).

    :param runners: the nodes, each with its own open bus (the host closes them).
    """

    def __init__(self, runners: Sequence[NodeRunner]) -> None:
        if not runners:
            raise ValueError("a node host needs at least one node")
        self.runners = list(runners)
        self._stop = False

    def stop(self, *_: object) -> None:
        """Ask every node's loop to end (a signal handler)."""
        self._stop = True
        for r in self.runners:
            r.stop()

    def _stopping(self) -> bool:
        if self._stop:
            return True
        if any(r.stopping() for r in self.runners):  # one parent watch saw it: all stop
            self.stop()
            return True
        return False

    def run(self) -> None:
        """Run every node until stopped (no safe stop: see :meth:`stop_safe`)."""
        runners = self.runners
        poll_ns = int(LOCKSTEP_POLL_S * 1e9)
        with selectors.DefaultSelector() as sel:
            for i, r in enumerate(runners):
                sel.register(r.bus.fileno(), selectors.EVENT_READ, i)
            for r in runners:
                r.start_lockstep()
            last = [time.monotonic_ns()] * len(runners)  # each node's last pass
            pending: set[int] = set()  # buses left with frames (the batch ended first)
            while not self._stopping():
                now = time.monotonic_ns()
                timeout = 0.0 if pending else max(0, min(last) + poll_ns - now) / 1e9
                ready = {key.data for key, _ in sel.select(timeout)} | pending
                pending = set()
                for i in sorted(ready):
                    r, bus = runners[i], runners[i].bus
                    taken = 0
                    while taken < BATCH:
                        # None: no accepted frame left (a hilmesh bus skips the frames its
                        # filters reject within the call; hilbus reads one datagram a call)
                        msg = bus.recv(timeout=0.0)
                        if msg is None:
                            break
                        taken += 1
                        r.lockstep_poll(msg)
                    else:
                        pending.add(i)
                    if taken:
                        last[i] = time.monotonic_ns()
                now = time.monotonic_ns()
                for i, r in enumerate(runners):
                    if now - last[i] >= poll_ns:  # silent: the idle poll of its own process
                        r.lockstep_poll(None)
                        last[i] = now

    def stop_safe(self) -> None:
        """Every node's clean stop (safe outputs, final NODE_STATUS), in node order."""
        for r in self.runners:
            r.stop_safe()

    def close(self) -> None:
        """Shut every bus (idempotent)."""
        for r in self.runners:
            r.running = False
            r.close()


def main_host(
    specs: Sequence[HostedSpec],
    bus_conn: str,
    *,
    period_s: float,
    plant_timeout_s: float,
    stats_path: Path | None = None,
) -> int:
    """Entry point of ``hil mcu-host``: run the nodes in lockstep until SIGTERM/SIGINT (or the
    parent gone); returns the exit code.

    Each node gets its own bus (``open_bus(bus_conn)``) and prints the ready line its own
    ``hil mcu`` prints. ``stats_path``: the nodes' counters as one JSON document (``nodes``:
    node ID → counters), rewritten every second (atomically) and at exit (``"final": true``).

    :raises ConfigError: unknown firmware or a bad option (before any bus is opened).
    :raises BusError: a bus could not be opened.
    """
    nodes = [make_node(s.firmware, s.node_id, store=s.store, period_s=period_s,
                       options=dict(s.options)) for s in specs]
    for n in nodes:
        if n.params.load_error:
            log.warning("node %d: %s", n.node_id, n.params.load_error)
        if n.params.stale_removed:
            print(f"mcu: node {n.node_id}: removed temporary files of an interrupted store "
                  f"save: {', '.join(n.params.stale_removed)}", flush=True)
    runners: list[NodeRunner] = []

    def write_stats() -> None:
        assert stats_path is not None
        doc = {"nodes": {str(r.node.node_id): {
            "rx_overflow": r.node.rx_overflow, "malformed": r.node.malformed,
            "node_overruns": r.node.overruns, "cpu_load_pct": r.node.cpu_load,
            "state": int(r.node.state)} for r in runners},
            "final": not any(r.running for r in runners)}
        write_atomic(stats_path, json.dumps(doc, indent=1))

    try:
        for i, n in enumerate(nodes):
            bus = with_descriptor(open_bus(bus_conn))
            runners.append(NodeRunner(n, bus, lockstep=True, plant_timeout_s=plant_timeout_s,
                                      on_stats=write_stats if stats_path and i == 0 else None))
        host = NodeHost(runners)
        signal.signal(signal.SIGTERM, host.stop)
        signal.signal(signal.SIGINT, host.stop)
        for s in specs:
            print(f"mcu {s.firmware} node {s.node_id} on {bus_conn} (lockstep, hosted with "
                  f"node(s) {', '.join(str(x.node_id) for x in specs)})", flush=True)
        host.run()
        host.stop_safe()
    finally:
        for r in runners:
            r.running = False
            r.close()
    if stats_path is not None and runners:
        write_stats()
    return 0

