"""The far end of ``bench bus``, run as a child process: ``python -m hil.bench.peer CONN``.

Echoes pings (ID 0x100 → 0x101, same data) and records their one-way latency from the
embedded send time; counts throughput frames (ID 0x200 + step, data = seq) per step; on a step
marker (0x300 + step) notes the bus's drop counter; on END (0x7FF) prints one JSON line and
exits.
"""

from __future__ import annotations

import json
import struct
import sys
import time
from collections.abc import Callable
from typing import Any

import can

from hil.bench.stats import sequence_gaps
from hil.bus import open_bus

PING_ID = 0x100
PONG_ID = 0x101
STEP_BASE = 0x200
MARK_BASE = 0x300
END_ID = 0x7FF
PING = struct.Struct("<II")  # seq, low 32 bits of the sender's monotonic ns
SEQ = struct.Struct("<I")


def serve(conn: str, ready: Callable[[], None]) -> dict[str, Any]:
    """Serve on ``conn`` until END (or 60 s of silence); return
    ``{"oneway_us": [...], "steps": {step: {...}}}``. ``ready()`` is called once the bus is open.
    """
    bus = open_bus(conn)
    oneway: list[float] = []
    seqs: dict[int, list[int]] = {}
    firsts: dict[int, int] = {}
    lasts: dict[int, int] = {}
    dropped_at: dict[int, int] = {}
    ready()
    try:
        while True:
            msg = bus.recv(60.0)
            if msg is None:
                break
            arb = msg.arbitration_id
            if arb == PING_ID:
                t_rx = time.monotonic_ns()
                bus.send(can.Message(arbitration_id=PONG_ID, is_extended_id=False,
                                     data=msg.data))
                _, t_low = PING.unpack(bytes(msg.data))
                oneway.append(((t_rx - t_low) & 0xFFFFFFFF) / 1e3)
            elif STEP_BASE <= arb < MARK_BASE:
                now = time.monotonic_ns()
                step = arb - STEP_BASE
                seqs.setdefault(step, []).append(SEQ.unpack_from(bytes(msg.data))[0])
                firsts.setdefault(step, now)
                lasts[step] = now
            elif MARK_BASE <= arb < END_ID:
                dropped_at[arb - MARK_BASE] = int(getattr(bus, "dropped", 0))
            elif arb == END_ID:
                break
    finally:
        bus.shutdown()
    steps: dict[int, dict[str, Any]] = {}
    prev_dropped = 0
    for step in sorted(set(seqs) | set(dropped_at)):
        got = seqs.get(step, [])
        d = dropped_at.get(step, prev_dropped)
        gaps = sequence_gaps(got)
        span_ns = lasts.get(step, 0) - firsts.get(step, 0)
        steps[step] = {
            "received": gaps.received, "max_seq": max(got) if got else -1,
            "reordered": gaps.reordered, "duplicates": gaps.duplicates,
            "dropped_counted": d - prev_dropped, "span_s": span_ns / 1e9,
        }
        prev_dropped = d
    return {"oneway_us": oneway, "steps": steps}


def main(argv: list[str]) -> int:
    """``python -m hil.bench.peer CONN``: print ``ready``, serve, print the report as JSON."""
    report = serve(argv[0], lambda: print("ready", flush=True))
    print(json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
