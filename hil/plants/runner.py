"""The plant process: a plant model on the bus, in real time or in lockstep.

Lockstep (deterministic): the plant starts paused at step 0 and runs only when the orchestrator
sends ``SIM_CONTROL(command=1, step=N)``. For each step k < N it sends the sensor frames of
sample k, waits until every actuator frame the model needs has arrived *for sample k* (matched
on the echoed sequence number), applies them, integrates one period and moves on; at N it
announces ``SIM_STATUS(paused, N)`` and repeats it every 100 ms while paused, so the nodes'
watchdogs can tell a paused plant from a dead one (loggers keep only the first of identical
repeats, which keeps the log deterministic). The same scenario twice gives the same frames in
the same order.

Real time: after the start command the plant ticks on absolute monotonic deadlines, applying
the latest actuator frames, integrating one period and sending the new sample each tick. An
actuator that stops updating is treated as a real driver treats signal loss: after
``model.actuator_timeout_periods`` sample periods without its frame (a plant parameter, default
50; see :class:`hil.plants.base.PlantModel`) the model puts that input in its safe state (duty 0),
the plant logs one line (``plant: actuator MOTOR_PWM node 1 lost ...``) and counts it in
``actuator_timeouts`` of its stats file (``--record plant.csv`` → ``plant_stats.json``, written
at each loss and at exit). A frame arriving again resumes the drive (and is logged).
"""

from __future__ import annotations

import csv
import json
import logging
import os
import signal
import time
from pathlib import Path
from types import FrameType
from typing import IO, Any

import can
from can.typechecking import CanFilter

from firmware_sim.lateness import LatenessHistogram
from hil.bus.connection import batch_sender, open_bus
from hil.errors import BusTimeoutError, ConfigError
from hil.lifeline import ParentWatch
from hil.plants.base import PlantModel, SensorFrame
from hil.protocol.codec import BadFrame, Codec, Frame
from hil.timing import Pacer

__all__ = ["PlantRunner", "SimCommand", "SimState"]

log = logging.getLogger(__name__)


class SimCommand:
    """SIM_CONTROL.command values."""

    RUN_UNTIL = 1
    STOP = 2
    QUERY = 3


class SimState:
    """SIM_STATUS.state values."""

    RUNNING = 0
    PAUSED = 1
    FINISHED = 2


FREE_RUN = 0xFFFFFFFF
RECORD_BLOCK = 1000  # plant.csv rows written per block
#: Lockstep: rows held in memory before they are written (a multiple of RECORD_BLOCK, written
#: block by block, so the record rotates at the same rows as in real time). The CSV text of a
#: row costs 5-17 µs (6-22 columns; 2-vCPU AMD EPYC, 2026-12-18), and a lockstep step waits
#: for the plant: held, the text is written when the run ends (or this many rows are held:
#: ~10 MB for 17 columns), not inside the timeline. A plant killed by SIGKILL loses at most
#: this many rows.
LOCKSTEP_RECORD_ROWS = 16 * RECORD_BLOCK
#: Default bound of the record file, MB (10^6 bytes): ``$HIL_PLANT_CSV_MAX_MB``, else 256. A
#: 1 kHz ``hil up`` writes ~113 MB/h; at the bound the file is rotated to ``<name>.1`` (the
#: previous ``.1`` is dropped) and a fresh file with the header starts, so the record takes at
#: most twice the bound. 0 = unbounded.
DEFAULT_RECORD_MAX_MB = 256.0


def record_max_mb_default() -> float:
    """The record bound, MB: ``$HIL_PLANT_CSV_MAX_MB`` if set (a number >= 0), else 256.

    :raises ConfigError: the variable is not a number >= 0.
    """
    text = os.environ.get("HIL_PLANT_CSV_MAX_MB", "")
    if not text:
        return DEFAULT_RECORD_MAX_MB
    try:
        v = float(text)
    except ValueError:
        v = -1.0
    if not 0 <= v < 1e9:
        raise ConfigError(f"HIL_PLANT_CSV_MAX_MB={text!r}: need a number of MB >= 0")
    return v
PAUSED_HEARTBEAT_S = 0.1


class PlantRunner:
    """Runs ``model`` on ``bus`` with sample period ``period_s``.

    :param barrier_timeout_s: lockstep: wall time to wait for a step's actuator frames before
        giving up (the process exits non-zero so the orchestrator sees it).
    :param record: CSV file for the true signals, one row per step (None: no record).
    :param record_max_mb: bound of ``record``, MB; rotated to ``<record>.1`` when reached
        (see :data:`DEFAULT_RECORD_MAX_MB`; None: that default, 0: unbounded).
    """

    def __init__(
        self,
        model: PlantModel,
        bus: can.BusABC,
        period_s: float,
        *,
        barrier_timeout_s: float = 5.0,
        record: Path | None = None,
        latency_log: Path | None = None,
        record_max_mb: float | None = None,
    ) -> None:
        self.model = model
        mb = record_max_mb_default() if record_max_mb is None else record_max_mb
        if not 0 <= mb < 1e9:
            raise ConfigError(f"record bound must be 0..1e9 MB (0 = unbounded), got {mb}")
        self.record_max_bytes = int(mb * 1e6)
        #: times the record was rotated to ``<record>.1``
        self.record_rotations = 0
        self.bus = bus
        self._send_many = batch_sender(bus)
        self.period_s = period_s
        self.barrier_timeout_s = barrier_timeout_s
        self.codec = Codec()
        self.step = 0
        self.run_until = 0
        self.malformed = 0
        self.barrier_waits = 0
        #: real time: actuator inputs lost (stopped updating) and put in their safe state
        self.actuator_timeouts = 0
        self._act_keys = model.actuator_keys()
        self._act_last: dict[tuple[str, int], int] = {}  # key → step of its last frame
        self._act_lost: set[tuple[str, int]] = set()
        #: real time: the plant's own pacing (None in lockstep): wake-up lateness (ns), overruns
        #: and skipped periods of its deadline loop
        self._pacer: Pacer | None = None
        self._lateness: LatenessHistogram | None = None
        self._stats_path = (None if record is None
                            else record.with_name(record.stem + "_stats.json"))
        self._stop = False
        self._parent = ParentWatch()  # the orchestrator gone: stop (see hil.lifeline)
        self._record_path = record
        self._latency_path = latency_log
        self._latency: list[tuple[str, str, int, int, int]] = []  # dir, frame, node, seq, ns
        self._record_file: IO[str] | None = None
        self._writer: Any = None  # a csv.writer
        self._fields: list[str] = []
        self._rows: list[list[Any]] = []
        #: rows held before they are written: RECORD_BLOCK, LOCKSTEP_RECORD_ROWS once the
        #: plant runs in lockstep (:meth:`announce`)
        self.record_hold = RECORD_BLOCK
        self._ctl_id = self.codec.frame_id("SIM_CONTROL", 0)
        names = {name for name, _ in model.actuator_keys()} | set(model.barrier_frames())
        self._masks = {name: self.codec.seq_mask(name) for name in names}
        bases = {self.codec.frame_id(name, 0) for name in names}
        filters: list[CanFilter] = [
            {"can_id": b, "can_mask": 0x7F0, "extended": False} for b in sorted(bases)
        ]
        filters.append({"can_id": self._ctl_id, "can_mask": 0x7FF, "extended": False})
        bus.set_filters(filters)

    def stop(self, *_: object) -> None:
        """End the run after the current step."""
        self._stop = True

    def _parent_lost(self) -> bool:
        if self._parent.lost():
            log.warning("plant: parent process %s gone: stopping", self._parent.parent)
            self._stop = True
            return True
        return False

    # --- I/O helpers ---------------------------------------------------------------------
    def _send_status(self, state: int) -> None:
        self.bus.send(self.codec.encode("SIM_STATUS", 0, state=state, step=self.step & 0xFFFFFFFF,
                                        period_us=min(65535, round(self.period_s * 1e6))))

    def _send(self, frames: list[SensorFrame]) -> None:
        """One stage's frames: sent together (:func:`hil.bus.connection.batch_sender`), or
        one by one when the latency log stamps each as it leaves."""
        encode = self.codec.encode
        if self._send_many is not None and self._latency_path is None:
            self._send_many([encode(sf.name, sf.node, **sf.signals) for sf in frames])
            return
        for sf in frames:
            self.bus.send(encode(sf.name, sf.node, **sf.signals))
            if self._latency_path is not None and "seq" in sf.signals:
                self._latency.append(("tx", sf.name, sf.node, sf.signals["seq"],
                                      time.monotonic_ns()))

    def _apply_timed(self, f: Frame) -> None:
        """Real time: apply an actuator frame, noting its arrival for the latency log."""
        if self._latency_path is not None and "seq" in f.signals:
            self._latency.append(("rx", f.name, f.node, f.signals["seq"], time.monotonic_ns()))
        if self.model.apply(f):
            key = (f.name, f.node)
            if key in self._act_keys:
                self._act_last[key] = self.step
                if key in self._act_lost:
                    self._act_lost.discard(key)
                    log.warning("plant: actuator %s node %d back at step %d", *key, self.step)
                    print(f"plant: actuator {key[0]} node {key[1]} back at step {self.step}",
                          flush=True)

    def _check_actuators(self) -> None:
        """Real time: an actuator silent for ``actuator_timeout_periods`` → its safe state."""
        limit = self.model.actuator_timeout_periods
        if not limit:
            return
        for key, last in self._act_last.items():
            if key in self._act_lost or self.step - last < limit:
                continue
            self._act_lost.add(key)
            self.actuator_timeouts += 1
            safe = self.model.actuator_lost(*key)
            what = "output to its safe value" if safe else "the model holds its last value"
            # one line, with the monotonic time (ns) for cross-process latency figures
            print(f"plant: actuator {key[0]} node {key[1]} lost: no frame for {self.step - last} "
                  f"periods at step {self.step}: {what} (t_mono_ns={time.monotonic_ns()})",
                  flush=True)
            self.write_stats()

    def stats(self) -> dict[str, object]:
        """The plant's counters (frames malformed, barrier waits, actuator timeouts); in real
        time also ``pacing``: ticks, overruns, skipped periods and the wake-up lateness
        percentiles (ns) of its deadline loop, as the MCU nodes' ``--stats`` report them."""
        out: dict[str, object] = {
            "step": self.step, "malformed": self.malformed,
            "barrier_waits": self.barrier_waits,
            "actuator_timeouts": self.actuator_timeouts,
            "actuator_timeout_periods": self.model.actuator_timeout_periods,
            "record_rotations": self.record_rotations,
            "actuators_lost": sorted(f"{n}:{i}" for n, i in self._act_lost)}
        if self._pacer is not None and self._lateness is not None:
            h = self._lateness
            out["pacing"] = {
                "ticks": h.count, "overruns": self._pacer.overruns,
                "skipped": self._pacer.skipped,
                "lateness_ns": {"p50": h.percentile(0.5), "p90": h.percentile(0.9),
                                "p99": h.percentile(0.99), "p999": h.percentile(0.999),
                                "max": h.max_ns}}
        return out

    def write_stats(self) -> None:
        """Write :meth:`stats` to the stats file (atomically; no file without ``record``)."""
        if self._stats_path is None:
            return
        tmp = self._stats_path.with_name(self._stats_path.name + ".tmp")
        tmp.write_text(json.dumps(self.stats(), indent=1))
        os.replace(tmp, self._stats_path)

    def _record(self) -> None:
        if self._record_path is None:
            return
        truth = self.model.truth()
        if self._writer is None:
            self._record_file = open(self._record_path, "w", newline="")  # noqa: SIM115
            self._writer = csv.writer(self._record_file)
            self._fields = list(truth)
            self._writer.writerow(["step", "t", *self._fields])
        # rows go out in blocks: one csv call per RECORD_BLOCK steps (a lockstep step is
        # ~100 µs, and a DictWriter row cost ~6 µs of it), held longer in lockstep
        self._rows.append([self.step, round(self.step * self.period_s, 9),
                           *map(truth.__getitem__, self._fields)])
        if len(self._rows) >= self.record_hold:
            self._flush_rows()

    def _flush_rows(self) -> None:
        """Write the held rows, RECORD_BLOCK at a time, rotating the record at its bound."""
        rows, self._rows = self._rows, []
        if self._writer is None:
            return
        for k in range(0, len(rows), RECORD_BLOCK):
            self._writer.writerows(rows[k:k + RECORD_BLOCK])
            f = self._record_file
            if self.record_max_bytes and f is not None and f.tell() >= self.record_max_bytes:
                self._rotate_record()

    def _rotate_record(self) -> None:
        """``record`` → ``record.1`` (replacing it); a new ``record`` starts with the header."""
        assert self._record_file is not None and self._record_path is not None
        self._record_file.close()
        os.replace(self._record_path, self._record_path.with_name(self._record_path.name + ".1"))
        self.record_rotations += 1
        self._record_file = open(self._record_path, "w", newline="")  # noqa: SIM115
        self._writer = csv.writer(self._record_file)
        self._writer.writerow(["step", "t", *self._fields])

    def _handle(self, msg: can.Message) -> Frame | None:
        f = self.codec.decode(msg)
        if isinstance(f, BadFrame):
            self.malformed += 1
            return None
        if f.name == "SIM_CONTROL":
            cmd = f["command"]
            if cmd == SimCommand.RUN_UNTIL:
                self.run_until = f["step"]
            elif cmd == SimCommand.STOP:
                self._stop = True
            elif cmd == SimCommand.QUERY:
                running = self.step < self.run_until
                self._send_status(SimState.RUNNING if running else SimState.PAUSED)
            return None
        return f

    # --- lockstep --------------------------------------------------------------------------
    def run_lockstep(self) -> None:
        """Step on command, waiting for each step's actuator frames (see the module doc)."""
        self.announce()
        next_beat = time.monotonic() + PAUSED_HEARTBEAT_S
        while not self._stop and not self._parent_lost():
            if self.step >= self.run_until:
                msg = self.bus.recv(timeout=0.05)
                if msg is not None:
                    self._handle(msg)
                now = time.monotonic()
                if now >= next_beat:  # liveness for the nodes' watchdogs while paused
                    next_beat = now + PAUSED_HEARTBEAT_S
                    self._send_status(SimState.PAUSED)
                continue
            next_beat = time.monotonic() + PAUSED_HEARTBEAT_S
            self.step_lockstep()
        self._send_status(SimState.FINISHED)

    def step_lockstep(self) -> None:
        """One lockstep step: record, send each stage's frames and wait at its barrier, then
        integrate one period; announce ``SIM_STATUS(paused)`` on reaching ``run_until``.

        The body of :meth:`run_lockstep`'s loop, also driven directly by the in-process mode
        (:mod:`hil.rig.inprocess`). A stop asked during a stage ends the step there.
        """
        self._record()
        for frames, keys in self.model.stages(self.step):
            self._send(frames)
            self._barrier(keys)
            if self._stop:
                return
        self.model.advance(self.period_s)
        self.step += 1
        if self.step == self.run_until:
            self._send_status(SimState.PAUSED)

    def announce(self) -> None:
        """Lockstep: send ``SIM_STATUS(paused)`` now (what :meth:`run_lockstep` does first),
        and hold the record's rows until the run ends (:data:`LOCKSTEP_RECORD_ROWS`)."""
        self.record_hold = LOCKSTEP_RECORD_ROWS
        self._send_status(SimState.PAUSED)

    def take_commands(self) -> None:
        """Handle the frames already waiting (``SIM_CONTROL``...), without waiting."""
        while (msg := self.bus.recv(timeout=0)) is not None:
            self._handle(msg)

    def _barrier(self, keys: frozenset[tuple[str, int]]) -> None:
        missing = set(keys)
        deadline = time.monotonic() + self.barrier_timeout_s
        while missing and not self._stop:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise BusTimeoutError(
                    f"lockstep: step {self.step}: no {sorted(missing)} within "
                    f"{self.barrier_timeout_s} s"
                )
            msg = self.bus.recv(timeout=remaining)
            if msg is None:
                continue
            f = self._handle(msg)
            if f is None:
                continue
            key = (f.name, f.node)
            if key in missing and f.signals.get("seq") == self.step & self._masks[f.name]:
                self.model.apply(f)
                missing.discard(key)
            else:
                self.barrier_waits += 1  # a stale frame (earlier step) or not awaited: ignore

    # --- real time ---------------------------------------------------------------------------
    def run_realtime(self, duration_s: float | None = None, *, autostart: bool = False) -> None:
        """Tick on absolute deadlines after the start command (or at once with autostart)."""
        self._send_status(SimState.PAUSED)
        while not autostart and not self._stop and self.run_until == 0 \
                and not self._parent_lost():
            msg = self.bus.recv(timeout=0.05)
            if msg is not None:
                self._handle(msg)
        pacer = Pacer(round(self.period_s * 1e9))
        hist = LatenessHistogram()
        self._pacer, self._lateness = pacer, hist
        limit = None if duration_s is None else round(duration_s / self.period_s)
        self._record()
        self._send(self.model.sample(self.step))
        while not self._stop and (limit is None or self.step < limit) \
                and not self._parent_lost():
            while (rem := pacer.remaining_ns() - pacer.spin_margin_ns) > 0:
                msg = self.bus.recv(timeout=rem / 1e9)
                if msg is not None and (f := self._handle(msg)) is not None:
                    self._apply_timed(f)
            hist.add(pacer.wait())
            while (msg := self.bus.recv(timeout=0)) is not None:
                if (f := self._handle(msg)) is not None:
                    self._apply_timed(f)
            self._check_actuators()
            self.model.advance(self.period_s)
            self.step += 1
            self._record()
            self._send(self.model.sample(self.step))
            if self.step % 100 == 0:
                self._send_status(SimState.RUNNING)
        self._send_status(SimState.FINISHED)

    def close(self) -> None:
        """Flush the record and the latency log, and shut the bus (idempotent)."""
        if self._latency_path is not None and self._latency:
            with open(self._latency_path, "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(["dir", "frame", "node", "seq", "t_ns"])
                w.writerows(self._latency)
            self._latency = []
        if self._record_file is not None:
            self._flush_rows()
            self._record_file.close()
            self._record_file = None
        self.write_stats()
        self.bus.shutdown()


def main_plant(
    model: PlantModel,
    bus_conn: str,
    *,
    period_s: float,
    lockstep: bool,
    record: Path | None,
    duration_s: float | None = None,
    autostart: bool = False,
    latency_log: Path | None = None,
    record_max_mb: float | None = None,
) -> int:
    """Entry point of ``hil plant``; returns the exit code."""
    runner = PlantRunner(model, open_bus(bus_conn), period_s, record=record,
                         latency_log=latency_log, record_max_mb=record_max_mb)

    def on_signal(signum: int, frame: FrameType | None) -> None:
        runner.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    print(f"plant {model.name} on {bus_conn} at {1 / period_s:.0f} Hz "
          f"({'lockstep' if lockstep else 'real time'})", flush=True)
    try:
        if lockstep:
            runner.run_lockstep()
        else:
            runner.run_realtime(duration_s, autostart=autostart)
    except BusTimeoutError as exc:
        log.error("%s", exc)
        print(f"error: {exc}", flush=True)
        return 3
    finally:
        runner.close()
    return 0
