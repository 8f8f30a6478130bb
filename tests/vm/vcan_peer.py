"""A second process on vcan0 for the guest tests: ``echo`` or ``send`` frames via python-can.

Usage: ``vcan_peer.py echo COUNT [--fd]`` replies to COUNT frames with ID+1 and the same data;
``vcan_peer.py send COUNT`` sends COUNT frames (ID 0x100, data = 4-byte big-endian sequence).
Prints ``READY`` once its socket is bound, then waits for ``GO`` on stdin.
"""

from __future__ import annotations

import sys

import can


def main(argv: list[str]) -> int:
    mode, count = argv[0], int(argv[1])
    fd = "--fd" in argv
    with can.Bus(interface="socketcan", channel="vcan0", receive_own_messages=False, fd=fd) as bus:
        print("READY", flush=True)
        if sys.stdin.readline().strip() != "GO":
            return 2
        if mode == "echo":
            done = 0
            while done < count:
                msg = bus.recv(timeout=10.0)
                if msg is None:
                    print(f"echo: timed out after {done} frames", file=sys.stderr)
                    return 1
                reply = can.Message(
                    arbitration_id=msg.arbitration_id + 1,
                    is_extended_id=msg.is_extended_id,
                    data=msg.data,
                    is_fd=msg.is_fd,
                    bitrate_switch=msg.bitrate_switch,
                )
                bus.send(reply)
                done += 1
        elif mode == "send":
            for seq in range(count):
                bus.send(
                    can.Message(
                        arbitration_id=0x100, is_extended_id=False, data=seq.to_bytes(4, "big")
                    )
                )
        else:
            print(f"unknown mode {mode!r}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
