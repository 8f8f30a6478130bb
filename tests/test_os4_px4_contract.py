"""PX4's HIL contract as separate processes, in lockstep (issue 21).

Real processes on one hilmesh channel and loopback UDP: ``python -m rigs.os4.mavsim`` (the
PX4-style simulator: HIL_SENSOR + RAW_RPM out, HIL_ACTUATOR_CONTROLS in), ``hil gateway
--lockstep`` (the OS4 extension turns each HIL_SENSOR into IMU frames on CAN and answers it
once) and six ``hil mcu --lockstep`` nodes (four motor modules, the IMU node, the attitude
node). The test is the ground station: it waits for the gateway to be ready and arms.

What is checked, each from a witness other than the one that produces it:

* the simulator (``--stats``, ``--record``): every step got its answer (same time_usec), no
  stray or late answer, the round trips;
* the gateway's tlog (every packet it received and sent, in order): HIL_SENSOR(t₀),
  HIL_ACTUATOR_CONTROLS(t₀), HIL_SENSOR(t₁), ... strictly alternating — the simulator never
  sent step k+1 before the gateway had answered step k (lockstep), one answer per sensor
  message, every answer flagged LOCKSTEP and HIL_ENABLED | SAFETY_ARMED;
* the gateway's ``--stats`` (written at SIGTERM): hil_sent = N, no timeouts, refusals, drops,
  every node still ARMED (no node failsafe);
* the physics (the simulator's true angles): the firmware behind the contract (the paper's
  simulation PD, ``N6_CTRL`` = 0) brings the bench back from 0.4 rad, |angle| falling on every
  axis throughout;
* determinism: the same plant and firmware in one process (the bench of
  ``tests/test_os4_hil_contract.py``) give the same duties and angles at every step.

Channel ``px4_*``, UDP ports 46000–46999, outputs under ``/tmp/px4_runs/``.
"""

from __future__ import annotations

import csv
import itertools
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from gw_procs import env, free_port_in_range, hil_cmd

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mav
from test_os4_hil_contract import _Bench

from firmware_sim.node import NodeState
from hil.bus.mesh import MeshChannel
from hil.rig.gcs import GroundStation
from rigs.os4.mavsim import MavSim

RUNS = Path("/tmp/px4_runs")
STEPS = 800  # 0.5 s held (rotor spin-up, IMU calibration: 200 samples at 500 Hz) + 0.3 s free
ANGLE0 = 0.4  # rad, all three axes
WALL_BOUND_S = 25.0  # the simulator's 800 steps: 6-10 s measured on 2 loaded cores
NODES = [(1, "motor_module"), (2, "motor_module"), (3, "motor_module"), (4, "motor_module"),
         (5, "os4_imu"), (6, "os4_attitude")]


def _stop(procs: list[subprocess.Popen[bytes]]) -> list[int | None]:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    codes: list[int | None] = []
    for p in procs:
        try:
            codes.append(p.wait(10))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
            codes.append(None)
    return codes


def _tlog(path: Path) -> Iterator[Any]:
    """The messages of a .tlog, in order (8-byte timestamp + raw packet each)."""
    parser = mav.MAVLink(None)
    parser.robust_parsing = True
    data = path.read_bytes()
    i = 0
    while i + 8 < len(data):
        magic = data[i + 8]
        assert magic == 0xFD, f"not a MAVLink 2 packet at {i}"
        length = data[i + 9]
        incompat = data[i + 10]
        size = 10 + length + 2 + (13 if incompat & 1 else 0)  # header, payload, CRC, sig
        yield from parser.parse_buffer(data[i + 8:i + 8 + size]) or []
        i += 8 + size


class _Rig:
    """The gateway and MCU processes on a fresh channel; the test as ground station."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.port = free_port_in_range(46000, 46999)
        self.channel = MeshChannel(f"px4_{uuid.uuid4().hex[:8]}")
        self.bus = self.channel.conn
        self.procs: list[subprocess.Popen[bytes]] = []
        self.gateway: subprocess.Popen[bytes] | None = None
        self.logs: list[Any] = []

    def _start(self, name: str, args: list[str]) -> subprocess.Popen[bytes]:
        log = open(self.out / f"{name}.log", "wb")  # noqa: SIM115 - closed in close()
        self.logs.append(log)
        p = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env(),
                             cwd=self.out)
        self.procs.append(p)
        return p

    def start(self) -> None:
        self.channel.start()
        for nid, fw in NODES:
            # armed before the simulator starts: the plant-lost watchdog must ride that out
            self._start(f"mcu{nid}", hil_cmd("mcu", "--firmware", fw, "--node", str(nid),
                                             "--bus", self.bus, "--lockstep",
                                             "--plant-timeout", "60"))
        self.gateway = self._start("gateway", hil_cmd(
            "gateway", "--bus", self.bus, "--mavlink", f"udpin:127.0.0.1:{self.port}",
            "--lockstep", "--expect-nodes", str(len(NODES)), "--tlog",
            str(self.out / "gateway.tlog"), "--stats", str(self.out / "gateway_stats.json")))
        gcs = GroundStation(f"udpout:127.0.0.1:{self.port}")
        try:
            gcs.wait_ready(timeout_s=40.0)  # every node found, parameters loaded
            # the paper's simulation PD (os4_recovery_pd): overdamped, so |angle| falls
            assert gcs.set_param("N6_CTRL", 0) == 0
            assert gcs.arm() == mav.MAV_RESULT_ACCEPTED
        finally:
            gcs.close()

    def close(self) -> list[int | None]:
        # the gateway first: its statistics are the nodes' states during the contract. A node
        # stopped first says so (its clean stop's NODE_STATUS is state FAULT, no fault bit),
        # and a gateway still running took that into its statistics (CI, 2026-12-18)
        gw = [p for p in self.procs if p is self.gateway]
        codes = _stop(gw) + _stop([p for p in self.procs if p is not self.gateway])
        for log in self.logs:
            log.close()
        self.channel.close()
        return codes


@pytest.mark.timeout(240)
def test_px4_hil_contract_as_processes_in_lockstep() -> None:
    out = RUNS / f"contract-{uuid.uuid4().hex[:8]}"
    out.mkdir(parents=True)
    rig = _Rig(out)
    try:
        t_start = time.monotonic()
        rig.start()
        print(f"rig up in {time.monotonic() - t_start:.1f} s")
        plant = {"initial_angles": [ANGLE0] * 3, "hold_s": 0.5, "seed": 1}
        t0 = time.monotonic()
        sim = subprocess.run(
            [sys.executable, "-m", "rigs.os4.mavsim", "--mavlink",
             f"udpout:127.0.0.1:{rig.port}", "--steps", str(STEPS), "--timeout", "5",
             "--plant", json.dumps(plant), "--record", str(out / "mavsim.csv"),
             "--stats", str(out / "mavsim.json")],
            env=env(), cwd=out, capture_output=True, text=True, timeout=WALL_BOUND_S + 10)
        wall = time.monotonic() - t0
    finally:
        codes = rig.close()
    assert sim.returncode == 0, sim.stdout + sim.stderr
    assert codes == [0] * len(codes), codes  # every process stopped cleanly on SIGTERM

    # --- the simulator's view --------------------------------------------------------------
    st = json.loads((out / "mavsim.json").read_text())
    assert st["steps"] == STEPS == st["actuator_msgs"]
    assert st["strays"] == 0  # no duplicate, no answer to a step not asked (nor late ones)
    assert st["wall_s"] < WALL_BOUND_S and wall < WALL_BOUND_S + 20, (st["wall_s"], wall)
    with open(out / "mavsim.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["time_usec"]) for r in rows] == [1_000_000 + 1000 * k for k in range(STEPS)]

    # --- the gateway's view: its tlog, every packet in and out, in order ------------------
    seq = [m for m in _tlog(out / "gateway.tlog")
           if m.get_type() in ("HIL_SENSOR", "HIL_ACTUATOR_CONTROLS")]
    kinds = [m.get_type() for m in seq]
    assert kinds == ["HIL_SENSOR", "HIL_ACTUATOR_CONTROLS"] * STEPS  # strict alternation
    sensors, answers = seq[0::2], seq[1::2]
    assert [a.time_usec for a in answers] == [s.time_usec for s in sensors] \
        == [1_000_000 + 1000 * k for k in range(STEPS)]
    assert all(a.flags & mav.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP for a in answers)
    armed = mav.MAV_MODE_FLAG_HIL_ENABLED | mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert all(a.mode & armed == armed for a in answers)
    # the duties the simulator applied are the ones the gateway sent
    for r, a in zip(rows, answers, strict=True):
        assert [int(r[f"duty{i}"]) for i in range(4)] == \
            [round(min(1.0, max(0.0, c)) * 1023) for c in a.controls[:4]]

    gw = json.loads((out / "gateway_stats.json").read_text())
    hil = gw["extensions"]["os4"]
    assert hil["hil_sent"] == STEPS
    assert hil["hil_timeouts"] == hil["hil_refused"] == hil["hil_dropped"] == 0
    assert {n: s["state"] for n, s in gw["nodes"].items()} == \
        {str(n): int(NodeState.ARMED) for n, _ in NODES}

    # --- the physics: the firmware behind the contract recovers the attitude ---------------
    ang = [[float(r[k]) for k in ("roll", "pitch", "yaw")] for r in rows]
    release = 500  # hold_s / 1 ms
    assert all(abs(x - ANGLE0) < 1e-9 for x in ang[release - 1])  # held until the release
    for axis, frac in enumerate((0.65, 0.65, 0.8)):  # PD from 0.4 rad, 0.3 s after release
        marks = [abs(ang[k][axis]) for k in range(release - 1, STEPS, 50)]
        assert all(b < a for a, b in itertools.pairwise(marks)), (axis, marks)  # falls throughout
        assert marks[-1] < frac * ANGLE0, (axis, marks[-1])

    # --- the same run in one process (tests/test_os4_hil_contract.py's bench) --------------
    # lockstep is deterministic: the processes must give the in-process run, step for step
    twin = _Bench(lockstep=True)
    twin.sim = MavSim(plant)
    node = twin.rig.nodes[6]
    idx = node.params.index("CTRL")
    node.params.write(idx, 0)
    node.on_param_changed(node.params.table[idx])
    for k in range(STEPS):
        twin.step()
        assert [int(r) for r in twin.sim.plant.duty] == \
            [int(rows[k][f"duty{i}"]) for i in range(4)], k
        assert max(abs(x - y) for x, y in zip(twin.sim.angles(), ang[k], strict=True)) < 1e-6, k
