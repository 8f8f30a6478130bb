"""Run directories opened with the field's own tools: stock cantools, canmatrix, the mcap reader.

One real ``hil run os4_motor_step`` (lockstep) makes the run directory every test reads.
"""

from __future__ import annotations

import io
import itertools
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import cantools
import pytest

from hil.artifacts.mcapfile import write_run_mcap
from hil.protocol.rigdbc import node_message_name, rig_database, rig_dbc_text

pytestmark = pytest.mark.slow

NODES = {1: "motor_module"}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("artifacts") / "run"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run(
        [sys.executable, "-m", "hil.cli", "run", "os4_motor_step", "--lockstep", "--bus", "mesh",
         "-q", "--out", str(out)],
        capture_output=True, text=True, timeout=240, env=env,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out


def test_the_run_writes_rig_dbc_and_run_mcap(run_dir: Path) -> None:
    import json

    assert (run_dir / "rig.dbc").read_text().splitlines() == rig_dbc_text(
        NODES, period_ms=1.0).splitlines()
    mcap = json.loads((run_dir / "metrics.json").read_text())["run"]["mcap"]
    assert mcap["file"] == "run.mcap" and (run_dir / "run.mcap").stat().st_size > 10_000
    assert mcap["can_frames"] == len(_log_lines(run_dir))


def _log_lines(run_dir: Path) -> list[str]:
    return [ln for ln in (run_dir / "can.log").read_text().splitlines() if ln.strip()]


def test_stock_cantools_decodes_every_frame_without_a_mask(run_dir: Path) -> None:
    lines = _log_lines(run_dir)
    proc = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", str(run_dir / "rig.dbc")],
        input="\n".join(lines) + "\n", capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-500:]
    assert "Unknown frame id" not in proc.stdout
    decoded = [ln for ln in proc.stdout.splitlines() if ln.rstrip().endswith("::")]
    assert len(decoded) == len(lines) > 1000
    assert "MOTOR_SPEED_N1(" in proc.stdout and "SIM_CONTROL(" in proc.stdout


def test_shipped_dbc_decodes_with_the_documented_mask(run_dir: Path) -> None:
    import importlib.resources

    dbc = importlib.resources.files("hil.protocol").joinpath("hilgate.dbc")
    lines = _log_lines(run_dir)
    with importlib.resources.as_file(dbc) as path:
        proc = subprocess.run(
            [sys.executable, "-m", "cantools", "decode", "-m", "0x7f0", str(path)],
            input="\n".join(lines) + "\n", capture_output=True, text=True, timeout=120,
        )
    assert proc.returncode == 0
    assert "Unknown frame id" not in proc.stdout


def test_canmatrix_decodes_the_log_and_round_trips_the_dbc(run_dir: Path) -> None:
    import can
    import canmatrix
    import canmatrix.formats

    cm = canmatrix.formats.loadp_flat(str(run_dir / "rig.dbc"))
    n = 0
    for msg in can.CanutilsLogReader(str(run_dir / "can.log")):
        frame = cm.frame_by_id(canmatrix.ArbitrationId(id=msg.arbitration_id, extended=False))
        assert frame is not None, hex(msg.arbitration_id)
        assert set(frame.decode(bytes(msg.data))) == {s.name for s in frame.signals}
        n += 1
    assert n == len(_log_lines(run_dir))
    buf = io.BytesIO()
    canmatrix.formats.dump(cm, buf, "dbc")
    again = cantools.database.load_string(buf.getvalue().decode("cp1252"), database_format="dbc")
    ours = cantools.database.load_file(str(run_dir / "rig.dbc"))
    assert isinstance(again, cantools.database.can.Database)
    assert isinstance(ours, cantools.database.can.Database)
    assert sorted((m.frame_id, m.name, m.length) for m in again.messages) == sorted(
        (m.frame_id, m.name, m.length) for m in ours.messages)
    for m in ours.messages:
        other = again.get_message_by_name(m.name)
        assert [(s.name, s.start, s.length, s.is_signed, s.unit or "") for s in m.signals] == [
            (s.name, s.start, s.length, s.is_signed, s.unit or "") for s in other.signals]


def test_rig_database_names_and_ids() -> None:
    db = rig_database({1: "motor_module", 3: "imu"}, period_ms=1.0)
    m = db.get_message_by_name(node_message_name("MOTOR_SPEED", 3))
    assert m.frame_id == 0x100 | 3 and "node 3: imu" in (m.comment or "")
    assert db.get_message_by_frame_id(0x100 | 1).name == "MOTOR_SPEED_N1"
    assert len({m.frame_id for m in db.messages}) == len(db.messages)  # no clash


def test_mcap_reads_back_with_counts_of_the_logs(run_dir: Path) -> None:
    from mcap.reader import make_reader
    from pymavlink import mavutil

    summary = write_run_mcap(run_dir)
    topics: Counter[str] = Counter()
    with summary.path.open("rb") as f:
        reader = make_reader(f)
        last = -1
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            assert schema is not None and schema.encoding == "jsonschema"
            assert channel.message_encoding == "json"
            assert message.log_time >= last
            last = message.log_time
            topics[channel.topic] += 1
    lines = _log_lines(run_dir)
    assert topics["/can/raw"] == len(lines) == summary.can_frames
    decoded = sum(n for t, n in topics.items() if t.startswith("/can/") and t.count("/") == 3)
    assert decoded + topics["/can/bad"] == len(lines)
    conn = mavutil.mavlink_connection(str(run_dir / "gateway.tlog"), dialect="common")
    packets = 0
    while conn.recv_match(blocking=False) is not None:
        packets += 1
    conn.close()
    assert sum(n for t, n in topics.items() if t.startswith("/mavlink/")) == packets > 0
    plant_rows = len((run_dir / "plant.csv").read_text().splitlines()) - 1
    assert topics["/plant"] == plant_rows
    assert topics["/nodes/n1/status"] == topics["/can/NODE_STATUS/n1"] > 0


def test_value_tables_are_the_firmware_enums() -> None:
    """The DBC's VAL_ tables and the Python enums cannot drift apart."""
    from firmware_sim.eeprom import PTYPE_RANGES, ParamStatus
    from firmware_sim.node import AckResult, NodeCommand, NodeState
    from hil.plants.runner import SimCommand, SimState
    from hil.protocol.codec import load_database
    from rigs.cmg.firmware import CMGMode

    db = load_database()

    def table(msg: str, sig: str) -> dict[int, str]:
        choices = db.get_message_by_name(msg).get_signal_by_name(sig).choices or {}
        return {int(k): str(v) for k, v in choices.items()}

    assert table("NODE_STATUS", "state") == {int(s): s.name for s in NodeState}
    commands = {int(c): c.name for c in NodeCommand}
    assert table("CMD_ACK", "command") == commands
    assert table("NODE_CMD", "command") == {k: v for k, v in commands.items() if k != 16}
    assert table("CMD_ACK", "result") == {int(r): r.name for r in AckResult}
    assert table("PARAM_RESP", "status") == {
        getattr(ParamStatus, n): n for n in dir(ParamStatus) if n.isupper()}
    assert set(table("PARAM_RESP", "ptype")) == set(PTYPE_RANGES)
    assert table("SIM_CONTROL", "command") == {
        getattr(SimCommand, n): n for n in dir(SimCommand) if n.isupper()}
    assert table("SIM_STATUS", "state") == {
        getattr(SimState, n): n for n in dir(SimState) if n.isupper()}
    assert table("CMG_TLM_STATE", "mode") == {int(m): m.name for m in CMGMode}


def test_lockstep_tlog_is_stamped_in_simulated_time(run_dir: Path) -> None:
    """Issue 14, one time base: the tlog's stamps minus ``run.tlog_epoch_us`` are simulated
    seconds, within the run's simulated duration (can.log's last stamp), non-decreasing, and
    spanning the run (not all at 0); mavlogdump still prints the epoch's date."""
    import datetime
    import json

    from pymavlink import mavutil

    epoch_us = json.loads((run_dir / "metrics.json").read_text())["run"]["tlog_epoch_us"]
    assert isinstance(epoch_us, int)
    can_end = float(_log_lines(run_dir)[-1].split(")")[0].strip("( "))
    assert can_end > 1.0
    conn = mavutil.mavlink_connection(str(run_dir / "gateway.tlog"), dialect="common")
    stamps: list[float] = []
    while (msg := conn.recv_match(blocking=False)) is not None:
        if msg.get_type() != "BAD_DATA":
            stamps.append(float(msg._timestamp))
    conn.close()
    rel = [round(ts * 1e6) - epoch_us for ts in stamps]
    # at least the parameter fetch, the timeline's exchanges and the heartbeats: how much
    # periodic telemetry a lockstep run streams follows its wall time (the gateway's streams
    # are wall-clock paced), and that shrinks as the rig gets faster (90 messages in 2026-12-17
    # runs against > 100 before)
    assert len(rel) >= 20
    assert all(b >= a for a, b in itertools.pairwise(rel))
    assert rel[0] >= 0 and rel[-1] <= round(can_end * 1e6) + 1000
    assert rel[-1] >= 0.9 * can_end * 1e6  # the stamps follow the simulation to its end
    proc = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types",
                           "HEARTBEAT", str(run_dir / "gateway.tlog")],
                          capture_output=True, text=True, timeout=120)
    day = datetime.datetime.fromtimestamp(epoch_us / 1e6).strftime("%Y-%m-%d")
    assert proc.stdout.splitlines()[0].startswith(day), proc.stdout[:300]
    # run.mcap puts the MAVLink channels on can.log's time base (run.tlog_epoch_us)
    from mcap.reader import make_reader

    with open(run_dir / "run.mcap", "rb") as f:
        mav_t = [m.log_time for _, ch, m in make_reader(f).iter_messages()
                 if ch.topic.startswith("/mavlink/")]
    assert mav_t and min(mav_t) >= 0 and max(mav_t) <= round(can_end * 1e9) + 1_000_000
    assert max(mav_t) >= 0.9 * can_end * 1e9
