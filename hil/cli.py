"""The ``hil`` command: run scenarios, or each part of the rig on its own.

Errors are one line on stderr and a non-zero exit: 2 for bad input (configuration, usage),
1 for a run whose checks failed, 3 for a failure of the rig (a process died, a peer timed out).
Bad input is found before anything starts (:mod:`hil.cliargs`), so it loses nothing and
leaves nothing behind; a rig that fails to start removes the run directory it created.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.metadata
import logging
import os
import signal
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, NoReturn

from hil.cliargs import (
    bounded,
    check_channel_name,
    check_mavlink,
    check_out_dir,
    check_process_bus,
    gcs_master,
    json_object,
    path_arg,
)
from hil.errors import ConfigError, HilError

if TYPE_CHECKING:
    from hil.rig.scenario import RunSettings, Scenario

__all__ = ["main"]

# Optional subcommand providers: module → function adding its subparser. A provider that
# fails to import becomes a command that reports why (cantools' pattern), instead of breaking
# the whole CLI.
_PROVIDERS = (
    "hil.artifacts.cli",
    "hil.bench.cli",
    "controllers.fixedpoint.report",
    "hil.vm.cli",
    "hil.sweep.cli",
)


_RATE = bounded(1.0, 20000.0, "Hz")  # the scenario loader's range
_DURATION = bounded(0.0, 86400.0, "s", lo_open=True)
_RECORD_MB = bounded(0.0, 1e6, "MB")
_TIMEOUT = bounded(0.05, 600.0, "s")


class _Parser(argparse.ArgumentParser):
    """argparse with the ``hil`` error rule: one line on stderr, exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} "
                     f"(see {self.prog} --help)\n")


def _version() -> str:
    try:
        return importlib.metadata.version("hilgate")
    except importlib.metadata.PackageNotFoundError:
        return "unknown (not installed; run from a source tree)"


def _stage_printer(quiet: bool) -> Callable[[str], None] | None:
    """Progress lines on stderr with the elapsed time since the command started."""
    if quiet:
        return None
    t0 = time.monotonic()

    def stage(text: str) -> None:
        print(f"hil: {time.monotonic() - t0:5.1f} s  {text}", file=sys.stderr, flush=True)

    return stage


def _file_arg(path: Path | None, option: str) -> None:
    """An output file's directory must exist (or be creatable) and the path not be a dir."""
    if path is None:
        return
    if path.is_dir():
        raise ConfigError(f"{option} {path}: is a directory; give a file name")
    check_out_dir(path.parent, option=f"{option} {path}: directory")


def _check_rig(sc: Scenario, settings: RunSettings, out: Path | None, *, gcs: bool) -> None:
    """Everything a rig needs, checked before it starts (see :mod:`hil.cliargs`): the cheap
    checks first, so bad input is answered in about a second."""
    src = settings.sources
    check_process_bus(settings.bus, option=f"bus ({src['bus']})", rig=True)
    if settings.mavlink != "auto":
        option = f"mavlink ({src['mavlink']})"
        ep = check_mavlink(settings.mavlink, option=option)
        if gcs and ep.scheme not in ("udpin", "udp", "udpout", "tcpin"):
            raise ConfigError(f"{option} {settings.mavlink}: hil run's ground station needs the "
                              "gateway on udpin:, udpout: or tcpin:HOST:PORT")
    if out is not None:
        check_out_dir(out)
    _check_models(sc)


def _check_models(sc: Scenario) -> None:
    """Build the plant and every node's firmware here, once, so bad parameters and options
    are one line now instead of a child's log after the rig started."""
    from hil.rig.scenario import check_models

    try:
        check_models(sc)
    except ConfigError as exc:
        raise ConfigError(f"{sc.path}: {exc}") from None


def _add_run(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("run", help="run a scenario end to end and write a run directory",
                       description="Start bus, plant, MCU nodes and gateway as processes, act "
                       "as the ground station along the scenario's timeline, write the run "
                       "directory (can.log, gateway.tlog, timeseries.csv, metrics.json, "
                       "report.png) and print it as the last line. Exit 1 when a check fails.")
    p.add_argument("scenario", help="scenario file, or a shipped name (e.g. os4_motor_step)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--lockstep", dest="mode", action="store_const", const="lockstep",
                   help="deterministic: the plant steps only when the actuators answered")
    g.add_argument("--realtime", dest="mode", action="store_const", const="realtime",
                   help="every process paces itself on the monotonic clock")
    p.add_argument("--out", type=path_arg, help="run directory (default ./runs/NAME-TIME)")
    p.add_argument("--bus", help="bus connection string, or 'mesh' (a fresh hub-less hilmesh "
                   "channel), 'hub' (start a hilbus hub), 'relay' (start a python-can-remote "
                   "relay on 127.0.0.1); default auto = socketcan:vcan0 if present, else mesh; "
                   "env HIL_BUS")
    p.add_argument("--mavlink", help="gateway MAVLink endpoint (default udpin:127.0.0.1:FREE); "
                   "env HIL_MAVLINK")
    p.add_argument("--pin", help="lockstep CPU placement: auto (plant and MCUs share the last "
                   "CPU, everything else the others), off, or a CPU number; env HIL_PIN")
    p.add_argument("--hosts", help="lockstep: off (one process per node), N (the nodes in N "
                   "host processes) or node groups like 1+2+3,4+5; env HIL_HOSTS")
    _add_param_encoding(p)
    p.add_argument("--inprocess", action="store_true",
                   help="lockstep in this one process: the same plant, firmware and gateway "
                   "objects on a deterministic in-memory bus, no child processes (the same "
                   "can.log and time series as the processes give; for sweeps and CI)")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="no progress lines (the stages on stderr, the timeline on stdout)")
    p.set_defaults(func=_cmd_run)


def _cmd_run(a: argparse.Namespace) -> int:
    from hil.rig.sidejobs import SideJobs

    stage = _stage_printer(a.quiet)
    # the second process (rig.dbc, scenario-only references, figures) starts first: it imports
    # matplotlib while this process imports the rest, loads the scenario and starts the rig
    with SideJobs.start() as jobs:
        from hil.rig.scenario import load_scenario, resolve_settings

        sc = load_scenario(a.scenario)
        settings = resolve_settings(sc, cli={"mode": a.mode, "bus": a.bus,
                                             "mavlink": a.mavlink, "pin": a.pin,
                                             "param_encoding": a.param_encoding,
                                             "hosts": a.hosts})
        if a.inprocess:
            from hil.rig.inprocess import check_inprocess

            check_inprocess(sc, settings)
        _check_rig(sc, settings, a.out, gcs=True)
        from hil.rig.orchestrator import default_out_dir, run_scenario

        out = a.out or default_out_dir(sc)
        check_out_dir(out)
        if stage is not None:
            stage(f"scenario {sc.name} checked (plant, {len(sc.nodes)} node(s), endpoints)")
        if not a.quiet:
            print(f"scenario {sc.name}: {sc.duration_s:g} s at {sc.rate_hz:g} Hz, "
                  f"{settings.mode}, {len(sc.nodes)} node(s), plant {sc.plant_model}",
                  flush=True)
        if a.inprocess:
            from hil.rig.inprocess import run_inprocess

            res = run_inprocess(sc, settings, out, progress=not a.quiet, stage=stage, jobs=jobs)
        else:
            res = run_scenario(sc, settings, out, progress=not a.quiet, stage=stage, jobs=jobs)
    m = res.metrics
    if not a.quiet:
        from hil.analysis.design import design_lines

        for line in design_lines(m):
            print(f"  design {line}")
        for name, c in m["checks"].items():
            v = c["value"]
            vs = "never" if v is None else f"{v:.4g}"
            print(f"  check {name:26s} {vs:>9s}  limit {c['limit']:g}  "
                  f"{'ok' if c['pass'] else 'FAIL'}")
        print(f"  wall {m['run'].get('wall_s', 0):.2f} s for {sc.duration_s:g} s simulated; "
              f"{m['run']['frames_logged']} CAN frames logged")
        print("PASS" if res.passed else "FAIL")
    print(res.out_dir)
    return 0 if res.passed else 1


def _add_up(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("up", help="start the rig in real time for a ground station",
                       description="Start bus, plant, nodes and gateway in real time and keep "
                       "them running until Ctrl-C/SIGTERM; attach QGroundControl or MAVProxy to "
                       "the printed endpoint. The scenario's timeline is not run. The run "
                       "directory gets can.log and gateway.tlog on one monotonic time base "
                       "(timebase.json; hil log RUN_DIR merges them). Settings: "
                       "command line > environment > scenario > default.")
    p.add_argument("scenario", help="scenario file, or a shipped name (e.g. os4_motor_step)")
    p.add_argument("--bus", help="bus connection string, or mesh, hub, relay, auto (as for "
                   "hil run); env HIL_BUS")
    p.add_argument("--mavlink", default=None,
                   help=f"gateway endpoint (default {UP_MAVLINK}); env HIL_MAVLINK")
    p.add_argument("--out", type=path_arg,
                   help="run directory for the logs (default ./runs/NAME-TIME)")
    _add_param_encoding(p)
    p.add_argument("--can-log-max-mb", type=_RECORD_MB, default=256.0,
                   help="bound of can.log, MB: at it the file is rotated to can.log.1 (at most "
                        "2x on disk; one motor node wrote 0.09-0.19 GB/h, 2026-12-17, 2 shared "
                        "vCPUs); 0 = unbounded (default 256)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=_cmd_up)


def _add_param_encoding(p: argparse.ArgumentParser) -> None:
    p.add_argument("--param-encoding", metavar="c_cast|bytewise",
                   help="how the gateway serves integer parameters: c_cast (MAVProxy, "
                        "QGroundControl) or bytewise (MAVSDK); env HIL_PARAM_ENCODING, "
                        "scenario gateway.param_encoding, default c_cast")


#: ``hil up``'s default endpoint: where QGroundControl and MAVProxy look first.
UP_MAVLINK = "udpin:127.0.0.1:14550"


def _cmd_up(a: argparse.Namespace) -> int:
    from hil.plants.runner import FREE_RUN, SimCommand
    from hil.rig.orchestrator import Rig, default_out_dir, write_rig_dbc
    from hil.rig.outputs import CanLogStream
    from hil.rig.procs import FAILSAFE_GRACE_S
    from hil.rig.scenario import load_scenario, resolve_settings

    stage = _stage_printer(a.quiet)
    sc = load_scenario(a.scenario)
    settings = resolve_settings(sc, cli={"mode": "realtime", "bus": a.bus,
                                         "mavlink": a.mavlink,
                                         "param_encoding": a.param_encoding},
                                defaults={"mavlink": UP_MAVLINK})
    _check_rig(sc, settings, a.out, gcs=False)
    out = a.out or default_out_dir(sc)
    check_out_dir(out)
    if stage is not None:
        stage(f"scenario {sc.name} checked (plant, {len(sc.nodes)} node(s), endpoints)")
    rig = Rig(sc, settings, out, lockstep=False)
    stop = False

    def on_signal(signum: int, frame: FrameType | None) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        rig.start(with_gcs=False, stage=stage)
    except BaseException:
        rig.close()
        rig.run_dir.discard()
        raise
    canlog: CanLogStream | None = None
    try:
        assert rig.logger is not None
        write_rig_dbc(sc, out / "rig.dbc")  # decodes can.log (hil log, cantools, SavvyCAN)
        canlog = CanLogStream(out / "can.log", a.can_log_max_mb)
        rig.logger.keep, rig.logger.sink = False, canlog.write  # streamed, flat memory
        rig.start_recording()  # run time 0 of can.log and the tlog (timebase.json)
        rig.sim(SimCommand.RUN_UNTIL, FREE_RUN)
        print(f"rig up: bus {rig.bus_conn}; gateway MAVLink {rig.gateway_conn} "
              f"(e.g. mavproxy.py --master={gcs_master(rig.gateway_conn)}); parameters "
              f"{settings.param_encoding} ({settings.sources['param_encoding']}); "
              "Ctrl-C stops", flush=True)
        while not stop:
            rig.procs.check(grace_s=FAILSAFE_GRACE_S)
            time.sleep(0.2)
    finally:
        rig.close()
        if canlog is not None:
            canlog.close()
    print(rig.out)
    return 0


def _add_bus(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("bus", help="run a software CAN bus (relay or hilbus hub)",
                       description="remote: the python-can-remote relay, clients connect with "
                       "remote:ws://HOST:PORT/. hilbus: hilgate's loopback hub (Unix datagram "
                       "sockets, one global frame order), clients connect with hilbus:CHANNEL.")
    p.add_argument("--kind", choices=("remote", "hilbus"), default="remote",
                   help="remote: python-can-remote relay (WebSocket); hilbus: loopback hub")
    p.add_argument("--host", default="127.0.0.1", help="relay bind address (default 127.0.0.1)")
    p.add_argument("--port", type=bounded(1, 65535, integer=True), default=54701,
                   help="relay TCP port (default 54701)")
    p.add_argument("--channel", default="hil", help="hilbus channel name (default hil)")
    p.add_argument("--runtime-dir", default=None, help="hilbus runtime directory")
    p.set_defaults(func=_cmd_bus)


def _cmd_bus(a: argparse.Namespace) -> int:
    if a.kind == "hilbus":
        check_channel_name(a.channel)
        if a.runtime_dir is not None:
            check_out_dir(Path(a.runtime_dir), option="--runtime-dir")
        from hil.bus.loopback import serve_hub

        serve_hub(a.channel, runtime_dir=a.runtime_dir)
        return 0
    from hil.bus.relay import serve

    check_mavlink(f"tcpin:{a.host}:{a.port}", option="--host/--port")
    serve(a.host, a.port)
    return 0


def _add_plant(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from hil.plants.base import known_plants

    p = sub.add_parser("plant", help="run a plant model on the bus")
    p.add_argument("--model", required=True, choices=sorted(known_plants()), help="plant model")
    p.add_argument("--params", default="{}", help="model parameters as JSON (SI units)")
    p.add_argument("--bus", required=True, help="bus connection string (not virtual:, which "
                   "is in-process only; e.g. hilmesh:NAME)")
    p.add_argument("--rate", type=_RATE, default=1000.0,
                   help="sample rate, 1..20000 Hz (default 1000)")
    p.add_argument("--lockstep", action="store_true", help="step on SIM_CONTROL commands")
    p.add_argument("--autostart", action="store_true",
                   help="real time: start at once instead of waiting for SIM_CONTROL")
    p.add_argument("--duration", type=_DURATION, help="real time: stop after N s (<= 86400)")
    p.add_argument("--record", type=path_arg, help="CSV of the true signals, one row per step")
    p.add_argument("--record-max-mb", type=_RECORD_MB, help="bound of --record, MB: at it the "
                   "file is rotated to FILE.1 (at most 2x on disk); default "
                   "$HIL_PLANT_CSV_MAX_MB or 256, 0 = unbounded (hil up writes ~113 MB/h)")
    p.add_argument("--latency-log", type=path_arg,
                   help="real time: CSV of each sensor frame's send time and each actuator "
                   "frame's arrival (monotonic ns, by seq); see hil.bench.loop")
    p.set_defaults(func=_cmd_plant)


def _cmd_plant(a: argparse.Namespace) -> int:
    from hil.plants.base import make_plant
    from hil.plants.runner import main_plant

    check_process_bus(a.bus)
    params = json_object(a.params, "--params")
    _file_arg(a.record, "--record")
    _file_arg(a.latency_log, "--latency-log")
    model = make_plant(a.model, params)
    return main_plant(model, a.bus, period_s=1.0 / a.rate, lockstep=a.lockstep,
                      record=a.record, duration_s=a.duration, autostart=a.autostart,
                      latency_log=a.latency_log, record_max_mb=a.record_max_mb)


def _add_mcu(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from firmware_sim.runner import known_firmwares

    p = sub.add_parser("mcu", help="run a simulated MCU node on the bus")
    p.add_argument("--firmware", required=True, choices=sorted(known_firmwares()),
                   help="the node's firmware: " + ", ".join(sorted(known_firmwares())))
    p.add_argument("--node", type=int, required=True, help="CAN node ID, 1..15")
    p.add_argument("--bus", required=True, help="bus connection string (not virtual:, which "
                   "is in-process only; e.g. hilmesh:NAME)")
    p.add_argument("--rate", type=_RATE, default=1000.0,
                   help="control tick rate, 1..20000 Hz (default 1000)")
    p.add_argument("--lockstep", action="store_true", help="tick on each sensor frame")
    p.add_argument("--store", type=path_arg, help="parameter store file (EEPROM), kept across runs")
    p.add_argument("--plant-timeout", type=_TIMEOUT, default=1.0,
                   help="lockstep: wall seconds without plant frames before the failsafe "
                   "(0.05..600, default 1)")
    p.add_argument("--stats", type=path_arg, help="write real-time pacing statistics (JSON) "
                   "here: every 1 s while running (atomic replace), and at exit")
    p.add_argument("--duration", type=_DURATION, help="real time: stop after N s (<= 86400)")
    p.add_argument("--options", default="{}",
                   help="firmware options as JSON (a scenario node's extra keys)")
    p.add_argument("--spin-margin-us", type=int, default=200,
                   help="real time: sleep until this many µs before each deadline, then spin "
                   "(0..100000, default 200; 0 = sleep only)")
    p.add_argument("--fifo", type=int, metavar="PRIO",
                   help="real time: SCHED_FIFO priority 1..99 (+ mlockall, cpu_dma_latency 0) "
                   "when permitted")
    p.add_argument("--cpu", type=bounded(0, 4095, integer=True),
                   help="real time: pin to this CPU when permitted")
    p.set_defaults(func=_cmd_mcu)


def _cmd_mcu(a: argparse.Namespace) -> int:
    from firmware_sim.runner import main_node

    if not 1 <= a.node <= 15:
        raise ConfigError(f"--node must be 1..15, got {a.node}")
    if a.fifo is not None and not 1 <= a.fifo <= 99:
        raise ConfigError(f"--fifo must be a SCHED_FIFO priority 1..99, got {a.fifo}")
    if not 0 <= a.spin_margin_us <= 100_000:
        raise ConfigError(f"--spin-margin-us must be 0..100000, got {a.spin_margin_us}")
    check_process_bus(a.bus)
    options = json_object(a.options, "--options")
    _file_arg(a.stats, "--stats")
    if a.store is not None:
        _file_arg(a.store, "--store")
        if a.store.exists() and not a.store.is_file():
            raise ConfigError(f"--store {a.store}: not a regular file")
    return main_node(a.firmware, a.node, a.bus, lockstep=a.lockstep, period_s=1.0 / a.rate,
                     store=a.store, plant_timeout_s=a.plant_timeout, stats_path=a.stats,
                     duration_s=a.duration, options=options,
                     spin_margin_us=a.spin_margin_us, fifo=a.fifo, cpu=a.cpu)


def _add_mcu_host(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("mcu-host", help="run several lockstep MCU nodes in one process",
                       description="Each node is what its own 'hil mcu --lockstep' is (its own "
                       "firmware object, bus connection and frames), served by one loop.")
    p.add_argument("--node", action="append", required=True, metavar="FIRMWARE:ID",
                   help="a hosted node (repeatable), e.g. motor_module:1")
    p.add_argument("--bus", required=True, help="bus connection string each node opens")
    p.add_argument("--rate", type=_RATE, default=1000.0, help="tick rate, Hz (default 1000)")
    p.add_argument("--store-dir", type=path_arg, help="parameter stores: eeprom_node<ID>.json")
    p.add_argument("--options", action="append", default=[], metavar="ID=JSON",
                   help="firmware options of node ID (repeatable)")
    p.add_argument("--plant-timeout", type=_TIMEOUT, default=1.0,
                   help="wall seconds without plant frames before the failsafe (default 1)")
    p.add_argument("--stats", type=path_arg, help="the nodes' counters (JSON), every 1 s")
    p.set_defaults(func=_cmd_mcu_host)


def _cmd_mcu_host(a: argparse.Namespace) -> int:
    from firmware_sim.host import main_host, parse_host_nodes

    check_process_bus(a.bus)
    if a.store_dir is not None:
        check_out_dir(a.store_dir, option="--store-dir")
    _file_arg(a.stats, "--stats")
    options = {}
    for text in a.options:
        nid, sep, body = text.partition("=")
        if not sep or not nid.strip().isdigit():
            raise ConfigError(f"--options {text[:40]!r}: must be ID=JSON")
        options[int(nid)] = json_object(body, f"--options {nid}")
    specs = parse_host_nodes(a.node, options, a.store_dir)
    return main_host(specs, a.bus, period_s=1.0 / a.rate, plant_timeout_s=a.plant_timeout,
                     stats_path=a.stats)


def _add_gateway(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("gateway", help="run the MAVLink ⇄ CAN gateway daemon")
    p.add_argument("--bus", required=True, help="bus connection string (not virtual:, which "
                   "is in-process only; e.g. hilmesh:NAME)")
    p.add_argument("--mavlink", default="udpin:127.0.0.1:14550",
                   help="pymavlink endpoint (default udpin:127.0.0.1:14550)")
    p.add_argument("--lockstep", action="store_true", help="no wall-clock setpoint keep-alives")
    p.add_argument("--tlog", type=path_arg, help="write every MAVLink packet to this .tlog")
    p.add_argument("--tlog-epoch-us", type=bounded(0, 2**63 - 1, integer=True),
                   help="stamp the tlog from this epoch (µs since 1970, the run's time 0): "
                        "plus the simulated time with --lockstep, plus the monotonic time "
                        "since --tlog-monotonic-ns in real time")
    p.add_argument("--tlog-monotonic-ns", type=bounded(0, 2**63 - 1, integer=True),
                   help="real time: the CLOCK_MONOTONIC reading (ns) at --tlog-epoch-us, so "
                        "the tlog follows the monotonic clock can.log is stamped with")
    p.add_argument("--param-encoding", choices=("c_cast", "bytewise"), default="c_cast",
                   help="integer parameters as ArduPilot (c_cast: MAVProxy, QGroundControl with "
                        "ArduPilot) or PX4 (bytewise: MAVSDK) encode them; advertised in "
                        "AUTOPILOT_VERSION (default c_cast)")
    p.add_argument("--param-defs", type=path_arg, metavar="JSON",
                   help="the nodes' parameter tables (param_defs.json, as hil up writes it): "
                        "serve their units, ranges, descriptions and Q formats as MAVLink "
                        "component metadata (COMPONENT_METADATA + FTP) for QGroundControl")
    p.add_argument("--expect-nodes", type=bounded(0, 15, integer=True), default=0,
                   help="report MAV_STATE_BOOT until this many nodes (0..15) are found")
    p.add_argument("--mavlink-extra", action="append", default=[], metavar="CONN",
                   help="another MAVLink endpoint (repeatable): udpin:/udpout:/tcpin:HOST:PORT "
                        "or a serial DEVICE[,BAUD]; binds 127.0.0.1 unless told otherwise")
    p.add_argument("--signing-key", type=path_arg,
                   help="MAVLink 2 signing key file (32 bytes or 64 hex digits)")
    p.add_argument("--signing-passphrase",
                   help="MAVLink 2 signing key from a passphrase (SHA-256, as MAVProxy)")
    p.add_argument("--signed-links", type=int, nargs="+", metavar="INDEX",
                   help="signed endpoints: 0 = --mavlink, 1.. = --mavlink-extra (default all)")
    p.add_argument("--allow-unsigned", type=bounded(0, 0xFFFFFF, integer=True), nargs="+",
                   metavar="MSGID",
                   help="message IDs accepted unsigned on signed links (default 109 RADIO_STATUS)")
    p.add_argument("--system", type=int, default=1, help="MAVLink system ID (default 1)")
    p.add_argument("--stats", type=path_arg, help="write link/forwarding statistics (JSON) at exit")
    p.set_defaults(func=_cmd_gateway)


def _cmd_gateway(a: argparse.Namespace) -> int:
    from gateway.daemon import check_gateway_args, main_gateway

    check_process_bus(a.bus)
    check_gateway_args([a.mavlink, *a.mavlink_extra], signed_links=a.signed_links)
    _file_arg(a.tlog, "--tlog")
    _file_arg(a.stats, "--stats")
    return main_gateway(a.bus, a.mavlink, lockstep=a.lockstep, tlog=a.tlog,
                        tlog_epoch_us=a.tlog_epoch_us, tlog_monotonic_ns=a.tlog_monotonic_ns,
                        param_encoding=a.param_encoding,
                        expect_nodes=a.expect_nodes, extra_mavlink=a.mavlink_extra,
                        signing_key=a.signing_key, signing_passphrase=a.signing_passphrase,
                        signed_links=a.signed_links, allow_unsigned=a.allow_unsigned,
                        system=a.system, stats=a.stats, param_defs=a.param_defs)


CORE_COMMANDS = frozenset({"run", "up", "bus", "plant", "mcu", "mcu-host", "gateway"})


def build_parser(*, skip_providers: bool = False) -> argparse.ArgumentParser:
    """The ``hil`` argument parser with every subcommand.

    ``skip_providers`` leaves out the optional commands (bench, controller, vm): their
    imports (python-control, matplotlib) cost seconds of CPU in every rig process.
    """
    parser = _Parser(prog="hil", description="hilgate: hardware-in-the-loop firmware gateway "
                     "(CAN, MAVLink, fixed-point MCU loops)",
                     epilog="Exit status: 0 ok, 1 a check failed, 2 bad input, 3 the rig "
                     "failed. Environment: HIL_BUS, HIL_MAVLINK, HIL_MODE, HIL_PIN, "
                     "HIL_PARAM_ENCODING, HIL_HOSTS (below the command line, above the scenario). "
                     "'hil COMMAND --help' for more.")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    parser.add_argument("-V", "--version", action="version", version=f"hil {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                title="commands")
    for add in (_add_run, _add_up, _add_bus, _add_plant, _add_mcu, _add_mcu_host,
                _add_gateway):
        add(sub)
    for module in () if skip_providers else _PROVIDERS:
        try:
            mod = importlib.import_module(module)
        except ImportError as exc:
            name = module.split(".")[1] if module.startswith("hil.") else module.split(".")[-1]
            if isinstance(exc, ModuleNotFoundError) and exc.name and module.startswith(
                    exc.name):
                continue  # provider not installed in this tree
            p = sub.add_parser(name, help=f"(unavailable: {exc})")
            p.set_defaults(func=lambda a, e=exc: _unavailable(e))
            continue
        mod.add_subparser(sub)
    return parser


def _one_line(exc: BaseException) -> str:
    """An error message as one line (the rule of this module's docstring)."""
    return " | ".join(line.strip() for line in str(exc).splitlines() if line.strip())


def _unavailable(exc: Exception) -> int:
    raise ConfigError(f"this command is unavailable: {exc}")


def main(argv: Sequence[str] | None = None) -> int:
    """The ``hil`` command: parse ``argv`` (default ``sys.argv[1:]``), run it, its exit code."""
    args = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(skip_providers=bool(args) and args[0] in CORE_COMMANDS)
    a = parser.parse_args(args)
    logging.basicConfig(level=logging.WARNING - 10 * min(a.verbose, 2),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return int(a.func(a))
    except ConfigError as exc:
        print(f"hil: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except HilError as exc:
        print(f"hil: error: {_one_line(exc)}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("hil: interrupted", file=sys.stderr)
        return 130


#: commands whose process ends at once when :func:`main` returns (streams flushed, logging shut
#: down): the interpreter's teardown of ``hil run``'s modules took ~0.3 s of the command's wall
#: and ~0.1-0.2 s of each rig process's stop (2-vCPU AMD EPYC, 2026-12-17), with nothing left
#: to do: every file, bus, child process and thread of these commands is closed (``finally``)
#: before their ``main`` returns
FAST_EXIT = frozenset({"run", "mcu", "mcu-host", "plant", "gateway"})


def console_main() -> None:
    """The ``hil`` console script and ``python -m hil.cli``: :func:`main`'s exit code."""
    code = main()
    if sys.argv[1:2] and sys.argv[1] in FAST_EXIT:
        logging.shutdown()
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(OSError, ValueError):
                stream.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    console_main()
