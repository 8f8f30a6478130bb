"""``hil run --inprocess``: the whole lockstep rig in one process, on a deterministic bus.

The same objects the processes run, built the same way, in one thread:

* the plant: :func:`hil.plants.base.make_plant` in a :class:`hil.plants.runner.PlantRunner`,
  stepped by :meth:`~hil.plants.runner.PlantRunner.step_lockstep` (the body of the plant
  process's loop: the same stages, the same barrier on the echoed ``seq``);
* every node: :func:`firmware_sim.runner.make_node` (the ``FIRMWARES`` table, the parameter
  store file ``eeprom_node<N>.json``) in a :class:`firmware_sim.runner.NodeRunner`, fed by
  :meth:`~firmware_sim.runner.NodeRunner.take_lockstep` at each frame's delivery;
* the gateway: its real CAN side (:class:`gateway.canside.CanSide`) and MAVLink service
  (:class:`gateway.mavside.MavlinkService`, with the rigs' extensions and the tlog);
* the ground station: the real :class:`hil.rig.gcs.GroundStation`, speaking MAVLink to that
  service over a loopback UDP link and serving the gateway (drain CAN, poll MAVLink) before
  each of its receives, so each answer is there when it looks;
* the orchestrator's CAN logger (:class:`hil.rig.buslogger.BusLogger`, fed frame by frame)
  and its ``SIM_CONTROL`` frames.

The bus is :class:`hil.bus.ordered.OrderedBus`: one queue, each frame delivered to every other
member before the next. The ground-station actions go through the real gateway (not CAN
frames made up here) so that what reaches the nodes — request sequence numbers, the arming
order, the parameter write and read-back, the extensions' commands — is the gateway's own,
byte for byte; only the transport differs. Outputs are those of the multi-process run (the
same :func:`hil.rig.orchestrator.finish_run`): ``can.log``, ``plant.csv``, ``timeseries.csv``,
``metrics.json``, ``report.png``, ``gateway.tlog``, ``run.mcap``.

Lockstep only; the timeline's ``kill`` and ``expect_fault`` need processes and are refused.
"""

from __future__ import annotations

import gc
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from firmware_sim.runner import NodeRunner, make_node
from gateway.canside import CanSide
from gateway.mavside import MavlinkService
from hil.bus.ordered import OrderedBus, OrderedMember
from hil.bus.relay import free_port
from hil.cliargs import RunDir
from hil.errors import BusTimeoutError, ConfigError, HilError, PeerTimeoutError
from hil.plants.base import make_plant
from hil.plants.runner import PlantRunner, SimCommand
from hil.protocol.codec import Codec
from hil.rig.gcs import GroundStation
from hil.rig.orchestrator import (
    GCS_ACTIONS,
    BusLogger,
    RunResult,
    default_out_dir,
    finish_run,
    gcs_action,
    gcs_side,
    start_side_jobs,
)
from hil.rig.outputs import write_param_defs
from hil.rig.procs import start_timeout_s
from hil.rig.scenario import RunSettings, Scenario, Step

if TYPE_CHECKING:
    from hil.rig.sidejobs import SideJobs

__all__ = ["InProcessRig", "can_log_by_node", "check_inprocess", "compare_runs",
           "plant_lines", "run_inprocess"]

#: Plant steps between two passes of the gateway over its CAN frames (bounds what waits for
#: it; the order it sees them in is the bus order whatever the batch).
GATEWAY_BATCH_STEPS = 50
#: Plant steps between two collections of the youngest generation while the cyclic garbage
#: collector is paused in :meth:`InProcessRig.run_until` (bounds what a reference cycle made
#: by a firmware or a plant could hold meanwhile: about 5 s simulated at 1 kHz).
GC_EVERY_STEPS = 5000


def check_inprocess(sc: Scenario, settings: RunSettings) -> None:
    """Refuse what the in-process mode cannot run.

    :raises ConfigError: real-time mode, a timeline action that needs processes, or node
        hosts asked for on the command line or in the environment.
    """
    if settings.mode != "lockstep":
        raise ConfigError(f"--inprocess runs lockstep only (mode {settings.mode} from "
                          f"{settings.sources.get('mode', 'default')})")
    # a scenario's hosts: is the placement of its processes (as pin:), moot here; asked for
    # on the command line or in the environment with --inprocess, it is a contradiction
    if settings.hosts != "off" and settings.sources.get("hosts") != "scenario":
        raise ConfigError(f"--inprocess has every node in this one process: hosts must be off "
                          f"(hosts {settings.hosts} from {settings.sources.get('hosts')})")
    for s in sc.timeline:
        if s.action not in GCS_ACTIONS:
            raise ConfigError(f"{sc.path}:{s.line}: {s.action}: needs processes; "
                              "not available with --inprocess")


class InProcessRig:
    """Plant, nodes, gateway and ground station in this process (see the module doc).

    :param out: the run directory (created by the caller).
    """

    def __init__(self, sc: Scenario, settings: RunSettings, out: Path) -> None:
        self.sc = sc
        self.settings = settings
        self.out = out
        self.codec = Codec()
        self.bus = OrderedBus()
        self.logger: BusLogger | None = None
        self.ctl: OrderedMember | None = None
        self.plant: PlantRunner | None = None
        self.nodes: dict[int, NodeRunner] = {}
        self.can: CanSide | None = None
        self.mav: MavlinkService | None = None
        self.gcs: GroundStation | None = None
        self.gateway_conn = ""
        self.tlog_epoch_us = 0
        #: wall s each part took to build (plant, node<N>, gateway, ready)
        self.start_s: dict[str, float] = {}

    def start(self, say: Callable[[str], None]) -> None:
        """Build everything and serve the gateway until it is ready (every node's table)."""
        sc, out = self.sc, self.out
        t0 = time.monotonic()
        log_member = self.bus.member()
        self.logger = BusLogger(log_member, sc.period_s, lockstep=True)
        log_member.on_frame = self.logger.take
        self.ctl = self.bus.member()
        self.ctl.set_filters([{"can_id": self.codec.frame_id("SIM_STATUS", 0),
                               "can_mask": 0x7FF, "extended": False}])
        say("bus in-process (ordered) open")
        # what the processes get through JSON on their command lines, the same values
        params = json.loads(json.dumps(dict(sc.plant_params)))
        model = make_plant(sc.plant_model, params)
        self.plant = PlantRunner(model, self.bus.member(starve=self._starved), sc.period_s,
                                 record=out / "plant.csv")
        self.start_s["plant"] = time.monotonic() - t0
        say(f"plant up ({sc.plant_model})")
        for n in sc.nodes:
            t1 = time.monotonic()
            opts = json.loads(json.dumps(dict(n.options))) if n.options else None
            node = make_node(n.firmware, n.id, store=out / f"eeprom_node{n.id}.json",
                             period_s=sc.period_s, options=opts)
            member = self.bus.member()
            runner = NodeRunner(node, member, lockstep=True, plant_timeout_s=sc.plant_timeout_s)
            member.on_frame = self._node_rx(runner)
            self.nodes[n.id] = runner
            self.start_s[f"node{n.id}"] = time.monotonic() - t1
            say(f"node {n.id} up ({n.firmware})")
        t1 = time.monotonic()
        mav = self.settings.mavlink
        if mav == "auto":
            mav = f"udpin:127.0.0.1:{free_port(kind=2)}"
        self.gateway_conn = mav
        self.tlog_epoch_us = time.time_ns() // 1000  # the tlog's epoch, as the processes'
        self.can = CanSide(self.bus.member(starve=self._no_answer))
        write_param_defs(sc, out / "param_defs.json")  # the gateway's parameter metadata
        self.mav = MavlinkService(mav, self.can, keepalive=False, tlog=out / "gateway.tlog",
                                  tlog_epoch_us=self.tlog_epoch_us,
                                  expect_nodes=len(sc.nodes), node_timeout_s=None,
                                  param_encoding=self.settings.param_encoding,
                                  param_defs=out / "param_defs.json")
        self.start_s["gateway"] = time.monotonic() - t1
        say(f"gateway up (MAVLink {mav})")
        # what each process does first: the plant announces itself paused, each node its status
        self.plant.announce()
        for runner in self.nodes.values():
            runner.node.send_status()
            runner.flush()
        t1 = time.monotonic()
        deadline = t1 + start_timeout_s()
        while not self.mav.ready:
            self.serve_gateway()
            if time.monotonic() > deadline:
                raise HilError("in-process: the gateway never became ready (found nodes "
                               f"{sorted(self.can.nodes)} of {len(sc.nodes)})")
        self.gcs = GroundStation(gcs_side(mav), pump=self.serve_gateway)
        self.start_s["ready"] = time.monotonic() - t1
        say("ground station connected, vehicle ready")

    def _node_rx(self, runner: NodeRunner) -> Callable[[Any], None]:
        status_id = self.codec.frame_id("SIM_STATUS", 0)

        def rx(msg: Any) -> None:
            if msg.arbitration_id != status_id:  # as run_lockstep: the plant's liveness only
                runner.take_lockstep(msg)
        return rx

    def _starved(self) -> Exception:
        step = self.plant.step if self.plant is not None else 0
        return BusTimeoutError(f"in-process: step {step}: the lockstep barrier waits for "
                               "actuator frames no node sent")

    @staticmethod
    def _no_answer() -> Exception:
        return PeerTimeoutError("in-process: no answer on the bus (nothing else can send)")

    def serve_gateway(self) -> None:
        """One pass of the gateway's loop: every CAN frame waiting, then MAVLink."""
        assert self.can is not None and self.mav is not None
        while self.can.drain(4096):
            pass
        self.mav.poll()

    def run_until(self, step: int) -> None:
        """Send ``SIM_CONTROL(run until step)`` and step the plant there.

        The cyclic garbage collector is paused while the plant steps (and restored after, as
        it was): the steps make no reference cycles to speak of (a whole OS4 timeline left 33
        objects to it), but every automatic pass walked the objects the run keeps, the
        logger's frames first, whose number grows with the run — 5 % of an OS4 step on the
        2-vCPU EPYC, 2026-12-17 (``benchmarks/bench_step.py``). The youngest generation is
        still collected every :data:`GC_EVERY_STEPS` steps.
        """
        assert self.ctl is not None and self.plant is not None and self.can is not None
        self.ctl.send(self.codec.encode("SIM_CONTROL", 0, command=SimCommand.RUN_UNTIL,
                                        step=step))
        plant = self.plant
        plant.take_commands()
        drain = self.can.drain
        n = 0
        collecting = gc.isenabled()
        gc.disable()
        try:
            while plant.step < plant.run_until:
                plant.step_lockstep()
                n += 1
                if n % GATEWAY_BATCH_STEPS == 0:
                    while drain(4096):
                        pass
                if n % GC_EVERY_STEPS == 0:
                    gc.collect(0)
        finally:
            if collecting:
                gc.enable()

    def do(self, step: Step, results: dict[str, Any]) -> None:
        """One timeline action as the ground station."""
        assert self.gcs is not None
        where = f"{self.sc.path}:{step.line}: t={step.t:g} {step.action}"
        if not gcs_action(self.gcs, step, where, results):
            raise ConfigError(f"{where}: not available with --inprocess")

    def close(self) -> None:
        """Stop as the processes stop: the plant (its record flushed), the nodes' safe stop,
        the gateway and its tlog, the ground station; idempotent."""
        if self.ctl is not None and self.plant is not None:
            self.ctl.send(self.codec.encode("SIM_CONTROL", 0, command=SimCommand.STOP, step=0))
            self.plant.take_commands()
        if self.gcs is not None:
            self.gcs.close()
            self.gcs = None
        if self.plant is not None:
            self.plant.close()
            self.plant = None
        for runner in self.nodes.values():
            runner.stop_safe()
            runner.close()
        self.nodes = {}
        if self.mav is not None:
            self.mav.close()
            self.mav = None
        if self.can is not None:
            self.can.bus.shutdown()
            self.can = None
        for m in list(self.bus.members):
            m.shutdown()


def run_inprocess(
    sc: Scenario, settings: RunSettings, out_dir: Path | None = None,
    *, progress: bool = False, stage: Callable[[str], None] | None = None,
    jobs: SideJobs | None = None,
) -> RunResult:
    """Run ``sc`` in this process (see the module doc) and write its run directory.

    :param jobs: the second process for the figures and ``rig.dbc`` (``hil run``; see
        :func:`hil.rig.orchestrator.finish_run`).

    :raises ConfigError: what :func:`check_inprocess` refuses (nothing is created then).
    """
    check_inprocess(sc, settings)
    out = out_dir or default_out_dir(sc)
    run_dir = RunDir(out)
    run_dir.create()
    say = stage or (lambda text: None)
    results: dict[str, Any] = {"bus": "inprocess", "mode": "lockstep",
                               "sources": settings.sources, "inprocess": True}
    wall0 = time.monotonic()
    rig = InProcessRig(sc, settings, out)
    try:
        rig.start(say)
    except BaseException:
        rig.close()
        run_dir.discard()
        raise
    side = start_side_jobs(sc, out, jobs)
    groups: dict[int, list[Step]] = {}
    for s in sc.timeline:
        groups.setdefault(round(s.t * sc.rate_hz), []).append(s)
    try:
        assert rig.logger is not None and rig.gcs is not None
        results["mavlink"] = rig.gateway_conn
        results["tlog_epoch_us"] = rig.tlog_epoch_us
        results["start_s"] = {k: round(v, 4) for k, v in rig.start_s.items()}
        results["params"] = rig.gcs.fetch_params()
        say(f"{len(results['params'])} parameters fetched; timeline running")
        rig.logger.start_recording()
        if jobs is not None:  # the side process only fills the gaps the timeline leaves
            jobs.background()
        t_start, cpu_start = time.monotonic(), time.process_time()
        for k in sorted(groups):
            rig.run_until(k)
            for s in groups[k]:
                rig.do(s, results)
            if progress:
                print(f"  t={k * sc.period_s:7.3f} s  {', '.join(s.action for s in groups[k])}",
                      flush=True)
        rig.run_until(sc.steps)
        rig.logger.stop_recording_at(sc.steps, timeout_s=0.0)
        results["wall_s"] = time.monotonic() - t_start
        results["timeline_cpu_s"] = time.process_time() - cpu_start  # this process: all of it
    finally:
        if jobs is not None:
            jobs.foreground()
        frames = list(rig.logger.frames) if rig.logger else []
        statustexts = list(rig.gcs.statustexts) if rig.gcs else []
        rig.close()
    results["exit_codes"] = {}
    results["logger_dropped"] = 0  # the ordered bus loses nothing
    results["statustext"] = statustexts
    return finish_run(sc, out, frames, results, lockstep=True, wall0=wall0, jobs=jobs,
                      side=side)


def can_log_by_node(log: Path) -> dict[int, dict[str, list[str]]]:
    """``can.log`` as node ID (the CAN ID's low 4 bits) → sender (the DBC's: ``PLANT``,
    ``SIM``, ``GATEWAY``, ``MCU``) → that sender's frames of that node (``ID#data``) in the
    order logged, without time stamps: every frame, and the order of what each sender sent to
    or from each node, but neither the interleaving of different nodes or senders nor the step
    a frame no barrier waits for was logged at — both vary between multi-process runs (a
    node's frame that the plant does not wait for, its NODE_STATUS, races the plant's next
    frames to that node to the logger)."""
    senders = {m.frame_id & ~0xF: (m.senders or ["?"])[0] for m in Codec().messages}
    out: dict[int, dict[str, list[str]]] = {}
    for line in log.read_text().splitlines():
        frame = line.split()[2]
        can_id = int(frame.split("#")[0], 16)
        by_sender = out.setdefault(can_id & 0xF, {})
        by_sender.setdefault(senders.get(can_id & ~0xF, "?"), []).append(frame)
    return out


def plant_lines(log: Path) -> list[str]:
    """The lines of ``can.log`` (stamp and frame) the plant and the orchestrator sent (DBC
    senders ``PLANT``/``SIM``): their stamps are the step they were sent at, in any mode."""
    codec = Codec()
    bases = {m.frame_id & ~0xF for m in codec.messages
             if {"PLANT", "SIM"} & set(m.senders or [])}
    return [line for line in log.read_text().splitlines()
            if int(line.split()[2].split("#")[0], 16) & ~0xF in bases]


def compare_runs(a: Path, b: Path) -> dict[str, bool]:
    """Two run directories of one scenario, compared: ``timeseries.csv`` and ``plant.csv``
    byte for byte; ``can.log`` byte for byte (``can_log``), per node (``can_log_per_node``,
    :func:`can_log_by_node`) and the plant's lines with their stamps (``can_log_plant``,
    :func:`plant_lines`)."""
    def same(name: str) -> bool:
        fa, fb = a / name, b / name
        return fa.exists() and fb.exists() and fa.read_bytes() == fb.read_bytes()

    la, lb = a / "can.log", b / "can.log"
    both = la.exists() and lb.exists()
    return {"timeseries": same("timeseries.csv"), "plant": same("plant.csv"),
            "can_log": same("can.log"),
            "can_log_per_node": both and can_log_by_node(la) == can_log_by_node(lb),
            "can_log_plant": both and plant_lines(la) == plant_lines(lb)}
