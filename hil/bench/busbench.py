"""``bench bus``: frame round trip, one-way latency and throughput to loss on any bus.

A peer child process (:mod:`hil.bench.peer`) opens the same connection string. Round trip: ping
→ pong, back to back (or at ``--ping-rate``). One-way: the peer's receive time minus the send
time embedded in the ping (both ``CLOCK_MONOTONIC``, one machine). Throughput: steps of offered
rate, frames/s, each ``--step-seconds`` long; a step has loss when the peer received fewer frames
than were sent; the figure is the highest delivered rate of a step without loss.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import can

from hil.bench.floor import ipc_rtt_floor, measure_floor
from hil.bench.peer import END_ID, MARK_BASE, PING, PING_ID, PONG_ID, SEQ, STEP_BASE, serve
from hil.bench.report import BenchResult, Progress
from hil.bench.servers import Server, start_server
from hil.bench.stats import ratio, summarize
from hil.bus import open_bus
from hil.bus.connection import parse_connection
from hil.errors import BusError, ConfigError

__all__ = ["DEFAULT_STEPS", "add_arguments", "run_bus"]

#: Offered rates of the throughput steps, frames/s (0 = as fast as the sender can).
DEFAULT_STEPS = (1_000, 2_000, 5_000, 10_000, 20_000, 50_000, 100_000, 0)
MAX_RATE_FPS = 1_000_000


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``bus`` options."""
    p.add_argument("--bus", required=True, help="connection string (hilbus:x, remote:ws://...)")
    p.add_argument("--start", action="store_true",
                   help="start the hub / relay the connection string names, then stop it")
    p.add_argument("--count", type=int, default=2000, help="round trips (default 2000)")
    p.add_argument("--ping-rate", type=float, default=0.0,
                   help="pings per second, Hz (default 0 = back to back)")
    p.add_argument("--max-rate", type=float, default=None,
                   help="highest offered throughput step, frames/s (default: up to unpaced)")
    p.add_argument("--step-seconds", type=float, default=1.0, help="throughput step length, s")
    p.add_argument("--no-throughput", action="store_true", help="skip the throughput steps")


def _validate(args: argparse.Namespace) -> list[int]:
    if args.count < 1:
        raise ConfigError(f"--count must be >= 1, got {args.count}")
    if not 0 <= args.ping_rate <= 100_000:
        raise ConfigError(f"impossible ping rate {args.ping_rate} Hz (0..100000)")
    if args.max_rate is not None and not 0 < args.max_rate <= MAX_RATE_FPS:
        raise ConfigError(f"impossible rate {args.max_rate} frames/s (0 < rate <= {MAX_RATE_FPS})")
    if args.step_seconds <= 0:
        raise ConfigError("--step-seconds must be > 0")
    if args.max_rate is None:
        return list(DEFAULT_STEPS)
    return [r for r in DEFAULT_STEPS if 0 < r < args.max_rate] + [int(args.max_rate)]


class _ThreadPeer:
    """The peer in a thread, for in-process buses (``virtual``)."""

    def __init__(self, conn: str) -> None:
        self._ready = threading.Event()
        self._report: dict[str, Any] = {}
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(conn,), daemon=True)
        self._thread.start()
        if not self._ready.wait(10):
            raise BusError(f"bench peer could not open {conn}: {self._error}")

    def _run(self, conn: str) -> None:
        try:
            self._report = serve(conn, self._ready.set)
        except BaseException as exc:  # reported to the caller through _ready's timeout
            self._error = exc

    def finish(self, timeout_s: float) -> dict[str, Any]:
        self._thread.join(timeout_s)
        return self._report


class _ProcessPeer:
    """The peer as a child process (every inter-process bus)."""

    def __init__(self, conn: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "hil.bench.peer", conn], stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            start_new_session=True,  # Ctrl-C goes to the bench, which ends the peer with END
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().strip()
        if line != "ready":
            self.proc.wait(10)
            assert self.proc.stderr is not None
            err = self.proc.stderr.read().strip().splitlines()
            raise BusError(f"bench peer could not open {conn}: {err[-1] if err else line}")

    def finish(self, timeout_s: float) -> dict[str, Any]:
        try:
            out, _ = self.proc.communicate(timeout=timeout_s)
            lines = out.strip().splitlines()
            report: dict[str, Any] = json.loads(lines[-1]) if lines else {}
            return report
        except (subprocess.TimeoutExpired, json.JSONDecodeError):
            return {}

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@contextlib.contextmanager
def _peer(conn: str) -> Iterator[_ThreadPeer | _ProcessPeer]:
    if parse_connection(conn).interface == "virtual":
        yield _ThreadPeer(conn)
        return
    peer = _ProcessPeer(conn)
    try:
        yield peer
    finally:
        peer.kill()


def _msg(arb: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arb, is_extended_id=False, data=data)


def _round_trips(bus: can.BusABC, args: argparse.Namespace, rtt: list[float]) -> int:
    lost = 0
    progress = Progress("bench bus: round trips", args.count)
    period_ns = int(1e9 / args.ping_rate) if args.ping_rate else 0
    t_next = time.monotonic_ns()
    for seq in range(args.count):
        if period_ns:
            t_next += period_ns
            gap = t_next - time.monotonic_ns()
            if gap > 0:
                time.sleep(gap / 1e9)
        t0 = time.monotonic_ns()
        bus.send(_msg(PING_ID, PING.pack(seq, t0 & 0xFFFFFFFF)), timeout=1.0)
        deadline = t0 + 1_000_000_000
        while True:
            left = (deadline - time.monotonic_ns()) / 1e9
            reply = bus.recv(max(0.0, left))
            if reply is None:
                lost += 1
                break
            if reply.arbitration_id == PONG_ID and PING.unpack(bytes(reply.data))[0] == seq:
                rtt.append((time.monotonic_ns() - t0) / 1e3)
                break
        progress.update(seq)
    return lost


def _throughput(bus: can.BusABC, steps: list[int], step_s: float) -> list[dict[str, Any]]:
    sent: list[dict[str, Any]] = []
    for k, rate in enumerate(steps):
        n = 0
        t0 = time.monotonic_ns()
        end = t0 + int(step_s * 1e9)
        tick_ns = 1_000_000
        next_tick = t0
        while True:
            now = time.monotonic_ns()
            if now >= end:
                break
            if rate:
                due = int((now - t0) / 1e9 * rate) + 1
                while n < due:
                    bus.send(_msg(STEP_BASE + k, SEQ.pack(n)), timeout=5.0)
                    n += 1
                next_tick += tick_ns
                gap = next_tick - time.monotonic_ns()
                if gap > 0:
                    time.sleep(gap / 1e9)
            else:
                for _ in range(64):
                    bus.send(_msg(STEP_BASE + k, SEQ.pack(n)), timeout=5.0)
                    n += 1
        elapsed = (time.monotonic_ns() - t0) / 1e9
        time.sleep(0.3)  # let the peer drain before the marker
        bus.send(_msg(MARK_BASE + k, b""), timeout=5.0)
        sent.append({"offered_fps": rate or None, "sent": n, "send_fps": n / elapsed})
        sys.stderr.write(f"bench bus: step {k}: offered {rate or 'max'} frames/s, "
                         f"sent {n / elapsed:.0f} frames/s\n")
    return sent


def run_bus(args: argparse.Namespace) -> BenchResult:
    """Measure round trip, one-way latency and throughput on ``args.bus``.

    :raises ConfigError: impossible rate or count.
    :raises BusError: the bus is not there (or its server could not be started).
    """
    steps = _validate(args)
    result = BenchResult("bus", {
        "bus": args.bus, "count": args.count, "ping_rate_hz": args.ping_rate,
        "steps_fps": steps, "step_seconds": args.step_seconds,
    })
    rtt: list[float] = []
    server: Server | None = start_server(args.bus) if args.start else None
    try:
        bus = open_bus(args.bus)
        try:
            with _peer(args.bus) as peer:
                oneway: list[float] = []
                try:
                    result.extra["lost_round_trips"] = _round_trips(bus, args, rtt)
                    if not args.no_throughput:
                        sent = _throughput(bus, steps, args.step_seconds)
                        result.extra["throughput_steps"] = sent
                except KeyboardInterrupt:
                    result.interrupted = True
                finally:
                    with contextlib.suppress(can.CanError):
                        bus.send(_msg(END_ID, b""), timeout=2.0)
                    try:
                        report = peer.finish(30.0)
                    except KeyboardInterrupt:
                        report = {}
                oneway = [float(x) for x in report.get("oneway_us", [])]
                _merge_steps(result, report.get("steps", {}))
        finally:
            bus.shutdown()
    finally:
        if server is not None:
            server.close()
    result.series = {"round_trip": rtt, "one_way": oneway}
    if not result.interrupted:
        _add_floor(result, args, rtt)
    return result


def _merge_steps(result: BenchResult, peer_steps: dict[str, Any]) -> None:
    steps = result.extra.get("throughput_steps")
    if not steps:
        return
    best: float | None = None
    peer_steps = {str(k): v for k, v in peer_steps.items()}  # JSON keys are strings
    for k, step in enumerate(steps):
        got = peer_steps.get(str(k), {})
        received = int(got.get("received", 0))
        counted = int(got.get("dropped_counted", 0))
        step.update({
            "received": received,
            "lost": step["sent"] - received,
            "dropped_counted": counted,
            "silent_loss": step["sent"] - received - counted,
            "delivered_fps": received / got["span_s"] if got.get("span_s") else None,
        })
        # a sender that cannot offer the rate is noted, not a loss; the first loss ends it
        step["sender_saturated"] = bool(
            step["offered_fps"] and step["send_fps"] < 0.9 * step["offered_fps"]
        )
        if step["lost"] == 0 and step["delivered_fps"]:
            best = max(best or 0.0, step["delivered_fps"])
        if step["lost"]:
            break
    result.extra["throughput_to_loss_fps"] = best


def _add_floor(result: BenchResult, args: argparse.Namespace, rtt: list[float]) -> None:
    period_us = int(1e6 / args.ping_rate) if args.ping_rate else 1000
    try:
        floor = measure_floor(period_us, args.floor_seconds, method=args.floor)
        ipc = ipc_rtt_floor(max(200, min(args.count, 5000)))
    except KeyboardInterrupt:
        result.notes.append("floor interrupted")
        return
    ours = summarize(rtt)
    if floor is not None:
        result.extra["floor"] = floor.as_dict()
        result.notes.extend(floor.notes)
        result.extra["ratio_to_floor"] = {"rtt_p50": ratio(ours.p50, summarize(floor.samples).p50)}
    result.extra["ipc_floor"] = {"method": "unix-dgram ping-pong between two processes",
                                 "rtt_us": summarize(ipc).as_dict()}
    ipc_s = summarize(ipc)
    result.extra.setdefault("ratio_to_floor", {}).update({
        "rtt_p50_to_ipc": ratio(ours.p50, ipc_s.p50),
        "rtt_p99_to_ipc": ratio(ours.p99, ipc_s.p99),
    })
