"""A rig's stop wakes each waiter when its event comes, not at its next poll: a child's exit
(:func:`hil.lifeline.wait_exit`, a pidfd) and a lockstep node's SIGTERM
(:meth:`firmware_sim.runner.NodeRunner.interrupt`, which ends the loop's receive). Each wait
is given a poll period far longer than the test's bound, so only the wake-up can pass it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator

import pytest

import firmware_sim.runner as runner_mod
from firmware_sim.runner import NodeRunner, make_node
from hil.bus.connection import open_bus
from hil.lifeline import stop_process, wait_exit
from hil.protocol.codec import Codec, Frame


def _child(code: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-c", code])


def test_wait_exit_gives_the_exit_code_or_none_while_the_child_runs() -> None:
    p = _child("import sys; sys.exit(7)")
    try:
        assert wait_exit(p, 60.0) == 7
        assert wait_exit(p, 0.0) == 7  # exited and reaped: the same code again
    finally:
        stop_process(p)
    q = _child("import time; time.sleep(60)")
    try:
        t0 = time.monotonic()
        assert wait_exit(q, 0.3) is None
        assert time.monotonic() - t0 >= 0.3  # it did wait the timeout out
    finally:
        assert stop_process(q, 10.0) == -signal.SIGTERM


def test_wait_exit_returns_when_the_child_exits_not_at_the_timeout() -> None:
    p = _child("import time; time.sleep(0.2)")
    try:
        t0 = time.monotonic()
        assert wait_exit(p, 120.0) == 0
        assert time.monotonic() - t0 < 60.0  # woken by the exit, far before the timeout
    finally:
        stop_process(p)


@pytest.fixture
def mesh_channel() -> Iterator[str]:
    yield f"hilmesh:me_stop_{uuid.uuid4().hex[:8]}"


def test_a_signal_ends_a_lockstep_nodes_wait_and_it_still_stops_safe(
        monkeypatch: pytest.MonkeyPatch, mesh_channel: str) -> None:
    """SIGTERM's handler (here SIGUSR1's, the same :meth:`NodeRunner.interrupt`) ends the
    receive the lockstep loop waits in: the loop returns long before its 120 s poll, and the
    node's clean stop still goes out (its last NODE_STATUS, as a stopped rig's nodes send)."""
    monkeypatch.setattr(runner_mod, "LOCKSTEP_POLL_S", 120.0)
    codec = Codec()
    observer = open_bus(mesh_channel)
    bus = open_bus(mesh_channel)
    runner = NodeRunner(make_node("motor_module", 1), bus, lockstep=True)
    old = signal.signal(signal.SIGUSR1, lambda *_: runner.interrupt())
    timer = threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGUSR1))
    try:
        timer.start()
        t0 = time.monotonic()
        runner.run_lockstep()
        waited = time.monotonic() - t0
        runner.stop_safe()
    finally:
        timer.cancel()
        signal.signal(signal.SIGUSR1, old)
        runner.close()
    try:
        assert waited < 60.0, waited
        statuses = []
        while (m := observer.recv(timeout=2.0)) is not None:
            f = codec.decode(m)
            if isinstance(f, Frame) and f.name == "NODE_STATUS":
                statuses.append(f)
        # the first NODE_STATUS at the loop's start, then the clean stop's last one
        assert len(statuses) >= 2
        assert statuses[-1]["state"] != statuses[0]["state"]
    finally:
        observer.shutdown()


def test_interrupt_outside_the_wait_only_asks_the_loop_to_stop() -> None:
    """Called while the loop is not in its receive (mid-tick), :meth:`interrupt` raises
    nothing: the tick finishes and the loop ends at its next check."""
    bus = open_bus(f"virtual:me_stop_{uuid.uuid4().hex[:8]}")
    runner = NodeRunner(make_node("motor_module", 1), bus, lockstep=True)
    try:
        runner.interrupt()
        assert runner.stopping()
        assert runner.run_lockstep() is runner.stats  # returns at once: already stopping
    finally:
        runner.close()
