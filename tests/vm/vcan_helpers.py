"""Helpers for the guest-only vcan tests (imported by the tests and conftest.py)."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

HERE = Path(__file__).resolve().parent
VCAN = "vcan0"
VCAN_SYS = Path("/sys/class/net") / VCAN
#: Receive buffer asked of the kernel for receivers, in bytes (the default dropped 9-29 %).
RCVBUF_BYTES = 8 * 1024 * 1024
PEER = HERE / "vcan_peer.py"


def vcan_mtu() -> int:
    """MTU of vcan0 in bytes (72 = CAN FD capable, 16 = classic only)."""
    return int((VCAN_SYS / "mtu").read_text())


def big_rcvbuf(sock: socket.socket, nbytes: int = RCVBUF_BYTES) -> int:
    """Give ``sock`` a receive buffer of ``nbytes`` (forced past rmem_max as root); the result."""
    force = getattr(socket, "SO_RCVBUFFORCE", 33)
    try:
        sock.setsockopt(socket.SOL_SOCKET, force, nbytes)
    except PermissionError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, nbytes)
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


class Peer:
    """A ``vcan_peer.py`` child process: another Python process on the bus."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, str(PEER), *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().strip()
        if line != "READY":
            err = self.proc.stderr.read() if self.proc.stderr else ""
            self.proc.kill()
            raise RuntimeError(f"peer {args} did not start: {line!r} {err}")

    def go(self) -> None:
        """Tell the peer to start (after this process has opened its own bus)."""
        assert self.proc.stdin is not None
        self.proc.stdin.write("GO\n")
        self.proc.stdin.flush()

    def finish(self, timeout_s: float = 30.0) -> str:
        """Wait for the peer to exit successfully; its remaining stdout."""
        out, err = self.proc.communicate(timeout=timeout_s)
        assert self.proc.returncode == 0, f"peer failed ({self.proc.returncode}): {err}"
        return out

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def wait_until(pred: Callable[[], bool], timeout_s: float) -> bool:
    """Poll ``pred()`` every 10 ms until true or ``timeout_s`` seconds (monotonic) pass."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return bool(pred())
