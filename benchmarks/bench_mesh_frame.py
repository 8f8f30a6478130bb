"""hilmesh per-frame CPU cost in one process: send, receive, send + receive (µs per frame).

A channel with the members of a one-node lockstep run — plant, node, gateway, CAN logger and
the orchestrator's control bus, with the filters they publish (the plant: three actuator
frame bases and SIM_CONTROL; the node: its node ID and broadcasts; the control bus: one ID) —
on real FIFOs. Measured, each ``--frames`` times, the median of ``--runs``:

``send_us``
    the plant sends a sensor frame (written to node, gateway and logger; nobody reads);
``recv_us``
    the node receives one of the frames already waiting;
``send_recv_us``
    the plant sends, the node receives it (a lockstep hop without the wake-up).

``--baseline DIR`` runs the same measurement with another tree's :mod:`hil.bus.mesh` (this
script in a child process with ``PYTHONPATH=DIR``), alternating with this tree's, and
reports both. One JSON document on stdout::

    python benchmarks/bench_mesh_frame.py [--runs 5] [--frames 5000] [--baseline DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def _measure(frames: int) -> dict[str, float]:
    import can

    from hil.bus.mesh import MeshBus

    with tempfile.TemporaryDirectory(prefix="mA_bench_mesh_") as tmp:
        ch = f"mA_frame_{secrets.token_hex(3)}"
        plant, node, gw, logger, ctl = (MeshBus(ch, runtime_dir=tmp) for _ in range(5))
        try:
            actuators: list[can.typechecking.CanFilter] = [
                {"can_id": b, "can_mask": 0x7F0, "extended": False} for b in (0x100, 0x120, 0x140)]
            plant.set_filters([*actuators,
                               {"can_id": 0x7F0, "can_mask": 0x7FF, "extended": False}])
            node.set_filters([{"can_id": 1, "can_mask": 0xF, "extended": False},
                              {"can_id": 0, "can_mask": 0xF, "extended": False}])
            ctl.set_filters([{"can_id": 0x7E0, "can_mask": 0x7FF, "extended": False}])
            sensor = can.Message(arbitration_id=0x201, data=bytes(8), is_extended_id=False)

            def drain() -> None:
                for b in (node, gw, logger):
                    while b.recv(timeout=0) is not None:
                        pass

            out: dict[str, float] = {}
            drain()
            t0 = time.perf_counter_ns()
            for _ in range(frames):
                plant.send(sensor)
            out["send_us"] = (time.perf_counter_ns() - t0) / frames / 1e3
            for b in (gw, logger):
                while b.recv(timeout=0) is not None:
                    pass
            t0 = time.perf_counter_ns()
            for _ in range(frames):
                node.recv(timeout=0)
            out["recv_us"] = (time.perf_counter_ns() - t0) / frames / 1e3
            drain()
            t0 = time.perf_counter_ns()
            for i in range(frames):
                plant.send(sensor)
                node.recv(timeout=1.0)
                if i % 1000 == 999:  # the others' FIFOs must not fill (1 MiB)
                    for b in (gw, logger):
                        while b.recv(timeout=0) is not None:
                            pass
            out["send_recv_us"] = (time.perf_counter_ns() - t0) / frames / 1e3
            return out
        finally:
            for b in (plant, node, gw, logger, ctl):
                b.shutdown()


def _child(tree: Path, frames: int) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    res = subprocess.run([sys.executable, __file__, "--child", "--frames", str(frames)],
                         cwd=tree, env=env, capture_output=True, text=True, check=True,
                         timeout=600)
    doc: dict[str, float] = json.loads(res.stdout)
    return doc


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--frames", type=int, default=5000)
    p.add_argument("--baseline", type=Path, help="also measure this tree's hil.bus.mesh")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.runs < 1 or a.frames < 1:
        p.error("--runs and --frames must be >= 1")
    if a.child:
        print(json.dumps(_measure(a.frames)))
        return 0
    if a.baseline is not None and not (a.baseline / "hil" / "bus" / "mesh.py").is_file():
        p.error(f"--baseline {a.baseline}: no hil/bus/mesh.py there")
    here = Path(__file__).resolve().parent.parent
    trees = {"this": here} | ({"baseline": a.baseline.resolve()} if a.baseline else {})
    runs: dict[str, list[dict[str, float]]] = {k: [] for k in trees}
    load_before = os.getloadavg()
    for i in range(a.runs):
        print(f"bench_mesh_frame: run {i + 1}/{a.runs}", file=sys.stderr)
        for name in reversed(list(trees)):  # the baseline first, as the other benches
            runs[name].append(_child(trees[name], a.frames))
    doc: dict[str, Any] = {
        "benchmark": "bench_mesh_frame", "date_utc": time.strftime("%Y-%m-%d %H:%M",
                                                                  time.gmtime()),
        "frames": a.frames, "runs": a.runs, "cpus": os.cpu_count(),
        "load_avg_before": load_before, "load_avg_after": os.getloadavg(),
        "trees": {k: str(v) for k, v in trees.items()},
        "median": {name: {key: round(statistics.median(r[key] for r in rs), 2)
                          for key in rs[0]} for name, rs in runs.items()},
        "all": runs,
    }
    print(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
