"""hilmesh's on-disk registry layout, member liveness, and the sweep of dead channels.

Shared by :mod:`hil.bus.mesh` (the bus) and its clean-up. A channel directory holds ``lock``
(one ``flock``), ``registry`` (a header and :data:`MAX_MEMBERS` slots, each with the member's
PID and token) and one ``m-<slot>-<token>.fifo`` per member (see :mod:`hil.bus.mesh`).
:class:`MeshChannel` names a channel for one run and removes its files once every member has
left.

**Sweep** (:func:`sweep_dead_channels`, run by every bus as it joins a channel): a channel whose
members all died (SIGKILL, a crash: nobody called ``shutdown`` or :meth:`MeshChannel.close`)
would otherwise stay in ``<runtime dir>/hilmesh-<uid>/`` forever. A sibling channel directory is
removed only when, first without and then with its lock held (taken without waiting: a
channel whose lock is busy is in use and is skipped), no slot names a live process that still
reads its FIFO and no FIFO file has a reader. A directory without a lock file is removed only
once it is older than :data:`ORPHAN_AGE_S` (a channel being created has none for an instant).
A bus joining a channel being swept re-opens the lock if its file was unlinked under it
(:func:`open_channel_lock`), so it never joins a removed directory.
"""

from __future__ import annotations

import contextlib
import fcntl
import mmap
import os
import stat
import struct
import time
from pathlib import Path

from hil.bus.loopback import LocalChannel

__all__ = ["FIFO_BYTES", "GEN_OFFSET", "MAX_MEMBERS", "MeshChannel", "bump", "fifo_alive",
           "fifo_name", "free_slot", "grow_fifo", "member_alive", "open_channel_lock",
           "pid_alive", "reap_stale", "sweep_dead_channels", "vacate"]

#: Members per channel.
MAX_MEMBERS = 64
MAGIC = b"HMSH"
VERSION = 1
# registry header: magic, version, generation (bumped on every membership or filter change),
# last global sequence number
HEADER = struct.Struct("<4sIQQ")
HEADER_SIZE = 64
# slot: state (0 free, 1 member), number of filters, pid, token, frames dropped for it
SLOT = struct.Struct("<BBxxIQQ")
SLOT_SIZE = 256
REGISTRY_SIZE = HEADER_SIZE + MAX_MEMBERS * SLOT_SIZE
#: byte offset of the header's generation (bumped on every membership or filter change)
GEN_OFFSET = 8
_U64 = struct.Struct("<Q")
#: a channel directory without a lock file older than this (s, by its mtime) is swept
ORPHAN_AGE_S = 60.0


def fifo_name(slot: int, token: int) -> str:
    """The file name of member ``slot``/``token``'s FIFO."""
    return f"m-{slot:02d}-{token:016x}.fifo"


#: Requested FIFO size, bytes (the kernel's ``pipe-max-size`` caps it; 1 MiB by default).
FIFO_BYTES = 1 << 20


def grow_fifo(fd: int) -> None:
    """Grow a FIFO towards :data:`FIFO_BYTES` (as far as ``pipe-max-size`` allows)."""
    size = FIFO_BYTES
    while size >= 1 << 16:
        try:
            fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, size)
            return
        except OSError:
            size //= 2


def pid_alive(pid: int) -> bool:
    """True when a process ``pid`` exists (a zombie counts as gone)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            text = f.read()
    except OSError:
        return True  # no /proc: trust kill(0)
    return text[text.rindex(b")") + 2:][:1] not in (b"Z", b"X")


def fifo_alive(path: Path) -> bool:
    """True when ``path`` is a FIFO that some process reads."""
    try:
        if not stat.S_ISFIFO(os.stat(path).st_mode):
            return False
        fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
    except OSError:  # ENXIO: no reader
        return False
    os.close(fd)
    return True


def open_channel_lock(directory: Path) -> int:
    """Create ``directory`` if needed, open its ``lock`` and take it (``LOCK_EX``); returns the
    descriptor, locked. Retries when the file was unlinked (a sweep) between open and lock."""
    while True:
        directory.mkdir(parents=True, exist_ok=True, mode=0o700)
        fd = os.open(directory / "lock", os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            with contextlib.suppress(FileNotFoundError):
                if os.stat(directory / "lock").st_ino == os.fstat(fd).st_ino:
                    return fd
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)  # swept under us: start again on the new directory


def _live_member(directory: Path) -> bool:
    """True when the channel in ``directory`` has a live member (see the module doc)."""
    try:
        raw = (directory / "registry").read_bytes()
    except FileNotFoundError:
        raw = b""
    except OSError:
        return True  # cannot tell: keep it
    for slot in range(MAX_MEMBERS):
        base = HEADER_SIZE + slot * SLOT_SIZE
        if len(raw) < base + SLOT.size:
            break
        state, _, pid, token, _ = SLOT.unpack_from(raw, base)
        if state and pid_alive(pid) and fifo_alive(directory / fifo_name(slot, token)):
            return True
    try:
        return any(p.name.endswith(".fifo") and fifo_alive(p) for p in directory.iterdir())
    except OSError:
        return True


def _remove(directory: Path) -> bool:
    for p in directory.iterdir():
        with contextlib.suppress(OSError):
            p.unlink()
    try:
        directory.rmdir()
    except OSError:  # something not ours inside, or a new member: leave it
        return False
    return True


def _sweep_one(directory: Path) -> bool:
    if _live_member(directory):
        return False
    lock = directory / "lock"
    try:
        fd = os.open(lock, os.O_RDWR)
    except FileNotFoundError:
        try:
            old = time.time() - directory.stat().st_mtime > ORPHAN_AGE_S
        except OSError:
            return False
        return old and not _live_member(directory) and _remove(directory)
    except OSError:
        return False
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # busy: someone is in it
            return False
        if os.stat(lock).st_ino != os.fstat(fd).st_ino or _live_member(directory):
            return False
        return _remove(directory)
    except OSError:
        return False
    finally:
        os.close(fd)  # closing drops the flock


def sweep_dead_channels(base: Path, keep: str = "") -> int:
    """Remove the channel directories under ``base`` (``<runtime dir>/hilmesh-<uid>``) that
    have no live member, except ``keep``; returns how many were removed."""
    try:
        entries = list(base.iterdir())
    except OSError:
        return 0
    n = 0
    for d in entries:
        if d.name == keep or d.is_symlink() or not d.is_dir():
            continue
        with contextlib.suppress(OSError):
            n += _sweep_one(d)
    return n


class MeshChannel(LocalChannel):
    """A fresh hilmesh channel for one run: its name, connection string and clean-up.

    No process is started (members create the channel); :meth:`close` removes the channel's
    files once every member has left. A context manager. ``conn`` carries ``runtime_dir`` when
    one is given, so another process can join with it alone.

    :param channel: channel name; default a fresh ``hil-<random>``.
    :param runtime_dir: base directory (see :func:`channel_dir`).
    """

    interface = "hilmesh"

    def __init__(self, channel: str | None = None, *,
                 runtime_dir: str | os.PathLike[str] | None = None) -> None:
        super().__init__(channel, runtime_dir=runtime_dir)
        if self.runtime_dir is not None:
            self.conn += f"?runtime_dir={self.runtime_dir}"

    def members(self) -> list[tuple[int, int]]:
        """``(slot, pid)`` of every registered member (members that died stay listed until a
        sender notices; see :mod:`hil.bus.mesh`)."""
        try:
            raw = (self.dir / "registry").read_bytes()
        except FileNotFoundError:
            return []
        out = []
        for slot in range(MAX_MEMBERS):
            base = HEADER_SIZE + slot * SLOT_SIZE
            if len(raw) >= base + SLOT.size:
                state, _, pid, _, _ = SLOT.unpack_from(raw, base)
                if state:
                    out.append((slot, pid))
        return out

    def close(self) -> None:
        """Remove the channel's files when no live member is left. Idempotent."""
        d = self.dir
        if not d.is_dir():
            return
        if any(p.name.endswith(".fifo") and fifo_alive(p) for p in d.iterdir()):
            return
        for p in d.iterdir():
            with contextlib.suppress(OSError):
                p.unlink()
        with contextlib.suppress(OSError):
            d.rmdir()


# --- the member table (every function: channel lock held, ``mm`` the mapped registry) ------
def bump(mm: mmap.mmap) -> None:
    """Bump the registry's generation: every member re-reads the table before its next send."""
    _U64.pack_into(mm, GEN_OFFSET, _U64.unpack_from(mm, GEN_OFFSET)[0] + 1)


def member_alive(directory: Path, slot: int, token: int) -> bool:
    """True when member ``slot``/``token`` still reads its FIFO."""
    return fifo_alive(directory / fifo_name(slot, token))


def vacate(mm: mmap.mmap, directory: Path, slot: int, token: int) -> None:
    """Free ``slot`` if ``token`` still owns it, and remove its FIFO file."""
    base = HEADER_SIZE + slot * SLOT_SIZE
    state, _, _, cur, _ = SLOT.unpack_from(mm, base)
    if state and cur == token:
        mm[base] = 0
        bump(mm)
    with contextlib.suppress(OSError):
        os.unlink(directory / fifo_name(slot, token))


def reap_stale(mm: mmap.mmap, directory: Path) -> int:
    """Remove members whose owner died (its PID is gone, or nobody reads its FIFO) and FIFO
    files no slot owns (left by a member killed between its FIFO and its slot): a SIGKILLed
    member cannot clean up after itself. Returns the members removed."""
    owned: set[str] = set()
    reaped = 0
    for slot in range(MAX_MEMBERS):
        state, _, pid, token, _ = SLOT.unpack_from(mm, HEADER_SIZE + slot * SLOT_SIZE)
        if not state:
            continue
        if pid_alive(pid) and member_alive(directory, slot, token):
            owned.add(fifo_name(slot, token))
            continue
        vacate(mm, directory, slot, token)
        reaped += 1
    for p in directory.glob("m-*.fifo"):
        if p.name not in owned:
            with contextlib.suppress(OSError):
                p.unlink()
    return reaped


def free_slot(mm: mmap.mmap, directory: Path) -> int | None:
    """A free slot, reaping a member that no longer reads its FIFO when the table is full;
    None when every slot is in use."""
    for reap in (False, True):
        for slot in range(MAX_MEMBERS):
            state, _, _pid, token, _ = SLOT.unpack_from(mm, HEADER_SIZE + slot * SLOT_SIZE)
            if state == 0:
                return slot
            if reap and not member_alive(directory, slot, token):
                vacate(mm, directory, slot, token)
                return slot
    return None

