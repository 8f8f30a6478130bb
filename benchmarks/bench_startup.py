"""Start to ready of each process kind alone: every shipped firmware's ``hil mcu``, every plant
model's ``hil plant``, and the ``hil run`` side-jobs child's preload (issue 16: "any node
process: start to ready ≤ 0.5 s").

Each process is started on its own (``python -m hil.cli mcu --firmware NAME --node N --bus
hilmesh:CHANNEL --lockstep``, or ``plant --model NAME ...``) and timed from ``Popen`` to its
first stdout line (the ready line the orchestrator waits for), monotonic clock; its peak RSS
up to then (``VmHWM`` of ``/proc/PID/status``, MB) is read at that line; then it is stopped by
PID (SIGTERM). With ``--baseline DIR`` the same process of a baseline source tree
runs alternately in each repeat. Medians of ``--repeat`` runs; the JSON has the CPU model,
the load average before and after, and whether ``PYTHONDONTWRITEBYTECODE`` was set (then every
start compiles the project's modules from source).

Usage::

    python benchmarks/bench_startup.py [--repeat 5] [--baseline DIR] [--out startup.json]
        [--channel-prefix NAME]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import select
import subprocess
import sys
import time
from pathlib import Path
from statistics import median
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hil.bench.report import cpu_model, emit_json, source_trees  # noqa: E402
from hil.lifeline import stop_process  # noqa: E402

#: firmware -> (node id, --options JSON or None): what a lone process needs to build
FIRMWARE_ARGS: dict[str, tuple[int, str | None]] = {
    "pq_fc": (3, json.dumps({"esc_nodes": [1, 2]})),
}


def peak_rss_mb(pid: int) -> float | None:
    """Peak resident set size of process ``pid`` so far (``VmHWM``), MB; None if unreadable."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


def time_to_ready(tree: Path, args: list[str], timeout_s: float = 60.0
                  ) -> tuple[float | None, float | None]:
    """Seconds from start to the first stdout line of ``python -m hil.cli ARGS`` in ``tree``
    (None: it exited or said nothing in time) and the peak RSS (MB) at that line."""
    env = {**os.environ, "PYTHONPATH": str(tree), "PYTHONUNBUFFERED": "1"}
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", *args], cwd=tree, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            stdin=subprocess.DEVNULL)
    try:
        assert proc.stdout is not None
        # a child that hangs silently must not hang the benchmark: wait at most timeout_s
        ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
        line = proc.stdout.readline() if ready else b""
        took = time.monotonic() - t0
        rss = peak_rss_mb(proc.pid) if line else None
        return (took if line else None), rss
    finally:
        stop_process(proc, 10.0)


def sidejobs_preload(tree: Path) -> float:
    """Seconds for the side-jobs child to take its first job (it preloads matplotlib and
    cantools then) and answer it: what it spends while the timeline runs."""
    code = ("import time, sys; from hil.rig.sidejobs import SideJobs; "
            "from hil.rig.scenario import load_scenario; from hil.rig.orchestrator import "
            "write_rig_dbc; import tempfile, pathlib; sc = load_scenario('os4_motor_step'); "
            "j = SideJobs.start(); t0 = time.monotonic(); "
            "j.call(write_rig_dbc, sc, pathlib.Path(tempfile.mkdtemp()) / 'rig.dbc'); "
            "j.finish(); print(time.monotonic() - t0)")
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, "-c", code], cwd=tree, env=env, check=True,
                         capture_output=True, text=True, timeout=120)
    return float(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=5, help="runs per process kind and tree")
    ap.add_argument("--baseline", type=Path, help="a baseline source tree (with hil/cli.py)")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    ap.add_argument("--channel-prefix", default="bst",
                    help="start of the hilmesh channel names (default bst)")
    a = ap.parse_args(argv)
    trees = source_trees(ap, ROOT, repeat=a.repeat, baseline=a.baseline)
    from firmware_sim.runner import known_firmwares
    from hil.plants.base import known_plants

    kinds: dict[str, list[str]] = {}
    for fw in sorted(known_firmwares()):
        node, opts = FIRMWARE_ARGS.get(fw, (1, None))
        kinds[f"mcu {fw}"] = ["mcu", "--firmware", fw, "--node", str(node), "--bus",
                              f"hilmesh:{a.channel_prefix}_{fw}", "--lockstep",
                              *(["--options", opts] if opts else [])]
    for model in sorted(known_plants()):
        kinds[f"plant {model}"] = ["plant", "--model", model, "--params", "{}", "--bus",
                                   f"hilmesh:{a.channel_prefix}_p_{model}", "--lockstep"]
    doc: dict[str, Any] = {
        "benchmark": "bench_startup",
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        "cpu_model": cpu_model(), "cpus": os.cpu_count(), "python": platform.python_version(),
        "loadavg_before": os.getloadavg(),
        "pythondontwritebytecode": bool(os.environ.get("PYTHONDONTWRITEBYTECODE")),
        "repeat": a.repeat, "trees": {k: str(v) for k, v in trees.items()},
        "start_to_ready_s": {},
    }
    samples: dict[str, dict[str, list[float]]] = {k: {t: [] for t in trees} for k in kinds}
    rss: dict[str, dict[str, list[float]]] = {k: {t: [] for t in trees} for k in kinds}
    failed: dict[str, dict[str, int]] = {k: {t: 0 for t in trees} for k in kinds}
    side: dict[str, list[float]] = {t: [] for t in trees}
    for _ in range(a.repeat):
        for kind, args in kinds.items():
            for label, tree in trees.items():
                took, mb = time_to_ready(tree, args)
                if took is None:
                    failed[kind][label] += 1
                else:
                    samples[kind][label].append(took)
                if mb is not None:
                    rss[kind][label].append(mb)
        for label, tree in trees.items():
            if (tree / "hil" / "rig" / "sidejobs.py").is_file():
                side[label].append(sidejobs_preload(tree))
    for kind in kinds:
        doc["start_to_ready_s"][kind] = {
            label: {"median": round(median(v), 3) if v else None,
                    "min": round(min(v), 3) if v else None, "failed": failed[kind][label]}
            for label, v in samples[kind].items()}
    doc["peak_rss_at_ready_mb"] = {
        kind: {label: round(median(v), 1) if v else None for label, v in rss[kind].items()}
        for kind in kinds}
    doc["sidejobs_first_job_s"] = {label: round(median(v), 3) if v else None
                                   for label, v in side.items()}
    doc["loadavg_after"] = os.getloadavg()
    emit_json(doc, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
