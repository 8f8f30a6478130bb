"""A node process imports only what it runs: no python-control, no scipy, no numpy (issue 16).

``import control`` alone took 3.9 s on the CI machine under load and every MCU process paid
it, although the firmware runs integer code. Each check runs in a fresh interpreter; every
shipped firmware is also started as the real ``hil mcu`` process and its import log read up to
its ready line.
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
from pathlib import Path

import pytest

from hil.lifeline import stop_process

HEAVY = ("control", "scipy", "matplotlib", "sympy", "slycot", "dask", "distributed", "pyarrow")

PROBE = """
import json, sys
{imports}
print(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}} & set({heavy!r}))))
"""

CASES = {
    "cli parser (every child process builds it)":
        "from hil.cli import build_parser\nbuild_parser()",
    "MCU runtime": "import firmware_sim.runner, firmware_sim.node, firmware_sim.eeprom",
    "motor module firmware": "import rigs.os4.motor_module",
    "OS4 IMU and attitude firmware": "import rigs.os4.imu_node, rigs.os4.attitude_node",
    "plant runner and OS4 plants": "import hil.plants.runner, rigs.os4.plant, rigs.os4.motor",
    "fixed-point package and its Q formats":
        "import controllers.fixedpoint as f\nf.QFormat(16, 15)\nf.discretize",
}


@pytest.mark.parametrize("what", sorted(CASES))
def test_no_design_time_library_at_start(what: str) -> None:
    code = PROBE.format(imports=CASES[what], heavy=HEAVY)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == [], what


def test_the_probe_can_fail() -> None:
    code = PROBE.format(imports="import controllers.fixedpoint as f\nf.sos", heavy=HEAVY)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120)
    assert "control" in json.loads(out.stdout.strip().splitlines()[-1])


#: firmware whose node process runs on Python ints alone: not even numpy (about 0.1 s of each
#: start on the 2-vCPU machine, 2026-12-17)
NO_NUMPY = {
    "motor module": "import rigs.os4.motor_module",
    "OS4 IMU and attitude": "import rigs.os4.imu_node, rigs.os4.attitude_node",
    "fixed-point package": "import controllers.fixedpoint, controllers.fixedpoint.protocols",
}


@pytest.mark.parametrize("what", sorted(NO_NUMPY))
def test_integer_firmware_does_not_load_numpy(what: str) -> None:
    code = PROBE.format(imports=NO_NUMPY[what], heavy=("numpy",))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == [], what


# --- every shipped firmware, started as the real ``hil mcu`` process (issue 16) -------------

#: libraries a node process must not load before its ready line: numpy included (0.1-0.2 s of
#: each start on the 2-vCPU machine, 2026-12-17), and every design-time library
NODE_HEAVY = frozenset({"numpy", "scipy", "control", "matplotlib", "sympy", "slycot"})

#: node ID and --options of a firmware that cannot start alone as node 1 without options
NODE_ARGS: dict[str, tuple[int, dict[str, object]]] = {"pq_fc": (3, {"esc_nodes": [1, 2]})}

#: firmware that starts from the design cache (``controllers.cache``): with the cache off it
#: designs at start, which needs numpy and python-control
CACHED_DESIGN = frozenset({"cmg_controller", "ugv_balance"})


def _shipped_firmwares() -> list[str]:
    from firmware_sim.runner import FIRMWARES

    return sorted(FIRMWARES)


def imported_before_ready(args: list[str], log: Path, env: dict[str, str] | None = None,
                          timeout_s: float = 120.0) -> set[str]:
    """Top-level packages ``python -X importtime ARGS`` imported until its first stdout line
    (its ready line), read from the import-time log (stderr, to ``log``); then it is stopped."""
    with log.open("wb") as err:
        proc = subprocess.Popen([sys.executable, "-X", "importtime", *args], env=env,
                                stdout=subprocess.PIPE, stderr=err, stdin=subprocess.DEVNULL)
        try:
            assert proc.stdout is not None
            ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
            line = proc.stdout.readline() if ready else b""
            assert line, f"{args}: no ready line within {timeout_s} s (stderr in {log})"
        finally:
            stop_process(proc, 20)
    # stderr was written while running: the lines up to the ready line are all there, and a
    # module imported after it (at the stop) can only add names, never hide one
    names = set()
    for row in log.read_text(errors="replace").splitlines():
        if row.startswith("import time:") and "|" in row:
            names.add(row.rsplit("|", 1)[1].strip().split(".")[0])
    return names - {"cumulative"}


@pytest.fixture(scope="module")
def warm_node_env() -> dict[str, str]:
    """The environment of the node processes, once every shipped firmware was built in a
    process of its own (so a cold design cache is filled first, as the first ``hil run`` of a
    rig fills it; a node that had to design at start may import what it likes)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    code = ("import json, sys\nfrom firmware_sim.runner import make_node\n"
            "for fw, node, opts in json.loads(sys.argv[1]):\n"
            "    make_node(fw, node, options=opts)\n")
    todo = [[fw, *NODE_ARGS.get(fw, (1, {}))] for fw in _shipped_firmwares()]
    subprocess.run([sys.executable, "-c", code, json.dumps(todo)], env=env, check=True,
                   capture_output=True, timeout=600)
    return env


@pytest.mark.parametrize("firmware", _shipped_firmwares())
def test_node_process_loads_no_numpy_nor_design_libraries(
        firmware: str, warm_node_env: dict[str, str], tmp_path: Path) -> None:
    """``hil mcu --firmware NAME`` (as ``hil run`` and bench_startup start it) imports no
    numpy, scipy, python-control or matplotlib before it says it is ready."""
    from controllers.cache import cache_dir

    if firmware in CACHED_DESIGN and cache_dir() is None:
        pytest.skip("HILGATE_DESIGN_CACHE=off: this firmware designs at start")
    node, opts = NODE_ARGS.get(firmware, (1, {}))
    args = ["-m", "hil.cli", "mcu", "--firmware", firmware, "--node", str(node), "--lockstep",
            "--bus", f"hilmesh:startup_{firmware}?runtime_dir={tmp_path}",
            *(["--options", json.dumps(opts)] if opts else [])]
    names = imported_before_ready(args, tmp_path / "importtime.log", warm_node_env)
    assert {"firmware_sim", "can"} <= names, "the import log was not read"
    assert sorted(names & NODE_HEAVY) == [], firmware


def test_node_host_of_every_firmware_loads_no_numpy(warm_node_env: dict[str, str],
                                                     tmp_path: Path) -> None:
    """``hil mcu-host`` serving every shipped firmware at once imports none of them either."""
    from controllers.cache import cache_dir

    if cache_dir() is None:
        pytest.skip("HILGATE_DESIGN_CACHE=off: the CMG and UGV firmware design at start")
    args = ["-m", "hil.cli", "mcu-host", "--bus",
            f"hilmesh:startup_host?runtime_dir={tmp_path}"]
    for node, fw in enumerate(_shipped_firmwares(), start=1):
        args += ["--node", f"{fw}:{node}"]
        if fw == "pq_fc":
            args += ["--options", f"{node}={json.dumps({'esc_nodes': [14, 15]})}"]
    names = imported_before_ready(args, tmp_path / "importtime.log", warm_node_env)
    assert {"firmware_sim", "can"} <= names, "the import log was not read"
    assert sorted(names & NODE_HEAVY) == []


def test_the_process_probe_can_fail(tmp_path: Path) -> None:
    names = imported_before_ready(["-c", "import numpy, sys; print('ready', flush=True)"],
                                  tmp_path / "importtime.log")
    assert "numpy" in names


#: the modules a state-space firmware node runs, imported as the runner imports them
STATE_SPACE_NODES = {
    "CMG controller": "import rigs.cmg.firmware, rigs.cmg.params",
    "UGV balance controller and arm": "import rigs.ugv.controller, rigs.ugv.arm, rigs.ugv.params",
    "planar quad ESC and flight controller": "import rigs.planar_quad.esc, "
                                             "rigs.planar_quad.firmware",
    "every shipped rig's gateway extension (the gateway process loads them)":
        "import rigs.cmg.gateway, rigs.ugv.gateway, rigs.planar_quad.gateway, rigs.os4.gateway",
    "integer program executor and its JSON form":
        "import controllers.fixedpoint.intprogram, controllers.fixedpoint.program_io\n"
        "from controllers.fixedpoint import IntProgram, QFormat\n"
        "QFormat(24, 0).quantize(0.5)",
}


@pytest.mark.parametrize("what", sorted(STATE_SPACE_NODES))
def test_state_space_firmware_modules_do_not_load_numpy(what: str) -> None:
    code = PROBE.format(imports=STATE_SPACE_NODES[what], heavy=tuple(sorted(NODE_HEAVY)))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == [], what
