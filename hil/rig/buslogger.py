"""The run's CAN logger: every frame on the bus, stamped with the simulated step (lockstep) or
the monotonic clock (real time), kept for ``can.log`` (:class:`BusLogger`).

Used by the multi-process rig (:mod:`hil.rig.orchestrator`, its own thread on its own bus
connection) and the in-process mode (:mod:`hil.rig.inprocess`, fed frame by frame).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import can

from hil.protocol.codec import Codec
from hil.rig.outputs import LoggedFrame

__all__ = ["BusLogger"]


class BusLogger:
    """Records every frame on the bus in a thread; stamps them with the simulated step.

    In lockstep the stamp is ``step · period`` (the plant's step, from MOTOR_SPEED sequence
    numbers and SIM_STATUS), so the log is the same on every run; in real time it is the
    monotonic time since :meth:`start_recording` (``t0_ns``, CLOCK_MONOTONIC).

    Recorded frames are kept in :attr:`frames` (``keep``) and/or handed to ``sink`` (called
    in the logger's thread; ``hil up`` streams them to ``can.log`` so memory stays flat).
    """

    def __init__(self, bus: can.BusABC, period_s: float, lockstep: bool) -> None:
        self.bus = bus
        self.period_s = period_s
        self.lockstep = lockstep
        self.frames: list[LoggedFrame] = []
        self.recording = False
        self.step = 0
        self._t0 = time.monotonic_ns()
        self._held = False
        self.keep = True
        self.sink: Callable[[LoggedFrame], None] | None = None
        self._stop = threading.Event()
        # frames whose 16-bit seq is the plant step (the lockstep clock of each plant family)
        codec = Codec()
        names = {m.name for m in codec.messages}
        self._seq_bases = {codec.frame_id(n, 0) for n in ("MOTOR_SPEED", "CMG_SAMPLE")
                           if n in names}
        self._status_id = codec.frame_id("SIM_STATUS", 0)
        self._node_status_base = codec.frame_id("NODE_STATUS", 0)
        self.node_status: dict[int, tuple[int, int]] = {}
        self.sim_status: tuple[int, int] = (-1, -1)  # (state, step) of the last SIM_STATUS
        self._last_status_data = b""
        self._stamp_step, self._stamp = -1, 0.0  # lockstep: the last step and its stamp, s
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._run, name="bus-logger", daemon=True)

    def start(self) -> None:
        """Start the receiving thread."""
        self._thread.start()

    def start_recording(self, *, hold: bool = False) -> int:
        """Keep frames from now on (setup traffic before is not part of the run); returns
        the CLOCK_MONOTONIC reading (ns) that is the run's time 0 in real time.

        :param hold: real time: the plant is held at its initial state (the t = 0 actions
            run first); frames are stamped 0 until :meth:`release` fixes time 0.
        """
        self._t0 = time.monotonic_ns()
        self._held = hold
        self.recording = True
        return self._t0

    def release(self) -> int:
        """Real time: the plant starts now; time 0 of the stamps (CLOCK_MONOTONIC ns)."""
        with self._cond:
            self._t0 = time.monotonic_ns()
            self._held = False
        return self._t0

    #: Lockstep: pause after draining the bus, s. Frames then arrive in batches, one wake-up
    #: for dozens of frames instead of one each (the logger stamps by step, not by time, and a
    #: hilmesh FIFO holds ~30,000 frames); real time never pauses.
    BATCH_PAUSE_S = 0.001

    #: The thread's receive timeout, s: how late it notices :meth:`close` (100 idle wake-ups
    #: a second cost nothing measurable; at 50 ms they were 35 ms of every run's stop).
    POLL_S = 0.01

    def _run(self) -> None:
        recv = self.bus.recv
        while not self._stop.is_set():
            msg = recv(timeout=self.POLL_S)
            if msg is None:
                continue
            with self._cond:
                status = False
                while msg is not None:
                    status |= self.take(msg)
                    msg = recv(timeout=0.0)
                if status:  # waiters run once the lock is released: one wake-up per batch
                    self._cond.notify_all()
            if self.lockstep:
                self._stop.wait(self.BATCH_PAUSE_S)

    def take(self, msg: can.Message) -> bool:
        """Account for one frame; True when it was a new ``SIM_STATUS`` (:attr:`sim_status`
        changed: waiters to notify).

        The thread calls it with the condition's lock held (and notifies once per batch).
        The in-process mode's bus delivers each frame here directly, in the one thread that
        also reads what the logger keeps (:meth:`start` is then never called): no lock is
        taken and no one waits on the condition (:meth:`stop_recording_at` of that thread
        finds its answer at once)."""
        aid = msg.arbitration_id
        status = None
        if aid & ~0xF in self._seq_bases and len(msg.data) >= 2:
            seq = msg.data[0] | msg.data[1] << 8
            delta = (seq - self.step) & 0xFFFF  # unwrap the 16-bit sequence number
            self.step += delta if delta < 0x8000 else delta - 0x10000
        elif aid == self._status_id and len(msg.data) >= 5:
            self.step = int.from_bytes(bytes(msg.data[1:5]), "little")
            status = (msg.data[0], self.step)
        elif aid & ~0xF == self._node_status_base and len(msg.data) >= 1:
            self.node_status[aid & 0xF] = (msg.data[0] & 0xF, msg.data[0] >> 4)
        if status is not None:
            data = bytes(msg.data)
            if data == self._last_status_data:
                return False  # a paused plant's liveness repeat: keep the first only
            self._last_status_data = data
        if self.recording:
            if self.lockstep:
                step = self.step
                if step != self._stamp_step:  # the stamp of a step, computed once per step
                    self._stamp_step, self._stamp = step, round(step * self.period_s, 9)
                t = self._stamp
            else:
                t = round(0.0 if self._held else (time.monotonic_ns() - self._t0) / 1e9, 9)
            frame = LoggedFrame(t, self.step, msg)
            if self.keep:
                self.frames.append(frame)
            if self.sink is not None:
                self.sink(frame)
        if status is not None:
            self.sim_status = status
            return True
        return False

    def stop_recording_at(self, step: int, timeout_s: float = 5.0) -> None:
        """Stop recording once this logger has seen the plant pause at ``step`` (so the log
        ends at the same frame on every lockstep run)."""
        with self._cond:
            self._cond.wait_for(lambda: self.sim_status[1] >= step and self.sim_status[0] != 0,
                                timeout_s)
            self.recording = False

    def close(self) -> None:
        """Stop the thread and shut the bus (idempotent)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self.bus.shutdown()
