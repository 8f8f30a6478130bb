"""Runs a firmware node on a bus: real-time ticks on absolute deadlines, or lockstep.

Real time: the node ticks every period on the monotonic clock (:class:`hil.timing.Pacer`);
between ticks frames go into its RX FIFO; at each tick the FIFO is drained, then the control
runs. Deadline misses are added to the node's overrun counter (reported in NODE_STATUS).

Stopping: SIGTERM/SIGINT, or the parent orchestrator gone (:class:`hil.lifeline.ParentWatch`,
polled every 100 ms, and the kernel's ``PR_SET_PDEATHSIG`` SIGTERM), ends the loop; the node
then drives its outputs to the safe value and sends a final NODE_STATUS (state FAULT) before the
bus is closed (:meth:`firmware_sim.node.McuNode.stop_safe`).

Statistics (``hil mcu --stats FILE``): pacing, counters and the real-time report, rewritten
every :data:`STATS_EVERY_S` while the node runs (atomically: a temporary file, then
``os.replace``), so a SIGKILLed node leaves its last figures (``"final": false``); the clean
exit writes them once more with ``"final": true``.

Lockstep: the node ticks once per sensor frame from the plant, so the plant's step k and the
node's tick k are the same instant of simulated time; other frames are serviced as they arrive.
A plant that sends no valid tick frame for ``plant_timeout_s`` of wall time (monotonic clock;
a paused plant repeats its SIM_STATUS(paused) every 100 ms, which also counts) puts the node
into its failsafe (FAULT, PLANT_LOST, outputs off); other traffic, malformed frames included,
does not keep the plant alive nor delay the check (:meth:`NodeRunner.run_lockstep`).
"""

from __future__ import annotations

import importlib
import json
import logging
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import can

from firmware_sim.eeprom import ParamStore
from firmware_sim.lateness import LatenessHistogram
from firmware_sim.node import Fault, McuNode, NodeState
from hil.bus.connection import batch_sender, open_bus
from hil.errors import ConfigError
from hil.lifeline import ParentWatch
from hil.protocol.codec import BadFrame
from hil.registry import check_switches, plugin_table
from hil.timing import Pacer, RealtimeSession

__all__ = ["FIRMWARES", "NodeRunner", "firmware_class", "known_firmwares", "make_node"]

log = logging.getLogger(__name__)

# Firmware name → (module, class) of the shipped rigs; imported only when asked for. Third-party
# rigs add theirs through the ``hilgate.rigs`` entry points (:func:`hil.registry.plugin_table`).
FIRMWARES: dict[str, tuple[str, str]] = {
    "motor_module": ("rigs.os4.motor_module", "MotorModule"),
    "cmg_controller": ("rigs.cmg.firmware", "CMGController"),
    "os4_imu": ("rigs.os4.imu_node", "IMUNode"),
    "os4_attitude": ("rigs.os4.attitude_node", "AttitudeNode"),
    "pq_esc": ("rigs.planar_quad.esc", "RotorESC"),
    "pq_fc": ("rigs.planar_quad.firmware", "FlightController"),
    "ugv_balance": ("rigs.ugv.controller", "BalanceController"),
    "ugv_arm": ("rigs.ugv.arm", "ArmNode"),
}

IDLE_STATUS_S = 2.0
_IDLE_NS = int(IDLE_STATUS_S * 1e9)
#: lockstep: the receive timeout of one pass of the loop (s): the watchdog's idle poll
LOCKSTEP_POLL_S = 0.05
#: how often ``hil mcu --stats`` rewrites its file while running (s)
STATS_EVERY_S = 1.0
#: SIM_STATUS.state of a paused plant (:class:`hil.plants.runner.SimState`)
SIM_PAUSED = 1


def _split(target: str) -> tuple[str, str]:
    module, _, cls = target.partition(":")
    return module, cls


def known_firmwares() -> dict[str, tuple[str, str]]:
    """:data:`FIRMWARES` and the firmwares of the third-party rigs."""
    extra = {k: _split(v) for k, v in plugin_table("FIRMWARES").items()}
    return {**extra, **FIRMWARES}


def firmware_class(firmware: str) -> type[McuNode]:
    """The node class of firmware ``firmware`` (its ``table()`` is the parameter table).

    :raises ConfigError: unknown firmware.
    """
    table = known_firmwares()
    try:
        module, cls_name = table[firmware]
    except KeyError:
        raise ConfigError(
            f"unknown firmware {firmware!r}; known: {', '.join(sorted(table))}"
        ) from None
    cls: type[McuNode] = getattr(importlib.import_module(module), cls_name)
    return cls


def make_node(
    firmware: str,
    node_id: int,
    *,
    store: Path | None = None,
    period_s: float = 1e-3,
    options: dict[str, Any] | None = None,
) -> McuNode:
    """Build firmware ``firmware`` as node ``node_id`` with its parameter store file.

    ``options`` (a scenario node's extra keys) are passed to the firmware's constructor.

    :raises ConfigError: unknown firmware, an option it does not take, or a value other than
        true or false for an option its constructor annotates ``bool``.
    """
    cls = firmware_class(firmware)
    check_switches(f"firmware {firmware}", cls, options or {})
    params = ParamStore(cls.table(), store)
    try:
        return cls(node_id, params, period_s, **(options or {}))
    except TypeError as exc:
        raise ConfigError(f"firmware {firmware}: {exc}") from exc


class _Interrupted(Exception):
    """Raised by :meth:`NodeRunner.interrupt` into the lockstep loop's receive."""


@dataclass
class RunStats:
    """Real-time pacing figures of one run (ns): lateness in a fixed-size histogram (memory
    does not grow with the run's length; percentiles exact to 1 µs below 1 ms, see
    :mod:`firmware_sim.lateness`)."""

    lateness: LatenessHistogram = field(default_factory=LatenessHistogram)
    overruns: int = 0
    skipped: int = 0

    def to_json(self) -> dict[str, object]:
        h = self.lateness
        return {
            "ticks": h.count,
            "overruns": self.overruns,
            "skipped": self.skipped,
            "lateness_ns": {"p50": h.percentile(0.5), "p90": h.percentile(0.9),
                            "p99": h.percentile(0.99), "p999": h.percentile(0.999),
                            "max": h.max_ns},
        }


class NodeRunner:
    """Moves frames between a bus and a node, and decides when the node ticks.

    :param node: the firmware node.
    :param bus: an open python-can bus (the runner closes it).
    :param lockstep: tick on sensor frames instead of the clock.
    :param plant_timeout_s: lockstep: wall time without plant frames before the failsafe.
    :param on_stats: called every ``stats_every_s`` seconds (s, monotonic) from the loop, after
        a tick, and so never in the middle of one: ``hil mcu --stats`` writes its file there, so
        a SIGKILLed node leaves its last figures.
    """

    def __init__(
        self,
        node: McuNode,
        bus: can.BusABC,
        *,
        lockstep: bool = False,
        plant_timeout_s: float = 1.0,
        record_lateness: bool = False,
        spin_margin_ns: int = 200_000,
        on_stats: Callable[[], None] | None = None,
        stats_every_s: float = STATS_EVERY_S,
    ) -> None:
        self.node = node
        self.bus = bus
        self._send_many = batch_sender(bus)
        self.lockstep = lockstep
        self.plant_timeout_s = plant_timeout_s
        self.record_lateness = record_lateness
        self.spin_margin_ns = spin_margin_ns
        self.stats = RunStats()
        #: called every ``stats_every_s`` (monotonic clock) from the loop, after a tick
        self.on_stats = on_stats
        self._stats_every_ns = int(stats_every_s * 1e9)
        self._next_stats = time.monotonic_ns() + self._stats_every_ns
        self._stop = False
        self._idle = False  # lockstep: the loop is in its receive (:meth:`interrupt`)
        #: False once the run is over (the stats file then says ``"final": true``)
        self.running = True
        #: True once the loop ended because the parent process died
        self.orphaned = False
        self._parent = ParentWatch()
        # lockstep watchdog state (:meth:`start_lockstep`, :meth:`lockstep_poll`; monotonic ns)
        self._timeout_ns = 0
        self._last_plant = self._last_status = 0
        self._was_armed = self._seen_plant = False
        codec = node.codec
        self._sim_status_id = codec.frame_id("SIM_STATUS", 0)
        self._sensor_ids = {codec.frame_id(name, node.node_id) for name in node.tick_frames}
        self._tick_names = frozenset(node.tick_frames)
        bus.set_filters([
            {"can_id": node.node_id, "can_mask": 0x00F, "extended": False},
            {"can_id": 0, "can_mask": 0x00F, "extended": False},
        ])
        if lockstep and hasattr(node, "setpoint_watchdog"):
            # Lockstep: the gateway's wall-clock keep-alives would land at racy steps; the
            # setpoint watchdog is off, the plant-liveness watchdog is on.
            node.setpoint_watchdog = False

    def stop(self, *_: object) -> None:
        """Ask the loop to end after the current tick."""
        self._stop = True

    def _parent_lost(self) -> bool:
        if self._parent.lost():
            if not self.orphaned:
                log.warning("node %d: parent process %s gone: stopping", self.node.node_id,
                            self._parent.parent)
            self.orphaned = True
            self._stop = True
        return self.orphaned

    def _maybe_stats(self, now_ns: int) -> None:
        if self.on_stats is not None and now_ns >= self._next_stats:
            self._next_stats = max(self._next_stats + self._stats_every_ns, now_ns)
            try:
                self.on_stats()
            except OSError as exc:  # a full disk must not stop the node; said once a period
                log.warning("node %d: stats not written: %s", self.node.node_id, exc)

    def stop_safe(self) -> None:
        """The clean stop: safe outputs and a final NODE_STATUS, sent now (see the module doc)."""
        self.node.stop_safe()
        self.flush()

    def flush(self) -> None:
        """Send the node's queued frames."""
        node = self.node
        if not node.tx and not node.tx_last:
            return  # the lockstep loop calls this after every frame, most of which send none
        tx = node.tx + node.tx_last
        node.tx, node.tx_last = [], []
        if len(tx) > 1 and self._send_many is not None:
            try:
                self._send_many(tx)
            except can.CanError as exc:
                log.warning("node %d: send of %d frames failed: %s", self.node.node_id,
                            len(tx), exc)
            return
        for msg in tx:
            try:
                self.bus.send(msg)
            except can.CanError as exc:
                log.warning("node %d: send failed: %s", self.node.node_id, exc)

    def run_realtime(self, duration_s: float | None = None) -> RunStats:
        """Tick every ``node.period_s`` on absolute deadlines until stopped."""
        node, bus = self.node, self.bus
        period_ns = round(node.period_s * 1e9)
        pacer = Pacer(period_ns, spin_margin_ns=self.spin_margin_ns)
        end = None if duration_s is None else time.monotonic_ns() + int(duration_s * 1e9)
        node.send_status()
        self.flush()
        margin = pacer.spin_margin_ns
        while not self._stop and (end is None or time.monotonic_ns() < end):
            while True:
                rem = pacer.remaining_ns() - margin
                if rem <= 0:
                    break
                msg = bus.recv(timeout=rem / 1e9)
                if msg is not None and msg.arbitration_id != self._sim_status_id:
                    node.receive(msg)
            before = pacer.overruns
            lateness = pacer.wait()
            while (msg := bus.recv(timeout=0)) is not None:
                if msg.arbitration_id != self._sim_status_id:
                    node.receive(msg)
            node.overruns += pacer.overruns - before
            node.service()
            node.tick()
            self.flush()
            if self.record_lateness:
                self.stats.lateness.add(lateness)
            self.stats.overruns, self.stats.skipped = pacer.overruns, pacer.skipped
            self._maybe_stats(time.monotonic_ns())
            self._parent_lost()
        self.stats.overruns, self.stats.skipped = pacer.overruns, pacer.skipped
        return self.stats

    def run_lockstep(self) -> RunStats:
        """Tick once per sensor frame; failsafe when the plant goes quiet.

        The plant counts as alive only on a *valid* frame from it: a tick frame that decoded
        and that the firmware consumed, or a well-formed SIM_STATUS saying the plant is paused
        (what a paused plant repeats every 100 ms). Malformed frames, a frame with a tick
        frame's ID but the wrong length, and any other traffic do not keep it alive, and the
        timeout (``plant_timeout_s``, monotonic clock) is checked after every frame as well as
        on every idle poll, so a flood of frames cannot hold the failsafe off. The silence is
        counted from the last valid plant frame or from the ARM, whichever is later.
        """
        self.start_lockstep()
        recv = self.bus.recv
        while not self.stopping():
            try:
                self._idle = True  # only this receive may be cut short (:meth:`interrupt`)
                msg = recv(timeout=LOCKSTEP_POLL_S)
                self._idle = False
            except _Interrupted:
                break
            except BaseException:
                self._idle = False
                raise
            self.lockstep_poll(msg)
        return self.stats

    def interrupt(self) -> None:
        """From a signal handler in the loop's thread: :meth:`stop`, and when the loop is
        waiting for a frame, end that wait now rather than at its timeout (lockstep: up to
        :data:`LOCKSTEP_POLL_S`, 50 ms of every rig's stop). A Python signal handler runs in
        the main thread between bytecodes, so a raise lands in the receive call and never in
        the middle of a tick; a frame the interrupted receive had read is dropped, as the
        loop ends anyway."""
        self._stop = True
        if self._idle:
            self._idle = False
            raise _Interrupted

    def stopping(self) -> bool:
        """True once asked to stop (:meth:`stop`, a signal) or the parent process is gone."""
        return self._stop or self._parent_lost()

    def start_lockstep(self) -> None:
        """Lockstep: the first NODE_STATUS, and the watchdog's clocks start now (monotonic).

        The start of :meth:`run_lockstep`; a node host (:mod:`firmware_sim.host`) calls it,
        then :meth:`lockstep_poll` for each frame and each idle poll, as the loop does.
        """
        node = self.node
        node.send_status()
        self.flush()
        self._timeout_ns = int(self.plant_timeout_s * 1e9)
        now = time.monotonic_ns()
        self._last_plant = self._last_status = now
        self._was_armed = node.state == NodeState.ARMED
        self._seen_plant = False

    def lockstep_poll(self, msg: can.Message | None) -> None:
        """One pass of :meth:`run_lockstep`'s loop: ``msg`` is the frame received (None: the
        receive timed out after :data:`LOCKSTEP_POLL_S`). Takes the frame (the plant's
        liveness, a tick), then the plant-lost watchdog, the idle heartbeat before the plant
        was seen, the node's queued frames out and the stats callback."""
        node = self.node
        now = time.monotonic_ns()
        if msg is not None:
            if msg.arbitration_id == self._sim_status_id:
                if self._plant_paused(msg):
                    self._last_plant = now
                    self._seen_plant = True
            elif self.take_lockstep(msg):
                self._last_plant = now  # a valid tick frame: the plant is alive
                self._last_status = now
                self._seen_plant = True
        armed = node.state == NodeState.ARMED
        if armed and not self._was_armed:
            self._last_plant = max(self._last_plant, now)  # the watchdog starts at the ARM
        self._was_armed = armed
        silent = now - self._last_plant
        if armed and silent > self._timeout_ns:
            log.warning("node %d: no valid plant frame for %.2f s: failsafe", node.node_id,
                        silent / 1e9)
            node.enter_fault(Fault.PLANT_LOST)
        # no plant yet: a slow heartbeat for discovery. Once the plant has been seen, the
        # node speaks only on the plant's ticks (and its failsafe): a wall-clock heartbeat
        # during a load stall would put a frame in the run's log that another run lacks
        if not self._seen_plant and now - self._last_status > _IDLE_NS and silent > _IDLE_NS:
            node.send_status()
            self._last_status = now
        self.flush()
        self._maybe_stats(now)

    def _plant_paused(self, msg: can.Message) -> bool:
        """True for a well-formed SIM_STATUS with state PAUSED (a malformed one is counted)."""
        decoded = self.node.codec.decode(msg)
        if isinstance(decoded, BadFrame):
            self.node.malformed += 1
            return False
        return bool(decoded["state"] == SIM_PAUSED)

    def take_lockstep(self, msg: can.Message) -> bool:
        """Lockstep: one received frame (not ``SIM_STATUS``) into the node: the RX FIFO, the
        main loop, a tick when it was a sensor frame the firmware consumed, then the node's
        queued frames out. Returns True when the node ticked.

        The body of :meth:`run_lockstep`'s loop, also called directly by the in-process mode
        (:mod:`hil.rig.inprocess`) for each frame the in-memory bus delivers.
        """
        node = self.node
        node.receive(msg)
        consumed = node.service()
        ticked = False
        if msg.arbitration_id in self._sensor_ids:
            names = self._tick_names
            for f in consumed:  # any() without a generator per frame
                if f.name in names:
                    node.tick()
                    ticked = True
                    break
        if node.tx or node.tx_last:
            self.flush()
        return ticked

    def close(self) -> None:
        """Shut the bus down (idempotent)."""
        self.bus.shutdown()


def main_node(
    firmware: str,
    node_id: int,
    bus_conn: str,
    *,
    lockstep: bool,
    period_s: float,
    store: Path | None,
    plant_timeout_s: float,
    stats_path: Path | None,
    duration_s: float | None = None,
    options: dict[str, Any] | None = None,
    spin_margin_us: int = 200,
    fifo: int | None = None,
    cpu: int | None = None,
) -> int:
    """Entry point of ``hil mcu``: run until SIGTERM/SIGINT; returns the exit code.

    Real time: ``spin_margin_us`` is the pacer's sleep-then-spin margin (0 = sleep only);
    ``fifo`` a SCHED_FIFO priority and ``cpu`` a CPU to pin to, applied when permitted (what
    was refused is printed and written to the stats file, never hidden).
    """
    node = make_node(firmware, node_id, store=store, period_s=period_s, options=options)
    if node.params.load_error:
        log.warning("node %d: %s", node_id, node.params.load_error)
    if node.params.stale_removed:
        print(f"mcu: node {node_id}: removed temporary files of an interrupted store save: "
              f"{', '.join(node.params.stale_removed)}", flush=True)
    bus = open_bus(bus_conn)
    session = RealtimeSession(fifo, cpus=[cpu] if cpu is not None else None,
                              lock_memory=fifo is not None, hold_latency=fifo is not None)

    def write_stats() -> None:
        assert stats_path is not None
        doc = {**runner.stats.to_json(), "rx_overflow": node.rx_overflow,
               "malformed": node.malformed, "node_overruns": node.overruns,
               "cpu_load_pct": node.cpu_load, "spin_margin_us": spin_margin_us,
               "realtime": session.report.as_dict() if session.report else None,
               "final": not runner.running}
        write_atomic(stats_path, json.dumps(doc, indent=1))

    runner = NodeRunner(node, bus, lockstep=lockstep, plant_timeout_s=plant_timeout_s,
                        record_lateness=stats_path is not None,
                        spin_margin_ns=spin_margin_us * 1000,
                        on_stats=write_stats if stats_path is not None else None)

    def on_signal(signum: int, frame: FrameType | None) -> None:
        runner.interrupt()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    print(f"mcu {firmware} node {node_id} on {bus_conn} "
          f"({'lockstep' if lockstep else f'{1 / period_s:.0f} Hz real time'})", flush=True)
    try:
        if lockstep:
            runner.run_lockstep()
        elif fifo is None and cpu is None:
            runner.run_realtime(duration_s)
        else:
            with session:
                report = session.report
                for note in report.notes if report else ():
                    print(f"mcu: real-time request refused: {note}", flush=True)
                runner.run_realtime(duration_s)
        runner.stop_safe()
    finally:
        runner.running = False
        runner.close()
    if stats_path is not None:
        write_stats()
    return 0


def write_atomic(path: Path, text: str) -> None:
    """Replace ``path`` with ``text`` atomically: a temporary file beside it, then
    ``os.replace``, so a reader (or a node killed mid-write) never sees half a file.

    :raises OSError: the directory is not writable.
    """
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
