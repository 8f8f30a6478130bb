"""Long runs stay bounded: the plant record rotates, stale channel and store files are cleaned."""

from __future__ import annotations

import csv
import os
import secrets
import subprocess
import sys
from pathlib import Path

from hil.bus.mesh import MeshChannel
from hil.bus.ordered import OrderedBus
from hil.plants.base import PlantModel, SensorFrame
from hil.plants.runner import LOCKSTEP_RECORD_ROWS, RECORD_BLOCK, PlantRunner
from hil.protocol.codec import Frame

HIL = [sys.executable, "-m", "hil.cli"]


def test_plant_record_rotates_at_its_bound(tmp_path: Path) -> None:
    channel = f"safe_{secrets.token_hex(4)}"
    rec = tmp_path / "plant.csv"
    try:
        r = subprocess.run([*HIL, "plant", "--model", "os4_motor", "--bus", f"hilmesh:{channel}",
                            "--autostart", "--duration", "2.5", "--record", str(rec),
                            "--record-max-mb", "0.04"],
                           capture_output=True, text=True, timeout=60, env=dict(os.environ))
    finally:
        MeshChannel(channel).close()
    assert r.returncode == 0, r.stdout + r.stderr
    old = rec.with_name("plant.csv.1")
    assert old.exists()
    block = 1000 * 80  # one written block of rows (the size is checked per block)
    for f in (rec, old):
        assert f.stat().st_size <= 40_000 + block
        with f.open() as fh:
            rows = list(csv.reader(fh))
        assert rows[0][:2] == ["step", "t"] and len(rows) > 1
    # the current file continues where the rotated one ended
    with old.open() as fh:
        last_old = int(list(csv.reader(fh))[-1][0])
    with rec.open() as fh:
        first_new = int(list(csv.reader(fh))[1][0])
    assert first_new == last_old + 1
    stats = (tmp_path / "plant_stats.json").read_text()
    assert '"record_rotations": ' in stats and '"record_rotations": 0' not in stats


def test_plant_help_states_the_record_bound() -> None:
    r = subprocess.run([*HIL, "plant", "--help"], capture_output=True, text=True, timeout=60)
    assert "--record-max-mb" in r.stdout and "HIL_PLANT_CSV_MAX_MB" in r.stdout


def test_fifos_of_killed_mesh_members_are_removed_at_the_next_join(tmp_path: Path) -> None:
    import signal
    import time

    from hil.bus.mesh import MeshBus

    channel = f"safe_{secrets.token_hex(4)}"
    ch = MeshChannel(channel, runtime_dir=tmp_path)
    code = ("import sys, time; from hil.bus.mesh import MeshBus; "
            f"b = MeshBus({channel!r}, runtime_dir={str(tmp_path)!r}); print('in', flush=True); "
            "time.sleep(60)")
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
             for _ in range(3)]
    try:
        for p in procs:
            assert p.stdout is not None and p.stdout.readline().strip() == "in"
        assert len(list(ch.dir.glob("m-*.fifo"))) == 3
        (ch.dir / "m-63-00000000deadbeef.fifo").touch()  # a file no slot owns
        for p in procs[:2]:
            p.send_signal(signal.SIGKILL)
            p.wait(5)
        time.sleep(0.05)
        assert len(list(ch.dir.glob("m-*.fifo"))) == 4  # nobody cleaned up after them
        bus = MeshBus(channel, runtime_dir=tmp_path)
        try:
            assert bus.reaped == 2
            names = sorted(p.name for p in ch.dir.glob("m-*.fifo"))
            assert len(names) == 2  # the survivor's and ours
            assert sorted(pid for _, pid in ch.members()) == sorted([procs[2].pid, os.getpid()])
        finally:
            bus.shutdown()
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
            if p.stdout is not None:
                p.stdout.close()
        ch.close()


def test_a_store_save_killed_mid_write_is_cleaned_at_the_next_start(tmp_path: Path) -> None:
    import json
    import signal
    import time

    store = tmp_path / "eeprom_node1.json"
    # a first save, then a second one SIGKILLed after writing its temp file, before the rename
    code = (
        "import os, sys, time; from pathlib import Path\n"
        "from firmware_sim.eeprom import ParamStore\n"
        "from rigs.os4.motor_module import MotorModule\n"
        f"s = ParamStore(MotorModule.table(), Path({str(store)!r}))\n"
        "s.set('KI', 200); s.save()\n"
        "s.set('KI', 300)\n"
        "os.fsync = lambda fd: (print('writing', flush=True), time.sleep(60))\n"
        "s.save()\n")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == "writing"
        p.send_signal(signal.SIGKILL)
        p.wait(5)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        if p.stdout is not None:
            p.stdout.close()
    left = [f.name for f in tmp_path.iterdir() if f.name != store.name]
    assert len(left) == 1 and left[0].endswith(".tmp")  # what the kill left behind
    assert json.loads(store.read_text())["params"]["KI"] == 200  # the old page is intact
    channel = f"safe_{secrets.token_hex(4)}"
    t0 = time.monotonic()
    try:
        r = subprocess.run([*HIL, "mcu", "--firmware", "motor_module", "--node", "1", "--bus",
                            f"hilmesh:{channel}", "--store", str(store), "--duration", "0.3"],
                           capture_output=True, text=True, timeout=60, env=dict(os.environ))
    finally:
        MeshChannel(channel).close()
    assert r.returncode == 0, r.stdout + r.stderr
    assert "interrupted store save" in r.stdout and left[0] in r.stdout
    assert [f.name for f in tmp_path.iterdir()] == [store.name]
    assert json.loads(store.read_text())["params"]["KI"] == 200
    assert time.monotonic() - t0 < 60


def test_node_status_counters_wrap_modulo_2_16_and_the_totals_stay_true() -> None:
    from firmware_sim.eeprom import ParamStore
    from hil.protocol.codec import Codec, Frame
    from rigs.os4.motor_module import MotorModule

    node = MotorModule(1, ParamStore(MotorModule.table()))
    codec = Codec()
    bad = codec.encode("MOTOR_SETPOINT", 1, setpoint=1, seq=0, ack_req=0)
    bad.data = bad.data[:1]  # wrong length: malformed
    bad.dlc = 1
    seen = []
    for total in (65534, 65535, 65536, 65537, 140_000):
        while node.malformed < total:
            node.receive(bad)
            node.service()
        node.overruns = node.rx_overflow = total
        node.send_status()
        f = codec.decode(node.tx.pop())
        assert isinstance(f, Frame) and f.name == "NODE_STATUS"
        assert f["malformed"] == f["overruns"] == f["rx_overflow"] == total % 65536
        seen.append(f["malformed"])
    assert seen[:4] == [65534, 65535, 0, 1]  # wraps, never sticks at 65535
    assert node.malformed == 140_000


class _Counter(PlantModel):
    """A plant with no actuators and a 3-column record (the step's count, two floats)."""

    name = "counter"

    def __init__(self) -> None:
        self.n = 0

    def actuator_keys(self) -> frozenset[tuple[str, int]]:
        return frozenset()

    def apply(self, frame: Frame) -> bool:
        return False

    def advance(self, dt_s: float) -> None:
        self.n += 1

    def sample(self, step: int) -> list[SensorFrame]:
        return []

    def truth(self) -> dict[str, float]:
        return {"n": float(self.n), "half": self.n / 2, "third": self.n / 3}


def _run_counter(tmp_path: Path, name: str, steps: int, lockstep: bool,
                 max_mb: float) -> tuple[PlantRunner, Path]:
    rec = tmp_path / name / "plant.csv"
    rec.parent.mkdir()
    runner = PlantRunner(_Counter(), OrderedBus().member(), 0.001, record=rec,
                         record_max_mb=max_mb)
    if lockstep:
        runner.announce()
    for _ in range(steps):
        runner.step_lockstep()
    return runner, rec


def test_lockstep_holds_the_record_and_rotates_at_the_same_rows(tmp_path: Path) -> None:
    """A lockstep plant writes its held rows when it closes (none inside the timeline, up to
    LOCKSTEP_RECORD_ROWS), in the blocks real time writes, so both runs rotate at the same
    row and leave the same two files."""
    steps = LOCKSTEP_RECORD_ROWS + 2 * RECORD_BLOCK + 17
    files = {}
    for lockstep in (False, True):
        runner, rec = _run_counter(tmp_path, f"lock{lockstep}", steps, lockstep, 0.15)
        if lockstep:
            # the first LOCKSTEP_RECORD_ROWS rows went out when the hold filled; the rest
            # are held until close
            assert len(runner._rows) == steps - LOCKSTEP_RECORD_ROWS
        else:
            assert len(runner._rows) == steps % RECORD_BLOCK
        runner.close()
        runner.close()  # idempotent
        files[lockstep] = (rec.read_bytes(), rec.with_name("plant.csv.1").read_bytes())
        assert runner.record_rotations >= 1
    assert files[True] == files[False]
    with (tmp_path / "lockTrue" / "plant.csv").open() as fh:
        assert int(list(csv.reader(fh))[-1][0]) == steps - 1


def test_a_short_lockstep_run_writes_its_rows_only_at_close(tmp_path: Path) -> None:
    runner, rec = _run_counter(tmp_path, "short", 3 * RECORD_BLOCK, True, 0)
    assert len(runner._rows) == 3 * RECORD_BLOCK  # held: none written inside the timeline
    runner.close()
    with rec.open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["step", "t", "n", "half", "third"]
    assert [r[0] for r in rows[1:]] == [str(k) for k in range(3 * RECORD_BLOCK)]
    assert rows[-1][2:] == [repr(2999.0), repr(2999 / 2), repr(2999 / 3)]
