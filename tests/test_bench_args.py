"""The before/after benchmarks refuse bad arguments in one line with exit 2, before any run
(``hil.bench.report.source_trees``)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCHES = ("bench_scenarios.py", "bench_step.py", "bench_startup.py")


@pytest.mark.parametrize("bench", BENCHES)
@pytest.mark.parametrize(("args", "says"), [
    (["--repeat", "0"], "--repeat must be >= 1"),
    (["--baseline", "/nonexistent/tree"], "--baseline must be a source tree"),
])
def test_bad_arguments_are_one_line_exit_2(bench: str, args: list[str], says: str,
                                           tmp_path: Path) -> None:
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / bench), *args,
                          "--out", str(tmp_path / "x.json")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr[-500:]
    assert says in out.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "x.json").exists()


def test_bench_step_floor_runs_the_template_rig_from_its_entry_point(tmp_path: Path) -> None:
    """``template_floor``: the template rig, registered only through a ``hilgate.rigs`` entry
    point in the workers' path, runs its scenario at 5 s (5,000 steps) in process; the JSON
    has its µs per step and the frames it logged."""
    import json

    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_step.py"),
                          "--repeat", "1", "--scenarios", "template_floor", "--port", "46490",
                          "--split", "--out", str(tmp_path / "x.json")],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-1500:]
    entry = json.loads((tmp_path / "x.json").read_text())["scenarios"]["template_floor"]
    this = entry["this"]
    assert this["runs_ok"] == 1, this["errors"]
    assert this["cpu_us_per_step"] > 0
    assert len(this["frames_sha256"]) == 1
    line = next(ln for ln in out.stderr.splitlines() if ln.startswith("template_floor #0"))
    run = json.loads(line.split(": ", 1)[1])
    assert run["steps"] == 5000 and run["simulated_s"] == 5.0
    assert run["frames"] >= 2 * 5000  # a sensor and an actuator frame each step
    # --split: the sampled run's CPU by part; the template's own code (plant, P law) is some
    # of it, the framework (codec, bus, runner, node runtime, gateway, logger) the rest
    split = entry["split_this"]
    assert split["runs_ok"] == 1, split["errors"]
    assert split["samples"][0] > 100
    parts = split["share_by_part"]
    assert 0 < parts["rig"] < 0.5 and parts["codec"] > 0 and parts["node runtime"] > 0
    assert sum(parts.values()) == pytest.approx(1.0, abs=0.01)
    assert split["rig_us_per_step"] + split["framework_us_per_step"] == pytest.approx(
        this["cpu_us_per_step"], abs=0.2)
    assert split["rate_if_framework_free"] == pytest.approx(
        1000.0 / split["rig_us_per_step"], rel=0.01)
