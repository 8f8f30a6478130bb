"""Lockstep speed: simulated seconds per wall second, per transport (median of several runs).

Two set-ups, each at 1 kHz with the OS4 motor module:

``full``
    ``python -m hil.cli run SCENARIO --lockstep --bus hub|relay`` — bus server, plant, MCU,
    gateway and the orchestrator (bus logger + ground station): 5 processes. The scenario is
    the shipped ``os4_motor_step`` stretched to ``--sim-seconds`` (default 20 s) so start-up is
    amortized; the figure is ``duration / metrics.json run.wall_s`` (the timeline part only).
``core``
    Bus server, ``hil plant --lockstep`` and ``hil mcu --lockstep`` (3 processes) driven by
    this script with one ``SIM_CONTROL(run until N)``: the plant → bus → MCU → bus → plant
    cycle alone, without logger and gateway.

Usage::

    python benchmarks/bench_lockstep.py [--runs 3] [--sim-seconds 20] [--transports hub,relay]
        [--setups full,core] [--out lockstep.json]

Prints one JSON document (also written with ``--out``). Goal: >= 10x real time.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

from hil.bus.connection import open_bus
from hil.bus.loopback import HubProcess
from hil.bus.relay import RelayProcess
from hil.plant_node import SimCommand, SimState
from hil.protocol.codec import BadFrame, Codec

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ROOT / "hil" / "scenarios" / "os4_motor_step.yaml"


def stretched_scenario(sim_seconds: float, out: Path) -> Path:
    """The shipped motor scenario, ``sim_seconds`` long, steps spread over it, no parameter
    traffic (so the timeline is the lockstep loop and a few commands)."""
    doc = yaml.safe_load(SHIPPED.read_text())
    doc["name"] = "os4_motor_lockstep_bench"
    doc["duration_s"] = sim_seconds
    third = sim_seconds / 3
    doc["timeline"] = [
        {"t": 0.0, "arm": True},
        {"t": 0.1, "motor_test": {"node": 1, "percent": 50}},
        {"t": round(0.1 + third, 3), "motor_test": {"node": 1, "percent": 80}},
        {"t": round(0.1 + 2 * third, 3), "motor_test": {"node": 1, "percent": 30}},
    ]
    doc["checks"] = {k: v for k, v in doc["checks"].items() if k != "param_readback"}
    path = out / "os4_motor_lockstep_bench.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def run_full(scenario: Path, transport: str, out: Path) -> dict[str, Any]:
    """One ``hil run --lockstep``; its wall time and speed-up."""
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "hil.cli", "run", str(scenario), "--lockstep", "--bus",
         transport, "--out", str(out), "-q"],
        capture_output=True, text=True, timeout=600, cwd=ROOT)
    total = time.monotonic() - t0
    metrics = json.loads((out / "metrics.json").read_text())
    wall = float(metrics["run"]["wall_s"])
    sim = float(yaml.safe_load(scenario.read_text())["duration_s"])
    return {"wall_s": wall, "sim_s": sim, "speedup": sim / wall, "process_wall_s": total,
            "exit": proc.returncode, "passed": bool(metrics.get("pass")),
            "load_avg_1min": os.getloadavg()[0]}


def cpu_ticks(pid: int) -> tuple[int, int]:
    """(user, system) CPU time of a process, clock ticks (``/proc/PID/stat``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]), int(fields[12])


def run_core(transport: str, sim_seconds: float, tmp: Path) -> dict[str, Any]:
    """Hub/relay + plant + MCU, driven to ``sim_seconds`` with one SIM_CONTROL; also the CPU
    time each process spent per step (user and kernel, µs)."""
    server: HubProcess | RelayProcess = (HubProcess() if transport == "hub"
                                         else RelayProcess()).start()
    procs: list[subprocess.Popen[bytes]] = []
    ctl = None
    try:
        conn = server.conn
        node_conn = conn
        base = [sys.executable, "-m", "hil.cli"]
        procs.append(subprocess.Popen(
            [*base, "mcu", "--firmware", "motor_module", "--node", "1", "--bus", node_conn,
             "--lockstep", "--store", str(tmp / "eeprom.json")],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT))
        procs.append(subprocess.Popen(
            [*base, "plant", "--model", "os4_motor", "--params", '{"node": 1, "substeps": 4}',
             "--bus", node_conn, "--lockstep"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT))
        codec = Codec()
        ctl = open_bus(conn)
        ctl.set_filters([{"can_id": codec.frame_id("SIM_STATUS", 0), "can_mask": 0x7FF,
                          "extended": False}])
        steps = round(sim_seconds * 1000)

        def wait_status(pred: Any, timeout_s: float) -> None:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                msg = ctl.recv(timeout=0.2)
                if msg is None:
                    continue
                f = codec.decode(msg)
                if not isinstance(f, BadFrame) and f.name == "SIM_STATUS" and pred(f):
                    return
            raise TimeoutError("plant did not report the expected SIM_STATUS")

        wait_status(lambda f: f["state"] == SimState.PAUSED, 30.0)  # plant up
        time.sleep(1.0)  # the MCU opens its bus
        # warm-up: 100 steps (first frames, imports), then the timed run
        ctl.send(codec.encode("SIM_CONTROL", 0, command=SimCommand.RUN_UNTIL, step=100))
        wait_status(lambda f: f["step"] >= 100 and f["state"] != SimState.RUNNING, 30.0)
        pids = {"bus": server.pid, "mcu": procs[0].pid, "plant": procs[1].pid}
        before = {k: cpu_ticks(v) for k, v in pids.items() if v is not None}
        t0 = time.monotonic()
        ctl.send(codec.encode("SIM_CONTROL", 0, command=SimCommand.RUN_UNTIL, step=100 + steps))
        wait_status(lambda f: f["step"] >= 100 + steps and f["state"] != SimState.RUNNING,
                    sim_seconds * 20 + 30)
        wall = time.monotonic() - t0
        hz = os.sysconf("SC_CLK_TCK")
        cpu: dict[str, dict[str, float]] = {}
        for k, (u0, s0) in before.items():
            pid = pids[k]
            assert pid is not None
            u1, s1 = cpu_ticks(pid)
            cpu[k] = {"user_us_per_step": (u1 - u0) / hz / steps * 1e6,
                      "sys_us_per_step": (s1 - s0) / hz / steps * 1e6}
        return {"wall_s": wall, "sim_s": sim_seconds, "speedup": sim_seconds / wall,
                "us_per_step": wall / steps * 1e6, "cpu_per_step": cpu,
                "load_avg_1min": os.getloadavg()[0]}
    finally:
        if ctl is not None:
            ctl.shutdown()
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        server.close()


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print (and optionally write) the JSON document."""
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--sim-seconds", type=float, default=20.0)
    p.add_argument("--transports", default="hub,relay")
    p.add_argument("--setups", default="full,core")
    p.add_argument("--out", type=Path)
    a = p.parse_args(argv)
    doc: dict[str, Any] = {"rate_hz": 1000, "sim_seconds": a.sim_seconds, "runs": a.runs,
                           "goal_speedup": 10.0, "results": {}}
    with tempfile.TemporaryDirectory(prefix="hil-lockbench-") as tmpdir:
        tmp = Path(tmpdir)
        scenario = stretched_scenario(a.sim_seconds, tmp)
        for setup in a.setups.split(","):
            for transport in a.transports.split(","):
                runs = []
                for i in range(a.runs):
                    d = tmp / f"{setup}-{transport}-{i}"
                    d.mkdir()
                    r = (run_full(scenario, transport, d) if setup == "full"
                         else run_core(transport, a.sim_seconds, d))
                    runs.append(r)
                    print(f"{setup} {transport} run {i}: {r['speedup']:.2f}x real time "
                          f"({r['wall_s']:.2f} s wall)", file=sys.stderr, flush=True)
                doc["results"][f"{setup}/{transport}"] = {
                    "median_speedup": statistics.median(r["speedup"] for r in runs),
                    "median_wall_s": statistics.median(r["wall_s"] for r in runs),
                    "median_us_per_step": statistics.median(r["wall_s"] for r in runs)
                    / (a.sim_seconds * 1000) * 1e6,
                    "runs": runs,
                }
    text = json.dumps(doc, indent=2)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
