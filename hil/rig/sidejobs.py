"""Run-directory files written by a second process while the run writes the others.

A run's report phase has parts that depend only on data the run already has and that no other
part reads: the figures (``report.png``, ``fig6_tracking.png``...) and ``rig.dbc``. Drawn in the
``hil run`` process they add their CPU time to the command's wall time, and the figures first
import matplotlib (about 0.6 s on the 2-vCPU machine, 2026-12-17). :class:`SideJobs` starts
one helper process (``python -m hil.rig.sidejobs``) as the command starts, before it loads the
scenario: the child imports matplotlib and cantools at once, on the core the run's own imports
and the rig's start leave free. Its first job, ``rig.dbc``, comes once the rig is up; the
timeline puts it at idle priority (:meth:`SideJobs.background`) while it computes what the
analysis prepares (float references), and its end gives it its priority back
(:meth:`SideJobs.foreground`, where permitted) to draw each figure the analysis sends while
the run process writes ``can.log``, the time series and ``run.mcap`` on the other core.

A job is a module-level function and its arguments (pickled over the child's stdin; the child
is this package, started by this process, so nothing untrusted is unpickled). The function is
the same one :class:`hil.analysis.InlineJobs` calls directly, so a file is the same byte for
byte whichever process wrote it. Nothing is lost: a job the child did not confirm (it could
not start, died, did not answer in time, or the function cannot be named) is run here; a
job that raised in the child raises :class:`~hil.errors.ProcessError` there, with the child's
error line.

Wire format, parent to child: 4-byte big-endian length, then ``pickle((job_id, "module:name",
args))``; end of input ends the child. Child to parent, the same framing of ``pickle((job_id,
True, return value))`` or ``pickle((job_id, False, "Type: message"))`` per job, in order.
:meth:`SideJobs.submit` gives the return value back (an analysis's float reference computed
while the timeline runs); :meth:`SideJobs.call` drops it.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import pickle
import queue
import struct
import subprocess
import sys
import threading
import traceback
from collections.abc import Callable
from types import TracebackType
from typing import IO, Any

from hil.errors import ProcessError
from hil.lifeline import child_env, pdeathsig_preexec, wait_exit

__all__ = ["SideJobs", "SideResult", "function_ref", "main"]

_LEN = struct.Struct(">I")
#: the child's niceness increment during a timeline where ``SCHED_IDLE`` is refused
#: (:meth:`SideJobs.background`)
NICE = 10
#: modules the child imports before its first job (what the figure and DBC writers load)
PRELOAD = ("matplotlib", "matplotlib.figure", "matplotlib.backends.backend_agg",
           "hil.rig.figures", "hil.protocol.rigdbc")


def function_ref(fn: Callable[..., object]) -> str | None:
    """``"module:qualname"`` of a module-level function, or None when the child could not find
    it by name (a lambda, a local function, a bound method)."""
    mod, name = getattr(fn, "__module__", None), getattr(fn, "__qualname__", "")
    if not mod or not name or "<" in name or "." in name or mod == "__main__":
        return None
    return f"{mod}:{name}"


def _resolve(ref: str) -> Callable[..., object]:
    mod, name = ref.split(":", 1)
    fn = getattr(importlib.import_module(mod), name)
    if not callable(fn):
        raise TypeError(f"{ref} is not callable")
    return fn  # type: ignore[no-any-return]


class _Pending:
    """One job sent to the child: what to run here if the child does not answer."""

    def __init__(self, fn: Callable[..., Any], args: tuple[Any, ...], wanted: bool) -> None:
        self.fn, self.args, self.wanted = fn, args, wanted
        self.answered = False
        self.ok = False
        self.value: Any = None  # the result (ok) or the child's "Type: message" (not ok)


class SideResult:
    """The result of a :meth:`SideJobs.submit` job (or of :class:`hil.analysis.InlineJobs`)."""

    def __init__(self, get: Callable[[], Any]) -> None:
        self._get = get

    def result(self) -> Any:
        """The function's return value; waits for the child, or runs the job here if the
        child is gone without answering.

        :raises ProcessError: the job raised in the child (its type and message).
        """
        return self._get()


class SideJobs:
    """The helper process and the jobs sent to it (see the module doc).

    Use :meth:`start`, then :meth:`call` (a file writer) or :meth:`submit` (a value wanted
    back) for each job, then :meth:`finish` (waits for every job, runs here what the child did
    not do); :meth:`close` (idempotent, also the context exit) ends the child if it still runs.

    :param timeout_s: longest wait for the child's answer to one job, s; then the child is
        ended and the jobs it did not answer run here.
    """

    def __init__(self, proc: subprocess.Popen[bytes] | None, *, timeout_s: float = 120.0) -> None:
        self._proc = proc
        self._timeout_s = timeout_s
        self._next_id = 0
        self._jobs: dict[int, _Pending] = {}
        self._closed = False
        self._gone = proc is None  # the child's output ended (set by the reader thread)
        self._cond = threading.Condition()
        self.ran_here = 0  #: jobs run in this process (no child, or it did not confirm them)
        self.gave_up = False  #: True once a job went unanswered for ``timeout_s``
        self._lowered: str | None = None  # how background() lowered the child, until restored
        # a job's arguments (time series) exceed the pipe's buffer: a thread writes them, so
        # call() returns while the child still works on the previous job; another reads the
        # answers as they come
        self._out: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
        self._threads: list[threading.Thread] = []
        if proc is not None and proc.stdin is not None and proc.stdout is not None:
            self._threads = [
                threading.Thread(target=self._feed, args=(proc.stdin,),
                                 name="hil-sidejobs-feed", daemon=True),
                threading.Thread(target=self._read, args=(proc.stdout,),
                                 name="hil-sidejobs-read", daemon=True)]
            for t in self._threads:
                t.start()

    def _feed(self, stdin: IO[bytes]) -> None:
        with contextlib.suppress(OSError, ValueError):  # the child is gone: the reader sees it
            while (chunk := self._out.get()) is not None:
                stdin.write(chunk)
                stdin.flush()
        with contextlib.suppress(OSError, ValueError):
            stdin.close()  # the child's end of input

    def _read(self, stdout: IO[bytes]) -> None:
        try:
            while (head := _read_exact(stdout, _LEN.size)) is not None:
                body = _read_exact(stdout, _LEN.unpack(head)[0])
                if body is None:
                    break
                job, ok, value = pickle.loads(body)
                with self._cond:
                    p = self._jobs.get(job)
                    if p is not None:
                        p.answered, p.ok, p.value = True, bool(ok), value
                    self._cond.notify_all()
        except (OSError, ValueError, pickle.UnpicklingError, EOFError):
            pass
        finally:
            with self._cond:
                self._gone = True
                self._cond.notify_all()

    @classmethod
    def start(cls, *, timeout_s: float = 120.0) -> SideJobs:
        """Start the child; if it cannot be started, every job runs here at once."""
        try:
            proc: subprocess.Popen[bytes] | None = subprocess.Popen(
                [sys.executable, "-m", "hil.rig.sidejobs"], stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, env=child_env(), preexec_fn=pdeathsig_preexec())
        except OSError:
            proc = None
        return cls(proc, timeout_s=timeout_s)

    def background(self) -> None:
        """Put the child at idle priority (``SCHED_IDLE``; where that is refused, nice
        +:data:`NICE`): what a timeline calls first. In a multi-process lockstep run the rig's
        processes keep both CPUs busy, and the child's jobs (the float references) must only
        fill the gaps: at normal priority they slowed the CMG and OS4 timelines by 15-30 %
        (2-vCPU EPYC, 2026-12-17). Lowering one's own child's priority is always allowed."""
        proc = self._proc
        if proc is None or proc.poll() is not None:
            return
        try:
            os.sched_setscheduler(proc.pid, os.SCHED_IDLE, os.sched_param(0))
            self._lowered = "idle"
        except (AttributeError, OSError):
            with contextlib.suppress(OSError):
                os.setpriority(os.PRIO_PROCESS, proc.pid,
                               os.getpriority(os.PRIO_PROCESS, proc.pid) + NICE)
                self._lowered = "nice"

    def foreground(self) -> bool:
        """The timeline has ended: give the child its normal priority back, so the figures are
        drawn on a CPU of their own even on a machine with other work. Raising a priority
        again needs ``CAP_SYS_NICE`` or a permitting ``RLIMIT_NICE``; where it is refused the
        child stays low (it still gets the CPUs the ended rig left). Returns True when the
        child runs at normal priority (or was never lowered)."""
        proc, how = self._proc, self._lowered
        if proc is None or how is None:
            return True
        try:
            if how == "idle":
                os.sched_setscheduler(proc.pid, os.SCHED_OTHER, os.sched_param(0))
            else:
                os.setpriority(os.PRIO_PROCESS, proc.pid,
                               os.getpriority(os.PRIO_PROCESS, proc.pid) - NICE)
        except (AttributeError, OSError):
            return False
        self._lowered = None
        return True

    @property
    def pid(self) -> int | None:
        """The child's PID (None: no child)."""
        return self._proc.pid if self._proc is not None else None

    def call(self, fn: Callable[..., object], *args: Any) -> None:
        """Send ``fn(*args)`` to the child (its result is dropped, an error raises at
        :meth:`finish`); run it here when that is not possible."""
        self._send(fn, args, wanted=False)

    def submit(self, fn: Callable[..., Any], *args: Any) -> SideResult:
        """Send ``fn(*args)`` to the child; its return value comes back pickled."""
        job = self._send(fn, args, wanted=True)
        if isinstance(job, SideResult):
            return job
        return SideResult(lambda: self._wait(job))

    def _send(self, fn: Callable[..., Any], args: tuple[Any, ...], *, wanted: bool
              ) -> int | SideResult:
        if self._closed:
            raise ProcessError("side jobs already finished")
        ref = function_ref(fn)
        payload = None
        if ref is not None and not self._gone:
            with contextlib.suppress(pickle.PicklingError, TypeError, AttributeError):
                payload = pickle.dumps((self._next_id, ref, args),
                                       protocol=pickle.HIGHEST_PROTOCOL)
        if payload is None:  # no child, or the job cannot go there: here, now
            self.ran_here += 1
            value = fn(*args)
            return SideResult(lambda: value)
        job = self._next_id
        self._next_id += 1
        with self._cond:
            self._jobs[job] = _Pending(fn, args, wanted)
        self._out.put(_LEN.pack(len(payload)) + payload)
        return job

    def _wait(self, job: int) -> Any:
        """The answer to ``job``; run here if the child went without answering it."""
        p = self._jobs[job]
        with self._cond:
            answered = self._cond.wait_for(lambda: p.answered or self._gone, self._timeout_s)
        if not answered:  # a child starved (idle priority on a loaded machine) or stuck:
            self.gave_up = True  # end it; this job and those after it run here
            proc = self._proc
            if proc is not None and proc.poll() is None:
                proc.kill()
            with self._cond:
                self._cond.wait_for(lambda: self._gone, self._timeout_s)
                self._gone = True
        if not p.answered:
            p.answered, p.ok = True, True
            self.ran_here += 1
            p.value = p.fn(*p.args)
        if not p.ok:
            raise ProcessError(f"side job {p.fn.__module__}.{p.fn.__qualname__} failed: "
                               f"{p.value}")
        return p.value

    def finish(self) -> None:
        """Wait for the child's answers and run here the jobs it did not confirm.

        :raises ProcessError: a :meth:`call` job raised in the child (its type and message).
        """
        if self._closed:
            return
        self._closed = True
        self._out.put(None)  # end of input: the child exits after its last job
        errors = []
        for job, p in sorted(self._jobs.items()):
            try:
                self._wait(job)
            except ProcessError as exc:
                if not p.wanted:
                    errors.append(str(exc))
        proc = self._proc
        if proc is not None and wait_exit(proc, self._timeout_s) is None:
            proc.kill()
            proc.wait()
        if errors:
            raise ProcessError("; ".join(errors))

    def close(self) -> None:
        """End the child if it still runs (idempotent); unfinished jobs are dropped."""
        self._closed = True
        proc, self._proc = self._proc, None
        if proc is None:
            return
        self._out.put(None)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for t in self._threads:
            t.join()  # the writer fails and the reader ends once the child is gone
        if proc.stdout is not None:
            with contextlib.suppress(OSError):
                proc.stdout.close()

    def __enter__(self) -> SideJobs:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def _read_exact(f: IO[bytes], n: int) -> bytes | None:
    buf = b""
    while len(buf) < n:
        chunk = f.read(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return buf


def main() -> int:
    """The child: import what the figure and DBC writers load (:data:`PRELOAD`) at once, then
    run each job read from stdin until end of input.

    It starts before the run loads its scenario, so the import (about 0.8 s of CPU on the
    2-vCPU machine, 2026-12-17) fills the core the run's own imports and the rig's start leave
    free instead of coming after the timeline. Its priority is the parent's business
    (:meth:`SideJobs.background`, :meth:`SideJobs.foreground`): idle during a timeline."""
    for mod in PRELOAD:
        with contextlib.suppress(ImportError):  # the job that needs it reports it
            importlib.import_module(mod)
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # a job's prints must not mix with the answers
    while (head := _read_exact(stdin, _LEN.size)) is not None:
        body = _read_exact(stdin, _LEN.unpack(head)[0])
        if body is None:
            break
        job, ref, args = pickle.loads(body)
        try:
            answer = (job, True, _resolve(ref)(*args))
        except Exception as exc:  # reported to the parent, which raises it as ProcessError
            msg = " ".join(str(exc).split()) or traceback.format_exc(limit=1).strip()
            answer = (job, False, f"{type(exc).__name__}: {msg}")
        try:
            data = pickle.dumps(answer, protocol=pickle.HIGHEST_PROTOCOL)
        except (pickle.PicklingError, TypeError, AttributeError) as exc:
            data = pickle.dumps((job, False, f"result not picklable: {exc}"))
        stdout.write(_LEN.pack(len(data)) + data)
        stdout.flush()
    return 0


def _exit_now(code: int) -> None:
    """End the child without the interpreter's teardown of matplotlib's modules (0.1-0.2 s of
    the command's wall on the 2-vCPU machine, 2026-12-17, after the last answer): every job
    closed its files before answering, and the answers are flushed."""
    for stream in (sys.stdout, sys.stderr, sys.__stdout__):
        with contextlib.suppress(OSError, ValueError, AttributeError):
            stream.flush()  # type: ignore[union-attr]
    os._exit(code)


if __name__ == "__main__":
    _exit_now(main())
