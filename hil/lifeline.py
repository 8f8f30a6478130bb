"""Children die with their parent: ``PR_SET_PDEATHSIG`` plus a parent-liveness check.

A rig process (plant, MCU, gateway, hub) started by the orchestrator must not outlive it: an
orphan under PID 1 keeps the motor powered and the gateway's setpoint keep-alives going. Two
mechanisms, because each alone has a hole:

- :func:`pdeathsig_preexec` (Linux) runs in the child between ``fork`` and ``exec`` and asks the
  kernel for ``SIGTERM`` when the parent dies (``prctl(PR_SET_PDEATHSIG)``; it survives
  ``exec``). SIGTERM, not SIGKILL, so the child takes its clean stop path (an MCU drives its
  outputs to the safe value and says so on the bus). If the parent died before the ``prctl``
  took effect the child exits at once. The kernel fires it when the parent *thread* that
  started the child exits: start rig processes from a thread that lives as long as the rig
  (the orchestrator starts them from its main thread).
- :class:`ParentWatch` is the liveness check a long-running child polls from its own loop: the
  parent's PID is passed in ``$HIL_PARENT_PID``; once ``getppid()`` differs the parent is gone
  (the child was re-parented to PID 1 or a subreaper) and the loop stops itself. It covers a
  child whose SIGTERM handler was replaced, or a platform without ``prctl``.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable

__all__ = ["PARENT_ENV", "ParentWatch", "child_env", "pdeathsig_preexec", "stop_process",
           "wait_exit"]

#: Environment variable naming the PID the child must outlive no longer than a poll period.
PARENT_ENV = "HIL_PARENT_PID"
_PR_SET_PDEATHSIG = 1


def _prctl() -> Callable[..., int] | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn: Callable[..., int] = libc.prctl
    except (OSError, AttributeError):
        return None
    return fn


def pdeathsig_preexec(sig: int = signal.SIGTERM) -> Callable[[], None] | None:
    """A ``preexec_fn`` for :class:`subprocess.Popen`: the child gets ``sig`` when this process
    dies. None where ``prctl`` is unavailable (then :class:`ParentWatch` alone applies).

    The libc function is resolved here, in the parent, so the child (which may be forked from a
    multi-threaded parent) only makes the system calls ``prctl`` and ``getppid``.
    """
    prctl = _prctl()
    if prctl is None:
        return None
    parent = os.getpid()

    def preexec() -> None:
        prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
        if os.getppid() != parent:  # the parent died before prctl took effect
            os._exit(128 + int(sig))

    return preexec


def child_env(env: dict[str, str] | None = None) -> dict[str, str]:
    """``env`` (default ``os.environ``) with :data:`PARENT_ENV` set to this process's PID."""
    return {**(os.environ if env is None else env), PARENT_ENV: str(os.getpid())}


class ParentWatch:
    """Polls whether the parent named in ``$HIL_PARENT_PID`` is still this process's parent.

    :param poll_s: least time between two ``getppid`` calls, s (monotonic clock).
    :param parent: the expected parent PID; default from the environment (no variable: the
        process was started by hand, and :meth:`lost` is always False).
    """

    def __init__(self, poll_s: float = 0.1, parent: int | None = None) -> None:
        if parent is None:
            text = os.environ.get(PARENT_ENV, "")
            parent = int(text) if text.isdigit() else None
        self.parent = parent
        self.poll_ns = int(poll_s * 1e9)
        self._next = 0
        self._lost = False

    def lost(self) -> bool:
        """True once the expected parent is no longer this process's parent (sticky)."""
        if self._lost or self.parent is None:
            return self._lost
        now = time.monotonic_ns()
        if now >= self._next:
            self._next = now + self.poll_ns
            self._lost = os.getppid() != self.parent
        return self._lost


def stop_process(proc: subprocess.Popen[bytes], timeout_s: float = 5.0, *,
                 signalled: bool = False) -> int:
    """End a child we started: SIGTERM, wait ``timeout_s``, then SIGKILL; its exit code.

    :param signalled: the caller already sent the SIGTERM: only wait (a second SIGTERM that
        arrives while the child's interpreter is exiting, its Python handlers already reset
        to the default, kills it with -15 instead of the clean exit it was making).
    """
    if proc.poll() is None:
        if not signalled:
            proc.terminate()
        if wait_exit(proc, timeout_s) is None:
            proc.kill()
            proc.wait()
    return proc.returncode


def wait_exit(proc: subprocess.Popen[bytes], timeout_s: float) -> int | None:
    """Wait up to ``timeout_s`` (s, monotonic) for our child ``proc`` to exit; its exit code,
    or None when it still runs.

    :meth:`subprocess.Popen.wait` with a timeout polls: it sleeps 0.5 ms, then twice as long
    each time up to 50 ms, so it notices an exit up to 50 ms late (a rig's stop waits on
    three or four children in turn). Here the wait is on the child's pidfd (Linux >= 5.3),
    which becomes readable the moment the child exits; elsewhere it falls back to
    :meth:`~subprocess.Popen.wait`.
    """
    code = proc.poll()
    if code is not None:
        return code
    pidfd_open = getattr(os, "pidfd_open", None)
    fd = -1
    if pidfd_open is not None:
        with contextlib.suppress(OSError):  # ENOSYS (old kernel), EMFILE
            fd = pidfd_open(proc.pid)
    if fd < 0:
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None
    try:
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            if select.select([fd], [], [], left)[0]:
                break
    finally:
        os.close(fd)
    return proc.poll()
