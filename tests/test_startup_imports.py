"""A node process imports only what it runs: no python-control, no scipy (issue 16).

``import control`` alone took 3.9 s on the CI machine under load and every MCU process paid
it, although the firmware runs integer code. Each check runs in a fresh interpreter.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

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
