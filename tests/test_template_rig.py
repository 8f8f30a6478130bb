"""The template rig of docs/architecture.md runs end to end, registered as a third-party rig.

``rigs/template`` is in no core table: it is registered the way a rig shipped as its own
distribution is, by a ``hilgate.rigs`` entry point (here a ``.dist-info`` folder on the
``PYTHONPATH`` of the run, which is what ``pip install`` writes). Then ``hil run template_step``
starts the real processes (plant, MCU node, gateway) on a hilmesh bus in lockstep and the
template analysis checks the result.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


def _register(site: Path) -> dict[str, str]:
    """A dist-info with the template's entry point in ``site``; the environment that sees it."""
    info = site / "hilgate_template_rig-0.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: hilgate-template-rig\n"
                                   "Version: 0.0\n")
    (info / "entry_points.txt").write_text("[hilgate.rigs]\ntemplate = rigs.template\n")
    path = os.pathsep.join([str(site), str(ROOT), os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "PYTHONPATH": path.rstrip(os.pathsep)}


def test_template_rig_runs_end_to_end(tmp_path: Path) -> None:
    env = _register(tmp_path / "site")
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "hil.cli", "run", "template_step", "--lockstep", "--bus", "mesh",
         "--out", str(out)],
        capture_output=True, text=True, timeout=240, env=env, cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["pass"] is True
    assert metrics["samples"] == 500  # 0.5 s at 1 kHz, every step answered
    # KP = 4 on a unit-gain lag: y settles at 4/5 of SP = 1000 counts
    assert 190 <= metrics["final_error_counts"] <= 210
    with (out / "timeseries.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert abs(int(rows[-1]["y"]) - 800) <= 10
    assert (out / "can.log").stat().st_size > 0
    # the gateway loaded the template's extension through the entry point's EXTENSIONS
    from pymavlink import mavutil

    tlog = mavutil.mavlink_connection(str(out / "gateway.tlog"))
    ys = []
    while (m := tlog.recv_match(type="NAMED_VALUE_FLOAT")) is not None:
        if m.name == "TPL_Y":
            ys.append(m.value)
    assert ys, "no NAMED_VALUE_FLOAT TPL_Y in the tlog: the extension was not loaded"
    # every value streamed is one the plant reported (the extension relays, it does not
    # invent); how many samples a lockstep run streams follows its wall time (the extension
    # streams at 10 Hz on the monotonic clock), so a fast run may have streamed only y = 0
    assert all(-32768 <= y <= 32767 for y in ys)
    assert set(ys) <= {float(r["y"]) for r in rows} | {0.0}, (sorted(set(ys))[:10])


def test_template_rig_is_unknown_without_its_entry_point(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "hil.cli", "run", "template_step", "--lockstep"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(
            [str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)},
    )
    assert proc.returncode == 2
    assert "not found" in proc.stderr
