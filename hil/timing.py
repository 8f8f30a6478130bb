"""Pacing on absolute deadlines of the monotonic clock.

A loop that sleeps "one period" after its work drifts by the work's duration; a loop that
waits for ``t0 + k·period`` does not. :class:`Pacer` waits with a hybrid strategy: sleep until
``spin_margin_ns`` before the deadline, then spin on the clock (the kernel's sleep overshoots by
50–700 µs on a shared VM; spinning the last few hundred µs removes most of it).
Missed deadlines are counted as overruns; when more than one whole period is lost the pacer
skips ahead (counted in ``skipped``) instead of bursting to catch up.

:class:`RealtimeSession` optionally raises the process to ``SCHED_FIFO``, pins it to CPUs, locks
its memory (``mlockall``) and holds ``/dev/cpu_dma_latency`` at 0, each only when permitted; what
could not be done is stated in :attr:`RealtimeReport.notes`, never silently skipped. At a
real-time priority the pacer never busy-waits without sleeping: its spin phase is capped at half a
period, and an overrunning loop sleeps ``rt_min_sleep_ns`` per tick, because a FIFO task that
never blocks is throttled by the kernel (``sched_rt_runtime_us``: ~50 ms stalls each second).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import struct
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from types import TracebackType

__all__ = ["Pacer", "RealtimeReport", "RealtimeSession", "is_realtime"]

_RT_POLICIES = frozenset(
    p for p in (getattr(os, "SCHED_FIFO", None), getattr(os, "SCHED_RR", None)) if p is not None
)


def is_realtime(pid: int = 0) -> bool:
    """True when ``pid`` (0 = this process) runs under SCHED_FIFO or SCHED_RR."""
    try:
        return os.sched_getscheduler(pid) in _RT_POLICIES
    except (AttributeError, OSError):
        return False


class Pacer:
    """Waits for ``t0 + k·period_ns`` deadlines.

    :param period_ns: tick period, ns.
    :param spin_margin_ns: time before the deadline at which sleeping stops and spinning
        starts, ns (0 = sleep only).
    :param clock: the monotonic clock, ns (injectable for tests).
    :param sleep: the sleep function, s (injectable for tests).
    :param realtime: whether the caller runs at a real-time priority (None = ask the kernel);
        then the spin phase is capped at ``period_ns // 2`` and an overrunning tick sleeps
        ``rt_min_sleep_ns`` so the task always blocks once per tick.
    :param rt_min_sleep_ns: that sleep, ns.
    """

    def __init__(
        self,
        period_ns: int,
        *,
        spin_margin_ns: int = 200_000,
        clock: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
        realtime: bool | None = None,
        rt_min_sleep_ns: int = 50_000,
    ) -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        self.period_ns = period_ns
        self.realtime = is_realtime() if realtime is None else realtime
        margin = max(0, spin_margin_ns)
        self.spin_margin_ns = min(margin, period_ns // 2) if self.realtime else margin
        self.rt_min_sleep_ns = max(1, rt_min_sleep_ns)
        self._clock = clock
        self._sleep = sleep
        self.t0_ns = clock()
        self.k = 0
        self.overruns = 0
        self.skipped = 0

    @property
    def next_deadline_ns(self) -> int:
        """The absolute deadline of the next tick, ns on the monotonic clock."""
        return self.t0_ns + (self.k + 1) * self.period_ns

    def remaining_ns(self) -> int:
        """ns until the next deadline (negative when late)."""
        return self.next_deadline_ns - self._clock()

    def wait(self) -> int:
        """Wait for the next deadline; return the lateness of the wake-up, ns (>= 0)."""
        deadline = self.next_deadline_ns
        now = self._clock()
        if now > deadline:
            self.overruns += 1
            lost = (now - deadline) // self.period_ns
            if lost:
                self.skipped += lost
                self.k += lost
            if self.realtime:  # never run at FIFO priority without blocking once per tick
                self._sleep(self.rt_min_sleep_ns / 1e9)
        else:
            coarse = deadline - self.spin_margin_ns - now
            if coarse > 0:
                self._sleep(coarse / 1e9)
            now = self._clock()
            while now < deadline:
                now = self._clock()
        self.k += 1
        return max(0, now - deadline)


@dataclass(frozen=True)
class RealtimeReport:
    """What :class:`RealtimeSession` obtained; ``notes`` say what was refused and why."""

    policy: str
    priority: int
    cpus: tuple[int, ...] | None
    memory_locked: bool
    latency_hold: bool
    notes: tuple[str, ...] = ()

    @property
    def realtime(self) -> bool:
        """True when the process runs at a real-time policy."""
        return self.policy in ("SCHED_FIFO", "SCHED_RR")

    def as_dict(self) -> dict[str, object]:
        """A JSON-ready dict."""
        return {
            "policy": self.policy,
            "priority": self.priority,
            "cpus": list(self.cpus) if self.cpus is not None else None,
            "memory_locked": self.memory_locked,
            "latency_hold": self.latency_hold,
            "notes": list(self.notes),
        }


_MCL_CURRENT = 1
_MCL_FUTURE = 2


class RealtimeSession:
    """Optional real-time execution for this process; a context manager that restores it.

    Each request is tried and, when refused (no ``CAP_SYS_NICE``, ``RLIMIT_RTPRIO`` 0, no
    ``CAP_IPC_LOCK``, no ``/dev/cpu_dma_latency``...), noted in the report instead of raising.

    :param priority: SCHED_FIFO priority 1–99, or None to keep the current policy.
    :param cpus: CPUs to pin to, or None to keep the affinity.
    :param lock_memory: call ``mlockall(MCL_CURRENT | MCL_FUTURE)``.
    :param hold_latency: hold ``/dev/cpu_dma_latency`` at 0 µs while the session is open.
    """

    def __init__(
        self,
        priority: int | None = None,
        *,
        cpus: Iterable[int] | None = None,
        lock_memory: bool = False,
        hold_latency: bool = False,
    ) -> None:
        if priority is not None and not 1 <= priority <= 99:
            raise ValueError(f"SCHED_FIFO priority must be 1..99, got {priority}")
        self.priority = priority
        self.cpus = tuple(sorted(set(cpus))) if cpus is not None else None
        self.lock_memory = lock_memory
        self.hold_latency = hold_latency
        self.report: RealtimeReport | None = None
        self._saved_policy: tuple[int, int] | None = None
        self._saved_affinity: set[int] | None = None
        self._locked = False
        self._latency_fd: int | None = None

    def start(self) -> RealtimeReport:
        """Apply what was asked and permitted; return the report (also ``self.report``)."""
        notes: list[str] = []
        if self.cpus is not None:
            try:
                self._saved_affinity = os.sched_getaffinity(0)
                os.sched_setaffinity(0, self.cpus)
            except (AttributeError, OSError, ValueError) as exc:
                self._saved_affinity = None
                notes.append(f"CPU affinity {list(self.cpus)} not set: {exc}")
        if self.lock_memory:
            try:
                libc = ctypes.CDLL(None, use_errno=True)
                if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
                    raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
                self._locked = True
            except (AttributeError, OSError) as exc:
                notes.append(f"mlockall refused: {exc} (needs CAP_IPC_LOCK or RLIMIT_MEMLOCK)")
        if self.hold_latency:
            try:
                fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
                try:
                    os.write(fd, struct.pack("<i", 0))
                except OSError:
                    os.close(fd)
                    raise
                self._latency_fd = fd
            except OSError as exc:
                notes.append(f"/dev/cpu_dma_latency not held: {exc}")
        if self.priority is not None:
            try:
                self._saved_policy = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
            except (AttributeError, OSError) as exc:
                self._saved_policy = None
                notes.append(
                    f"SCHED_FIFO {self.priority} refused: {exc} "
                    "(needs CAP_SYS_NICE or RLIMIT_RTPRIO); running SCHED_OTHER"
                )
        self.report = self._describe(notes)
        return self.report

    def _describe(self, notes: list[str]) -> RealtimeReport:
        policy, prio = "SCHED_OTHER", 0
        with contextlib.suppress(AttributeError, OSError):
            pol = os.sched_getscheduler(0)
            prio = os.sched_getparam(0).sched_priority
            policy = {
                getattr(os, "SCHED_FIFO", -1): "SCHED_FIFO",
                getattr(os, "SCHED_RR", -1): "SCHED_RR",
            }.get(pol, "SCHED_OTHER")
        cpus: tuple[int, ...] | None = None
        with contextlib.suppress(AttributeError, OSError):
            cpus = tuple(sorted(os.sched_getaffinity(0)))
        return RealtimeReport(
            policy, prio, cpus, self._locked, self._latency_fd is not None, tuple(notes)
        )

    def close(self) -> None:
        """Restore the policy, affinity and memory locking; release the latency hold.

        Idempotent.
        """
        if self._saved_policy is not None:
            pol, prio = self._saved_policy
            self._saved_policy = None
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, pol, os.sched_param(prio))
        if self._saved_affinity is not None:
            saved, self._saved_affinity = self._saved_affinity, None
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, saved)
        if self._locked:
            self._locked = False
            with contextlib.suppress(AttributeError, OSError):
                ctypes.CDLL(None, use_errno=True).munlockall()
        if self._latency_fd is not None:
            fd, self._latency_fd = self._latency_fd, None
            os.close(fd)

    def __enter__(self) -> RealtimeReport:
        return self.start()

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
