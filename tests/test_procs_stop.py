"""A rig stop tells each node once: a second SIGTERM while a child's interpreter is exiting
(its Python handlers reset to the default by then) killed it with -15 instead of letting it
finish its clean exit (seen under load: mcu3 and mcu5 ended with -15)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from hil.rig.procs import ManagedProcess, ProcessGroup

# counts the SIGTERMs it gets (one line each in its log), then takes 0.5 s to exit cleanly
CHILD = """
import signal, sys, time
got = []
def on_term(signum, frame):
    got.append(signum)
    print("sigterm", flush=True)
signal.signal(signal.SIGTERM, on_term)
print("ready", flush=True)
while not got:
    time.sleep(0.01)
time.sleep(0.5)  # the clean exit's work (driving outputs safe, the last NODE_STATUS)
sys.exit(0)
"""


def _child(role: str, log: Path) -> ManagedProcess:
    p = ManagedProcess(role, [], log)
    p.argv = [sys.executable, "-c", CHILD]
    return p.start()


def test_stop_all_sends_the_first_group_one_sigterm(tmp_path: Path) -> None:
    group = ProcessGroup()
    for role in ("plant", "mcu1", "mcu2", "gateway"):
        group.procs.append(_child(role, tmp_path / f"{role}.log"))
    for p in group.procs:
        group.wait_output(p.role, "ready", timeout_s=60.0)
    t0 = time.monotonic()
    codes = group.stop_all(first=("mcu",), only_first=True)
    assert codes == {"mcu1": 0, "mcu2": 0}
    assert time.monotonic() - t0 < 5.0  # told at once, not one after the other's timeout
    for role in ("mcu1", "mcu2"):
        assert (tmp_path / f"{role}.log").read_text().count("sigterm") == 1, role
    rest = group.stop_all()
    assert rest == {"mcu1": 0, "mcu2": 0, "plant": 0, "gateway": 0}
    for role in ("plant", "gateway"):
        assert (tmp_path / f"{role}.log").read_text().count("sigterm") == 1, role
