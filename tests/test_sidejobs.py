"""``hil run``'s second process (:mod:`hil.rig.sidejobs`): the same files as drawn inline,
nothing lost when the child cannot do a job, its errors raised in the run; and the gateway
answering a newly heard ground station at once (the start-up's last wait)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mav

from gateway.testing import GatewayRig, encoder, pack
from hil.errors import ProcessError
from hil.rig.finish import write_rig_dbc
from hil.rig.scenario import load_scenario
from hil.rig.sidejobs import SideJobs, function_ref


@pytest.fixture
def jobs() -> Iterator[SideJobs]:
    j = SideJobs.start(timeout_s=60.0)
    try:
        yield j
    finally:
        j.close()


def test_a_job_in_the_child_writes_what_the_inline_call_writes(jobs: SideJobs,
                                                               tmp_path: Path) -> None:
    sc = load_scenario("os4_recovery_pd")
    assert jobs.pid is not None
    jobs.call(write_rig_dbc, sc, tmp_path / "child.dbc")
    probe = jobs.submit(os.getpid)
    assert probe.result() == jobs.pid
    jobs.finish()
    assert jobs.ran_here == 0  # the child did it
    write_rig_dbc(sc, tmp_path / "here.dbc")
    child = (tmp_path / "child.dbc").read_bytes()
    assert child and child == (tmp_path / "here.dbc").read_bytes()
    jobs.finish()  # idempotent


def test_the_child_is_idle_during_a_timeline_and_normal_around_it(jobs: SideJobs) -> None:
    """Normal priority while the rig starts (its import fills a free core), idle while a
    timeline runs (it only fills the CPU gaps the rig leaves: the timelines were 15-30 % slower
    otherwise), normal again after it where the system permits raising it back."""
    assert jobs.pid is not None
    assert jobs.submit(os.sched_getscheduler, 0).result() == os.SCHED_OTHER
    jobs.background()
    assert os.sched_getscheduler(jobs.pid) == os.SCHED_IDLE
    assert jobs.submit(os.sched_getscheduler, 0).result() == os.SCHED_IDLE  # as it sees itself
    restored = jobs.foreground()
    assert (os.sched_getscheduler(jobs.pid) == os.SCHED_OTHER) is restored
    if os.geteuid() == 0:  # CAP_SYS_NICE: raising it back is permitted
        assert restored
    assert jobs.foreground()  # nothing left to restore
    jobs.finish()
    assert jobs.ran_here == 0


def test_a_job_that_fails_in_the_child_raises_its_error_in_the_run(jobs: SideJobs,
                                                                   tmp_path: Path) -> None:
    sc = load_scenario("os4_motor_step")
    jobs.call(write_rig_dbc, sc, tmp_path / "no such dir" / "rig.dbc")
    with pytest.raises(ProcessError,
                       match=r"write_rig_dbc failed: FileNotFoundError: .*no such dir"):
        jobs.finish()
    assert jobs.ran_here == 0


def test_submit_returns_the_childs_value_and_raises_its_error(jobs: SideJobs) -> None:
    from controllers.fixedpoint.qformat import QFormat

    fmt = QFormat(16, 14)
    name = jobs.submit(QFormat.headroom_bits, fmt, 0.5)  # a method: not nameable, runs here
    assert jobs.ran_here == 1 and name.result() == fmt.headroom_bits(0.5)
    sc = load_scenario("os4_recovery_pd")
    from rigs.os4.analysis import _reference

    ref = jobs.submit(_reference, sc, 0.05, "modelled")
    bad = jobs.submit(_reference, sc, 0.05, "no such fidelity")
    got = ref.result()
    assert jobs.ran_here == 1  # the child computed it
    here = _reference(sc, 0.05, "modelled")
    assert got.keys() == here.keys()
    assert all((got[k] == here[k]).all() for k in here)  # bit for bit
    with pytest.raises(ProcessError, match="KeyError: 'no such fidelity'"):
        bad.result()
    jobs.finish()  # an error already raised by result() is not raised again


def test_jobs_the_child_did_not_do_run_here(jobs: SideJobs, tmp_path: Path) -> None:
    sc = load_scenario("os4_motor_step")
    assert jobs.pid is not None
    os.kill(jobs.pid, signal.SIGKILL)  # our own child, by PID
    deadline = time.monotonic() + 10.0
    while jobs._proc is not None and jobs._proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    jobs.call(write_rig_dbc, sc, tmp_path / "rig.dbc")
    jobs.finish()
    assert jobs.ran_here == 1
    assert (tmp_path / "rig.dbc").read_text().startswith("VERSION")


def test_a_child_that_does_not_answer_in_time_is_ended_and_the_jobs_run_here(
        tmp_path: Path) -> None:
    """A starved or stuck child (idle priority on a loaded machine) costs time, never a run."""
    j = SideJobs.start(timeout_s=0.5)
    try:
        slow = j.submit(time.sleep, 2.0)  # the child sleeps past the timeout
        sc = load_scenario("os4_motor_step")
        j.call(write_rig_dbc, sc, tmp_path / "rig.dbc")
        assert slow.result() is None
        assert j.gave_up and j._proc is not None and j._proc.poll() is not None
        j.finish()
        assert j.ran_here == 2  # both jobs, here
        assert (tmp_path / "rig.dbc").read_text().startswith("VERSION")
    finally:
        j.close()


def test_a_function_the_child_cannot_name_runs_here(jobs: SideJobs, tmp_path: Path) -> None:
    out = tmp_path / "local.txt"

    def local(text: str) -> None:
        out.write_text(text)

    assert function_ref(local) is None and function_ref(Path.write_text) is None
    assert function_ref(write_rig_dbc) == "hil.rig.finish:write_rig_dbc"
    jobs.call(local, "drawn here")
    assert out.read_text() == "drawn here" and jobs.ran_here == 1
    jobs.finish()
    with pytest.raises(ProcessError, match="already finished"):
        jobs.call(local, "late")


def test_the_child_ends_with_its_input_and_close_is_idempotent(tmp_path: Path) -> None:
    j = SideJobs.start()
    proc = j._proc
    assert proc is not None
    j.close()
    j.close()
    assert proc.returncode is not None
    # the child alone: end of input without any job is a clean exit
    child = subprocess.run([sys.executable, "-m", "hil.rig.sidejobs"], input=b"",
                           capture_output=True, timeout=60)
    assert child.returncode == 0 and child.stdout == b""


@pytest.mark.slow
def test_run_figures_drawn_by_the_child_equal_hil_reports_inline_ones(tmp_path: Path) -> None:
    """A real ``hil run --inprocess``: its report.png and rig.dbc (the second process) are
    byte-identical to what ``hil report`` (everything in one process) rebuilds."""
    out = tmp_path / "run"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "run", "os4_motor_step",
                           "--inprocess", "-q", "--out", str(out)],
                          capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    png, dbc = (out / "report.png").read_bytes(), (out / "rig.dbc").read_bytes()
    assert png.startswith(b"\x89PNG") and dbc.startswith(b"VERSION")
    (out / "report.png").unlink()
    rep = subprocess.run([sys.executable, "-m", "hil.cli", "report", str(out)],
                         capture_output=True, text=True, timeout=240, env=env)
    assert rep.returncode == 0, rep.stderr[-2000:]
    assert (out / "report.png").read_bytes() == png
    write_rig_dbc(load_scenario("os4_motor_step"), tmp_path / "inline.dbc")
    assert (tmp_path / "inline.dbc").read_bytes() == dbc


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["os4_recovery_pd", "ugv_tri_rotor_rfl", "cmg_ecp750",
                                      "planar_quad_payload", "os4_motor_step"])
def test_prepared_references_equal_the_inline_ones(scenario: str, tmp_path: Path) -> None:
    """The float references and twins the second process computed while the timeline ran
    (the analysis modules' ``prepare``) give the metrics and figures that ``hil report``
    computes in one process, and the run did use them (their length is the run's)."""
    out = tmp_path / "run"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, "-m", "hil.cli", "run", scenario,
                           "--inprocess", "-q", "--out", str(out)],
                          capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    ran = json.loads((out / "metrics.json").read_text())
    pngs = {f.name: f.read_bytes() for f in sorted(out.glob("*.png"))}
    assert pngs
    rep = subprocess.run([sys.executable, "-m", "hil.cli", "report", str(out)],
                         capture_output=True, text=True, timeout=300, env=env)
    assert rep.returncode == 0, rep.stderr[-2000:]
    rebuilt = json.loads((out / "metrics.json").read_text())
    for m in (ran, rebuilt):
        m.pop("run")
        m.pop("report", None)
    assert rebuilt == ran
    assert {f.name: f.read_bytes() for f in sorted(out.glob("*.png"))} == pngs

    class Record:
        def call(self, fn: object, *args: object) -> None:
            raise AssertionError("prepare only submits")

        def submit(self, fn: object, *args: object) -> object:
            return args

    from hil.analysis import analyzer_for

    sc = load_scenario(scenario)
    prep = analyzer_for(sc.plant_model).prepare(sc, Record())
    rows = (out / "plant.csv").read_text().rstrip().split("\n")[1:]
    last_t = float(rows[-1].split(",")[1])
    if sc.plant_model == "os4_bench":  # the record's last t plus one period
        assert prep["duration_s"] == last_t + sc.period_s
    elif "duration_s" in prep:  # planar quadrotor: the record's last t
        assert prep["duration_s"] == last_t
    elif sc.plant_model == "os4_motor":  # the reference of the scenario's node, whole timeline
        assert prep == {"ref": (sc, sc.nodes[0].id)}
    else:  # CMG, UGV: the steps the analysis uses
        assert prep["steps"] == min(len(rows), sc.steps)


def _next_vehicle_heartbeat(sock: socket.socket, parser: object, deadline: float) -> float:
    while True:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        data, _ = sock.recvfrom(65536)
        for m in parser.parse_buffer(data) or []:  # type: ignore[attr-defined]
            if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1:
                return time.monotonic()


def test_a_newly_heard_ground_station_gets_the_heartbeat_at_once() -> None:
    """The vehicle answers a system it hears for the first time without waiting for its 1 Hz
    heartbeat: right after one scheduled heartbeat, a new system's HEARTBEAT gets the next
    one long before the schedule's (which comes 1 s after the previous)."""
    with GatewayRig() as rig:
        rig.ground_station().wait_ready(10.0)
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", 0))
            parser = mav.MAVLink(None)
            first = encoder(system=201)
            s.sendto(pack(first, first.heartbeat_encode(mav.MAV_TYPE_GCS,
                                                        mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)),
                     ("127.0.0.1", rig.port))
            _next_vehicle_heartbeat(s, parser, time.monotonic() + 5.0)
            # the scheduled beats come every 1 s from here; a new system now
            t_beat = _next_vehicle_heartbeat(s, parser, time.monotonic() + 5.0)
            second = encoder(system=202)
            s.sendto(pack(second, second.heartbeat_encode(mav.MAV_TYPE_GCS,
                                                          mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)),
                     ("127.0.0.1", rig.port))
            t_answer = _next_vehicle_heartbeat(s, parser, time.monotonic() + 5.0)
            assert t_answer - t_beat < 0.6, "answered only on the 1 Hz schedule"
        finally:
            s.close()
