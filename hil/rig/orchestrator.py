"""The orchestrator: starts the bus, plant, MCU nodes and gateway as processes, acts as the
ground station along the scenario's timeline, and writes the run directory.

Lockstep: the plant is stepped by ``SIM_CONTROL`` frames to each timeline instant, the
ground-station actions happen while it is paused (each acknowledged over CAN by the node before
the gateway answers), then it runs on. Nothing depends on wall-clock time, so the CAN log and
the time series are the same bit for bit on every run.

Real time: every process paces itself; the timeline runs on absolute monotonic deadlines.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import time
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can

from hil.bus.connection import open_bus
from hil.bus.loopback import HubProcess
from hil.bus.mesh import MeshBus, MeshChannel
from hil.bus.relay import RelayProcess, free_port
from hil.cliargs import RunDir
from hil.errors import ConfigError, HilError, PeerTimeoutError, ProcessError
from hil.plants.runner import FREE_RUN, SimCommand, SimState
from hil.protocol.codec import Codec, Frame
from hil.rig.buslogger import BusLogger
from hil.rig.finish import (
    RunResult,
    SideStart,
    finish_run,
    start_side_jobs,
    write_mcap,
    write_rig_dbc,
    write_run_inputs,
)
from hil.rig.gcs import LOCKSTEP_PATIENCE, GroundStation
from hil.rig.hosting import host_groups, hosts_text, node_role, placement_dict, start_hosts
from hil.rig.outputs import write_param_defs, write_timebase
from hil.rig.placement import CpuPlan, plan_cpus
from hil.rig.procs import ProcessGroup, start_timeout_s
from hil.rig.scenario import RunSettings, Scenario, Step
from hil.rig.schema import action_arg

if TYPE_CHECKING:
    from hil.rig.sidejobs import SideJobs

__all__ = ["BusLogger", "Rig", "RunResult", "SideStart", "finish_run", "run_scenario",
           "start_side_jobs", "write_mcap", "write_rig_dbc", "write_run_inputs"]

log = logging.getLogger(__name__)


#: longest wait for the plant to end on SIM_CONTROL STOP before it is sent SIGTERM, s
PLANT_STOP_S = 0.5


def default_bus() -> str:
    """``socketcan:vcan0`` when the kernel has it, else ``mesh`` (a fresh hilmesh channel)."""
    return "socketcan:vcan0" if Path("/sys/class/net/vcan0").exists() else "mesh"


def gcs_side(gateway_conn: str) -> str:
    """The ground-station connection string matching the gateway's (udpin → udpout...)."""
    scheme, _, rest = gateway_conn.partition(":")
    pairs = {"udpin": "udpout", "udp": "udpout", "tcpin": "tcp", "udpout": "udpin"}
    if scheme not in pairs:
        raise ConfigError(f"--mavlink {gateway_conn!r}: hil run's ground station needs "
                          "udpin:HOST:PORT, udpout:HOST:PORT or tcpin:HOST:PORT")
    return f"{pairs[scheme]}:{rest}"


class Rig:
    """The processes of a scenario (bus relay, plant, nodes, gateway) and the ground station.

    Used by ``hil run`` (with a timeline) and ``hil up`` (kept running for a human GCS).
    """

    def __init__(self, sc: Scenario, settings: RunSettings, out_dir: Path, *, lockstep: bool)\
            -> None:
        self.sc = sc
        self.settings = settings
        self.out = out_dir
        self.lockstep = lockstep
        self.procs = ProcessGroup()
        self.relay: RelayProcess | HubProcess | MeshChannel | None = None
        self.placement = CpuPlan()
        self.hosts: tuple[tuple[int, ...], ...] = ()  # node hosts' node IDs (hil.rig.hosting)
        self._saved_affinity: set[int] | None = None
        self.bus_conn = ""
        self.gateway_conn = ""
        #: the tlog stamp (µs since 1970) of the run's time 0, can.log's 0: known at start in
        #: lockstep, at :meth:`start_recording` in real time
        self.tlog_epoch_us: int | None = None
        self._wall0_us = 0  # real time: the wall clock (µs) read at CLOCK_MONOTONIC _mono0_ns
        self._mono0_ns = 0
        self.gcs: GroundStation | None = None
        self.ctl: can.BusABC | None = None
        self.logger: BusLogger | None = None
        self.codec = Codec()
        self.run_dir = RunDir(out_dir)

    # --- start -----------------------------------------------------------------------------
    def start(self, *, with_gcs: bool = True, stage: Callable[[str], None] | None = None) \
            -> None:
        """Start everything and wait until the gateway reports ready.

        :param stage: called with one line as each part comes up (bus, plant, each node,
            gateway, ground station): the progress ``hil run`` and ``hil up`` print.
        :raises ConfigError: the run directory cannot be created (nothing was started).
        """
        sc, out = self.sc, self.out
        say = stage or (lambda text: None)
        self.run_dir.create()
        bus = self.settings.bus
        if bus == "auto":
            bus = default_bus()
        self.placement = plan_cpus(self.settings.pin, lockstep=self.lockstep)
        if self.placement.rest is not None:  # this process and the threads it starts
            self._saved_affinity = os.sched_getaffinity(0)
            self.placement.place_rest(0)
        if bus == "mesh":  # hilmesh: no server process, one global order, fastest lockstep
            self.relay = MeshChannel().start()
            bus = self.relay.conn
        elif bus == "relay":  # python-can-remote: interoperable (WebSocket), slower
            self.relay = RelayProcess(log_path=out / "relay.log").start()
            bus = self.relay.conn
        elif bus == "hub":  # hilbus: one global frame order, ~3x faster round trips
            self.relay = HubProcess(log_path=out / "hub.log").start()
            bus = self.relay.conn
        self.bus_conn = bus
        mav = self.settings.mavlink
        if mav == "auto":
            mav = f"udpin:127.0.0.1:{free_port(kind=2)}"
        self.gateway_conn = mav
        mode = ["--lockstep"] if self.lockstep else []
        rate = ["--rate", repr(sc.rate_hz)]
        self.logger = BusLogger(open_bus(bus), sc.period_s, self.lockstep)
        self.logger.start()
        self.ctl = open_bus(bus)
        self.ctl.set_filters([{"can_id": self.codec.frame_id("SIM_STATUS", 0),
                               "can_mask": 0x7FF, "extended": False}])
        say(f"bus {bus} open")
        if self.relay is not None and self.relay.pid is not None:
            self.placement.place_chain(self.relay.pid)  # a hub or relay carries the chain
        plant = self.procs.start("plant", ["plant", "--model", sc.plant_model, "--params",
                                           json.dumps(sc.plant_params), "--bus", bus, *rate,
                                           *mode, "--record", str(out / "plant.csv")],
                                 out / "plant.log")
        self._place_chain(plant.pid)
        self.hosts = host_groups(self.settings.hosts, [n.id for n in sc.nodes])
        for pid in start_hosts(self.procs, sc, self.hosts, bus, out):  # several nodes each
            self._place_chain(pid)
        for n in sc.nodes:
            if node_role(self.hosts, n.id) != f"mcu{n.id}":
                continue
            # lockstep: the plant-lost watchdog is wall-clock; 5 s rides out load stalls
            stats = ["--plant-timeout", repr(sc.plant_timeout_s)] if self.lockstep else [
                "--stats", str(out / f"mcu{n.id}_pacing.json"),
                *[a for k, v in n.pacing.items() for a in (f"--{k.replace('_', '-')}", str(v))]]
            opts = ["--options", json.dumps(dict(n.options))] if n.options else []
            mcu = self.procs.start(f"mcu{n.id}", ["mcu", "--firmware", n.firmware, "--node",
                                                  str(n.id), "--bus", bus, *rate, *mode, *stats,
                                                  *opts, "--store",
                                                  str(out / f"eeprom_node{n.id}.json")],
                                   out / f"mcu{n.id}.log")
            self._place_chain(mcu.pid)
        # one time base: lockstep, the tlog in simulated time from this epoch (the run's start,
        # µs since 1970); real time, the tlog follows CLOCK_MONOTONIC from this reading, the
        # clock the bus logger stamps can.log with
        if self.lockstep:
            self.tlog_epoch_us = time.time_ns() // 1000
            epoch = ["--tlog-epoch-us", str(self.tlog_epoch_us)]
        else:
            self._mono0_ns = time.monotonic_ns()
            self._wall0_us = time.time_ns() // 1000
            epoch = ["--tlog-epoch-us", str(self._wall0_us), "--tlog-monotonic-ns",
                     str(self._mono0_ns)]
        write_param_defs(sc, out / "param_defs.json")  # the gateway's parameter metadata
        gateway = self.procs.start("gateway", ["gateway", "--bus", bus, "--mavlink", mav, *mode,
                                               "--tlog", str(out / "gateway.tlog"), *epoch,
                                               "--param-encoding",
                                               self.settings.param_encoding,
                                               "--param-defs", str(out / "param_defs.json"),
                                               "--expect-nodes", str(len(sc.nodes))],
                                   out / "gateway.log")
        if gateway.pid is not None:
            self.placement.place_rest(gateway.pid)
        say(f"started plant, {len(sc.nodes)} node(s) and gateway{hosts_text(self.hosts)}; "
            "waiting for them")
        self.procs.wait_output("plant", "plant ")
        say(f"plant up ({sc.plant_model})")
        for n in sc.nodes:
            role = node_role(self.hosts, n.id)
            self.procs.wait_output(role, f"mcu {n.firmware} node {n.id} on ")
            say(f"node {n.id} up ({n.firmware}{'' if role == f'mcu{n.id}' else ', in ' + role})")
        self.procs.wait_output("gateway", "gateway:")
        say(f"gateway up (MAVLink {mav})")
        if with_gcs:
            self.gcs = GroundStation(gcs_side(mav),
                                     patience=LOCKSTEP_PATIENCE if self.lockstep else 1.0)
            deadline = time.monotonic() + start_timeout_s()
            while True:
                self.procs.check()
                try:
                    self.gcs.wait_ready(1.0)
                    break
                except PeerTimeoutError:
                    if time.monotonic() > deadline:
                        gw = self.procs.by_role("gateway")
                        raise ProcessError(
                            "the gateway never reported ready (nodes missing?); last line of "
                            f"its log {gw.log_path}: {gw.last_line()}") from None
            say("ground station connected, vehicle ready")

    def _place_chain(self, pid: int | None) -> None:
        if pid is not None:
            self.placement.place_chain(pid)

    def start_recording(self, *, hold: bool = False) -> None:
        """The run's time 0: the bus logger keeps frames from now on; in real time this fixes
        :attr:`tlog_epoch_us` (the tlog stamp at this monotonic instant). Writes
        ``timebase.json`` (:func:`hil.rig.outputs.write_timebase`).

        :param hold: real time: the plant stays held (frames stamped 0) until
            :meth:`release_plant`, which is then the run's time 0.
        """
        assert self.logger is not None
        self._set_time0(self.logger.start_recording(hold=hold))

    def release_plant(self) -> None:
        """Real time: start the plant's clock (``SIM_CONTROL`` free run) after the t = 0
        actions ran with the plant held at its initial state, as lockstep runs them; this is
        the run's time 0 (``can.log``, the tlog epoch, ``timebase.json``)."""
        assert self.logger is not None
        self.sim(SimCommand.RUN_UNTIL, FREE_RUN)
        self._set_time0(self.logger.release())

    def _set_time0(self, t0_ns: int) -> None:
        if not self.lockstep:
            self.tlog_epoch_us = self._wall0_us + (t0_ns - self._mono0_ns) // 1000
        assert self.tlog_epoch_us is not None
        write_timebase(self.out / "timebase.json", lockstep=self.lockstep,
                       tlog_epoch_us=self.tlog_epoch_us)

    # --- plant control -----------------------------------------------------------------------
    def sim(self, command: int, step: int = 0) -> None:
        """Send SIM_CONTROL."""
        assert self.ctl is not None
        self.ctl.send(self.codec.encode("SIM_CONTROL", 0, command=command, step=step))

    def run_until(self, step: int, *, allow_dead: frozenset[str] = frozenset()) -> None:
        """Lockstep: run the plant to ``step`` and wait until it reports paused there."""
        assert self.ctl is not None
        self.sim(SimCommand.RUN_UNTIL, step)
        last_check = time.monotonic()
        while True:
            msg = self.ctl.recv(timeout=0.2)
            if msg is not None:
                f = self.codec.decode(msg)
                if (isinstance(f, Frame) and f.name == "SIM_STATUS" and f["step"] >= step
                        and f["state"] != SimState.RUNNING):
                    if isinstance(self.ctl, MeshBus):
                        self.ctl.settle()  # the pause has reached every member, the gateway
                    return
            now = time.monotonic()
            if msg is None or now - last_check > 0.5:
                last_check = now
                self.procs.check(allow=allow_dead)
                if self.gcs is not None:
                    self.gcs.drain()  # the telemetry meanwhile: keep the socket's room

    # --- timeline ------------------------------------------------------------------------
    def do(self, step: Step, results: dict[str, Any]) -> None:
        """Perform one timeline action as the ground station."""
        gcs = self.gcs
        assert gcs is not None
        a, args = step.action, step.args
        where = f"{self.sc.path}:{step.line}: t={step.t:g} {a}"
        if gcs_action(gcs, step, where, results):
            return
        if a == "kill":
            self.procs.by_role(str(args["process"])).kill(signal.SIGKILL)
            results.setdefault("killed", []).append(args["process"])
        elif a == "expect_fault":
            assert self.logger is not None
            node = int(action_arg(a, args, "node"))
            within = float(action_arg(a, args, "within_s"))
            t0 = time.monotonic()
            while time.monotonic() - t0 < within:
                st = self.logger.node_status.get(node)
                if st is not None and st[0] == 3:
                    results.setdefault("faults", []).append(
                        {"node": node, "fault": st[1], "after_s": time.monotonic() - t0})
                    return
                time.sleep(0.01)
            raise HilError(f"{where}: node {node} did not enter FAULT within {within} s")

    def close(self) -> dict[str, int | None]:
        """Stop the plant, every process and the relay; idempotent."""
        codes: dict[str, int | None] = {}
        told_plant = False
        try:
            if self.gcs is not None:
                self.gcs.close()
                self.gcs = None
            # the nodes first, while the plant still feeds them (so none sees a sensor timeout
            # on the way out): each drives its outputs safe and says so on the bus while the
            # gateway still runs and tells the ground station (a STATUSTEXT per node)
            codes = self.procs.stop_all(first=("mcu",), only_first=True)
            if self.ctl is not None:
                with contextlib.suppress(can.CanError, OSError):
                    self.sim(SimCommand.STOP)
                    told_plant = True
        finally:
            # the plant ends on STOP by itself (its plant.csv closed): wait for that, not a
            # fixed pause; a plant that did not hear it gets SIGTERM below
            if told_plant:
                self.procs.wait_exit("plant", PLANT_STOP_S)
            else:
                time.sleep(0.05)
            codes.update(self.procs.stop_all())
            if self.logger is not None:
                self.logger.close()
                self.logger = None
            if self.ctl is not None:
                self.ctl.shutdown()
                self.ctl = None
            if self.relay is not None:
                self.relay.close()
                self.relay = None
            if self._saved_affinity is not None:
                with contextlib.suppress(OSError):
                    os.sched_setaffinity(0, self._saved_affinity)
                self._saved_affinity = None
        return codes


#: The timeline actions that are the ground station's alone (:func:`gcs_action`).
GCS_ACTIONS = frozenset({"param_read", "param_set", "arm", "motor_test", "command"})


def gcs_action(gcs: GroundStation, step: Step, where: str, results: dict[str, Any]) -> bool:
    """Perform ``step`` if it is a ground-station action (:data:`GCS_ACTIONS`), recording the
    answers in ``results``; False when it is not one. Shared by the multi-process rig and the
    in-process mode (:mod:`hil.rig.inprocess`).

    :raises HilError: the vehicle refused a command (``where`` starts the message).
    """
    a, args = step.action, step.args
    if a == "param_read":
        for name in args:
            results.setdefault("param_read", {})[name] = gcs.read_param(name)
    elif a == "param_set":
        for name, value in args.items():
            stored = gcs.set_param(name, float(value))
            back = gcs.read_param(name)  # read back from the node over CAN
            results.setdefault("param_set", {})[name] = {
                "requested": float(value), "stored": stored, "read_back": back}
    elif a == "arm":
        r = gcs.arm(bool(args))
        results.setdefault("commands", []).append({"t": step.t, "arm": bool(args),
                                                  "result": r})
        if r != 0:
            raise HilError(f"{where}: the vehicle refused (MAV_RESULT {r})")
    elif a == "motor_test":
        r = gcs.motor_test(int(action_arg(a, args, "node")), float(args["percent"]),
                           float(action_arg(a, args, "timeout_s")))
        results.setdefault("commands", []).append({"t": step.t, "motor_test": args,
                                                  "result": r})
        if r != 0:
            raise HilError(f"{where}: the vehicle refused (MAV_RESULT {r})")
    elif a == "command":
        r = gcs.command(int(args["command"]), *[float(x) for x in args.get("params", [])])
        expect = int(action_arg(a, args, "expect"))
        results.setdefault("commands", []).append({"t": step.t, "command": args,
                                                  "result": r})
        if r != expect:
            raise HilError(f"{where}: MAV_RESULT {r}, expected {expect}")
    else:
        return False
    return True


def default_out_dir(sc: Scenario) -> Path:
    """``./runs/<scenario>-<YYYYmmdd-HHMMSS>`` (the wall clock only names the folder)."""
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path.cwd() / "runs" / f"{sc.name}-{stamp}-{os.getpid()}"


def run_scenario(
    sc: Scenario, settings: RunSettings, out_dir: Path | None = None,
    *, progress: bool = False, stage: Callable[[str], None] | None = None,
    jobs: SideJobs | None = None,
) -> RunResult:
    """Run ``sc`` end to end and write its run directory.

    If the rig fails to start, what the run created is removed again where nothing else is
    left (:meth:`hil.cliargs.RunDir.discard`): a child's log with something in it is kept.

    :param stage: progress lines as the rig comes up (see :meth:`Rig.start`).
    :param jobs: the second process for the figures and ``rig.dbc`` (:func:`finish_run`).
    """
    out = out_dir or default_out_dir(sc)
    lockstep = settings.mode == "lockstep"
    rig = Rig(sc, settings, out, lockstep=lockstep)
    results: dict[str, Any] = {"bus": "", "mode": settings.mode, "sources": settings.sources,
                               "param_encoding": settings.param_encoding}
    wall0 = time.monotonic()
    groups: dict[int, list[Step]] = {}
    for s in sc.timeline:
        groups.setdefault(round(s.t * sc.rate_hz), []).append(s)
    dead: set[str] = set()
    try:
        rig.start(stage=stage)
    except BaseException:
        rig.close()
        rig.run_dir.discard()
        raise
    side = start_side_jobs(sc, out, jobs if lockstep else None)
    try:
        results["bus"] = rig.bus_conn
        results["cpu_placement"] = rig.placement.as_dict()
        results["node_placement"] = placement_dict(settings.hosts, rig.hosts,
                                                   [n.id for n in sc.nodes])
        results["mavlink"] = rig.gateway_conn
        assert rig.logger is not None and rig.gcs is not None
        results["params"] = rig.gcs.fetch_params()
        if stage is not None:
            stage(f"{len(results['params'])} parameters fetched; timeline running")
        # real time: the t = 0 actions (parameters, arming) run with the plant held at its
        # initial state, as lockstep runs them; the plant's clock starts after them
        if jobs is not None:  # the side process only fills the gaps the rig leaves
            jobs.background()
        rig.start_recording(hold=not lockstep)
        results["clock"] = "simulated" if lockstep else "monotonic"
        t_start = time.monotonic()
        released = lockstep
        for k in sorted(groups):
            if lockstep:
                rig.run_until(k, allow_dead=frozenset(dead))
            elif k > 0 and not released:
                rig.release_plant()
                released, t_start = True, time.monotonic()
            if not lockstep:
                _sleep_until(t_start + k * sc.period_s)
            for s in groups[k]:
                rig.do(s, results)
                if s.action == "kill":
                    dead.add(str(s.args["process"]))
            if progress:
                print(f"  t={k * sc.period_s:7.3f} s  {', '.join(s.action for s in groups[k])}",
                      flush=True)
        if not released:
            rig.release_plant()
            t_start = time.monotonic()
        results["tlog_epoch_us"] = rig.tlog_epoch_us
        if "plant" not in dead:
            if lockstep:
                rig.run_until(sc.steps, allow_dead=frozenset(dead))
                rig.logger.stop_recording_at(sc.steps)
            else:
                _sleep_until(t_start + sc.duration_s)
        results["wall_s"] = time.monotonic() - t_start
    finally:
        if jobs is not None:
            jobs.foreground()
        frames = list(rig.logger.frames) if rig.logger else []
        statustexts = list(rig.gcs.statustexts) if rig.gcs else []
        # frames the logger's bus lost (a full FIFO: a starved logger thread), where the bus
        # counts them (hilmesh); a log with losses is not the run's whole traffic
        lost = getattr(rig.logger.bus, "dropped", None) if rig.logger else None
        results["logger_dropped"] = lost if isinstance(lost, int) else None
        results["exit_codes"] = rig.close()
    results["statustext"] = statustexts
    return finish_run(sc, out, frames, results, lockstep=lockstep, wall0=wall0, jobs=jobs,
                      side=side)


def _sleep_until(deadline: float) -> None:
    while (rem := deadline - time.monotonic()) > 0:
        time.sleep(min(rem, 0.05))
