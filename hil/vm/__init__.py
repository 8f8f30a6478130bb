"""Run commands inside a small Linux guest that has SocketCAN (``vcan0``).

The host kernel here has no CAN; :mod:`hil.vm` boots a stock Debian kernel under QEMU (KVM when a
real one is present, software emulation otherwise) whose root is the host's own file system,
read-only over 9p, with the working tree writable at the same absolute path.

>>> from hil.vm import build_kit, run_in_guest  # doctest: +SKIP
>>> run_in_guest(["ip", "-br", "link", "show", "vcan0"], workdir=Path.cwd(), timeout_s=60)
"""

from __future__ import annotations

from hil.vm.errors import VMError, VMTimeoutError
from hil.vm.kit import Accel, Kit, build_kit, detect_accel, load_kit
from hil.vm.runner import GuestResult, run_in_guest

__all__ = [
    "Accel",
    "GuestResult",
    "Kit",
    "VMError",
    "VMTimeoutError",
    "build_kit",
    "detect_accel",
    "load_kit",
    "run_in_guest",
]
