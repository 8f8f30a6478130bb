"""hilmesh: a hub-less inter-process CAN bus on one machine, as a python-can interface plugin.

Registered by the ``can.interface`` entry point ``hilmesh``:
``can.Bus(interface="hilmesh", channel="NAME")`` joins (or creates) channel ``NAME``; no server
process is needed.

Why a second transport
----------------------
The hilbus hub (:mod:`hil.bus.loopback`) puts a process between every sender and receiver,
so a lockstep exchange (plant → MCU → plant) costs four process wake-ups instead of two, plus
the hub's own CPU time per frame (about 30 µs of its 70 µs per 1 kHz step, measured). Here
every bus writes each frame straight into every peer's receive queue; no third process wakes.

Design
------
A channel is a directory ``<runtime dir>/hilmesh-<uid>/<channel>/`` (see
:func:`hil.bus.loopback.channel_dir`) holding:

- ``lock``: one ``flock`` for the whole channel;
- ``registry``: a small memory-mapped table — a header (generation, global sequence number)
  and one slot per member (its PID, a random token, its filters and its drop counter);
- ``m-<slot>-<token>.fifo``: each member's receive queue, a named pipe (FIFO) grown to 1 MiB
  (``F_SETPIPE_SZ``; about 32,000 classic frames).

**Send**: under the channel lock the sender takes the next global sequence number and writes the
frame record (at most 88 bytes, well under ``PIPE_BUF``, so the kernel writes it whole or not at
all) to the FIFO of every member whose filters accept it — its own too, with
``receive_own_messages``. All writes of one frame happen inside the lock, so **every receiver
sees the frames in the same total order**, as bus arbitration gives: lockstep runs are
deterministic. A record wakes its receiver while the sender still holds the lock; in a pinned
lockstep run (plant and node on one CPU) about 40 % of the sends then find the lock taken by
the peer that was just woken (measured 2026-12-17). Waking receivers only after the lock is
released (a second "bell" FIFO per member, rung after unlocking) removed that wait but cost a
write per member and frame more, and the motor run got slower (timeline 0.66 s against 0.54 s,
medians of 12, 2-vCPU AMD EPYC, shared): kept as it is.

**No silent loss**: the writes never block (a slow receiver does not stall the bus, as a CAN
controller with a full RX FIFO does not). A frame that does not fit in a member's FIFO is
dropped *for that member* and counted in its slot: :attr:`MeshBus.dropped`. A member whose
process died (its FIFO has no reader: ``EPIPE``/``ENXIO``) is removed by the next sender,
and every joining bus first removes the members whose owner PID is dead and any FIFO file no
slot owns (what a SIGKILLed member leaves behind), so the directory does not fill up.

**Filters** are published in the member's slot, so senders skip members that would drop the
frame — a process is never woken for a frame it does not want. A sender computes once per
arbitration ID which members take it (until the member table or a filter changes). The
receiving bus applies its filters itself, as python-can's software filter would (that covers
frames written before a filter change): a record the filters reject is skipped and the next
buffered one is looked at in the same call, so ``recv(timeout=0)`` returns None only when no
accepted frame is buffered — a ``select`` on :meth:`MeshBus.fileno` then wakes for the next.

Why by hand: no library offers an inter-process CAN bus with a global order and counted
drops; python-can's ``virtual`` bus is in-process only and has no global order across
concurrent senders (see the contract tests).

Only files in the channel directory are used; nothing touches the network.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import mmap
import os
import secrets
import select
import struct
import threading
import time
from collections.abc import Sequence
from typing import Any

import can

from hil.bus.channel import init_channel_bus
from hil.bus.meshreg import (
    FIFO_BYTES,
    GEN_OFFSET,
    HEADER,
    HEADER_SIZE,
    MAGIC,
    MAX_MEMBERS,
    REGISTRY_SIZE,
    SLOT,
    SLOT_SIZE,
    VERSION,
    MeshChannel,
    bump,
    free_slot,
    grow_fifo,
    open_channel_lock,
    reap_stale,
    sweep_dead_channels,
    vacate,
)
from hil.bus.wire import (
    F_EXTENDED,
    F_FD,
    F_REMOTE,
    flags_of,
    message_of,
    payload_of,
)

__all__ = ["FIFO_BYTES", "MAX_MEMBERS", "MeshBus", "MeshChannel"]

#: Filters a member can publish to senders (more: senders send everything, the bus filters).
MAX_FILTERS = 16

# the registry's layout: :mod:`hil.bus.meshreg`
_MAGIC, _VERSION, _HEADER, _HEADER_SIZE = MAGIC, VERSION, HEADER, HEADER_SIZE
_SLOT, _SLOT_SIZE = SLOT, SLOT_SIZE
_GEN_OFFSET = GEN_OFFSET
_SEQ_OFFSET = 16
_U64 = struct.Struct("<Q")
_DROPS_OFFSET = 16  # within a slot
_FILTER = struct.Struct("<IIB3x")  # can_id, can_mask, 0 both / 1 standard / 2 extended
_FILTERS_OFFSET = 32
_REGISTRY_SIZE = REGISTRY_SIZE
# frame record: flags, length field, sender slot, pad, arbitration id, global seq, sender's
# monotonic time (ns); then the data bytes (0..64; none for remote frames)
_REC = struct.Struct("<BBBxIQq")
_REC_SIZE = _REC.size
_READ_BYTES = 1 << 16
#: frames per write of :meth:`MeshBus.send_many`: the most records of the largest size (FD,
#: 64 data bytes) that fit in ``PIPE_BUF`` (4096 bytes on Linux), which a pipe writes whole
_BATCH = 4096 // (_REC_SIZE + 64)
#: most arbitration IDs a bus keeps a routing / filter verdict for (then it starts afresh)
_CACHE_IDS = 4096
_FOREVER_S = 3600.0  # a receive with no deadline waits in slices of this, s

_Filters = tuple[tuple[int, int, int], ...] | None


def _accepts(filters: _Filters, arb: int, flags: int) -> bool:
    if filters is None:
        return True
    ext = 2 if flags & F_EXTENDED else 1
    return any(arb & mask == can_id & mask and (want == 0 or want == ext)
               for can_id, mask, want in filters)


def _id_key(arb: int, flags: int) -> int:
    """One int per (arbitration ID, extended, FD): the key of the per-ID caches."""
    return arb | (flags & (F_EXTENDED | F_FD)) << 32


class _Peer:
    __slots__ = ("fd", "filters", "slot", "token")

    def __init__(self, slot: int, token: int, fd: int, filters: _Filters) -> None:
        self.slot, self.token, self.fd, self.filters = slot, token, fd, filters


class MeshBus(can.BusABC):
    """A python-can bus on a hilmesh channel (created by the first member; see module doc).

    :param channel: channel name (1–64 of ``[A-Za-z0-9_.-]``).
    :param receive_own_messages: also receive the frames this bus sends (``is_rx=False``), in
        their place in the global order.
    :param fd: accept CAN FD frames (64 data bytes); the channel always carries them.
    :param runtime_dir: base directory of the channel (see :func:`channel_dir`).
    :raises can.CanInitializationError: bad channel name, channel full, or the channel's
        files cannot be created.
    """

    channel: str
    receive_own_messages: bool
    last_seq: int

    def __init__(
        self,
        channel: Any = "hil",
        can_filters: can.typechecking.CanFilters | None = None,
        *,
        receive_own_messages: bool = False,
        fd: bool = True,
        runtime_dir: str | os.PathLike[str] | None = None,
        **kwargs: Any,
    ) -> None:
        self._dir = init_channel_bus(self, channel, runtime_dir, kind="hilmesh",
                                     receive_own_messages=receive_own_messages, fd=fd)
        name = self.channel
        self._fd = fd
        #: Global sequence number of the last frame this bus received (1, 2, ... per channel).
        self.last_seq = 0
        self._closed = False
        self._tx_lock = threading.Lock()  # flock is per open file: threads need their own
        self._peers: list[_Peer] = []
        self._gen = -1
        # sender: id key → the peers whose filters take it (cleared with the member table)
        self._routes: dict[int, tuple[_Peer, ...]] = {}
        # receiver: id key → whether this bus's filters (and fd setting) take it
        self._takes: dict[int, bool] = {}
        self._buf = b""
        self._pos = 0
        self._lock_fd = self._rfd = self._wfd = -1
        self._epoll: select.epoll | None = None  # made on the first long wait
        self._mm: mmap.mmap | None = None
        self._fifo = ""
        #: members of dead processes removed when this bus joined
        self.reaped = 0
        #: channel directories with no live member removed when this bus joined
        self.swept = 0
        try:
            self._join()
        except OSError as exc:
            self._release()
            raise can.CanInitializationError(
                f"hilmesh: cannot join channel {name!r} ({self._dir}): {exc}",
                error_code=exc.errno,
            ) from exc
        except BaseException:
            self._release()
            raise
        super().__init__(channel=name, can_filters=can_filters, **kwargs)

    # --- membership ---------------------------------------------------------------------
    def _join(self) -> None:
        self._lock_fd = open_channel_lock(self._dir)  # taken: held while joining
        try:
            reg = os.open(self._dir / "registry", os.O_RDWR | os.O_CREAT, 0o600)
            try:
                if os.fstat(reg).st_size < _REGISTRY_SIZE:
                    os.ftruncate(reg, _REGISTRY_SIZE)
                    os.pwrite(reg, _HEADER.pack(_MAGIC, _VERSION, 0, 0), 0)
                self._mm = mmap.mmap(reg, _REGISTRY_SIZE)
            finally:
                os.close(reg)
            magic, version, _, _ = _HEADER.unpack_from(self._mm, 0)
            if magic != _MAGIC or version != _VERSION:
                raise can.CanInitializationError(
                    f"hilmesh: {self._dir / 'registry'} is not a version-{_VERSION} registry"
                )
            self.reaped = self._reap_stale()
            slot = self._free_slot()
            self._token = secrets.randbits(63)
            self._slot = slot
            self._fifo = str(self._dir / f"m-{slot:02d}-{self._token:016x}.fifo")
            os.mkfifo(self._fifo, 0o600)
            self._rfd = os.open(self._fifo, os.O_RDONLY | os.O_NONBLOCK)
            # our own writer: the FIFO never reads as closed, and it carries our own echo
            self._wfd = os.open(self._fifo, os.O_WRONLY | os.O_NONBLOCK)
            grow_fifo(self._wfd)
            mm = self._mm
            base = _HEADER_SIZE + slot * _SLOT_SIZE
            mm[base:base + _SLOT_SIZE] = bytes(_SLOT_SIZE)
            _SLOT.pack_into(mm, base, 1, 0, os.getpid(), self._token, 0)
            self._bump()
            self.last_seq = _U64.unpack_from(mm, _SEQ_OFFSET)[0]
        finally:
            fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
        # channels of this runtime directory whose members all died (see hil.bus.meshreg)
        self.swept = sweep_dead_channels(self._dir.parent, keep=self._dir.name)

    def _reap_stale(self) -> int:
        """Remove the members whose owner died (channel lock held; :func:`reap_stale`)."""
        assert self._mm is not None
        return reap_stale(self._mm, self._dir)

    def _free_slot(self) -> int:
        """A free slot (reaping members whose process is gone when the table is full)."""
        assert self._mm is not None
        slot = free_slot(self._mm, self._dir)
        if slot is None:
            raise can.CanInitializationError(
                f"hilmesh channel {self.channel!r} is full ({MAX_MEMBERS} members)")
        return slot

    def _vacate(self, slot: int, token: int) -> None:
        """Free ``slot`` if ``token`` still owns it (channel lock held)."""
        assert self._mm is not None
        vacate(self._mm, self._dir, slot, token)

    def _bump(self) -> None:
        assert self._mm is not None
        bump(self._mm)

    @contextlib.contextmanager
    def _channel_locked(self) -> Any:
        with self._tx_lock:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(self._lock_fd, fcntl.LOCK_UN)

    def _refresh(self) -> None:
        """Re-read the member table after a change (channel lock held)."""
        mm = self._mm
        assert mm is not None
        old = {(p.slot, p.token): p for p in self._peers}
        peers: list[_Peer] = []
        for slot in range(MAX_MEMBERS):
            base = _HEADER_SIZE + slot * _SLOT_SIZE
            state, nfilt, _, token, _ = _SLOT.unpack_from(mm, base)
            if not state or (slot == self._slot and not self.receive_own_messages):
                continue
            filters: _Filters = None
            if 0 < nfilt <= MAX_FILTERS:
                filters = tuple(_FILTER.unpack_from(mm, base + _FILTERS_OFFSET + i * _FILTER.size)
                                for i in range(nfilt))
            peer = old.pop((slot, token), None)
            if peer is None:
                if slot == self._slot:
                    fd = os.dup(self._wfd)
                else:
                    try:
                        fd = os.open(self._dir / f"m-{slot:02d}-{token:016x}.fifo",
                                     os.O_WRONLY | os.O_NONBLOCK)
                    except OSError:  # ENXIO (no reader) / ENOENT: that member is gone
                        self._vacate(slot, token)
                        continue
                peer = _Peer(slot, token, fd, filters)
            peer.filters = filters
            peers.append(peer)
        for gone in old.values():
            os.close(gone.fd)
        self._peers = peers
        self._routes = {}
        self._gen = _U64.unpack_from(mm, _GEN_OFFSET)[0]

    @property
    def dropped(self) -> int:
        """Frames this bus lost because its FIFO was full (counted by the senders)."""
        if self._mm is None:
            return 0
        return int(_U64.unpack_from(self._mm, _HEADER_SIZE + self._slot * _SLOT_SIZE
                                    + _DROPS_OFFSET)[0])

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """Publish ``filters`` so senders skip frames this bus would drop."""
        self._takes = {}
        if self._closed or self._mm is None:
            return
        items = list(filters or ())
        if len(items) > MAX_FILTERS:
            items = []  # senders send everything; python-can's software filter does the rest
        with self._channel_locked():
            base = _HEADER_SIZE + self._slot * _SLOT_SIZE
            for i, f in enumerate(items):
                want = 0 if "extended" not in f else (2 if f.get("extended") else 1)
                _FILTER.pack_into(self._mm, base + _FILTERS_OFFSET + i * _FILTER.size,
                                  int(f["can_id"]) & 0xFFFFFFFF, int(f["can_mask"]) & 0xFFFFFFFF,
                                  want)
            self._mm[base + 1] = len(items)
            self._bump()

    # --- data ---------------------------------------------------------------------------
    def fileno(self) -> int:
        """The receiving FIFO's descriptor (for :class:`can.Notifier` / asyncio)."""
        return self._rfd

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg`` to every member of the channel; never blocks (``timeout`` unused: a
        member whose FIFO is full loses the frame, counted in its :attr:`dropped`).

        :raises can.CanOperationError: the bus is shut down, or the frame is invalid (FD frame
            on a non-FD bus, too many data bytes).
        """
        flags, length, arb, data = self._item(msg)
        key = _id_key(arb, flags)
        mm = self._mm
        assert mm is not None
        with self._tx_lock:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX)
            try:
                if _U64.unpack_from(mm, _GEN_OFFSET)[0] != self._gen:
                    self._refresh()
                route = self._routes.get(key)
                if route is None:
                    route = self._route(key, arb, flags)
                seq = _U64.unpack_from(mm, _SEQ_OFFSET)[0] + 1
                _U64.pack_into(mm, _SEQ_OFFSET, seq)
                rec = _REC.pack(flags, length, self._slot, arb, seq, time.monotonic_ns()) + data
                self._deliver(mm, [(peer, rec, 1) for peer in route])
            finally:
                fcntl.flock(self._lock_fd, fcntl.LOCK_UN)

    def send_many(self, msgs: Sequence[can.Message]) -> None:
        """Send ``msgs`` in order, as that many :meth:`send` calls would, with one channel lock
        and one write per member for up to :data:`_BATCH` frames (each its own record and
        sequence number; no other sender's frame comes between them). A member whose FIFO
        cannot take a write loses that write's frames, counted in its :attr:`dropped`.

        :raises can.CanOperationError: the bus is shut down, or a frame is invalid (FD frame
            on a non-FD bus, too many data bytes): then none is sent.
        """
        if len(msgs) == 1:  # a one-frame stage (the motor plant's, every tick): as send
            self.send(msgs[0])
            return
        items = [self._item(msg) for msg in msgs]
        mm = self._mm
        if not items or mm is None:
            return
        with self._tx_lock:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX)
            try:
                for start in range(0, len(items), _BATCH):
                    self._write_batch(mm, items[start:start + _BATCH])
            finally:
                fcntl.flock(self._lock_fd, fcntl.LOCK_UN)

    def _item(self, msg: can.Message) -> tuple[int, int, int, bytes]:
        """(flags, data length code, arbitration ID, data) of a frame this bus may send.

        :raises can.CanOperationError: see :meth:`send`.
        """
        if self._closed:
            raise can.CanOperationError("hilmesh bus is shut down")
        if msg.is_fd and not self._fd:
            raise can.CanOperationError("CAN FD frame on a bus opened with fd=False")
        try:
            data, length = payload_of(msg)
        except ValueError as exc:
            raise can.CanOperationError(str(exc)) from exc
        return flags_of(msg), length, msg.arbitration_id, data

    def _write_batch(self, mm: mmap.mmap, items: list[tuple[int, int, int, bytes]]) -> None:
        """The records of ``items`` (:meth:`_item`), one write per member (channel lock held;
        at most :data:`_BATCH` records: one ``PIPE_BUF``)."""
        if _U64.unpack_from(mm, _GEN_OFFSET)[0] != self._gen:
            self._refresh()
        seq = _U64.unpack_from(mm, _SEQ_OFFSET)[0]
        out: dict[int, tuple[_Peer, list[bytes]]] = {}
        for flags, length, arb, data in items:
            key = _id_key(arb, flags)
            route = self._routes.get(key)
            if route is None:
                route = self._route(key, arb, flags)
            seq += 1
            rec = _REC.pack(flags, length, self._slot, arb, seq, time.monotonic_ns()) + data
            for peer in route:
                out.setdefault(peer.slot, (peer, []))[1].append(rec)
        _U64.pack_into(mm, _SEQ_OFFSET, seq)
        self._deliver(mm, [(peer, b"".join(recs), len(recs)) for peer, recs in out.values()])

    def _deliver(self, mm: mmap.mmap, writes: list[tuple[_Peer, bytes, int]]) -> None:
        """Write each ``(member, records, how many)`` (channel lock held): a full FIFO loses
        them for that member, counted in its slot; a member with no reader is removed."""
        dead: list[_Peer] = []
        for peer, buf, n in writes:
            try:
                os.write(peer.fd, buf)
            except BlockingIOError:  # that member's FIFO is full: its loss, counted
                off = _HEADER_SIZE + peer.slot * _SLOT_SIZE + _DROPS_OFFSET
                _U64.pack_into(mm, off, _U64.unpack_from(mm, off)[0] + n)
            except OSError as exc:
                if exc.errno != errno.EPIPE:
                    raise can.CanOperationError(
                        f"hilmesh send failed: {exc}", error_code=exc.errno) from exc
                dead.append(peer)  # no reader: that process is gone
        for peer in dead:
            self._vacate(peer.slot, peer.token)

    def _route(self, key: int, arb: int, flags: int) -> tuple[_Peer, ...]:
        """The peers whose published filters take frames of ``key`` (channel lock held)."""
        if len(self._routes) >= _CACHE_IDS:
            self._routes = {}
        route = self._routes[key] = tuple(p for p in self._peers
                                          if _accepts(p.filters, arb, flags))
        return route

    def _take(self, key: int, arb: int, flags: int) -> bool:
        """Whether this bus keeps frames of ``key``: python-can's filter semantics
        (:meth:`can.BusABC._matches_filters`), and no FD frame on a bus opened with
        ``fd=False``."""
        if len(self._takes) >= _CACHE_IDS:
            self._takes = {}
        ok = not (flags & F_FD and not self._fd)
        filters = self._filters
        if ok and filters is not None:
            ext = bool(flags & F_EXTENDED)
            ok = any(("extended" not in f or f["extended"] == ext)
                     and (f["can_id"] ^ arb) & f["can_mask"] == 0 for f in filters)
        self._takes[key] = ok
        return ok

    def settle(self) -> None:
        """Wait until no member is in the middle of a send (the channel lock): every frame
        this bus has received has then reached all the members it was sent to. A sender
        writes to its members one after the other; the orchestrator calls this before it acts
        on the plant's pause, so the gateway has the frames before its MAVLink packet.

        :raises can.CanOperationError: the bus is shut down.
        """
        if self._closed:
            raise can.CanOperationError("hilmesh bus is shut down")
        fcntl.flock(self._lock_fd, fcntl.LOCK_SH)
        fcntl.flock(self._lock_fd, fcntl.LOCK_UN)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame this bus's filters accept, waiting up to ``timeout`` s (None: for
        ever; 0: only what is already there); None when none came in time.

        As :meth:`can.BusABC.recv`, without its second pass: the filters are applied here,
        to every buffered record (see the module doc), so None means no accepted frame is
        waiting.

        :raises can.CanOperationError: the bus is shut down, or the FIFO cannot be read.
        """
        return self._next(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self._next(timeout), True

    def _next(self, timeout: float | None) -> can.Message | None:
        if self._closed:
            raise can.CanOperationError("hilmesh bus is shut down")
        takes = self._takes
        deadline = -1  # computed on the first wait (-1: not yet)
        while True:
            buf, pos = self._buf, self._pos
            size = len(buf)
            while size - pos >= _REC_SIZE:
                flags, length, sender, arb, seq, _ = _REC.unpack_from(buf, pos)
                end = pos + _REC_SIZE + (0 if flags & F_REMOTE else length)  # remote: no data
                if end > size:
                    break  # the rest of this record is still in the FIFO
                self.last_seq = seq
                key = arb | (flags & (F_EXTENDED | F_FD)) << 32
                ok = takes.get(key)
                if ok is None:
                    ok = self._take(key, arb, flags)
                    takes = self._takes
                if ok:
                    self._pos = end
                    return message_of(flags, length, arb, buf[pos + _REC_SIZE:end],
                                      channel=self.channel, is_rx=sender != self._slot)
                pos = end
            self._pos = pos
            if timeout != 0:
                # nothing buffered: wait first (in a ping-pong the FIFO is empty by now; a
                # read first would mostly fail, at the price of an exception)
                if deadline == -1:
                    deadline = 0 if timeout is None else time.monotonic_ns() + int(timeout * 1e9)
                if not self._wait(deadline):
                    return None
            try:
                chunk = os.read(self._rfd, _READ_BYTES)
            except BlockingIOError:
                if timeout == 0:
                    return None
                continue
            except OSError as exc:
                raise can.CanOperationError(f"hilmesh receive failed: {exc}") from exc
            # a read may end inside a record (the pipe holds more than one read): keep the rest
            self._buf = buf[pos:] + chunk if pos < size else chunk
            self._pos = 0

    def _wait(self, deadline_ns: int) -> bool:
        """Wait until the FIFO is readable (True) or the monotonic ``deadline_ns`` passes
        (False; 0: no deadline). With 2 ms or more to wait, ``epoll`` (half the CPU of a
        ``select`` call on the 2-vCPU EPYC, 1.1 against 2.3 µs, 2026-12-17); below, ``select``,
        whose timeout has µs resolution (``epoll`` rounds up to whole ms)."""
        while True:
            if deadline_ns:
                left = (deadline_ns - time.monotonic_ns()) / 1e9
                if left <= 0:
                    return False
            else:
                left = _FOREVER_S
            try:
                if left >= 0.002:
                    ep = self._epoll
                    if ep is None:
                        ep = self._epoll = select.epoll(1)
                        ep.register(self._rfd, select.EPOLLIN)
                    if ep.poll(left - 0.001, 1):  # rounded up to whole ms: at most the left
                        return True
                elif select.select([self._rfd], [], [], left)[0]:
                    return True
            except (OSError, ValueError) as exc:
                raise can.CanOperationError(f"hilmesh receive failed: {exc}") from exc

    # --- closing --------------------------------------------------------------------------
    def _release(self) -> None:
        if self._epoll is not None:
            self._epoll.close()
            self._epoll = None
        for p in self._peers:
            os.close(p.fd)
        self._peers = []
        for fd in (self._rfd, self._wfd):
            if fd >= 0:
                os.close(fd)
        self._rfd = self._wfd = -1
        if self._fifo:
            with contextlib.suppress(OSError):
                os.unlink(self._fifo)
        if self._mm is not None:
            self._mm.close()
            self._mm = None
        if self._lock_fd >= 0:
            os.close(self._lock_fd)
            self._lock_fd = -1

    def shutdown(self) -> None:
        """Leave the channel and close every descriptor. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._mm is not None:
            with self._channel_locked():
                self._vacate(self._slot, self._token)
        self._release()
        super().shutdown()
