"""Bus transports compared: round trip p50/p99 (µs) and throughput to loss (frames/s).

Runs ``hil bench bus`` against ``virtual`` (in-process), ``remote`` (python-can-remote relay),
``hilbus`` (hilgate's hub) and ``hilmesh`` (hilgate's hub-less bus), each ``--runs`` times, and
prints one JSON document with the median of the runs per transport (and every run's figures)::

    python benchmarks/bench_bus.py [--runs 5] [--count 3000] [--transports virtual,hilbus,hilmesh]
        [--baseline DIR]

``ipc_floor_rtt_p50_us`` is the bare-pipe floor of the same run (a Unix datagram to an echo
process and back, :func:`hil.bench.floor.ipc_rtt_floor`). ``--baseline DIR`` (a checkout of
another commit) runs each transport with that tree too, one run of it right before each run of
this tree (its own ``benchmarks/bench_bus.py`` in a child process with ``PYTHONPATH=DIR``), and
reports both trees' medians (``baseline``).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

from hil.bench.busbench import run_bus
from hil.bus.relay import free_port


def _conn(kind: str) -> tuple[str, bool]:
    tag = secrets.token_hex(3)
    if kind == "virtual":
        return f"virtual:bench-{tag}", False
    if kind == "remote":
        return f"remote:ws://127.0.0.1:{free_port()}/", True
    if kind == "hilbus":
        return f"hilbus:bench-{tag}", True
    if kind == "hilmesh":
        return f"hilmesh:bench-{tag}", True
    raise SystemExit(f"error: unknown transport {kind!r}")


def _one(kind: str, count: int, step_s: float) -> dict[str, Any]:
    conn, start = _conn(kind)
    args = argparse.Namespace(
        bus=conn, start=start, count=count, ping_rate=0.0, max_rate=None,
        step_seconds=step_s, no_throughput=False, floor="none", floor_seconds=0.0,
    )
    doc = run_bus(args).as_dict()
    rtt = doc["summary"]["round_trip"]
    one = doc["summary"]["one_way"]
    return {
        "rtt_p50_us": rtt["p50"], "rtt_p99_us": rtt["p99"],
        "one_way_p50_us": one["p50"], "one_way_p99_us": one["p99"],
        "throughput_to_loss_fps": doc.get("throughput_to_loss_fps"),
        "lost_round_trips": doc.get("lost_round_trips"),
        "silent_loss": sum(s.get("silent_loss", 0) for s in doc.get("throughput_steps", [])),
        "ipc_floor_rtt_p50_us": doc.get("ipc_floor", {}).get("rtt_us", {}).get("p50"),
    }


def _baseline_run(tree: Path, kind: str, count: int, step_s: float) -> dict[str, Any]:
    """One run of ``kind`` with the baseline tree's own bench (a child process)."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run(
        [sys.executable, str(tree / "benchmarks" / "bench_bus.py"), "--runs", "1",
         "--count", str(count), "--step-seconds", str(step_s), "--transports", kind],
        cwd=tree, env=env, capture_output=True, text=True, check=True, timeout=600)
    run: dict[str, Any] = json.loads(out.stdout)["transports"][kind]["runs"][0]
    return run


def _median(runs: list[dict[str, Any]], key: str) -> float | None:
    values = [r[key] for r in runs if r.get(key) is not None]
    return statistics.median(values) if values else None


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--count", type=int, default=3000, help="round trips per run")
    p.add_argument("--step-seconds", type=float, default=0.5)
    p.add_argument("--transports", default="virtual,remote,hilbus,hilmesh")
    p.add_argument("--baseline", type=Path, help="also run each transport with this tree")
    args = p.parse_args()
    if args.baseline is not None and not (args.baseline / "benchmarks" / "bench_bus.py").is_file():
        p.error(f"--baseline {args.baseline}: no benchmarks/bench_bus.py there")
    out: dict[str, Any] = {"runs": args.runs, "count": args.count,
                           "load_avg_before": os.getloadavg(), "transports": {}}
    if args.baseline is not None:
        out["baseline_tree"] = str(args.baseline.resolve())
        out["baseline"] = {}
    for kind in [k.strip() for k in args.transports.split(",") if k.strip()]:
        runs, base = [], []
        for i in range(args.runs):
            print(f"bench_bus: {kind} run {i + 1}/{args.runs}", file=sys.stderr)
            if args.baseline is not None:
                base.append(_baseline_run(args.baseline.resolve(), kind, args.count,
                                          args.step_seconds))
            runs.append(_one(kind, args.count, args.step_seconds))
        keys = runs[0].keys()
        out["transports"][kind] = {
            "median": {k: _median(runs, k) for k in keys},
            "runs": runs,
        }
        if base:
            out["baseline"][kind] = {"median": {k: _median(base, k) for k in keys},
                                     "runs": base}
    out["load_avg_after"] = os.getloadavg()
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
