"""The rig's process commands: ``hil bus``, ``hil plant``, ``hil mcu``, ``hil mcu-host`` and
``hil gateway`` (what ``hil run`` and ``hil up`` start, one process each; a user may start them
by hand). Each ``_add_*`` adds its subparser to :func:`hil.cli.build_parser`, each ``_cmd_*``
checks its arguments (:mod:`hil.cliargs`: one line, exit 2) before it imports its runtime.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

from hil.cliargs import (
    bounded,
    check_channel_name,
    check_mavlink,
    check_out_dir,
    check_process_bus,
    file_arg,
    json_object,
    path_arg,
)
from hil.errors import ConfigError

__all__ = ["PROCESS_COMMANDS"]

_RATE = bounded(1.0, 20000.0, "Hz")  # the scenario loader's range
_DURATION = bounded(0.0, 86400.0, "s", lo_open=True)
_RECORD_MB = bounded(0.0, 1e6, "MB")
_TIMEOUT = bounded(0.05, 600.0, "s")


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
    file_arg(a.record, "--record")
    file_arg(a.latency_log, "--latency-log")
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
    file_arg(a.stats, "--stats")
    if a.store is not None:
        file_arg(a.store, "--store")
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
    file_arg(a.stats, "--stats")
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
    file_arg(a.tlog, "--tlog")
    file_arg(a.stats, "--stats")
    return main_gateway(a.bus, a.mavlink, lockstep=a.lockstep, tlog=a.tlog,
                        tlog_epoch_us=a.tlog_epoch_us, tlog_monotonic_ns=a.tlog_monotonic_ns,
                        param_encoding=a.param_encoding,
                        expect_nodes=a.expect_nodes, extra_mavlink=a.mavlink_extra,
                        signing_key=a.signing_key, signing_passphrase=a.signing_passphrase,
                        signed_links=a.signed_links, allow_unsigned=a.allow_unsigned,
                        system=a.system, stats=a.stats, param_defs=a.param_defs)


#: the subparser builders, in ``hil --help`` order
PROCESS_COMMANDS: tuple[Callable[[argparse._SubParsersAction], None], ...] = (  # type: ignore[type-arg]
    _add_bus, _add_plant, _add_mcu, _add_mcu_host, _add_gateway)
