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
