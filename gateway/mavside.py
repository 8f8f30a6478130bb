"""The gateway's MAVLink side: a vehicle ground stations accept, bridged to the CAN nodes.

Presents itself as system 1, component 1 (MAV_COMP_ID_AUTOPILOT1), MAV_TYPE_QUADROTOR,
MAV_AUTOPILOT_GENERIC, so QGroundControl and MAVProxy connect to it as to a vehicle.

Parameters: each node's parameter ``NAME`` is ``N<node>_NAME`` on MAVLink. Values use the
C-cast encoding (the float value of the real number, as ArduPilot does): Q-format parameters
(frac_bits > 0) are MAV_PARAM_TYPE_REAL32 with value raw·2^-frac; integer ones keep their
integer MAV_PARAM_TYPE and carry the integer as a float. A PARAM_SET goes to the node over CAN;
the node's answer decides. PARAM_VALUE is broadcast after every PARAM_SET, with the stored value
— the old one when the node refused — and a refusal also gets a STATUSTEXT.

Commands (COMMAND_LONG, answered with COMMAND_ACK):

* MAV_CMD_COMPONENT_ARM_DISARM: param1 1 arms, 0 disarms every node.
* MAV_CMD_DO_MOTOR_TEST — the speed setpoint command: param1 motor instance = node ID (0: all),
  param2 MOTOR_TEST_THROTTLE_PERCENT, param3 speed in percent of the node's SPD_MAX (0..100),
  param4 timeout in s (0: hold until changed). Refused (DENIED) unless the node is armed; other
  throttle types are UNSUPPORTED; a value out of 0..100 is DENIED.

Telemetry at ``telemetry_hz``: NAMED_VALUE_FLOAT ``N<n>_SPD`` (counts/tick), ``N<n>_SP``,
``N<n>_PWM`` and ACTUATOR_CONTROL_TARGET group 0 (controls[n-1] = duty/1023; the
common dialect has no ACTUATOR_OUTPUT_STATUS); HEARTBEAT and SYS_STATUS
at 1 Hz; STATUSTEXT for node events.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections import deque
from pathlib import Path
from typing import IO, Any

from pymavlink.dialects.v20 import common as mav

from firmware_sim.eeprom import ParamStatus
from firmware_sim.node import AckResult, NodeCommand, NodeState
from gateway.canside import CanSide, NodeInfo, ParamEntry
from gateway.extensions import load_extensions
from hil.errors import PeerTimeoutError
from hil.mavlink import connect

__all__ = ["MavlinkService"]

log = logging.getLogger(__name__)

_ACK = {
    AckResult.ACCEPTED: mav.MAV_RESULT_ACCEPTED,
    AckResult.DENIED: mav.MAV_RESULT_DENIED,
    AckResult.UNSUPPORTED: mav.MAV_RESULT_UNSUPPORTED,
    AckResult.FAILED: mav.MAV_RESULT_FAILED,
}
_STATUS_TEXT = {
    ParamStatus.UNKNOWN: "unknown parameter",
    ParamStatus.OUT_OF_RANGE: "value out of range",
    ParamStatus.READ_ONLY: "read-only parameter",
    ParamStatus.BAD_OP: "bad request",
}


class TlogWriter:
    """A .tlog: for each packet an 8-byte big-endian µs timestamp then the raw packet.

    The timestamp is wall-clock time because that is the format (mavlogdump reads it so); it
    is never used for timing.
    """

    def __init__(self, path: Path) -> None:
        self._f: IO[bytes] | None = open(path, "wb")  # noqa: SIM115

    def write(self, buf: bytes) -> None:
        if self._f is not None:
            self._f.write(struct.pack(">Q", int(time.time() * 1e6)) + buf)

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


class MavlinkService:
    """The MAVLink endpoint (see the module docstring).

    :param conn: pymavlink connection string (``udpin:127.0.0.1:14550``).
    :param can: the CAN side.
    :param keepalive: resend setpoints every 100 ms (real time; off in lockstep).
    """

    def __init__(
        self,
        conn: str,
        can: CanSide,
        *,
        telemetry_hz: float = 10.0,
        keepalive: bool = True,
        tlog: Path | None = None,
        expect_nodes: int = 0,
    ) -> None:
        self.mav_conn = connect(conn, system=1, component=mav.MAV_COMP_ID_AUTOPILOT1)
        self.mav = self.mav_conn.mav
        self.can = can
        self.telemetry_period = 1.0 / telemetry_hz if telemetry_hz > 0 else math.inf
        self.keepalive = keepalive
        self.expect_nodes = expect_nodes
        self.bad_packets = 0
        self.packets_rx = 0
        self.commanded: dict[int, int] = {}
        self._motor_test_until: dict[int, float] = {}
        self._texts: deque[tuple[int, str]] = deque(maxlen=64)
        self._tlog = TlogWriter(tlog) if tlog else None
        if self._tlog is not None:
            tl = self._tlog
            self.mav.set_send_callback(lambda m, *a, **k: tl.write(m.get_msgbuf()))
        now = time.monotonic()
        self._next_hb = now
        self._next_probe = now
        self._probed = False
        self._next_tlm = now
        self._next_keepalive = now
        self._next_text = now
        self._boot = now
        can.on_event = self.statustext
        self.extensions = load_extensions(self)
        for ext in self.extensions:
            can.listeners.append(ext.on_frame)

    # --- helpers --------------------------------------------------------------------------
    def statustext(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT (sent at most 10 per second)."""
        log.info("statustext: %s", text)
        self._texts.append((severity, text[:50]))

    def _params(self) -> list[tuple[NodeInfo, ParamEntry]]:
        out = []
        for nid in sorted(self.can.nodes):
            info = self.can.nodes[nid]
            out.extend((info, p) for p in info.params)
        return out

    @staticmethod
    def param_name(node: int, p: ParamEntry) -> str:
        """MAVLink name of a node parameter."""
        return f"N{node}_{p.name}"[:16]

    @staticmethod
    def mav_type(p: ParamEntry) -> int:
        """The MAV_PARAM_TYPE reported for ``p``."""
        return mav.MAV_PARAM_TYPE_REAL32 if p.frac_bits > 0 else p.ptype

    def _send_param(self, info: NodeInfo, p: ParamEntry, index: int, count: int) -> None:
        self.mav.param_value_send(self.param_name(info.node_id, p).encode(), p.value,
                                  self.mav_type(p), count, index)

    def _find(self, name: str) -> tuple[NodeInfo, ParamEntry, int] | None:
        for i, (info, p) in enumerate(self._params()):
            if self.param_name(info.node_id, p) == name:
                return info, p, i
        return None

    @property
    def ready(self) -> bool:
        """All expected nodes found and their parameters loaded."""
        loaded = sum(1 for n in self.can.nodes.values() if n.params_loaded)
        return loaded >= self.expect_nodes

    # --- the loop body ----------------------------------------------------------------------
    @property
    def dropped_packets(self) -> int:
        """Bad packets plus unfinished ones dropped when the next datagram arrived."""
        return self.bad_packets + int(getattr(self.mav_conn, "partial_drops", 0))

    def poll(self) -> None:
        """Handle every MAVLink packet waiting, then the periodic duties."""
        while True:
            msg = self.mav_conn.recv_msg()
            if msg is None:
                break
            self.packets_rx += 1
            if self._tlog is not None:
                self._tlog.write(msg.get_msgbuf())
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                self.bad_packets += 1
                continue
            handler = getattr(self, f"_on_{mtype.lower()}", None)
            try:
                if handler is not None:
                    handler(msg)
                else:
                    for ext in self.extensions:
                        if ext.on_message(msg):
                            break
            except PeerTimeoutError as exc:
                self.statustext(3, f"CAN timeout: {exc}"[:50])
        for nid in self.can.take_new_nodes():
            try:
                self.can.load_params(nid)
            except PeerTimeoutError as exc:
                self.statustext(3, f"node {nid}: param table: {exc}"[:50])
        now = time.monotonic()
        self._periodic(now)
        for ext in self.extensions:
            ext.periodic(now)

    def _periodic(self, now: float) -> None:
        if (not self.ready or not self._probed) and now >= self._next_probe:
            self._next_probe = now + 1.0
            self._probed = True
            self.can.probe()
        if now >= self._next_hb:
            self._next_hb += 1.0
            self._heartbeat()
            self._sys_status()
        if now >= self._next_tlm:
            self._next_tlm = now + self.telemetry_period
            self._telemetry()
        if self.keepalive and now >= self._next_keepalive:
            self._next_keepalive = now + 0.1
            for nid, sp in self.commanded.items():
                until = self._motor_test_until.get(nid)
                if until is not None and now >= until:
                    sp = self.commanded[nid] = 0
                    del self._motor_test_until[nid]
                if nid in self.can.nodes:
                    self.can.setpoint(nid, sp, ack=False)
        if self._texts and now >= self._next_text:
            self._next_text = now + 0.1
            sev, text = self._texts.popleft()
            self.mav.statustext_send(sev, text.encode())

    def _heartbeat(self) -> None:
        nodes = list(self.can.nodes.values())
        armed = any(n.state == NodeState.ARMED for n in nodes)
        if any(n.state == NodeState.FAULT for n in nodes):
            status = mav.MAV_STATE_CRITICAL
        elif not self.ready:
            status = mav.MAV_STATE_BOOT
        else:
            status = mav.MAV_STATE_ACTIVE if armed else mav.MAV_STATE_STANDBY
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        )
        self.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_GENERIC, base, 0, status)

    def _sys_status(self) -> None:
        nodes = list(self.can.nodes.values())
        present = mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS if nodes else 0
        healthy = present if all(n.state != NodeState.FAULT for n in nodes) else 0
        load = max((n.cpu_load for n in nodes), default=0) * 10
        drops = self.can.malformed + self.dropped_packets
        self.mav.sys_status_send(present, present, healthy, min(load, 1000), 0, -1, -1,
                                 0, min(drops, 65535), 0, 0, 0, 0)

    def _telemetry(self) -> None:
        t_ms = int((time.monotonic() - self._boot) * 1000) & 0xFFFFFFFF
        controls = [0.0] * 8
        for nid, info in sorted(self.can.nodes.items()):
            for suffix, v in (("SPD", info.speed), ("SP", info.setpoint), ("PWM", info.duty)):
                self.mav.named_value_float_send(t_ms, f"N{nid}_{suffix}".encode(), float(v))
            if nid <= 8:
                controls[nid - 1] = info.duty / 1023.0
        if self.can.nodes:
            self.mav.actuator_control_target_send(t_ms * 1000, 0, controls)

    # --- parameters ---------------------------------------------------------------------
    def _on_param_request_list(self, msg: Any) -> None:
        params = self._params()
        for i, (info, p) in enumerate(params):
            self._send_param(info, p, i, len(params))

    def _on_param_request_read(self, msg: Any) -> None:
        params = self._params()
        if msg.param_index >= 0:
            if msg.param_index >= len(params):
                return
            info, p = params[msg.param_index]
            index = msg.param_index
        else:
            found = self._find(_name(msg.param_id))
            if found is None:
                self.statustext(4, f"unknown parameter {_name(msg.param_id)}")
                return
            info, p, index = found
        resp = self.can.param_request(info.node_id, 0, p.index)  # fresh from the node
        p.raw = resp["value"]
        self._send_param(info, p, index, len(params))

    def _on_param_set(self, msg: Any) -> None:
        name = _name(msg.param_id)
        found = self._find(name)
        if found is None:
            self.statustext(4, f"PARAM_SET {name}: unknown parameter")
            return
        info, p, index = found
        count = len(self._params())
        value = float(msg.param_value)
        raw = _to_raw(p, value)
        if raw is None:
            self.statustext(4, f"{name}: {value:g} is not a valid value")
            self._send_param(info, p, index, count)
            return
        status, stored = self.can.param_write(info.node_id, p.index, raw)
        p.raw = stored
        if status != ParamStatus.OK:
            self.statustext(4, f"{name}={value:g} refused: {_STATUS_TEXT.get(status, status)}")
        self._send_param(info, p, index, count)

    # --- commands -----------------------------------------------------------------------
    def _ack(self, msg: Any, result: int) -> None:
        self.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(),
                                  msg.get_srcComponent())

    def _on_command_long(self, msg: Any) -> None:
        if msg.target_system not in (0, self.mav.srcSystem):
            return
        cmd = msg.command
        try:
            if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                self._ack(msg, self._arm(msg.param1 >= 0.5))
            elif cmd == mav.MAV_CMD_DO_MOTOR_TEST:
                self._ack(msg, self._motor_test(msg))
            else:
                for ext in self.extensions:
                    result = ext.on_command(msg)
                    if result is not None:
                        self._ack(msg, result)
                        return
                self._ack(msg, mav.MAV_RESULT_UNSUPPORTED)
        except PeerTimeoutError as exc:
            self.statustext(3, f"command {cmd}: {exc}"[:50])
            self._ack(msg, mav.MAV_RESULT_FAILED)

    def _arm(self, arm: bool) -> int:
        if not self.can.nodes:
            self.statustext(4, "no nodes on the bus")
            return int(mav.MAV_RESULT_DENIED)
        worst = AckResult.ACCEPTED
        for nid in sorted(self.can.nodes):
            r = self.can.command(nid, NodeCommand.ARM if arm else NodeCommand.DISARM)
            if r != AckResult.ACCEPTED:
                self.statustext(4, f"node {nid} refused {'arm' if arm else 'disarm'}")
                worst = max(worst, r)
            elif not arm:
                self.commanded.pop(nid, None)
        return int(_ACK[worst])

    def _motor_test(self, msg: Any) -> int:
        instance, kind, value, timeout = int(msg.param1), int(msg.param2), msg.param3, msg.param4
        if kind != mav.MOTOR_TEST_THROTTLE_PERCENT:
            self.statustext(4, "motor test: only throttle type PERCENT is supported")
            return int(mav.MAV_RESULT_UNSUPPORTED)
        if not (math.isfinite(value) and 0.0 <= value <= 100.0):
            self.statustext(4, f"motor test: {value} % out of 0..100")
            return int(mav.MAV_RESULT_DENIED)
        targets = sorted(self.can.nodes) if instance == 0 else [instance]
        for nid in targets:
            info = self.can.nodes.get(nid)
            if info is None:
                self.statustext(4, f"motor test: no node {nid}")
                return int(mav.MAV_RESULT_DENIED)
            if info.state != NodeState.ARMED:
                self.statustext(4, f"motor test: node {nid} not armed")
                return int(mav.MAV_RESULT_DENIED)
        for nid in targets:
            info = self.can.nodes[nid]
            spd = info.param("SPD_MAX")
            spd_max = spd.raw if spd is not None else 0
            sp = round(value / 100.0 * spd_max)
            r = self.can.setpoint(nid, sp, ack=True)
            if r != AckResult.ACCEPTED:
                return int(_ACK[r if r is not None else AckResult.FAILED])
            self.commanded[nid] = sp
            if timeout > 0:
                self._motor_test_until[nid] = time.monotonic() + timeout
            else:
                self._motor_test_until.pop(nid, None)
        return int(mav.MAV_RESULT_ACCEPTED)

    def close(self) -> None:
        """Close the MAVLink port and the tlog (idempotent)."""
        if self._tlog is not None:
            self._tlog.close()
        if self.mav_conn is not None:
            self.mav_conn.close()
            self.mav_conn = None  # type: ignore[assignment]


def _name(param_id: str | bytes) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", "replace")
    return param_id.split("\0", 1)[0]


def _to_raw(p: ParamEntry, value: float) -> int | None:
    """Real value → raw integer for the node; None when it can't be represented at all."""
    if not math.isfinite(value):
        return None
    raw = round(value * (1 << p.frac_bits)) if p.frac_bits > 0 else round(value)
    if p.frac_bits <= 0 and raw != value:
        return None
    # The node checks the range; keep within int32 so the frame can carry it.
    return max(-(2**31), min(2**31 - 1, raw))
