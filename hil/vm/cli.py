"""``hil vm``: build the guest kit, run a command in the guest, run the guest test stage.

    hil vm build                 # build (or reuse) the kit; prints its folder
    hil vm run -- CMD [ARG...]   # run CMD in the guest; exits with its status
    hil vm test [--bench]        # the guest tests (tests/vm + the socketcan transport contract)

Also ``python -m hil.vm ...``. Exit status 3 means the guest could not start (reason on stderr).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from hil.vm.errors import VMError, VMTimeoutError
from hil.vm.kit import build_kit, default_cache_dir, detect_accel, kit_summary
from hil.vm.runner import run_in_guest

#: The repository root (this file is hil/vm/cli.py).
REPO_ROOT = Path(__file__).resolve().parents[2]
#: Exit status when the guest cannot be built or started.
EXIT_VM_ERROR = 3
#: Guest pytest command of the ``test`` stage (run from the repository root): the guest-only
#: tests and the transport contract on ``socketcan:vcan0``, in one run so one summary line
#: counts them all.
GUEST_TEST_ARGV = [
    "python",
    "-m",
    "pytest",
    "-p",
    "no:cacheprovider",
    "-q",
    "-rfEs",
    "--durations=8",
    "tests/vm",
    "tests/test_transport_contract.py::TestTransportContract",
]
#: Contract checks left out in the guest, with the reason (printed by the stage). vcan delivers a
#: frame to every socket in the sending CPU's context, so two senders on two vCPUs reach two
#: receivers in different orders (seen: index 386 of 800 differed; with one vCPU it passed 3/3).
#: Real CAN hardware serializes reception; the contract should mark socketcan on vcan as
#: ``total_order=False`` (change requested from the lead), then this list empties.
#: Tests left out of the guest run, with the reason (printed and counted by the stage).
#: Empty: vcan's lack of a global order across CPUs is now a reasoned skip in the contract.
GUEST_DESELECT: dict[str, str] = {}
#: Environment of the ``test`` stage: the contract test runs on vcan0 only.
GUEST_TEST_ENV = {"HIL_CONTRACT_BUSES": "socketcan:vcan0"}
#: Benchmark command appended by ``test --bench``.
GUEST_BENCH_ARGV = ["python", "benchmarks/bench_vcan.py"]


def _cache(args: argparse.Namespace) -> Path:
    return Path(args.cache).expanduser().resolve() if args.cache else default_cache_dir()


def _echo(text: str) -> None:
    sys.stdout.write(text)
    sys.stdout.flush()


def cmd_build(args: argparse.Namespace) -> int:
    """Build the kit and print its folder (``--json``: a description)."""
    t0 = time.monotonic()
    kit = build_kit(_cache(args), force=args.force)
    took = time.monotonic() - t0
    if args.json:
        print(json.dumps({**kit_summary(kit), "took_s": round(took, 3)}, indent=1))
    else:
        print(kit.root)
        print(
            f"kernel {kit.kernel_package}={kit.kernel_version}; accel "
            f"{detect_accel().name}; {took:.2f} s",
            file=sys.stderr,
        )
    return 0


def _run(argv: list[str], args: argparse.Namespace, env: dict[str, str] | None = None) -> int:
    """Run ``argv`` in the guest (``env`` added) with live output on stdout; its exit status."""
    kit = build_kit(_cache(args))
    accel = detect_accel()
    workdir = Path(args.workdir).resolve() if args.workdir else REPO_ROOT
    print(f"hil vm: accel {accel.name} ({accel.reason}); workdir {workdir}", file=sys.stderr)
    res = run_in_guest(
        argv,
        workdir=workdir,
        timeout_s=args.timeout,
        env=env,
        kit=kit,
        accel=accel,
        on_output=_echo,
    )
    print(
        f"hil vm: guest exit status {res.returncode} after {res.wall_s:.1f} s wall", file=sys.stderr
    )
    return res.returncode


def cmd_run(args: argparse.Namespace) -> int:
    """Run the command after ``--`` in the guest."""
    argv = list(args.command)
    if argv and argv[0] == "--":
        argv = argv[1:]
    if not argv:
        print("hil vm run: give a command after --", file=sys.stderr)
        return 2
    return _run(argv, args)


def cmd_test(args: argparse.Namespace) -> int:
    """The guest test stage: the vm-marked tests, then (``--bench``) the vcan benchmark."""
    deselect = [f"--deselect={node}" for node in GUEST_DESELECT]
    for node, reason in GUEST_DESELECT.items():
        print(f"hil vm: deselected {node}: {reason}", file=sys.stderr)
    argv = [*GUEST_TEST_ARGV, *deselect, *args.pytest_args]
    if args.bench:
        bench = " ".join([*GUEST_BENCH_ARGV, *args.bench_args.split()])
        pytest_cmd = " ".join(argv)
        script = (
            f"{pytest_cmd}; rc=$?; echo '--- bench_vcan ---'; {bench} || "
            "{ echo 'bench_vcan failed'; [ $rc -eq 0 ] && rc=1; }; exit $rc"
        )
        argv = ["/bin/sh", "-c", script]
    return _run(argv, args, dict(GUEST_TEST_ENV))


def add_subparser(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``vm`` (with ``build``, ``run``, ``test``) to a ``hil`` command's subparsers.

    Each leaf sets ``func`` (``Callable[[argparse.Namespace], int]``, the exit status); call
    :func:`dispatch` or ``args.func(args)``.
    """
    vm = subparsers.add_parser(
        "vm",
        help="run commands in a Linux guest with SocketCAN (vcan0)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    vm.add_argument("--cache", help="kit folder (default $HILGATE_CACHE or ~/.cache/hilgate/vm)")
    vm.set_defaults(func=lambda _a: (vm.print_help(), 2)[1])
    sub = vm.add_subparsers(dest="vm_command", metavar="{build,run,test}")

    b = sub.add_parser("build", help="build (or reuse) the guest kit and print its folder")
    b.add_argument("--force", action="store_true", help="rebuild even if the stamp matches")
    b.add_argument("--json", action="store_true", help="print a JSON description")
    b.set_defaults(func=cmd_build)

    def common(p: argparse.ArgumentParser, timeout: float) -> None:
        p.add_argument("--workdir", help="writable folder shared at the same path (default: repo)")
        p.add_argument(
            "--timeout",
            type=float,
            default=timeout,
            help=f"whole-run limit in seconds, boot included (default {timeout:.0f})",
        )

    r = sub.add_parser("run", help="run a command in the guest; exit with its status")
    common(r, 600.0)
    r.add_argument("command", nargs=argparse.REMAINDER, help="-- CMD [ARG...]")
    r.set_defaults(func=cmd_run)

    t = sub.add_parser("test", help="run the guest tests (tests/vm, socketcan contract)")
    common(t, 480.0)
    t.add_argument("--bench", action="store_true", help="then run benchmarks/bench_vcan.py")
    t.add_argument("--bench-args", default="--repeat 3", help="arguments for bench_vcan.py")
    t.add_argument("pytest_args", nargs="*", help="extra pytest arguments (after --)")
    t.set_defaults(func=cmd_test)


def dispatch(args: argparse.Namespace) -> int:
    """Run the chosen ``vm`` leaf; turn :class:`VMError` into exit status 3 with the reason."""
    try:
        rc: int = args.func(args)
    except VMTimeoutError as exc:
        print(f"hil vm: TIMEOUT: {exc}", file=sys.stderr)
        return EXIT_VM_ERROR
    except VMError as exc:
        print(f"hil vm: GUEST FAILED: {exc}", file=sys.stderr)
        return EXIT_VM_ERROR
    return rc


def main(argv: list[str] | None = None) -> int:
    """``python -m hil.vm``."""
    parser = argparse.ArgumentParser(prog="python -m hil.vm")
    subparsers = parser.add_subparsers(dest="command", required=True)
    add_subparser(subparsers)
    return dispatch(parser.parse_args(["vm", *(sys.argv[1:] if argv is None else argv)]))
