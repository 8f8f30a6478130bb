"""Where a process's CPU time goes, by part of the source tree: a statistical sampler.

:class:`PartSampler` asks the kernel for ``SIGALRM`` every ``interval_s`` (``setitimer
(ITIMER_REAL)``: a high-resolution timer; the CPU-time timers ``ITIMER_PROF`` and
``ITIMER_VIRTUAL`` only fire at the scheduler's tick, 4 ms on a 250 Hz kernel). At each one it
reads this process's CPU time (``time.process_time``) and gives what was used since the last
sample to the Python frame that was running: a sample taken after the process sat descheduled
weighs what it used, not the wall time. The innermost frame whose file lies in ``root`` names
the part: time in builtins, the standard library, site packages or a compiled kernel called
from there counts for the project frame that called it. :func:`part_of` is the rule, the first
matching prefix of :data:`PARTS`, else ``other``. So ``rig`` is everything under ``rigs/`` and
``controllers/`` — a rig's firmware, plant and gateway extension and the control laws they
run — and the rest is the framework's, split by folder (``sampler``: a sample that landed in
the sampler's own handler).

It takes ``SIGALRM`` while started and gives back the handler and the timer it found. It needs
no profiler package and costs one short Python call per sample (about 2 µs: at 0.25 ms, under
1 %). Interrupted system calls are retried (PEP 475), so the sampled code runs as it would. The
handler runs in the main thread only (CPython delivers signals there), so what other threads
do is counted for the main thread's frame at that moment: use it on single-threaded work, as
the in-process timeline is. Python runs a handler between bytecodes: a sample that falls
inside one long C call is taken when it returns, in the frame that made it, which is the frame
it belongs to.
"""

from __future__ import annotations

import signal
import time
import types
from collections import Counter, defaultdict
from pathlib import Path

__all__ = ["PARTS", "PartSampler", "part_of"]

#: (path prefix relative to the tree root, part): the first that matches names the part
PARTS: tuple[tuple[str, str], ...] = (
    ("rigs/", "rig"),
    ("controllers/", "rig"),
    ("hil/protocol/", "codec"),
    ("hil/bus/", "bus"),
    ("hil/plants/", "plant runner"),
    ("firmware_sim/", "node runtime"),
    ("gateway/", "gateway"),
    ("hil/rig/buslogger.py", "logger"),
    ("hil/", "other framework"),
)


def part_of(relpath: str) -> str:
    """The part a file of the tree belongs to (``relpath`` relative to the root, with ``/``);
    ``other`` when no prefix of :data:`PARTS` matches."""
    for prefix, part in PARTS:
        if relpath.startswith(prefix):
            return part
    return "other"


class PartSampler:
    """CPU time by part, sampled while started (see the module doc).

    :param root: the source tree whose files name the parts.
    :param interval_s: wall seconds between two samples (> 0).
    """

    def __init__(self, root: Path, interval_s: float = 0.00025) -> None:
        if not interval_s > 0:
            raise ValueError(f"interval_s must be > 0, got {interval_s!r}")
        self.root = str(root.resolve()) + "/"
        self.interval_s = interval_s
        #: samples per part
        self.samples: Counter[str] = Counter()
        #: CPU s per part
        self.cpu_s: defaultdict[str, float] = defaultdict(float)
        #: id(code) → (code, part): code objects compare equal across files when their
        #: bytecode is (equality ignores ``co_filename``), so the cache keys by identity and
        #: keeps the object (its id is not reused meanwhile)
        self._parts: dict[int, tuple[types.CodeType, str | None]] = {}
        self._previous: object = None
        #: the timer the sampler found armed (delay s, interval s) and when it found it
        self._previous_timer = (0.0, 0.0)
        self._started = 0.0
        self._running = False
        self._last = 0.0

    def _classify(self, code: types.CodeType) -> str | None:
        name = code.co_filename
        part = part_of(name[len(self.root):]) if name.startswith(self.root) else None
        if part is not None and name == __file__:
            part = "sampler"
        self._parts[id(code)] = (code, part)
        return part

    def _handler(self, signum: int, frame: types.FrameType | None) -> None:
        now = time.process_time()
        used, self._last = now - self._last, now
        parts = self._parts
        part: str | None = None
        while frame is not None:
            code = frame.f_code
            known = parts.get(id(code))
            part = known[1] if known is not None and known[0] is code else self._classify(code)
            if part is not None:
                break
            frame = frame.f_back
        part = part or "outside the tree"
        self.samples[part] += 1
        self.cpu_s[part] += used

    def start(self) -> None:
        """Install the handler and start the timer; the ``SIGALRM`` handler and the real-time
        timer found (pytest-timeout's, say) are kept for :meth:`stop`."""
        if self._running:
            return
        self._previous = signal.signal(signal.SIGALRM, self._handler)
        self._last = time.process_time()
        self._started = time.monotonic()
        self._previous_timer = signal.setitimer(signal.ITIMER_REAL, self.interval_s,
                                                self.interval_s)
        self._running = True

    def stop(self) -> None:
        """Stop the timer and put back what :meth:`start` found: the handler, and a timer that
        was armed, with the time that has passed since taken off its delay (at once when it
        would have fired meanwhile). Idempotent."""
        if not self._running:
            return
        signal.setitimer(signal.ITIMER_REAL, 0.0, 0.0)
        signal.signal(signal.SIGALRM, self._previous)  # type: ignore[arg-type]
        delay, interval = self._previous_timer
        if delay > 0:
            left = delay - (time.monotonic() - self._started)
            signal.setitimer(signal.ITIMER_REAL, max(left, 1e-6), interval)
        self._running = False

    def shares(self) -> dict[str, float]:
        """Each part's share of the CPU time sampled (0..1, largest first); empty before any
        sample."""
        total = sum(self.cpu_s.values())
        if not total > 0:
            return {}
        return {part: t / total for part, t in sorted(self.cpu_s.items(),
                                                       key=lambda kv: -kv[1])}

    def __enter__(self) -> PartSampler:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
