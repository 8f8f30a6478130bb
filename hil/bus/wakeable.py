"""A descriptor for buses that have none (python-can ``virtual``, python-can-remote).

A single-threaded event loop (the gateway's) waits on its sockets with ``select``; a bus whose
``fileno()`` is not implemented cannot join that wait, so the loop used to poll it every
0.5 ms: ~8 % of a CPU while idle and up to 0.5 ms added to every MAVLink answer. The
:class:`WakeableBus` wrapper gives such a bus a descriptor: one thread receives from it into a
queue and writes a byte to a pipe whenever the queue goes from empty to non-empty; ``fileno()``
is the pipe's read end. Frames are still handled by the caller's thread, in order.

Why by hand: python-can's :class:`can.Notifier` runs listeners in its own thread, but offers
no descriptor to wait on together with other sockets.
"""

from __future__ import annotations

import collections
import contextlib
import os
import select
import threading
import time
from typing import Any

import can

__all__ = ["WakeableBus", "with_descriptor"]

_POLL_S = 0.05  # the reader thread's receive timeout, s (only bounds shutdown)


class WakeableBus(can.BusABC):
    """Wraps ``inner`` (which it owns and shuts down) and adds :meth:`fileno`.

    :param inner: an open python-can bus without a usable ``fileno()``.
    """

    def __init__(self, inner: can.BusABC, **kwargs: Any) -> None:
        self.inner = inner
        self.channel_info = f"{inner.channel_info} (with a reader thread)"
        self._queue: collections.deque[can.Message] = collections.deque()
        self._r, self._w = os.pipe()
        os.set_blocking(self._r, False)
        os.set_blocking(self._w, False)
        self._stop = threading.Event()
        self._closed = False
        #: Receive errors of the inner bus (the reader thread ends on the first one).
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="can-reader", daemon=True)
        super().__init__(channel=str(getattr(inner, "channel", "") or ""), **kwargs)
        self._thread.start()

    def _run(self) -> None:
        q, inner = self._queue, self.inner
        while not self._stop.is_set():
            try:
                msg = inner.recv(timeout=_POLL_S)
            except (can.CanError, OSError, ValueError) as exc:
                self.error = exc
                self._wake()
                return
            if msg is None:
                continue
            was_empty = not q
            q.append(msg)
            if was_empty:
                self._wake()

    def _wake(self) -> None:
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._w, b"\x01")

    def fileno(self) -> int:
        """Readable when frames are waiting (the pipe's read end)."""
        return self._r

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._closed:
            raise can.CanOperationError("bus is shut down")
        deadline = None if timeout is None else time.monotonic() + timeout
        q = self._queue
        while True:
            # drain the wake-ups first, then look: a frame queued after this look writes again
            with contextlib.suppress(BlockingIOError):
                os.read(self._r, 4096)
            # this bus's filters are applied here, to every queued frame (frames the wrapped
            # bus took before a filter change): python-can's recv would give up after one
            # rejected frame when timeout=0, leaving an accepted one queued behind it with
            # the wake-up already read
            while q:
                msg = q.popleft()
                if self._matches_filters(msg):
                    return msg, True
            if self.error is not None:
                raise can.CanOperationError(f"receive failed: {self.error}") from self.error
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return None, False
            select.select([self._r], [], [], left)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send through the wrapped bus."""
        if self._closed:
            raise can.CanOperationError("bus is shut down")
        self.inner.send(msg, timeout)

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        self.inner.set_filters(filters)  # the wrapped bus filters (in its server, if any)

    def shutdown(self) -> None:
        """Stop the reader, shut the wrapped bus, close the pipe. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._thread.join(1.0)
        self.inner.shutdown()
        for fd in (self._r, self._w):
            os.close(fd)
        super().shutdown()


def with_descriptor(bus: can.BusABC) -> can.BusABC:
    """``bus`` itself when it has a ``fileno()``, else a :class:`WakeableBus` around it."""
    try:
        if bus.fileno() >= 0:
            return bus
    except (NotImplementedError, OSError, AttributeError):
        pass
    return WakeableBus(bus)
