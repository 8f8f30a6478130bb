"""The planar quadrotor across real processes: a short lockstep run (plant, two ESC nodes, the
flight controller, gateway, ground station) that must equal the in-process fixed-point closed
loop bit for bit and stream the rig's MAVLink; and bad input against the real ``hil mcu``
process, as raw CAN bytes on its hilmesh channel.

Channels ``hilmesh:pq_*``, MAVLink on 127.0.0.1 ports 46200-46289.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from gw_procs import free_port_in_range

from hil.bus.connection import open_bus
from hil.protocol.codec import Codec, Frame
from rigs.planar_quad.control import EST0, Gains
from rigs.planar_quad.firmware import FlightController, as_stored
from rigs.planar_quad.sim import simulate

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]
CODEC = Codec()


def _port() -> int:
    return free_port_in_range(46200, 46289)


def _env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    e.setdefault("HIL_START_TIMEOUT_S", "240")  # the shared machine is slow to start 5 Pythons
    return e


SCENARIO = """
name: pq_integration
description: planar quadrotor, short lockstep run across the switch
mode: lockstep
rate_hz: 100
duration_s: 6.0
plant:
  model: planar_quad
  params: {switch_t: 3.0}
nodes:
  - {id: 1, firmware: pq_esc}
  - {id: 2, firmware: pq_esc}
  - {id: 3, firmware: pq_fc}
timeline:
  - t: 0.0
    param_set: {N3_K_TH: 0.8, N3_TLM_DIV: 5}
  - t: 0.0
    arm: true
checks:
  fixed_float_pre_max_m: 0.005
"""


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("pq")
    sc = d / "pq_integration.yaml"
    sc.write_text(SCENARIO)
    out = d / "run"
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", str(sc), "--lockstep", "--bus",
                        f"hilmesh:pq_it_{uuid.uuid4().hex[:8]}", "--mavlink",
                        f"udpin:127.0.0.1:{_port()}", "--out", str(out), "-q"],
                       capture_output=True, text=True, timeout=600, env=_env())
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return out


def test_bus_run_equals_the_in_process_fixed_point_loop(run_dir: Path) -> None:
    with open(run_dir / "plant.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    hil = np.array([[float(r[k]) for k in ("x", "z", "theta", "T_L", "T_R")] for r in rows])
    assert len(rows) == 600 and rows[-1]["phase"] == "1.0"  # crossed the switch at 3 s
    g, e0 = as_stored(Gains(k_th=0.8), EST0)
    twin = simulate(5.99, 0.01, fixed=True, gains=g, est0=e0, plant_params={"switch_t": 3.0})
    # plant.csv row k is the state at k·dt; the twin's row k the state after step k
    assert np.array_equal(hil[1:, :3], twin.state[:, :3])
    assert np.array_equal(hil[1:, 3:], twin.state[:, 6:8])


def test_metrics_timeseries_and_figure(run_dir: Path) -> None:
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["pass"], m["checks"]
    fvf = m["fixed_vs_float"]
    assert 0 < fvf["max_diff_m"] < 5e-3 and fvf["estimate_format"]["a_in2"] == "Q7.8"
    with open(run_dir / "timeseries.csv", newline="") as f:
        head = next(csv.reader(f))
    for col in ("t", "x", "z", "theta", "x_d", "z_d", "T_L", "T_R", "a_out1", "a_out2",
                "a_in1", "a_in2"):
        assert col in head
    assert (run_dir / "report.png").stat().st_size > 10_000
    with open(run_dir / "timeseries.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    a_in2 = np.array([float(r["a_in2"]) for r in rows if r["a_in2"] != "nan"])
    # the estimates as the node reported them, held between telemetry frames: they start at
    # EST0 and move after the switch (at 3 s)
    assert a_in2[0] == pytest.approx(EST0[3], abs=0.01) and abs(a_in2[-1] - a_in2[0]) > 0.01


def test_gateway_streams_position_attitude_thrusts_and_estimates(run_dir: Path) -> None:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(run_dir / "gateway.tlog"), dialect="common")
    seen: dict[str, list[float]] = {}
    pos, att = [], []
    while (msg := conn.recv_match(blocking=False)) is not None:
        t = msg.get_type()
        if t == "NAMED_VALUE_FLOAT":
            seen.setdefault(msg.name, []).append(msg.value)
        elif t == "LOCAL_POSITION_NED":
            pos.append((msg.x, msg.z))
        elif t == "ATTITUDE":
            att.append(msg.pitch)
    conn.close()
    for key in ("PQ_TL", "PQ_TR", "PQ_TLD", "PQ_TRD", "PQ_AO1", "PQ_AO2", "PQ_AI1", "PQ_AI2",
                "PQ_XD", "PQ_ZD"):
        assert key in seen, sorted(seen)
    assert all(0 < v < 80 for v in seen["PQ_TL"][1:])  # N, a flying vehicle
    # â_out,1 as the node reported it (the run's time series): it starts at (m+m_p)/c_t ≈ 5 and
    # adapts after the switch; the gateway's last value is one of the node's last reports
    with open(run_dir / "timeseries.csv", newline="") as f:
        reported = [float(r["a_out1"]) for r in csv.DictReader(f) if r["a_out1"] != "nan"]
    assert seen["PQ_AO1"][0] == pytest.approx(reported[0], abs=1e-4) == pytest.approx(5.0)
    # every value the gateway streamed is one the node reported (relayed, not invented); how
    # many it streamed follows the run's wall time (its streams are wall-clock paced at
    # 10 Hz), so a fast lockstep run may end before a sample after the switch
    assert all(any(abs(g - v) < 1e-4 for v in reported) for g in seen["PQ_AO1"]), (
        seen["PQ_AO1"], reported[-50:])
    assert pos and all(-11 < x < 11 and -11 < z < 11 for x, z in pos)  # on the 10 m circle
    assert att and any(abs(p) > 0.01 for p in att)


def test_bad_input_against_the_real_node_process(tmp_path: Path) -> None:
    """Real bytes on the real process's channel: a gain write out of range is refused (the
    value kept), a truncated state frame is counted as malformed and not acted on; the node
    keeps answering valid samples."""
    bus_conn = f"hilmesh:pq_bad_{uuid.uuid4().hex[:8]}"
    stats = tmp_path / "stats.json"
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "mcu", "--firmware", "pq_fc",
                             "--node", "3", "--bus", bus_conn, "--lockstep", "--rate", "100",
                             "--plant-timeout", "600", "--stats", str(stats)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env())
    names = [d.name for d in FlightController.table()]
    try:
        bus = open_bus(bus_conn)
        try:
            def wait_for(name: str, timeout: float = 60.0) -> list[Frame]:
                got: list[Frame] = []
                end = time.monotonic() + timeout
                while time.monotonic() < end:
                    m = bus.recv(timeout=0.2)
                    if m is None:
                        if got:
                            return got
                        continue
                    f = CODEC.decode(m)
                    if isinstance(f, Frame) and f.name == name:
                        got.append(f)
                return got

            # the node is up once it answers a parameter read
            i_phi = names.index("PHI_TH")
            resp: list[Frame] = []
            end = time.monotonic() + 240
            while not resp and time.monotonic() < end:
                bus.send(CODEC.encode("PARAM_REQ", 3, op=0, index=i_phi, seq=1, value=0))
                resp = wait_for("PARAM_RESP", 2.0)
            assert resp and resp[0]["value"] == round(0.1 * 65536)
            # Φ_θ = 0 (a division by zero in sat(s/Φ)) is refused, the old value kept
            bus.send(CODEC.encode("PARAM_REQ", 3, op=1, index=i_phi, seq=2, value=0))
            (r,) = wait_for("PARAM_RESP")
            assert r["status"] == 2 and r["value"] == round(0.1 * 65536)  # OUT_OF_RANGE
            # a truncated PQ_ATT (3 of 8 bytes): malformed, no tick, no rotor command
            bus.send(can.Message(arbitration_id=0x270 | 3, data=b"\x00\x00\x01",
                                 is_extended_id=False))
            assert wait_for("PQ_THR_SP", 1.5) == []
            # a valid sample still gets its two (disarmed: zero) rotor commands
            for name, sig in (("PQ_POS", {"x": 0, "z": 0}), ("PQ_VEL", {"vx": 0, "vz": 0}),
                              ("PQ_ATT", {"theta": 0, "q": 0})):
                bus.send(CODEC.encode(name, 3, seq=9, **sig))
            sp = wait_for("PQ_THR_SP")
            assert sorted((f.node, f["seq"], f["thrust"]) for f in sp) == [(1, 9, 0),
                                                                           (2, 9, 0)]
        finally:
            bus.shutdown()
    finally:
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    doc = json.loads(stats.read_text())
    assert doc["malformed"] == 1, doc


def test_bad_plant_parameters_are_one_line_at_the_cli() -> None:
    r = subprocess.run([sys.executable, "-m", "hil.cli", "plant", "--model", "planar_quad",
                        "--bus", "hilmesh:pq_cli_x", "--params", '{"switch_t": -5}'],
                       capture_output=True, text=True, timeout=120, env=_env())
    assert r.returncode == 2 and "switch_t must be >= 0" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
