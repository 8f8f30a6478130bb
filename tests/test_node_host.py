"""Node hosts: several lockstep nodes in one process (``hil mcu-host``, ``hil run --hosts``).

* The ``hosts`` setting: its forms, its precedence (CLI > environment > scenario > default)
  and what it refuses (real time, ``kill``/``expect_fault`` of a hosted node, ``--inprocess``),
  through :func:`hil.rig.scenario.resolve_settings` and through the real CLI (exit 2, one line).
* Each hosted node keeps its own process's behaviour (:class:`firmware_sim.host.NodeHost` on
  python-can ``virtual`` buses, in a thread): the idle NODE_STATUS before the plant is seen, the
  plant-lost watchdog of each armed node, the safe stop of every node.
* A real ``hil mcu-host`` process with three nodes, SIGTERMed: every node drives its outputs
  safe and sends its final NODE_STATUS (FAULT, no fault bit), and the process exits 0.
  A host whose parent is gone (``$HIL_PARENT_PID`` not its parent) stops the same way.
* A real hosted run of ``os4_recovery_pd`` (cut to its first 0.8 s, as ``test_inprocess``
  does; nodes 1-3 in one host, 4-5 in another, 6 in its own process) gives the in-process
  run's ``timeseries.csv`` and ``plant.csv`` byte for byte and the same frames per node in
  ``can.log`` (:func:`hil.rig.inprocess.compare_runs`; ``test_inprocess`` holds the in-process
  run to the one-process-per-node run the same way). About 25-40 s on the loaded 2-vCPU machine.
"""

from __future__ import annotations

import dataclasses
import json
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import firmware_sim.runner as runner_mod
from firmware_sim.host import NodeHost, parse_host_nodes
from firmware_sim.node import Fault, NodeCommand, NodeState
from firmware_sim.runner import NodeRunner, make_node
from hil.bus.connection import open_bus
from hil.bus.mesh import MeshChannel
from hil.bus.wakeable import with_descriptor
from hil.errors import ConfigError
from hil.lifeline import PARENT_ENV, stop_process
from hil.protocol.codec import Codec, Frame
from hil.rig.failsafe import BusWatch
from hil.rig.hosting import host_groups
from hil.rig.inprocess import check_inprocess, compare_runs, run_inprocess
from hil.rig.orchestrator import run_scenario
from hil.rig.scenario import Step, load_scenario, resolve_settings

ROOT = Path(__file__).resolve().parent.parent
PORT = 46120  # this file's loopback UDP ports: 46120, 46121


def test_hosts_forms_and_groups() -> None:
    ids = [1, 2, 3, 4, 5, 6]
    assert host_groups("off", ids) == ()
    assert host_groups("1", ids) == ((1, 2, 3, 4, 5, 6),)
    assert host_groups("4", ids) == ((1, 2), (3, 4), (5,), (6,))
    assert host_groups("1+2+3, 4+5", ids) == ((1, 2, 3), (4, 5))
    for bad, why in (("7", "between 1 and"), ("0", "between 1 and"), ("1+9", "not a node"),
                     ("1+2,2+3", "two hosts"), ("all", "groups of node"), ("1+", "groups")):
        with pytest.raises(ConfigError, match=why):
            host_groups(bad, ids)


def test_hosts_setting_precedence_and_refusals() -> None:
    sc = load_scenario("os4_recovery_pd")
    s = resolve_settings(sc, cli={}, env={})
    assert s.hosts == "off" and s.sources["hosts"] == "default"
    s = resolve_settings(dataclasses.replace(sc, hosts="2"), cli={}, env={})
    assert (s.hosts, s.sources["hosts"]) == ("2", "scenario")
    s = resolve_settings(dataclasses.replace(sc, hosts="2"), cli={}, env={"HIL_HOSTS": "1"})
    assert (s.hosts, s.sources["hosts"]) == ("1", "environment")
    s = resolve_settings(sc, cli={"hosts": "1+2,3"}, env={"HIL_HOSTS": "1"})
    assert (s.hosts, s.sources["hosts"]) == ("1+2,3", "command line")
    with pytest.raises(ConfigError, match=r"hosts \(environment\).*lockstep only"):
        resolve_settings(sc, cli={"mode": "realtime"}, env={"HIL_HOSTS": "1"})
    killing = dataclasses.replace(sc, timeline=(
        *sc.timeline, Step(1.0, "kill", {"process": "mcu3"}, 40)))
    with pytest.raises(ConfigError, match=r"hosts \(command line\).*:40: kill mcu3: that node "
                                          "is hosted"):
        resolve_settings(killing, cli={"hosts": "1"}, env={})
    resolve_settings(killing, cli={"hosts": "1+2,4+5+6"}, env={})  # mcu3 runs alone: fine
    faulting = dataclasses.replace(sc, timeline=(
        *sc.timeline, Step(1.0, "expect_fault", {"node": 5, "within_s": 2.0}, 41)))
    with pytest.raises(ConfigError, match="expect_fault of node 5: that node is hosted"):
        resolve_settings(faulting, cli={"hosts": "2"}, env={})
    with pytest.raises(ConfigError, match="--inprocess has every node"):
        check_inprocess(sc, resolve_settings(sc, cli={"hosts": "1"}, env={}))
    # a scenario's hosts: places its processes (as pin:); in-process it is moot, not refused
    check_inprocess(sc, resolve_settings(dataclasses.replace(sc, hosts="1"), cli={}, env={}))


def _hil(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    base = {k: v for k, v in os.environ.items() if not k.startswith("HIL_")}
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], cwd=ROOT, text=True,
                          capture_output=True, timeout=120,
                          env={**base, "PYTHONPATH": str(ROOT), **(env or {})})


def test_the_cli_refuses_what_cannot_run_hosted(tmp_path: Path) -> None:
    kill = tmp_path / "kill_hosted.yaml"
    text = (ROOT / "rigs/os4/scenarios/os4_motor_step.yaml").read_text()
    kill.write_text(text.replace("name: os4_motor_step", "name: kill_hosted").replace(
        "checks:\n", "  - t: 2.5\n    kill: {process: mcu1}\nchecks:\n"))
    bad = tmp_path / "bad_hosts.yaml"
    bad.write_text(text.replace("name: os4_motor_step", "name: bad_hosts") + "hosts: 3\n")
    good = tmp_path / "one_host.yaml"
    good.write_text(text.replace("name: os4_motor_step", "name: one_host") + "hosts: 1\n")
    assert load_scenario(str(good)).hosts == "1"
    cases = [
        (("run", str(bad)), None, f"{bad}:{len(text.splitlines()) + 1}: hosts: hosts '3'"),
        (("run", "os4_motor_step", "--hosts", "1", "--realtime"), None, "lockstep only"),
        (("run", str(kill), "--hosts", "1"), None, "kill mcu1: that node is hosted"),
        (("run", "os4_motor_step", "--inprocess"), {"HIL_HOSTS": "1"}, "every node in this"),
        (("run", "os4_motor_step", "--hosts", "2"), None, "between 1 and the 1 node"),
        (("mcu-host", "--bus", "hilmesh:hA_none", "--node", "nope:1"), None,
         "unknown firmware"),
        (("mcu-host", "--bus", "hilmesh:hA_none", "--node", "motor_module:1",
          "--node", "motor_module:1"), None, "hosted twice"),
    ]
    out = tmp_path / "out"
    for args, env, why in cases:
        r = _hil(*args, *(["--out", str(out)] if args[0] == "run" else []), env=env)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and why in lines[0], (args, r.stderr)
        assert not out.exists()  # refused before anything was created


def _status(frames: list[Frame], node: int) -> list[Frame]:
    return [f for f in frames if f.name == "NODE_STATUS" and f.node == node]


def test_each_hosted_node_keeps_its_heartbeat_watchdog_and_safe_stop(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(runner_mod, "_IDLE_NS", 200_000_000)  # the idle heartbeat: 0.2 s
    channel = f"hA_host_{secrets.token_hex(4)}"
    codec = Codec()
    runners = [NodeRunner(make_node("motor_module", nid), with_descriptor(
        open_bus(f"virtual:{channel}")), lockstep=True, plant_timeout_s=0.3) for nid in (1, 2)]
    host = NodeHost(runners)
    test_bus = open_bus(f"virtual:{channel}")
    seen: list[Frame] = []
    thread = threading.Thread(target=host.run, daemon=True)
    thread.start()

    def collect(until_s: float) -> None:
        end = time.monotonic() + until_s
        while time.monotonic() < end:
            msg = test_bus.recv(timeout=0.05)
            if msg is not None and isinstance(f := codec.decode(msg), Frame):
                seen.append(f)

    try:
        collect(1.0)  # no plant yet: the first status, then one every 0.2 s, per node
        for nid in (1, 2):
            assert len(_status(seen, nid)) >= 3, nid
        for nid in (1, 2):
            test_bus.send(codec.encode("NODE_CMD", nid, command=int(NodeCommand.ARM), seq=nid,
                                       arg=0))
        collect(1.5)  # armed, and no plant: each node's own watchdog fails it safe
        for r in runners:
            assert r.node.state == NodeState.FAULT and r.node.fault & Fault.PLANT_LOST
            last = _status(seen, r.node.node_id)[-1]
            assert last["state"] == int(NodeState.FAULT)
            assert last["fault"] & int(Fault.PLANT_LOST)
    finally:
        host.stop()
        thread.join(5)
        assert not thread.is_alive()
        host.stop_safe()
        n = len(seen)
        collect(0.3)
        host.close()
        test_bus.shutdown()
    for nid in (1, 2):  # the clean stop: FAULT with no fault bit, after the safe outputs
        final = _status(seen[n:], nid)
        assert [(f["state"], f["fault"]) for f in final] == [(int(NodeState.FAULT), 0)], nid
        pwm = [f for f in seen[n:] if f.name == "MOTOR_PWM" and f.node == nid]
        assert pwm and pwm[-1]["duty"] == 0


def test_parse_host_nodes_names_the_stores(tmp_path: Path) -> None:
    specs = parse_host_nodes(["motor_module:1", "os4_imu:5"], {5: {}}, tmp_path)
    assert [(s.firmware, s.node_id, s.store) for s in specs] == [
        ("motor_module", 1, tmp_path / "eeprom_node1.json"),
        ("os4_imu", 5, tmp_path / "eeprom_node5.json")]
    with pytest.raises(ConfigError, match="not hosted"):
        parse_host_nodes(["motor_module:1"], {2: {}}, None)
    with pytest.raises(ConfigError, match=r"1\.\.15"):
        parse_host_nodes(["motor_module:16"], {}, None)


def test_sigterm_of_a_real_host_stops_every_node_safe(tmp_path: Path) -> None:
    channel = MeshChannel(f"hA_sig_{os.getpid()}").start()
    watch = BusWatch(channel.conn)
    log = tmp_path / "host.log"
    nodes = ("motor_module:1", "motor_module:2", "os4_imu:5")
    try:
        with open(log, "wb") as out:
            proc = subprocess.Popen(
                [sys.executable, "-m", "hil.cli", "mcu-host", "--bus", channel.conn,
                 "--store-dir", str(tmp_path), "--stats", str(tmp_path / "stats.json"),
                 *[a for n in nodes for a in ("--node", n)]],
                cwd=ROOT, stdout=out, stderr=subprocess.STDOUT,
                env={**os.environ, "PYTHONPATH": str(ROOT)})
        try:
            deadline = time.monotonic() + 60
            while log.read_text().count("(lockstep, hosted") < len(nodes):
                assert proc.poll() is None, log.read_text()
                assert time.monotonic() < deadline, log.read_text()
                time.sleep(0.05)
            deadline = time.monotonic() + 30  # each node's first NODE_STATUS is on the bus
            while {s.frame.node for s in watch.frames("NODE_STATUS")} != {1, 2, 5}:
                assert time.monotonic() < deadline
                time.sleep(0.05)
            t_stop = time.monotonic_ns()
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(30) == 0, log.read_text()
        finally:
            stop_process(proc)
        time.sleep(0.3)
        for nid in (1, 2, 5):
            final = watch.frames("NODE_STATUS", nid, after_ns=t_stop)
            assert [(s.frame["state"], s.frame["fault"]) for s in final] == \
                [(int(NodeState.FAULT), 0)], (nid, log.read_text())
        for nid in (1, 2):
            pwm = watch.frames("MOTOR_PWM", nid, after_ns=t_stop)
            assert pwm and pwm[-1].frame["duty"] == 0
        stats = json.loads((tmp_path / "stats.json").read_text())
        assert stats["final"] is True and sorted(stats["nodes"]) == ["1", "2", "5"]
        assert all(n["state"] == int(NodeState.FAULT) for n in stats["nodes"].values())
    finally:
        watch.close()
        channel.close()


@pytest.mark.slow
def test_a_hosted_run_is_the_inprocess_run(tmp_path: Path) -> None:
    sc = dataclasses.replace(load_scenario("os4_recovery_pd"), duration_s=0.8)
    channel = MeshChannel(f"hA_run_{os.getpid()}").start()
    stages: list[str] = []
    try:
        hosted = run_scenario(sc, resolve_settings(sc, cli={
            "mode": "lockstep", "bus": channel.conn, "mavlink": f"udpin:127.0.0.1:{PORT}",
            "hosts": "1+2+3,4+5"}, env={}), tmp_path / "hosted", stage=stages.append)
    finally:
        channel.close()
    single = run_inprocess(sc, resolve_settings(sc, cli={
        "mavlink": f"udpin:127.0.0.1:{PORT + 1}"}, env={}), tmp_path / "inproc")
    run = hosted.metrics["run"]
    assert run["node_placement"] == {
        "hosts": "1+2+3,4+5", "own_process": ["mcu6"],
        "host_processes": {"mcuhost1": [1, 2, 3], "mcuhost2": [4, 5]}}
    assert run["logger_dropped"] == 0
    assert {k: v for k, v in run["exit_codes"].items() if k.startswith("mcu")} == {
        "mcuhost1": 0, "mcuhost2": 0, "mcu6": 0}
    assert any("mcuhost1 hosts node(s) 1, 2, 3; mcuhost2 hosts node(s) 4, 5" in s
               for s in stages), stages
    assert "node 5 up (os4_imu, in mcuhost2)" in stages and "node 6 up (os4_attitude)" in stages
    assert (tmp_path / "hosted" / "mcuhost1.log").read_text().count("hosted with") == 3
    same = compare_runs(hosted.out_dir, single.out_dir)
    assert all(same[k] for k in ("timeseries", "plant", "can_log_per_node",
                                 "can_log_plant")), same
    assert len((hosted.out_dir / "timeseries.csv").read_bytes().splitlines()) > 100
    assert run["frames_logged"] == single.metrics["run"]["frames_logged"] > 0
    assert {k: c["value"] for k, c in hosted.metrics["checks"].items()} == \
        {k: c["value"] for k, c in single.metrics["checks"].items()}
    assert run.get("param_set") == single.metrics["run"].get("param_set")


def test_a_host_needs_a_node() -> None:
    with pytest.raises(ValueError, match="at least one node"):
        NodeHost([])


def test_a_host_whose_parent_is_gone_stops_every_node_safe(tmp_path: Path) -> None:
    """``$HIL_PARENT_PID`` names a process that is not the host's parent: each runner's
    parent watch sees it at its first poll, and the host stops all its nodes safe."""
    channel = MeshChannel(f"hA_orph_{os.getpid()}").start()
    watch = BusWatch(channel.conn)
    try:
        env = {**os.environ, "PYTHONPATH": str(ROOT), PARENT_ENV: str(os.getpid() + 10**6)}
        r = subprocess.run([sys.executable, "-m", "hil.cli", "mcu-host", "--bus", channel.conn,
                            "--node", "motor_module:1", "--node", "motor_module:2"], cwd=ROOT,
                           env=env, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        assert "parent process" in r.stderr and "gone: stopping" in r.stderr, r.stderr
        time.sleep(0.3)
        for nid in (1, 2):  # the first status, then the clean stop's
            states = [(s.frame["state"], s.frame["fault"])
                      for s in watch.frames("NODE_STATUS", nid)]
            assert states[-1] == (int(NodeState.FAULT), 0), (nid, states)
    finally:
        watch.close()
        channel.close()
