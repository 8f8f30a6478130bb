"""vcan0 throughput and latency between two processes with python-can (runs only in the guest).

    python -m hil.vm run -- python benchmarks/bench_vcan.py --repeat 3

prints one JSON object: for each repeat, the throughput of a burst of ``--frames`` 8-byte frames
from one process to one receiver (frames/s sent and received, frames lost) and the latency of
``--samples`` ping-pongs (one-way from the sender's ``send`` to the peer's ``recv`` return, and
round trip, in microseconds, p50/p90/p99/max); then the median over repeats. Without vcan0 (on
the host) it says so and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can

VCAN = "vcan0"
RCVBUF_BYTES = 8 * 1024 * 1024
THROUGHPUT_ID = 0x200
PING_ID = 0x300
PONG_ID = 0x301


def open_bus(rcvbuf: int | None = RCVBUF_BYTES) -> can.BusABC:
    """A socketcan bus on vcan0 with a forced receive buffer of ``rcvbuf`` bytes (None: default)."""
    bus = can.Bus(interface="socketcan", channel=VCAN, receive_own_messages=False)
    if rcvbuf is not None:
        sock: socket.socket = bus.socket  # type: ignore[attr-defined]
        sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), rcvbuf)
    return bus


def percentiles(values_us: list[float]) -> dict[str, float]:
    """p50/p90/p99/max/mean of ``values_us`` (microseconds), rounded to 0.1 µs."""
    s = sorted(values_us)

    def q(p: float) -> float:
        return s[min(len(s) - 1, int(p * len(s)))]

    return {
        "p50": round(q(0.50), 1),
        "p90": round(q(0.90), 1),
        "p99": round(q(0.99), 1),
        "max": round(s[-1], 1),
        "mean": round(statistics.fmean(s), 1),
    }


# ---------------------------------------------------------------- child roles


def child_rx(count: int, rcvbuf: int | None) -> dict[str, Any]:
    """Receive up to ``count`` throughput frames (stop after 2 s of silence)."""
    with open_bus(rcvbuf) as bus:
        bus.set_filters([{"can_id": THROUGHPUT_ID, "can_mask": 0x7FF, "extended": False}])
        print("READY", flush=True)
        sys.stdin.readline()
        got = 0
        first = last = 0.0
        seq_errors = 0
        expect = 0
        while got < count:
            msg = bus.recv(timeout=2.0)
            if msg is None:
                break
            now = time.monotonic()
            if got == 0:
                first = now
            last = now
            seq = int.from_bytes(msg.data[:4], "big")
            if seq != expect:
                seq_errors += 1
            expect = seq + 1
            got += 1
    span = last - first
    return {"received": got, "rx_span_s": span, "seq_gaps": seq_errors}


def child_echo(count: int) -> dict[str, Any]:
    """Answer ``count`` pings with pongs; report the one-way delays it saw (µs)."""
    one_way: list[float] = []
    with open_bus() as bus:
        bus.set_filters([{"can_id": PING_ID, "can_mask": 0x7FF, "extended": False}])
        print("READY", flush=True)
        sys.stdin.readline()
        for _ in range(count):
            msg = bus.recv(timeout=5.0)
            if msg is None:
                break
            now = time.monotonic_ns()
            sent = int.from_bytes(msg.data, "big")
            one_way.append((now - sent) / 1000.0)
            bus.send(can.Message(arbitration_id=PONG_ID, is_extended_id=False, data=msg.data))
    return {"one_way_us": one_way}


# ---------------------------------------------------------------- parent


def spawn(*args: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), "--child", *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None and proc.stdin is not None
    if proc.stdout.readline().strip() != "READY":
        proc.kill()
        raise RuntimeError(f"child {args} did not start")
    return proc


def finish(proc: subprocess.Popen[str]) -> dict[str, Any]:
    out, _ = proc.communicate(timeout=120)
    if proc.returncode != 0:
        raise RuntimeError(f"child failed with {proc.returncode}")
    result: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    return result


def throughput(frames: int, rcvbuf: int | None) -> dict[str, Any]:
    """Blast ``frames`` frames at one receiver; rates in frames/s."""
    rx = spawn("rx", str(frames), str(rcvbuf or 0))
    with open_bus() as bus:
        assert rx.stdin is not None
        rx.stdin.write("GO\n")
        rx.stdin.flush()
        time.sleep(0.05)
        t0 = time.monotonic()
        for seq in range(frames):
            bus.send(
                can.Message(
                    arbitration_id=THROUGHPUT_ID,
                    is_extended_id=False,
                    data=seq.to_bytes(4, "big") + b"\0\0\0\0",
                )
            )
        tx_s = time.monotonic() - t0
    res = finish(rx)
    lost = frames - int(res["received"])
    span = float(res["rx_span_s"])
    return {
        "frames": frames,
        "rcvbuf_bytes": rcvbuf or "default",
        "tx_fps": round(frames / tx_s),
        "rx_fps": round(res["received"] / span) if span > 0 else None,
        "lost": lost,
        "seq_gaps": res["seq_gaps"],
    }


def latency(samples: int, warmup: int = 100) -> dict[str, Any]:
    """Ping-pong ``samples`` times (after ``warmup``); delays in µs."""
    echo = spawn("echo", str(samples + warmup))
    rtt: list[float] = []
    with open_bus() as bus:
        bus.set_filters([{"can_id": PONG_ID, "can_mask": 0x7FF, "extended": False}])
        assert echo.stdin is not None
        echo.stdin.write("GO\n")
        echo.stdin.flush()
        for i in range(samples + warmup):
            t0 = time.monotonic_ns()
            bus.send(
                can.Message(
                    arbitration_id=PING_ID, is_extended_id=False, data=t0.to_bytes(8, "big")
                )
            )
            msg = bus.recv(timeout=5.0)
            if msg is None:
                raise RuntimeError(f"no pong {i}")
            if i >= warmup:
                rtt.append((time.monotonic_ns() - t0) / 1000.0)
    res = finish(echo)
    return {
        "samples": samples,
        "one_way_us": percentiles(list(res["one_way_us"])[warmup:]),
        "rtt_us": percentiles(rtt),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--frames", type=int, default=20000, help="frames per throughput burst")
    ap.add_argument("--samples", type=int, default=2000, help="ping-pongs per latency run")
    ap.add_argument("--repeat", type=int, default=3, help="runs; the median is reported")
    ap.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        role, count = args.child[0], int(args.child[1])
        if role == "rx":
            rcv = int(args.child[2]) or None
            print(json.dumps(child_rx(count, rcv)))
        else:
            print(json.dumps(child_echo(count)))
        return 0
    if not Path("/sys/class/net", VCAN).exists():
        print(json.dumps({"skipped": f"no {VCAN}: run in the guest (python -m hil.vm run -- ...)"}))
        return 2
    runs = []
    for _ in range(args.repeat):
        runs.append(
            {
                "throughput": throughput(args.frames, RCVBUF_BYTES),
                "throughput_default_rcvbuf": throughput(args.frames, None),
                "latency": latency(args.samples),
            }
        )

    def med(path: tuple[str, ...]) -> float | None:
        vals = []
        for r in runs:
            v: Any = r
            for p in path:
                v = v[p]
            if v is not None:
                vals.append(float(v))
        return statistics.median(vals) if vals else None

    summary = {
        "tx_fps": med(("throughput", "tx_fps")),
        "rx_fps": med(("throughput", "rx_fps")),
        "lost": med(("throughput", "lost")),
        "lost_default_rcvbuf": med(("throughput_default_rcvbuf", "lost")),
        "one_way_p50_us": med(("latency", "one_way_us", "p50")),
        "one_way_p99_us": med(("latency", "one_way_us", "p99")),
        "rtt_p50_us": med(("latency", "rtt_us", "p50")),
        "rtt_p99_us": med(("latency", "rtt_us", "p99")),
    }
    print(
        json.dumps(
            {
                "bench": "vcan",
                "kernel": platform.release(),
                "cpus": os.cpu_count(),
                "in_guest": os.environ.get("HILGATE_IN_GUEST") == "1",
                "median": summary,
                "runs": runs,
            },
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
