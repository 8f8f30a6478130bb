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
    check_mavlink,
    check_out_dir,
    check_process_bus,
    gcs_master,
    path_arg,
)
from hil.cliprocs import PROCESS_COMMANDS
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


_RECORD_MB = bounded(0.0, 1e6, "MB")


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
    for add in (_add_run, _add_up, *PROCESS_COMMANDS):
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
