"""Run-directory files written by a second process while the run writes the others.

A run's report phase has parts that depend only on data the run already has and that no other
part reads: the figures (``report.png``, ``fig6_tracking.png``...) and ``rig.dbc``. Drawn in the
``hil run`` process they add their CPU time to the command's wall time, and the figures first
import matplotlib (about 0.6 s on the 2-vCPU machine, 2026-12-17). :class:`SideJobs` starts
one helper process (``python -m hil.rig.sidejobs``) when the run starts. Its first job,
``rig.dbc``, comes once the rig is up; the child then imports matplotlib and cantools while
the timeline runs, writes ``rig.dbc``, and draws each figure the analysis sends while the run
process writes ``can.log``, the time series and ``run.mcap`` on the other core.

A job is a module-level function and its arguments (pickled over the child's stdin; the child
is this package, started by this process, so nothing untrusted is unpickled). The function is
the same one :class:`hil.analysis.InlineJobs` calls directly, so a file is the same byte for
byte whichever process wrote it. Nothing is lost: a job the child did not confirm (it could
not start, died, or the function cannot be named) is run here at :meth:`SideJobs.finish`; a
job that raised in the child raises :class:`~hil.errors.ProcessError` there, with the child's
error line.

Wire format, parent to child: 4-byte big-endian length, then ``pickle((job_id, "module:name",
args))``; end of input ends the child. Child to parent, one stdout line per job:
``hil-sidejob <id> ok`` or ``hil-sidejob <id> err <Type>: <message>``.
"""

from __future__ import annotations

import contextlib
import importlib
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
from hil.lifeline import child_env, pdeathsig_preexec

__all__ = ["SideJobs", "function_ref", "main"]

_TAG = "hil-sidejob"
_LEN = struct.Struct(">I")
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


class SideJobs:
    """The helper process and the jobs sent to it (see the module doc).

    Use :meth:`start`, then :meth:`call` for each job, then :meth:`finish` (waits for every
    job, runs here what the child did not do); :meth:`close` (idempotent, also the context
    exit) ends the child if it still runs.

    :param timeout_s: longest wait in :meth:`finish` for the child's last answer, s.
    """

    def __init__(self, proc: subprocess.Popen[bytes] | None, *, timeout_s: float = 120.0) -> None:
        self._proc = proc
        self._timeout_s = timeout_s
        self._next_id = 0
        self._sent: dict[int, tuple[Callable[..., object], tuple[Any, ...]]] = {}
        self._closed = False
        self.ran_here = 0  #: jobs run in this process (no child, or it did not confirm them)
        # a job's arguments (time series) exceed the pipe's buffer: a thread writes them, so
        # call() returns while the child still works on the previous job
        self._out: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
        self._feeder: threading.Thread | None = None
        if proc is not None and proc.stdin is not None:
            self._feeder = threading.Thread(target=self._feed, args=(proc.stdin,),
                                            name="hil-sidejobs-feed", daemon=True)
            self._feeder.start()

    def _feed(self, stdin: IO[bytes]) -> None:
        with contextlib.suppress(OSError, ValueError):  # the child is gone: finish() copes
            while (chunk := self._out.get()) is not None:
                stdin.write(chunk)
                stdin.flush()
        with contextlib.suppress(OSError, ValueError):
            stdin.close()  # the child's end of input

    @classmethod
    def start(cls, *, timeout_s: float = 120.0) -> SideJobs:
        """Start the child; if it cannot be started, every job runs here at :meth:`call`."""
        try:
            proc: subprocess.Popen[bytes] | None = subprocess.Popen(
                [sys.executable, "-m", "hil.rig.sidejobs"], stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, env=child_env(), preexec_fn=pdeathsig_preexec())
        except OSError:
            proc = None
        return cls(proc, timeout_s=timeout_s)

    @property
    def pid(self) -> int | None:
        """The child's PID (None: no child)."""
        return self._proc.pid if self._proc is not None else None

    def call(self, fn: Callable[..., object], *args: Any) -> None:
        """Send ``fn(*args)`` to the child; run it here when that is not possible."""
        if self._closed:
            raise ProcessError("side jobs already finished")
        ref = function_ref(fn)
        proc = self._proc
        if ref is None or proc is None or proc.stdin is None or proc.poll() is not None:
            self.ran_here += 1
            fn(*args)
            return
        job = self._next_id
        self._next_id += 1
        try:
            payload = pickle.dumps((job, ref, args), protocol=pickle.HIGHEST_PROTOCOL)
        except (pickle.PicklingError, TypeError, AttributeError):
            self.ran_here += 1
            fn(*args)
            return
        self._sent[job] = (fn, args)
        self._out.put(_LEN.pack(len(payload)) + payload)

    def finish(self) -> None:
        """Wait for the child's answers and run here the jobs it did not confirm.

        :raises ProcessError: a job raised in the child (its type and message), or the child
            gave no answer within ``timeout_s``.
        """
        if self._closed:
            return
        self._closed = True
        proc, done, errors = self._proc, set(), []
        if proc is not None:
            self._out.put(None)
            if self._feeder is not None:
                self._feeder.join(self._timeout_s)
            proc.stdin = None  # the feeder closed it (or the child is gone); only read now
            try:
                out, _ = proc.communicate(timeout=self._timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
                raise ProcessError(f"side jobs: no answer within {self._timeout_s:g} s "
                                   f"({len(self._sent)} job(s) sent)") from None
            for line in out.decode("utf-8", "replace").splitlines():
                parts = line.split(" ", 3)
                if len(parts) < 3 or parts[0] != _TAG or not parts[1].isdigit():
                    continue
                job = int(parts[1])
                if parts[2] == "ok":
                    done.add(job)
                elif parts[2] == "err" and job in self._sent:
                    done.add(job)
                    fn = self._sent[job][0]
                    errors.append(f"{fn.__module__}.{fn.__qualname__}: "
                                  f"{parts[3] if len(parts) > 3 else '?'}")
        for job, (fn, args) in self._sent.items():
            if job not in done:
                self.ran_here += 1
                fn(*args)
        if errors:
            raise ProcessError("side job failed: " + "; ".join(errors))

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
        if self._feeder is not None:
            self._feeder.join()  # its write fails once the child is gone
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
    """The child: wait for the first job, preload (the rig has started by then, so the import
    does not compete with the rig's own processes starting), then run each job read from stdin
    until end of input."""
    stdin, stdout = sys.stdin.buffer, sys.stdout
    preloaded = False
    while (head := _read_exact(stdin, _LEN.size)) is not None:
        body = _read_exact(stdin, _LEN.unpack(head)[0])
        if body is None:
            break
        if not preloaded:
            preloaded = True
            for mod in PRELOAD:
                with contextlib.suppress(ImportError):  # the job that needs it reports it
                    importlib.import_module(mod)
        job, ref, args = pickle.loads(body)
        try:
            _resolve(ref)(*args)
        except Exception as exc:  # reported to the parent, which raises it as ProcessError
            msg = " ".join(str(exc).split()) or traceback.format_exc(limit=1).strip()
            stdout.write(f"{_TAG} {job} err {type(exc).__name__}: {msg}\n")
        else:
            stdout.write(f"{_TAG} {job} ok\n")
        stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
