"""Bus transports compared: round trip p50/p99 (µs) and throughput to loss (frames/s).

Runs ``hil bench bus`` against ``virtual`` (in-process), ``remote`` (python-can-remote relay),
``hilbus`` (hilgate's hub) and ``hilmesh`` (hilgate's hub-less bus), each ``--runs`` times, and
prints one JSON document with the median of the runs per transport (and every run's figures)::

    python benchmarks/bench_bus.py [--runs 5] [--count 3000] [--transports virtual,hilbus,hilmesh]
"""

from __future__ import annotations

import argparse
import json
import secrets
import statistics
import sys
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
    args = p.parse_args()
    out: dict[str, Any] = {"runs": args.runs, "count": args.count, "transports": {}}
    for kind in [k.strip() for k in args.transports.split(",") if k.strip()]:
        runs = []
        for i in range(args.runs):
            print(f"bench_bus: {kind} run {i + 1}/{args.runs}", file=sys.stderr)
            runs.append(_one(kind, args.count, args.step_seconds))
        keys = runs[0].keys()
        out["transports"][kind] = {
            "median": {k: _median(runs, k) for k in keys},
            "runs": runs,
        }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
