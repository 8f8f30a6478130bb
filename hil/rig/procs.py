"""Child processes the orchestrator starts: one role each, logged, ended by PID.

Every process is ``python -m hil.cli <subcommand> ...``, so each part can equally be run by
hand on another machine. Stopping is SIGTERM, a wait, then SIGKILL: no orphans. A child also
dies with its parent (:mod:`hil.lifeline`): the kernel sends it SIGTERM when the orchestrator
dies, even by SIGKILL, and ``$HIL_PARENT_PID`` lets its loop notice the re-parenting.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import TracebackType

from hil.errors import ProcessError
from hil.lifeline import child_env, pdeathsig_preexec, stop_process, wait_exit

__all__ = ["FAILSAFE_GRACE_S", "ManagedProcess", "ProcessGroup", "start_timeout_s",
           "stop_process"]

# stop_process lives in the base layer (the buses stop their hub and relay children with it)


#: ``hil up``: how long the rest of a rig keeps running after one of its processes died, s:
#: longer than the shipped nodes' watchdogs, so each node's own failsafe (outputs safe, the
#: fault told to the ground station) acts before the rig's stop (it overtook the motor
#: module's 50 ms watchdog in about a third of the runs of
#: ``tests/test_stop_statustext.py``, 2026-12-17)
FAILSAFE_GRACE_S = 0.5


def start_timeout_s() -> float:
    """Longest wait for a child to come up, s: ``$HIL_START_TIMEOUT_S``, 60 by default (a
    software-emulated guest needs minutes to start Python)."""
    return float(os.environ.get("HIL_START_TIMEOUT_S", "60"))


class ManagedProcess:
    """One child process with its log file."""

    def __init__(self, role: str, args: list[str], log_path: Path) -> None:
        self.role = role
        self.argv = [sys.executable, "-m", "hil.cli", *args]
        self.log_path = log_path
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def pid(self) -> int | None:
        """The child's PID once started."""
        return self.proc.pid if self.proc else None

    def start(self) -> ManagedProcess:
        """Start the child, stdout and stderr to its log file."""
        with open(self.log_path, "ab") as log:
            env = {**child_env(), "PYTHONUNBUFFERED": "1"}
            self.proc = subprocess.Popen(self.argv, stdout=log, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL, env=env,
                                         preexec_fn=pdeathsig_preexec())
        return self

    def alive(self) -> bool:
        """True while the child runs."""
        return self.proc is not None and self.proc.poll() is None

    def returncode(self) -> int | None:
        """Exit code, None while running."""
        return None if self.proc is None else self.proc.poll()

    def last_line(self) -> str:
        """The last non-empty line of the child's log ("(empty log)" if none)."""
        for line in reversed(self.log_tail(40).splitlines()):
            if line.strip():
                return line.strip()
        return "(empty log)"

    def log_tail(self, lines: int = 15) -> str:
        """The last lines of the child's log."""
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to the child (fault injection)."""
        if self.alive() and self.proc is not None:
            self.proc.send_signal(sig)

    def stop(self, timeout_s: float = 5.0, *, signalled: bool = False) -> int | None:
        """SIGTERM (unless ``signalled``: sent already), wait ``timeout_s``, then SIGKILL.
        Idempotent; returns the exit code."""
        if self.proc is None:
            return None
        return stop_process(self.proc, timeout_s, signalled=signalled)


class ProcessGroup:
    """The processes of one run; stopped in reverse start order."""

    def __init__(self) -> None:
        self.procs: list[ManagedProcess] = []

    def start(self, role: str, args: list[str], log_path: Path) -> ManagedProcess:
        """Start and remember a child."""
        p = ManagedProcess(role, args, log_path).start()
        self.procs.append(p)
        return p

    def by_role(self, role: str) -> ManagedProcess:
        """The child with ``role``."""
        for p in self.procs:
            if p.role == role:
                return p
        raise ProcessError(f"no process with role {role!r}")

    def check(self, *, allow: frozenset[str] = frozenset(), grace_s: float = 0.0) -> None:
        """Raise if a child died (except the roles in ``allow``).

        :param grace_s: when one died, wait this long (s) before raising, the others still
            running: a real-time rig's nodes are their own failsafe (a node whose plant went
            silent drives its outputs safe and reports the fault to the ground station after
            its watchdog, 50 ms for the OS4 motor module), and the rig's stop must not
            overtake that (see :data:`FAILSAFE_GRACE_S`).
        :raises ProcessError: with the dead child's log tail.
        """
        for p in self.procs:
            if p.role in allow:
                continue
            code = p.returncode()
            if code is not None:
                if grace_s > 0:
                    time.sleep(grace_s)
                raise ProcessError(f"{p.role} (pid {p.pid}) exited with code {code}: "
                                   f"{p.last_line()} (log {p.log_path})")

    def stop_all(self, timeout_s: float = 5.0, *, first: tuple[str, ...] = (),
                 only_first: bool = False) -> dict[str, int | None]:
        """Stop every child, newest first, except that roles starting with one of ``first``
        go before all others (``only_first``: stop just those); the exit codes by role.
        Stopping a stopped child again is harmless (its code is returned again)."""
        order = sorted(reversed(self.procs), key=lambda p: not p.role.startswith(first))
        if only_first:
            order = [p for p in order if first and p.role.startswith(first)]
        told = set()
        for p in order:  # the ``first`` group is told at once, so none outlives its peers
            if p.role.startswith(first) and first and p.alive():
                p.kill(signal.SIGTERM)
                told.add(p.role)
        return {p.role: p.stop(timeout_s, signalled=p.role in told) for p in order}

    def wait_exit(self, role: str, timeout_s: float) -> int | None:
        """Wait up to ``timeout_s`` (s) for ``role`` to exit by itself; its exit code, or None
        while it runs or when no child has that role (see :func:`hil.lifeline.wait_exit`)."""
        p = next((p for p in self.procs if p.role == role), None)
        return None if p is None or p.proc is None else wait_exit(p.proc, timeout_s)

    def wait_output(self, role: str, text: str, timeout_s: float | None = None) -> None:
        """Wait until ``role``'s log contains ``text`` (default wait :func:`start_timeout_s`).

        :raises ProcessError: the child died or the text did not appear in time.
        """
        p = self.by_role(role)
        timeout_s = start_timeout_s() if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in p.log_tail(200):
                return
            if not p.alive():
                raise ProcessError(f"{role} exited with code {p.returncode()}: "
                                   f"{p.last_line()} (log {p.log_path})")
            time.sleep(0.02)
        raise ProcessError(f"{role} did not report {text!r} within {timeout_s} s")

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop_all()
