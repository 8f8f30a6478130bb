"""``hil run --inprocess`` gives the multi-process lockstep run's results, bit for bit.

The ordered bus itself (delivery order, filters, a barrier that can never be met) is tested
directly. Then shipped scenarios run both ways, each once per test module: the time series
(``timeseries.csv``) and the plant record (``plant.csv``) must be byte-identical; ``can.log``
too for a single-node scenario. With several nodes two things vary between multi-process runs:
the interleaving of different nodes' frames, and the step a node's frame is stamped with when
no barrier waits for it (the OS4 IMU node's outputs between attitude steps, NODE_STATUS: they
race the plant's next frames to the logger). So there the log is compared per node ID (the low
4 bits of the CAN ID; every frame to and from each node, in order, without stamps) and the
plant's own frames with their stamps (:func:`hil.rig.inprocess.compare_runs`).

Cost (CI budget): a multi-process run takes 15-35 s on the loaded 2-vCPU machine (mostly
start-up), so this file runs three both ways: the shipped single-node ``os4_motor_step`` whole,
and the six-node ``os4_recovery_pd`` cut to its first 0.8 s (past the release at 0.5 s; its
checks are not meant for that length, so only the equality is asserted) — about 2 to 3
minutes there in all; and the single-node ``cmg_ecp750`` cut to its first 25.2 s, past the
``param_set`` at 25 s (the ground station's read-back of a parameter the gateway holds as a Q
value once raced the next steps: the whole ``can.log`` must match; about 10 s more). Every
shipped scenario, whole, is compared both ways by
``benchmarks/bench_scenarios.py`` (its ``identical`` field), not here. A multi-process reference
run that fails (its wall-clock timeouts on a loaded machine) is run once more, with a warning.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from collections import defaultdict
from pathlib import Path

import can
import pytest

from hil.bus.mesh import MeshChannel
from hil.bus.ordered import OrderedBus
from hil.errors import BusTimeoutError, ConfigError, HilError
from hil.rig.inprocess import (
    can_log_by_node,
    check_inprocess,
    compare_runs,
    plant_lines,
    run_inprocess,
)
from hil.rig.orchestrator import RunResult, run_scenario
from hil.rig.scenario import builtin_scenarios, load_scenario, resolve_settings

#: the scenarios compared here: UDP port (two from it), simulated s (None: the whole scenario)
COMPARED: dict[str, tuple[int, float | None]] = {"os4_motor_step": (46650, None),
                                                 "os4_recovery_pd": (46652, 0.8),
                                                 "cmg_ecp750": (46654, 25.2)}


def _msg(aid: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=aid, data=data, is_extended_id=False)


def test_ordered_bus_delivers_in_send_order_to_every_other_member() -> None:
    bus = OrderedBus()
    seen: dict[str, list[int]] = defaultdict(list)
    fifo = bus.member()
    echo = bus.member()

    def on_echo(m: can.Message) -> None:
        seen["echo"].append(m.arbitration_id)
        if m.arbitration_id < 0x10:  # answers with two frames: queued behind what is waiting
            echo.send(_msg(0x100 | m.arbitration_id))
            echo.send(_msg(0x200 | m.arbitration_id))

    echo.on_frame = on_echo
    bus.member(lambda m: seen["late"].append(m.arbitration_id))
    filtered = bus.member(lambda m: seen["filtered"].append(m.arbitration_id))
    filtered.set_filters([{"can_id": 0x200, "can_mask": 0x700, "extended": False}])
    src = bus.member()
    src.send(_msg(0x01))
    src.send(_msg(0x02))
    got = []
    while (m := fifo.recv(timeout=0)) is not None:
        got.append(m.arbitration_id)
    assert got == [0x01, 0x101, 0x201, 0x02, 0x102, 0x202]
    assert seen["late"] == got  # every member the same global order
    assert seen["echo"] == [0x01, 0x02]  # never its own frames
    assert seen["filtered"] == [0x201, 0x202]
    assert fifo.recv(timeout=0) is None
    for member in list(bus.members):
        member.shutdown()
    assert bus.members == []


def test_a_barrier_no_frame_can_meet_fails_at_once() -> None:
    bus = OrderedBus()
    plant = bus.member(starve=lambda: BusTimeoutError("nothing more can arrive"))
    assert plant.recv(timeout=0) is None
    with pytest.raises(BusTimeoutError, match="nothing more"):
        plant.recv(timeout=5.0)
    plant.shutdown()


def test_per_node_comparison_allows_only_a_race_between_senders(tmp_path: Path) -> None:
    """A node's NODE_STATUS (no barrier waits for it) logged a frame later among the plant's
    frames to that node is the same run; a frame changed, lost or reordered within one sender
    is not."""
    plant = ["(0.001000) hil 305#0100020003000400 R", "(0.001000) hil 315#0100020003000400 R",
             "(0.002000) hil 305#0200020003000400 R"]
    status = "(0.001000) hil 705#02 R"

    def by_node(*lines: str) -> dict[int, dict[str, list[str]]]:
        log = tmp_path / "can.log"
        log.write_text("\n".join(lines) + "\n")
        return can_log_by_node(log)

    ref = by_node(plant[0], status, plant[1], plant[2])
    assert ref[5] == {"PLANT": ["305#0100020003000400", "315#0100020003000400",
                                "305#0200020003000400"], "MCU": ["705#02"]}
    assert by_node(plant[0], plant[1], status, plant[2]) == ref  # the race: same run
    assert by_node(plant[1], plant[0], status, plant[2]) != ref  # the plant's order changed
    assert by_node(plant[0], status, plant[2]) != ref  # a frame lost
    assert by_node(plant[0], "(0.001000) hil 705#03 R", plant[1], plant[2]) != ref


def test_inprocess_refuses_what_needs_processes() -> None:
    sc = load_scenario("os4_motor_step")
    with pytest.raises(ConfigError, match="lockstep only"):
        check_inprocess(sc, resolve_settings(sc, cli={"mode": "realtime"}))
    check_inprocess(sc, resolve_settings(sc, cli={}))  # the shipped one runs


def test_every_shipped_scenario_is_accepted_in_process() -> None:
    for name in builtin_scenarios():
        sc = load_scenario(name)
        check_inprocess(sc, resolve_settings(sc, cli={}))
    assert set(COMPARED) <= set(builtin_scenarios())


def _runs(name: str, port: int, duration_s: float | None, tmp: Path) \
        -> tuple[RunResult, RunResult]:
    sc = load_scenario(name)
    if duration_s is not None:
        sc = dataclasses.replace(sc, duration_s=duration_s)
    multi = None
    for attempt in range(2):
        # The multi-process lockstep run still has wall-clock timeouts (the gateway's 0.5 s
        # CAN request, the ground station's retries): on a badly loaded machine a node starved
        # past them makes the run fail (MAV_RESULT_FAILED). That is the reference failing, not
        # the in-process mode: it is run once more, and a second failure fails the test.
        channel = MeshChannel(f"inp_t_{name}_{os.getpid()}_{attempt}").start()
        try:
            multi = run_scenario(sc, resolve_settings(sc, cli={
                "mode": "lockstep", "bus": channel.conn,
                "mavlink": f"udpin:127.0.0.1:{port}"}), tmp / f"multi{attempt}")
            break
        except HilError as exc:
            if attempt == 1:
                raise
            warnings.warn(f"{name}: multi-process reference run failed, once more: {exc}",
                          stacklevel=1)
        finally:
            channel.close()
    assert multi is not None
    single = run_inprocess(sc, resolve_settings(sc, cli={
        "mavlink": f"udpin:127.0.0.1:{port + 1}"}), tmp / "inproc")
    return multi, single


@pytest.fixture(scope="module", params=sorted(COMPARED))
def both(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) \
        -> tuple[str, RunResult, RunResult]:
    name = request.param
    multi, single = _runs(name, *COMPARED[name], tmp_path_factory.mktemp(name))
    return name, multi, single


@pytest.mark.slow
def test_inprocess_time_series_and_can_log_are_the_processes(
        both: tuple[str, RunResult, RunResult]) -> None:
    name, multi, single = both
    mrun, srun = multi.metrics["run"], single.metrics["run"]
    # the multi-process log is the whole traffic only if its logger lost nothing
    assert mrun["logger_dropped"] == 0, mrun["logger_dropped"]
    assert srun["inprocess"] is True and srun["exit_codes"] == {}
    for f in ("timeseries.csv", "plant.csv"):
        a, b = (multi.out_dir / f).read_bytes(), (single.out_dir / f).read_bytes()
        assert a == b, f"{name}: {f} differs"
        assert len(a.splitlines()) > 100
    log_m, log_s = multi.out_dir / "can.log", single.out_dir / "can.log"
    assert mrun["frames_logged"] == srun["frames_logged"] > 0
    if len(load_scenario(name).nodes) == 1:
        assert log_m.read_bytes() == log_s.read_bytes(), f"{name}: can.log differs"
    else:
        by_node_m, by_node_s = can_log_by_node(log_m), can_log_by_node(log_s)
        assert by_node_m.keys() == by_node_s.keys() == set(range(7))  # plant/SIM + 6 nodes
        for nid in by_node_m:
            assert by_node_m[nid] == by_node_s[nid], f"{name}: node {nid}'s frames differ"
        assert plant_lines(log_m) == plant_lines(log_s)
        same = compare_runs(multi.out_dir, single.out_dir)
        assert all(same[k] for k in ("timeseries", "plant", "can_log_per_node",
                                     "can_log_plant")), same
    # the checks and what the ground station got are the same too
    assert multi.passed == single.passed
    if COMPARED[name][1] is None:
        assert single.passed  # a whole shipped scenario passes
    assert {k: c["value"] for k, c in multi.metrics["checks"].items()} == \
        {k: c["value"] for k, c in single.metrics["checks"].items()}
    assert mrun.get("param_set") == srun.get("param_set")
    assert mrun.get("param_read") == srun.get("param_read")
    assert [c["result"] for c in mrun.get("commands", [])] == \
        [c["result"] for c in srun.get("commands", [])]
    for f in ("metrics.json", "gateway.tlog", "run.mcap"):
        assert (single.out_dir / f).stat().st_size > 0
    figures = sorted(p.name for p in single.out_dir.glob("*.png"))  # report.png, CMG fig6...
    assert figures and figures == sorted(p.name for p in multi.out_dir.glob("*.png"))
    assert all((single.out_dir / f).stat().st_size > 0 for f in figures)
