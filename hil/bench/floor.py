"""The machine's floor, measured in the same run: timer wake-up latency of the kernel.

``cyclictest`` (Debian ``rt-tests``) at the bench's period when it is installed; otherwise a
Python sleep-wake probe (plain ``time.sleep`` to absolute deadlines, no spinning), which is
what a Python loop can get from the kernel without help.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.bench.stats import summarize

__all__ = ["Floor", "cyclictest_floor", "ipc_rtt_floor", "measure_floor", "python_floor"]


@dataclass
class Floor:
    """Wake-up latency samples of the floor probe, µs."""

    method: str
    period_us: int
    samples: list[float]
    notes: list[str] = field(default_factory=list)
    command: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready dict: method, period and the latency summary, µs."""
        return {
            "method": self.method,
            "period_us": self.period_us,
            "latency_us": summarize(self.samples).as_dict(),
            "command": self.command,
            "notes": self.notes,
        }


def python_floor(period_us: int, loops: int) -> Floor:
    """Sleep to ``t0 + k·period`` with ``time.sleep`` only; the wake lateness, µs."""
    period_ns = period_us * 1000
    samples: list[float] = []
    t0 = time.monotonic_ns()
    try:
        for k in range(1, loops + 1):
            deadline = t0 + k * period_ns
            gap = deadline - time.monotonic_ns()
            if gap > 0:
                time.sleep(gap / 1e9)
            samples.append(max(0, time.monotonic_ns() - deadline) / 1000.0)
    except KeyboardInterrupt:
        return Floor("python-sleep", period_us, samples, ["interrupted"])
    return Floor("python-sleep", period_us, samples)


def cyclictest_floor(
    period_us: int,
    loops: int,
    *,
    priority: int | None = None,
    cpu: int | None = None,
    mlock: bool = False,
    latency_hold: bool = False,
    max_us: int = 20_000,
) -> Floor | None:
    """Run cyclictest (one thread, same period, same priority/pinning as the bench).

    Returns None when cyclictest is not installed.
    """
    exe = shutil.which("cyclictest")
    if exe is None:
        return None
    with tempfile.TemporaryDirectory(prefix="hil-ct-") as tmp:
        jpath = Path(tmp) / "ct.json"
        cmd = [exe, "-q", "-i", str(period_us), "-l", str(loops), "-h", str(max_us),
               f"--histfile={Path(tmp) / 'ct.hist'}", f"--json={jpath}"]
        cmd += ["-p", str(priority)] if priority else ["--policy=other"]
        if cpu is not None:
            cmd += ["-a", str(cpu)]
        if mlock:
            cmd.append("-m")
        if not latency_hold:
            cmd.append("--default-system")  # don't hold /dev/cpu_dma_latency unless we do
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True,
                                  timeout=loops * period_us / 1e6 + 30)
        except (subprocess.TimeoutExpired, OSError) as exc:
            return Floor("cyclictest", period_us, [], [f"cyclictest failed: {exc}"], cmd)
        except KeyboardInterrupt:
            return Floor("cyclictest", period_us, [], ["interrupted"], cmd)
        if proc.returncode != 0 or not jpath.exists():
            err = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
            return Floor("cyclictest", period_us, [],
                         [f"cyclictest exit {proc.returncode}: {err[0]}"], cmd)
        doc = json.loads(jpath.read_text())
    thread = doc["thread"]["0"]
    samples: list[float] = []
    for us, count in thread["histogram"].items():
        samples.extend([float(us)] * int(count))
    overflow = int(thread["cycles"]) - len(samples)
    if overflow > 0:  # beyond the histogram: counted at the measured max
        samples.extend([float(thread["max"])] * overflow)
    notes = [f"{overflow} samples above {max_us} us counted at max"] if overflow > 0 else []
    return Floor("cyclictest", period_us, samples, notes, cmd)


def measure_floor(
    period_us: int,
    seconds: float,
    *,
    method: str = "auto",
    priority: int | None = None,
    cpu: int | None = None,
    mlock: bool = False,
    latency_hold: bool = False,
) -> Floor | None:
    """The floor by ``method`` (``auto``: cyclictest if installed, else Python; ``none``)."""
    if method == "none":
        return None
    loops = max(100, int(seconds * 1e6 / period_us))
    if method in ("auto", "cyclictest"):
        floor = cyclictest_floor(period_us, loops, priority=priority, cpu=cpu, mlock=mlock,
                                 latency_hold=latency_hold)
        if floor is not None and floor.samples:
            return floor
        if method == "cyclictest":
            return floor or Floor("cyclictest", period_us, [], ["cyclictest is not installed"])
        fallback = python_floor(period_us, loops)
        fallback.notes.append("cyclictest not installed (apt-get install rt-tests)"
                              if floor is None else "; ".join(floor.notes))
        return fallback
    return python_floor(period_us, loops)


_IPC_ECHO = r"""
import socket, sys
s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
s.bind(sys.argv[1])
print("ready", flush=True)
while True:
    data, addr = s.recvfrom(64)
    if data == b"q":
        break
    s.sendto(data, addr)
"""


def ipc_rtt_floor(count: int) -> list[float]:
    """Round trip of a 16-byte Unix datagram to an echo child process and back, µs.

    The floor any inter-process bus on this machine pays (two hops, two wake-ups).
    """
    samples: list[float] = []
    with tempfile.TemporaryDirectory(prefix="hil-ipc-") as tmp:
        echo_path, my_path = str(Path(tmp) / "echo"), str(Path(tmp) / "me")
        proc = subprocess.Popen([sys.executable, "-c", _IPC_ECHO, echo_path],
                                stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout is not None
            proc.stdout.readline()
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
                s.bind(my_path)
                s.connect(echo_path)
                s.settimeout(2.0)
                payload = bytes(16)
                for _ in range(count):
                    t0 = time.monotonic_ns()
                    s.send(payload)
                    s.recv(64)
                    samples.append((time.monotonic_ns() - t0) / 1e3)
                s.send(b"q")
            proc.wait(5)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return samples
