"""Foundation benchmark: the os4_motor_step scenario across real processes.

Prints JSON: lockstep steps/s (simulated steps per wall second of the timeline, plant + MCU +
gateway + orchestrator as processes) per bus, and the MCU's real-time tick lateness
percentiles (ns) from its own pacing statistics. Medians over ``--runs`` runs.

    python benchmarks/bench_foundation.py --runs 5
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any


def run(mode: str, bus: str, out: Path) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "hil.cli", "run", "os4_motor_step", f"--{mode}", "--bus", bus,
           "--out", str(out), "-q"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        raise SystemExit(f"run failed ({r.returncode}): {r.stderr.strip()}")
    m: dict[str, Any] = json.loads((out / "metrics.json").read_text())
    return m


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--buses", default="hub,relay")
    a = ap.parse_args()
    doc: dict[str, Any] = {"scenario": "os4_motor_step", "runs": a.runs, "lockstep": {},
                           "realtime": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for bus in a.buses.split(","):
            rates, walls = [], []
            for i in range(a.runs):
                m = run("lockstep", bus, Path(tmp) / f"l-{bus}-{i}")
                rates.append(m["steps"] / m["run"]["wall_s"])
                walls.append(m["run"]["total_wall_s"])
                print(f"lockstep {bus} {i + 1}/{a.runs}: {rates[-1]:.0f} steps/s",
                      file=sys.stderr)
            doc["lockstep"][bus] = {
                "steps_per_s_median": round(statistics.median(rates)),
                "realtime_factor_median": round(statistics.median(rates) / 1000.0, 2),
                "steps_per_s_all": [round(r) for r in rates],
                "total_wall_s_median": round(statistics.median(walls), 2),
            }
            lat: dict[str, list[float]] = {}
            for i in range(max(1, a.runs // 2)):
                m = run("realtime", bus, Path(tmp) / f"r-{bus}-{i}")
                pacing = m["run"]["mcu_pacing"]["node1"]
                for k, v in pacing["lateness_ns"].items():
                    lat.setdefault(k, []).append(v)
                lat.setdefault("overruns", []).append(pacing["overruns"])
                print(f"realtime {bus} {i + 1}: p99 {pacing['lateness_ns']['p99']} ns",
                      file=sys.stderr)
            doc["realtime"][bus] = {f"{k}_median": statistics.median(v) for k, v in lat.items()}
    print(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
