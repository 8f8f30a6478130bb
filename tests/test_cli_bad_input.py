"""Bad input at the command line: one table, one row per input, each run as the real ``hil``.

Every row must give exit status 2, exactly one line on stderr that names the problem, no
traceback, nothing left behind (no run directory, nothing in the working directory, no file
the input named as an output), and an answer within :data:`BOUND_S` — no child process is
started for bad input, so nothing can hang. Rows came from issue 13 ("CLI and scenario
input"), issue 20 ("At the command line") and from trying each command as an attacker would.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from hil.rig.scenario import MAX_BYTES

#: Wall-clock bound per row, s. The inputs are answered in about a second on an idle machine;
#: this leaves room for a 2-core machine shared with other test runs.
BOUND_S = 20.0

STEP = (Path(__file__).parent.parent / "rigs" / "os4" / "scenarios" / "os4_motor_step.yaml"
        ).read_text()


def _edit(old: str, new: str) -> str:
    assert old in STEP, old
    return STEP.replace(old, new, 1)


def _bomb() -> str:
    lines = ['a0: &a0 ["x", "x", "x", "x", "x", "x", "x", "x", "x"]']
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, 9)]
    # the bomb sits inside plant params, where any keys are allowed
    return _edit("    substeps: 4\n", "    substeps: 4\n    junk:\n" + "".join(
        f"      {ln}\n" for ln in lines))


#: scenario file name → its text (str) or bytes
SCENARIOS: dict[str, str | bytes] = {
    "binary.yaml": bytes(range(256)) * 8,
    "deep.yaml": "a: " + "[" * 3000 + "]" * 3000 + "\n",
    "deep_map.yaml": "".join("  " * i + f"k{i}:\n" for i in range(60)) + "  " * 60 + "v: 1\n",
    "bomb.yaml": _bomb(),
    "recursive.yaml": _edit("    substeps: 4\n", "    substeps: 4\n    loop: &l [1, *l]\n"),
    "huge.yaml": "# " + "x" * (MAX_BYTES + 10) + "\n" + STEP,
    "big_params.yaml": _edit("    substeps: 4\n",
                             "    substeps: 4\n    blob: " + "y" * 20000 + "\n"),
    "substeps.yaml": _edit("substeps: 4", "substeps: 1000000000000"),
    "substeps_str.yaml": _edit("substeps: 4", "substeps: 1e12"),
    "escape.yaml": _edit("name: os4_motor_step", "name: ../../escaped"),
    "slash.yaml": _edit("name: os4_motor_step", "name: a/b"),
    "bad_fw.yaml": _edit("firmware: motor_module", "firmware: nosuchfw"),
    "bad_opt.yaml": _edit("firmware: motor_module", "firmware: motor_module\n    warp: 9"),
    "bad_model.yaml": _edit("model: os4_motor", "model: nosuchplant"),
    "bad_pparam.yaml": _edit("substeps: 4", "substeps: 4\n    warp: 1"),
    "native_str.yaml": _edit("substeps: 4", "substeps: 4\n    native: \"off\""),
    "arm_list.yaml": _edit("arm: true", "arm: [1]"),
    "read_int.yaml": _edit("param_read: [N1_KP, N1_KI, N1_SPD_MAX]", "param_read: 5"),
    "set_str.yaml": _edit("param_set: {N1_KI: 0.145}", "param_set: {N1_KI: abc}"),
    "set_nan.yaml": _edit("param_set: {N1_KI: 0.145}", "param_set: {N1_KI: .nan}"),
    "mt_node.yaml": _edit("motor_test: {node: 1, percent: 50}",
                          "motor_test: {node: x, percent: 50}"),
    "mt_node9.yaml": _edit("motor_test: {node: 1, percent: 50}",
                           "motor_test: {node: 9, percent: 50}"),
    "mt_timeout.yaml": _edit("motor_test: {node: 1, percent: 50}",
                             "motor_test: {node: 1, percent: 50, timeout_s: abc}"),
    "kill.yaml": _edit("  - t: 2.1\n", "  - t: 2.0\n    kill: {process: nobody}\n  - t: 2.1\n"),
    "cmd_params.yaml": _edit("  - t: 2.1\n",
                             "  - t: 2.0\n    command: {command: 31010, params: [a]}\n"
                             "  - t: 2.1\n"),
    "cmd_expect.yaml": _edit("  - t: 2.1\n",
                             "  - t: 2.0\n    command: {command: 31010, expect: x}\n"
                             "  - t: 2.1\n"),
    "fault_within.yaml": _edit("  - t: 2.1\n",
                               "  - t: 2.0\n    expect_fault: {node: 1, within_s: -1}\n"
                               "  - t: 2.1\n"),
    "t_str.yaml": _edit("  - t: 1.1\n", '  - t: "1.1"\n'),
    "t_huge.yaml": _edit("  - t: 1.1\n", "  - t: " + "9" * 400 + "\n"),
    "check_str.yaml": _edit("overshoot_pct: 15", "overshoot_pct: abc"),
    "check_nan.yaml": _edit("overshoot_pct: 15", "overshoot_pct: .nan"),
    "rate.yaml": _edit("rate_hz: 1000", "rate_hz: 1.0e+308"),
    "duration.yaml": _edit("duration_s: 3.0", "duration_s: .inf"),
    "int_key.yaml": _edit("  model: os4_motor\n", "  model: os4_motor\n  7: x\n"),
    "list.yaml": "- a\n- b\n",
    "utf16.yaml": STEP.encode("utf-16"),
}


@dataclass(frozen=True)
class Row:
    """A bad input: ``hil`` arguments and words its one stderr line must contain."""

    id: str
    args: tuple[str, ...]
    says: tuple[str, ...]
    env: tuple[tuple[str, str], ...] = ()


def row(id_: str, args: str | list[str], *says: str, env: dict[str, str] | None = None) -> Row:
    argv = tuple(args.split()) if isinstance(args, str) else tuple(args)
    return Row(id_, argv, says, tuple((env or {}).items()))


RUN = "run os4_motor_step -q --out {out}"
GW = "gateway --bus hilmesh:cli_gw --mavlink udpin:127.0.0.1:{free}"
MCU = "mcu --firmware motor_module --node 1 --bus hilmesh:cli_mcu --duration 0.2"
PLANT = "plant --model os4_motor --bus hilmesh:cli_plant --duration 0.2"
ROWS = [
    # --- issue 20: buses and MAVLink endpoints
    row("run-virtual-bus", RUN + " --bus virtual:x", "virtual bus", "one process", "mesh"),
    row("up-virtual-bus", "up os4_motor_step -q --out {out} --bus virtual:x", "virtual",
        "hilmesh:NAME"),
    row("plant-virtual-bus", "plant --model os4_motor --bus virtual:x", "virtual"),
    row("mcu-virtual-bus", "mcu --firmware motor_module --node 1 --bus virtual:x", "virtual"),
    row("gateway-virtual-bus", "gateway --bus virtual:x --mavlink udpin:127.0.0.1:{free}",
        "virtual"),
    row("env-virtual-bus", RUN, "environment", "virtual",
        env={"HIL_BUS": "virtual:x"}),
    row("run-no-vcan0", RUN + " --bus socketcan:cli_nocan0", "no CAN interface", "cli_nocan0"),
    row("run-unknown-bus", RUN + " --bus nosuch:x", "unknown bus scheme 'nosuch'"),
    row("run-mavlink-port-99999", RUN + " --mavlink udpin:127.0.0.1:99999", "port must be "
        "1..65535", "99999"),
    row("run-mavlink-abc", RUN + " --mavlink abc", "no serial device 'abc'"),
    row("run-mavlink-garbage", RUN + " --mavlink garbage", "no serial device 'garbage'"),
    row("run-mavlink-garbage-scheme", RUN + " --mavlink garbage:1:2", "unknown scheme"),
    row("run-mavlink-busy", RUN + " --mavlink udpin:127.0.0.1:{busy_udp}", "already in use",
        "port {busy_udp}"),
    row("run-mavlink-tcp-refused", RUN + " --mavlink tcp:127.0.0.1:{free}",
        "no TCP server", "connection refused"),
    row("env-mavlink-busy", RUN, "environment", "port {busy_udp}", "already in use",
        env={"HIL_MAVLINK": "udpin:127.0.0.1:{busy_udp}"}),
    row("up-env-mavlink-bad", "up os4_motor_step -q --out {out}", "environment",
        "port must be", env={"HIL_MAVLINK": "udpin:127.0.0.1:0"}),
    row("gateway-port-99999", "gateway --bus hilmesh:cli_gw --mavlink udpin:127.0.0.1:99999",
        "port must be 1..65535"),
    row("gateway-busy", "gateway --bus hilmesh:cli_gw --mavlink udpin:127.0.0.1:{busy_udp}",
        "port {busy_udp}", "already in use"),
    row("gateway-tcpin-busy", "gateway --bus hilmesh:cli_gw --mavlink tcpin:127.0.0.1:"
        "{busy_tcp}", "TCP port {busy_tcp}", "already in use"),
    row("gateway-extra-garbage", GW + " --mavlink-extra garbage", "--mavlink-extra",
        "garbage"),
    row("gateway-extra-twice", GW + " --mavlink-extra udpin:127.0.0.1:{free}",
        "same endpoint"),
    row("gateway-no-host", "gateway --bus hilmesh:cli_gw --mavlink udpin::{free}",
        "needs HOST:PORT"),
    row("gateway-unknown-host", "gateway --bus hilmesh:cli_gw --mavlink "
        "udpin:nosuchhost.invalid:{free}", "unknown host"),
    row("gateway-foreign-addr", "gateway --bus hilmesh:cli_gw --mavlink udpin:192.0.2.1:{free}",
        "not an address of this machine"),
    row("gateway-bad-baud", "gateway --bus hilmesh:cli_gw --mavlink /dev/null,fast",
        "baud rate"),
    row("gateway-not-serial", "gateway --bus hilmesh:cli_gw --mavlink {file}",
        "not a serial"),
    row("gateway-signed-links", GW + " --signing-passphrase pw --signed-links 7",
        "--signed-links 7", "no such link"),
    row("gateway-expect-nodes", GW + " --expect-nodes 99999", "--expect-nodes", "0..15"),
    row("gateway-allow-unsigned", GW + " --signing-passphrase pw --allow-unsigned 99999999",
        "--allow-unsigned"),
    row("gateway-system", GW + " --system 0", "--system must be 1..255"),
    # --- issue 13: signing input
    row("gateway-missing-key", GW + " --signing-key {tmp}/no/such.key", "--signing-key",
        "No such file"),
    row("gateway-key-is-dir", GW + " --signing-key {tmp}", "--signing-key", "directory"),
    row("gateway-bad-key", GW + " --signing-key {file}", "32 bytes or 64 hex digits"),
    row("gateway-non-ascii-passphrase", [*GW.split(), "--signing-passphrase", "pässwörd"],
        "--signing-passphrase", "ASCII"),
    row("gateway-key-and-passphrase", GW + " --signing-key {file} --signing-passphrase pw",
        "not both"),
    # --- issue 13: output paths
    row("run-out-at-file", "run os4_motor_step -q --out {file}", "--out", "not a directory"),
    row("run-out-under-file", "run os4_motor_step -q --out {file}/sub", "--out",
        "not a directory"),
    row("run-out-unwritable", "run os4_motor_step -q --out /proc/cli_out/x", "--out",
        "/proc"),
    row("plant-record-under-file", PLANT + " --record {file}/x.csv", "--record",
        "not a directory"),
    row("plant-record-is-dir", PLANT + " --record {tmp}", "--record", "is a directory"),
    row("mcu-store-is-dir", MCU + " --store {tmp}", "--store", "directory"),
    row("gateway-tlog-under-file", GW + " --tlog {file}/x.tlog", "--tlog", "not a directory"),
    row("bus-runtime-dir-file", "bus --kind hilbus --channel cli_b --runtime-dir {file}",
        "--runtime-dir", "not a directory"),
    row("controller-out-at-file", ["controller", "report", "--tf", "1;1 -0.5", "--out",
                                   "{file}"], "--out", "not a directory"),
    # --- issue 13: scenario files
    row("scenario-is-dir", "run {sc} -q --out {out}", "is a directory"),
    row("scenario-dev-zero", "run /dev/zero -q --out {out}", "not a regular file"),
    row("scenario-missing", "run {tmp}/nope.yaml -q --out {out}", "not found"),
    *[row(f"scenario-{name[:-5]}", f"run {{sc}}/{name} -q --out {{out}}", *says)
      for name, says in {
          "binary.yaml": ("not UTF-8",),
          "utf16.yaml": ("not UTF-8",),
          "deep.yaml": ("nested deeper than",),
          "deep_map.yaml": ("nested deeper than",),
          "bomb.yaml": ("aliases are expanded",),
          "recursive.yaml": ("alias refers to the node that contains it",),
          "huge.yaml": ("larger than",),
          "big_params.yaml": ("plant.params", "too large"),
          "substeps.yaml": ("substeps must be an integer 1..1000",),
          "substeps_str.yaml": ("substeps must be an integer 1..1000",),
          "escape.yaml": ("name", "names the run directory"),
          "slash.yaml": ("name", "names the run directory"),
          "bad_fw.yaml": ("nodes[0].firmware", "unknown firmware 'nosuchfw'"),
          "bad_opt.yaml": ("nodes[0]", "warp"),
          "bad_model.yaml": ("plant.model", "unknown plant model 'nosuchplant'"),
          "bad_pparam.yaml": ("plant.params", "warp"),
          "native_str.yaml": ("plant.params", "native must be true or false, got 'off'"),
          "arm_list.yaml": ("arm", "true or false"),
          "read_int.yaml": ("param_read", "list of parameter names"),
          "set_str.yaml": ("param_set.N1_KI", "finite number"),
          "set_nan.yaml": ("param_set.N1_KI", "finite number"),
          "mt_node.yaml": ("motor_test.node",),
          "mt_node9.yaml": ("motor_test.node", "node of this scenario"),
          "mt_timeout.yaml": ("motor_test.timeout_s",),
          "kill.yaml": ("kill.process", "plant, gateway, mcu1"),
          "cmd_params.yaml": ("command.params",),
          "cmd_expect.yaml": ("command.expect",),
          "fault_within.yaml": ("expect_fault.within_s",),
          "t_str.yaml": ("timeline[4].t", "must be float"),
          "t_huge.yaml": ("timeline[4].t", "out of range"),
          "check_str.yaml": ("checks.overshoot_pct",),
          "check_nan.yaml": ("checks.overshoot_pct", "finite"),
          "rate.yaml": ("rate_hz", "1..20000"),
          "duration.yaml": ("duration_s",),
          "int_key.yaml": ("keys must be strings",),
          "list.yaml": ("must be a mapping",),
      }.items()],
    row("up-bad-firmware", "up {sc}/bad_fw.yaml -q --out {out}", "unknown firmware"),
    row("run-escape-default-out", "run {sc}/escape.yaml -q", "names the run directory"),
    # --- issue 13: numbers out of range on the command line
    row("plant-rate-1e308", PLANT + " --rate 1e308", "--rate", "1..20000"),
    row("plant-rate-inf", PLANT + " --rate inf", "--rate"),
    row("plant-duration-1e308", PLANT + " --duration 1e308", "--duration"),
    row("plant-params-substeps", [*PLANT.split(), "--params", '{"substeps": 1000000000000}'],
        "substeps must be an integer 1..1000"),
    row("plant-params-nan", [*PLANT.split(), "--params", '{"substeps": NaN}'], "NaN"),
    row("plant-params-native-int", [*PLANT.split(), "--params", '{"native": 1}'],
        "native must be true or false, got 1"),
    row("plant-params-deep", [*PLANT.split(), "--params", "[" * 30000 + "]" * 30000],
        "--params"),
    row("mcu-rate-1e308", MCU + " --rate 1e308", "--rate"),
    row("mcu-plant-timeout", MCU + " --plant-timeout 1e308", "--plant-timeout"),
    row("mcu-cpu", MCU + " --cpu 99999", "--cpu"),
    row("mcu-spin-margin", MCU + " --spin-margin-us 99999999999", "--spin-margin-us"),
    row("mcu-node", MCU.replace("--node 1", "--node 99"), "--node must be 1..15"),
    row("mcu-unknown-firmware", MCU.replace("motor_module", "nosuchfw"), "--firmware",
        "nosuchfw"),
    row("mcu-options", [*MCU.split(), "--options", '{"warp": 9}'], "warp"),
    row("bus-port", "bus --port 99999", "--port"),
    row("bus-port-busy", "bus --host 127.0.0.1 --port {busy_tcp}", "port {busy_tcp}",
        "already in use"),
    row("bus-channel-escape", "bus --kind hilbus --channel ../../etc", "--channel"),
    row("bench-floor-rate", "bench floor --rate 1e308", "rate"),
    row("bench-floor-seconds", "bench floor --rate 100 --floor-seconds 1e308",
        "--floor-seconds"),
    row("bench-jitter-duration", "bench jitter --duration 1e308 --floor none", "duration"),
    row("bench-bus-unknown", "bench bus --bus nosuch:x", "unknown bus scheme"),
    row("controller-steps", ["controller", "report", "--tf", "1;1 -0.5", "--steps",
                             "1000000000"], "--steps"),
    row("controller-yaml-binary", "controller report --yaml {sc}/binary.yaml", "not UTF-8"),
    row("controller-yaml-deep", "controller report --yaml {sc}/deep.yaml", "nested"),
    row("controller-yaml-dir", "controller report --yaml {sc}", "directory"),
    row("run-out-empty", ["run", "os4_motor_step", "-q", "--out", ""], "--out", "empty path"),
    row("run-scenario-empty", ["run", "", "-q", "--out", "{out}"], "empty name"),
    row("run-mesh-dotdot", RUN + " --bus hilmesh:..", "channel", "'..'"),
    row("mcu-mesh-escape", MCU.replace("hilmesh:cli_mcu", "hilmesh:../../etc"), "channel"),
    row("run-pin", RUN + " --pin 99999", "pin"),
    row("env-mode", RUN, "mode (environment)", env={"HIL_MODE": "warp"}),
    row("env-pin", RUN, "pin (environment)", env={"HIL_PIN": "banana"}),
    row("bench-mavlink-port", "bench mavlink --mavlink udpin:127.0.0.1:99999",
        "cannot open MAVLink"),
    # --- usage
    row("unknown-command", "frobnicate", "invalid choice"),
    row("unknown-option", "run os4_motor_step --frobnicate", "unrecognized arguments"),
]


def _port(kind: int) -> int:
    """A port in 48000-48999 no one uses (this suite's range)."""
    for port in range(48000 + os.getpid() % 500, 49000):
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port in 48000-48999")


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """The scenario files, a plain file, and ports held busy (UDP and TCP) for the module."""
    tmp = tmp_path_factory.mktemp("bad_input")
    sc = tmp / "sc"
    sc.mkdir()
    for name, text in SCENARIOS.items():
        p = sc / name
        if isinstance(text, bytes):
            p.write_bytes(text)
        else:
            p.write_text(text)
    (tmp / "plain.txt").write_text("not a key, not a directory\n")
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", _port(socket.SOCK_DGRAM)))
    tcp = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    tcp.bind(("127.0.0.1", _port(socket.SOCK_STREAM)))
    tcp.listen()
    try:
        yield {"tmp": str(tmp), "sc": str(sc), "file": str(tmp / "plain.txt"),
               "busy_udp": str(udp.getsockname()[1]), "busy_tcp": str(tcp.getsockname()[1]),
               "free": str(_port(socket.SOCK_DGRAM))}
    finally:
        udp.close()
        tcp.close()


def _tree(root: Path) -> dict[str, tuple[int, float]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime)
            for p in root.rglob("*")}


def _fill(text: str, values: dict[str, str]) -> str:
    for key, value in values.items():
        text = text.replace("{" + key + "}", value)
    return text


def hil_cmd() -> list[str]:
    return [sys.executable, "-m", "hil.cli"]


@pytest.mark.parametrize("r", ROWS, ids=[r.id for r in ROWS])
def test_bad_input_is_one_line_exit_2_and_leaves_nothing(
    r: Row, world: dict[str, str], tmp_path: Path
) -> None:
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    out = tmp_path / "out" / "run"
    fill = {**world, "out": str(out)}
    args = [_fill(a, fill) for a in r.args]
    env = {**os.environ, **{k: _fill(v, fill) for k, v in r.env}}
    for key in ("HIL_BUS", "HIL_MAVLINK", "HIL_MODE", "HIL_PIN"):
        if key not in dict(r.env):
            env.pop(key, None)
    shared_before = _tree(Path(world["tmp"]))
    t0 = time.monotonic()
    p = subprocess.run([*hil_cmd(), *args], capture_output=True, text=True, env=env, cwd=cwd,
                       timeout=BOUND_S * 3)
    elapsed = time.monotonic() - t0
    lines = p.stderr.splitlines()
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert len(lines) == 1, p.stderr[-2000:]
    assert "Traceback" not in p.stderr and lines[0].startswith(("hil", "error:")), lines[0]
    for word in r.says:
        assert _fill(word, fill) in lines[0], (word, lines[0])
    assert elapsed < BOUND_S, f"{elapsed:.1f} s"
    # nothing left behind: no run directory, nothing in the working directory or beside it
    assert not (tmp_path / "out").exists()
    assert list(cwd.iterdir()) == []
    assert sorted(x.name for x in tmp_path.iterdir()) == ["cwd"]
    assert _tree(Path(world["tmp"])) == shared_before
