"""A scripted ground station: what the orchestrator (and tests) use to drive the gateway.

It speaks MAVLink 2 through pymavlink exactly as QGroundControl or MAVProxy would: heartbeat
as a GCS, PARAM_REQUEST_LIST / READ / SET, COMMAND_LONG with COMMAND_ACK and retries (the
``confirmation`` field counts them).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mav

from hil.errors import PeerTimeoutError
from hil.protocol.mavlink import connect

__all__ = ["LOCKSTEP_PATIENCE", "GroundStation"]

#: :class:`GroundStation` patience of a lockstep run: 15 s for a parameter's answer, longer
#: than the gateway's own lockstep CAN request timeout (5 s), so the gateway answers (value or
#: error) before the ground station would resend.
LOCKSTEP_PATIENCE = 10.0


class GroundStation:
    """A MAVLink ground station on ``conn`` (e.g. ``udpout:127.0.0.1:14550``).

    :param patience: factor on the default answer timeouts of :meth:`read_param`,
        :meth:`set_param` and :meth:`command` (1.5 s, 1.5 s, 2 s, as QGroundControl waits).
        A lockstep run asks for more (:data:`LOCKSTEP_PATIENCE`): on a loaded machine the
        answer can take seconds, and a resent request would put a second write on the bus.
    """

    def __init__(self, conn: str, *, system: int = 255, component: int = 190,
                 pump: Callable[[], None] | None = None, patience: float = 1.0) -> None:
        self.conn = connect(conn, system=system, component=component)
        self.patience = patience
        #: called before each receive: the in-process mode serves the gateway there (it runs
        #: in this thread, so the answers are waiting by the time the receive looks)
        self.pump = pump
        self.statustexts: list[str] = []
        self.target_system = 1
        self.target_component = 1
        self._next_hb = 0.0
        self._last_ts1 = 0  # the last sync's TIMESYNC ts1 (ns, unique)
        self.last_heartbeat: Any = None

    def close(self) -> None:
        """Close the link (idempotent)."""
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    def _beat(self) -> None:
        now = time.monotonic()
        if now >= self._next_hb:
            self._next_hb = now + 1.0
            self.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                         mav.MAV_STATE_ACTIVE)

    def _note(self, msg: Any) -> None:
        mtype = msg.get_type()
        if mtype == "STATUSTEXT":
            self.statustexts.append(msg.text)
        elif mtype == "HEARTBEAT" and msg.get_srcSystem() == self.target_system:
            self.last_heartbeat = msg

    def drain(self, limit: int = 10_000) -> int:
        """Read everything already waiting on the link without blocking (STATUSTEXTs are
        collected, the rest dropped); the number of messages read.

        A scripted ground station that does not read while the plant runs lets the vehicle's
        telemetry pile up; a loopback UDP socket holds only ~200 small datagrams, so the
        answer to its next request would be dropped by the kernel. The orchestrator drains
        while it waits for the plant, and every request drains first.
        """
        n = 0
        while n < limit:
            msg = self.conn.recv_match(blocking=False)
            if msg is None:
                break
            self._note(msg)
            n += 1
        return n

    def wait(self, pred: Callable[[Any], bool], timeout_s: float, what: str) -> Any:
        """Receive until ``pred(msg)``; STATUSTEXTs are collected on the way.

        :raises PeerTimeoutError: nothing matched in ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            self._beat()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise PeerTimeoutError(f"ground station: no {what} within {timeout_s} s")
            if self.pump is not None:
                self.pump()
            msg = self.conn.recv_match(blocking=True, timeout=min(
                remaining, 0.05 if self.pump is None else 0.001))
            if msg is None:
                continue
            self._note(msg)
            if pred(msg):
                return msg

    def wait_ready(self, timeout_s: float = 20.0) -> Any:
        """Wait for a vehicle heartbeat whose system_status is past BOOT."""
        return self.wait(
            lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == self.target_system
            and m.system_status != mav.MAV_STATE_BOOT,
            timeout_s, "ready vehicle heartbeat",
        )

    def fetch_params(self, timeout_s: float = 10.0) -> dict[str, float]:
        """PARAM_REQUEST_LIST; returns every parameter (re-requesting missing ones by index)."""
        self.conn.mav.param_request_list_send(self.target_system, self.target_component)
        got: dict[int, tuple[str, float]] = {}
        count = None
        deadline = time.monotonic() + timeout_s
        while count is None or len(got) < count:
            try:
                m = self.wait(lambda m: m.get_type() == "PARAM_VALUE",
                              min(1.0, max(0.01, deadline - time.monotonic())), "PARAM_VALUE")
            except PeerTimeoutError:
                if time.monotonic() >= deadline:
                    raise
                if count is not None:
                    for i in range(count):
                        if i not in got:
                            self.conn.mav.param_request_read_send(
                                self.target_system, self.target_component, b"", i)
                continue
            count = m.param_count
            got[m.param_index] = (m.param_id, m.param_value)
        return dict(got.values())

    def _param_exchange(self, send: Callable[[], None], name: str, timeout_s: float,
                        retries: int, *, settle: bool = False) -> float:
        """Send, wait up to ``timeout_s`` for PARAM_VALUE ``name``; resend up to ``retries``
        times in all, as QGroundControl and MAVProxy do (both requests are idempotent).
        ``settle``: then :meth:`sync`, and the value is the last PARAM_VALUE ``name`` before
        the sync's answer."""
        self.drain()
        for attempt in range(retries):
            send()
            try:
                m = self.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name,
                              timeout_s, f"PARAM_VALUE {name}")
            except PeerTimeoutError:
                if attempt == retries - 1:
                    raise
                continue
            return self._settled(name, float(m.param_value), timeout_s) if settle \
                else float(m.param_value)
        raise PeerTimeoutError(f"no PARAM_VALUE {name}")  # pragma: no cover (retries >= 1)

    def _settled(self, name: str, value: float, timeout_s: float) -> float:
        """The last PARAM_VALUE ``name`` (``value`` the first) before a :meth:`sync`."""
        values = [value]

        def seen(m: Any) -> None:
            if m.get_type() == "PARAM_VALUE" and m.param_id == name:
                values.append(float(m.param_value))

        self.sync(timeout_s, seen)
        return values[-1]

    def sync(self, timeout_s: float | None = None,
             seen: Callable[[Any], object] | None = None) -> bool:
        """A round trip through the vehicle: a TIMESYNC request (``tc1`` = 0, a ``ts1`` of
        its own) and its answer. The vehicle answers in order, so every message it sent
        before that answer has then been read (each passed to ``seen``). False when no
        answer came within ``timeout_s`` (default 1.5 s × ``patience``): a vehicle that does
        not answer TIMESYNC.
        """
        timeout_s = 1.5 * self.patience if timeout_s is None else timeout_s
        ts1 = self._last_ts1 = max(time.monotonic_ns(), self._last_ts1 + 1)
        self.conn.mav.timesync_send(0, ts1)

        def answer(m: Any) -> bool:
            if m.get_type() == "TIMESYNC" and m.tc1 != 0 and m.ts1 == ts1:
                return True
            if seen is not None:
                seen(m)
            return False

        try:
            self.wait(answer, timeout_s, "TIMESYNC answer")
        except PeerTimeoutError:
            return False
        return True

    def read_param(self, name: str, timeout_s: float | None = None, retries: int = 3) -> float:
        """PARAM_REQUEST_READ by name; the value from the answering PARAM_VALUE.

        :param timeout_s: wait per try, s (default 1.5 s × ``patience``).
        """
        return self._param_exchange(
            lambda: self.conn.mav.param_request_read_send(
                self.target_system, self.target_component, name.encode(), -1),
            name, 1.5 * self.patience if timeout_s is None else timeout_s, retries)

    def set_param(self, name: str, value: float, timeout_s: float | None = None,
                  retries: int = 3) -> float:
        """PARAM_SET; returns the value the vehicle reports as stored (old one if refused).

        The whole answer is taken (:meth:`sync` after the first PARAM_VALUE): hilgate's
        gateway echoes the requested value to the requester and then sends every link the
        value held (the nearest Q value), and the stored value is that last one. A
        :meth:`read_param` right after would otherwise take the held-value message as its
        answer, before the vehicle has read the parameter back.

        :param timeout_s: wait per try, s (default 1.5 s × ``patience``).
        """
        return self._param_exchange(
            lambda: self.conn.mav.param_set_send(
                self.target_system, self.target_component, name.encode(), float(value),
                mav.MAV_PARAM_TYPE_REAL32),
            name, 1.5 * self.patience if timeout_s is None else timeout_s, retries,
            settle=True)

    def command(self, command: int, *params: float, timeout_s: float | None = None,
                retries: int = 3) -> int:
        """COMMAND_LONG with retries (``confirmation`` 0, 1, ...); returns the MAV_RESULT.

        :param timeout_s: wait per try for the COMMAND_ACK, s (default 2 s × ``patience``).
        """
        timeout_s = 2.0 * self.patience if timeout_s is None else timeout_s
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.drain()
        for confirmation in range(retries):
            self.conn.mav.command_long_send(self.target_system, self.target_component, command,
                                            confirmation, *p)
            try:
                ack = self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command,
                                timeout_s, f"COMMAND_ACK {command}")
            except PeerTimeoutError:
                continue
            return int(ack.result)
        raise PeerTimeoutError(f"no COMMAND_ACK for command {command} after {retries} tries")

    def arm(self, arm: bool = True) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM."""
        return self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)

    def motor_test(self, node: int, percent: float, timeout_s: float = 0.0) -> int:
        """MAV_CMD_DO_MOTOR_TEST with MOTOR_TEST_THROTTLE_PERCENT (a speed setpoint)."""
        return self.command(mav.MAV_CMD_DO_MOTOR_TEST, float(node),
                            float(mav.MOTOR_TEST_THROTTLE_PERCENT), float(percent), timeout_s,
                            1.0, 0.0)
