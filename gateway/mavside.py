"""The gateway's MAVLink side: a vehicle ground stations accept, bridged to the CAN nodes.

Presents itself as system 1, component 1 (MAV_COMP_ID_AUTOPILOT1), MAV_TYPE_QUADROTOR,
MAV_AUTOPILOT_GENERIC, so QGroundControl and MAVProxy connect to it as to a vehicle. It serves
any number of endpoints through :class:`gateway.router.Router` (routing, signing, statistics,
the .tlog).

**Parameters** (the PARAM microservice, for every node on the bus): each node parameter
``NAME`` is ``N<node>_NAME`` on MAVLink (at most 16 characters; a name of exactly 16 is sent
without a NUL, as the protocol allows). Indexes run over all nodes in node-ID order, so
``param_count`` changes when a node appears or vanishes. Values use the **C-cast encoding**
(AUTOPILOT_VERSION advertises MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST): Q-format parameters
(frac_bits > 0) are MAV_PARAM_TYPE_REAL32 with value raw·2^-frac; integer ones keep their
integer MAV_PARAM_TYPE and carry the integer as a float. A PARAM_SET goes to the node over CAN;
the node's answer decides. PARAM_VALUE is broadcast after every PARAM_SET with the stored value
— the old one when refused — and a refusal also gets a STATUSTEXT and a PARAM_ERROR (ignored by
peers that don't know it). The node parameter's own type decides what a PARAM_SET may carry:
a non-integer value for an integer parameter is refused, whatever ``param_type`` the set says.

**MAVLink FTP**: ``@PARAM/param.pck`` (ArduPilot's packed parameter file) is served at once,
so MAVProxy's and QGroundControl's first parameter download succeeds without a timeout; every
other path is NAKed at once (:mod:`gateway.ftp`).

**Commands** (COMMAND_LONG and COMMAND_INT, answered with COMMAND_ACK to the sender). A retry
(``confirmation`` > 0, same command and parameters, same sender, within 5 s) of a command
already executed is not executed again: its ACK is repeated.

* MAV_CMD_COMPONENT_ARM_DISARM: param1 1 arms, 0 disarms every node (any other value:
  DENIED). Arming is all or none: when a node refuses or does not answer, the nodes that
  accepted are disarmed again and the ACK carries the worst result.
* MAV_CMD_DO_MOTOR_TEST — the speed setpoint command: param1 motor instance = node ID (0: all),
  param2 MOTOR_TEST_THROTTLE_PERCENT, param3 speed in percent of the node's SPD_MAX (0..100),
  param4 timeout in s (0: hold until changed). Refused (DENIED) unless the node is armed; other
  throttle types are UNSUPPORTED; a value out of 0..100, an instance that is not an integer
  0..255, a timeout that is negative or not finite are DENIED.
* MAV_CMD_SET_MESSAGE_INTERVAL (param1 message ID, param2 interval µs; -1 off, 0 default),
  MAV_CMD_GET_MESSAGE_INTERVAL, MAV_CMD_REQUEST_MESSAGE (param1 message ID; param2 the message
  ID when asking for MESSAGE_INTERVAL): a MESSAGE_INTERVAL answers the interval ones.
  A message ID that is not an integer 0..65535 (MESSAGE_INTERVAL's field is a uint16), an
  interval that is not finite or above 2^31-1 µs (its int32) are DENIED; intervals below
  1 ms are raised to 1 ms. Messages that can be streamed or requested are those registered with
  :meth:`MavlinkService.register_stream` (extensions add theirs there).
* MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: AUTOPILOT_VERSION.
* MAV_CMD_CAN_FORWARD and CAN_FILTER_MODIFY / CAN_FRAME / CANFD_FRAME: :mod:`gateway.canforward`.

**Time and status**: TIMESYNC requests (tc1 = 0) are answered with ts1 mirrored and tc1 = the
gateway's monotonic clock in ns, sent only towards the requester; SYSTEM_TIME; STATUSTEXT at
most 10 per second (longer texts in 50-character chunks with an ``id``; queue overflow counted
in ``texts_dropped``); HEARTBEAT and SYS_STATUS at 1 Hz — MOTOR_OUTPUTS present when nodes
are, healthy while no node is in FAULT; PREARM_CHECK healthy once every expected node is found.

Telemetry at ``telemetry_hz``: NAMED_VALUE_FLOAT ``N<n>_SPD`` (counts/tick), ``N<n>_SP``,
``N<n>_PWM`` and ACTUATOR_CONTROL_TARGET group 0 (controls[n-1] = duty/1023).
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Collection, Sequence
from pathlib import Path
from typing import Any

import can
from pymavlink.dialects.v20 import common as mav

from gateway.api import Stream
from gateway.canforward import CanForwarder
from gateway.canside import CanSide
from gateway.commands import CommandService
from gateway.compmeta import (
    MSG_ID_COMPONENT_INFORMATION,
    MSG_ID_COMPONENT_METADATA,
    ComponentMetadata,
    load_param_defs,
)
from gateway.extensions import GatewayExtension, load_extensions
from gateway.ftp import FtpServer
from gateway.params import ParamService
from gateway.router import Link, Router
from gateway.service_base import CAPABILITIES, _Sender
from gateway.signing import SigningConfig
from gateway.telemetry import TelemetryService
from gateway.tlog import TlogWriter
from hil.errors import ConfigError, PeerTimeoutError

__all__ = ["CAPABILITIES", "MavlinkService", "Stream", "TlogWriter"]

log = logging.getLogger(__name__)

_PARAM_BURST = 64  # PARAM_VALUEs of a list sent per loop pass
#: s between attempts to load a parameter table that went unanswered (MavlinkService._load_table)
TABLE_RETRY_S = 1.0
#: s from the gateway's first node-discovery probe to its second; doubled after each probe up
#: to PROBE_MAX_S while an expected node is missing (nodes started with the gateway may not
#: have listened to the first)
PROBE_FIRST_S = 0.05
PROBE_MAX_S = 1.0
#: (system, component) pairs whose first HEARTBEAT is answered at once (MavlinkService)
HEARD_MAX = 256


class MavlinkService(ParamService, CommandService, TelemetryService):
    """The MAVLink vehicle (see the module docstring).

    :param conn: one pymavlink connection string (``udpin:127.0.0.1:14550``) or several.
    :param can: the CAN side.
    :param telemetry_hz: NAMED_VALUE_FLOAT / ACTUATOR_CONTROL_TARGET rate, Hz.
    :param keepalive: resend setpoints every 100 ms (real time; off in lockstep).
    :param tlog: write every packet received and sent to this .tlog.
    :param param_encoding: integer parameters in PARAM_VALUE/PARAM_SET: ``c_cast`` (the value
        as a float, ArduPilot's; MAVProxy and QGroundControl with ArduPilot read it) or
        ``bytewise`` (the integer's bytes in the float, PX4's; MAVSDK reads it), advertised in
        AUTOPILOT_VERSION (see :class:`gateway.params.ParamService`).
    :param tlog_epoch_us: stamp the tlog in simulated time, this epoch (µs since the Unix
        epoch) plus the simulated time seen on the bus (lockstep; see :mod:`gateway.tlog`);
        with ``tlog_monotonic_ns``, this epoch plus the monotonic time since then (real time).
    :param tlog_monotonic_ns: real time: the CLOCK_MONOTONIC reading (ns) at which the wall
        clock read ``tlog_epoch_us``; the tlog's stamps then follow the monotonic clock, the
        one the orchestrator stamps ``can.log`` with (one time base, no wall-clock steps).
    :param expect_nodes: report MAV_STATE_BOOT until this many nodes have their parameters.
    :param signing: sign (and require signatures on) the links in ``signed_links``.
    :param signed_links: indexes into ``conn`` of the signed links (default: all).
    :param node_timeout_s: a node whose NODE_STATUS stops this long vanishes (s; None: never —
        the default in lockstep, where node time does not follow the wall clock).
    :param system: the MAVLink system ID (1..255) the gateway presents.
    :param param_defs: the nodes' parameter tables (``param_defs.json``): then the gateway
        serves their metadata as MAVLink component metadata (:mod:`gateway.compmeta`).
    :param extensions: builds the extensions for this service (default: every one in
        :data:`gateway.extensions.EXTENSIONS`); the registry is given to the service, so the
        extensions never import it.
    """

    def __init__(
        self,
        conn: str | Sequence[str],
        can: CanSide,
        *,
        telemetry_hz: float = 10.0,
        keepalive: bool = True,
        tlog: Path | None = None,
        tlog_epoch_us: int | None = None,
        tlog_monotonic_ns: int | None = None,
        param_encoding: str = "c_cast",
        expect_nodes: int = 0,
        signing: SigningConfig | None = None,
        signed_links: Collection[int] | None = None,
        node_timeout_s: float | None = 3.0,
        system: int = 1,
        param_defs: Path | None = None,
        extensions: Callable[[MavlinkService], list[GatewayExtension]] = load_extensions,
    ) -> None:
        if param_encoding not in ("c_cast", "bytewise"):
            raise ConfigError(f"parameter encoding {param_encoding!r}: c_cast or bytewise")
        self.param_encoding = param_encoding
        defs = load_param_defs(param_defs) if param_defs is not None else None  # before I/O
        conns = [conn] if isinstance(conn, str) else list(conn)
        if not conns:
            raise ConfigError("the gateway needs at least one MAVLink endpoint")
        clock: Callable[[], int] | None = None  # default: the wall clock
        if tlog_epoch_us is not None and tlog_monotonic_ns is not None:  # real time
            epoch, mono0 = tlog_epoch_us, tlog_monotonic_ns
            clock = lambda: epoch + (time.monotonic_ns() - mono0) // 1000  # noqa: E731
        elif tlog_epoch_us is not None:  # lockstep: the tlog in simulated time from this epoch
            epoch = tlog_epoch_us
            clock = lambda: epoch + can.sim.time_us()  # noqa: E731
        self._tlog = TlogWriter(tlog, clock=clock) if tlog else None
        self.router = Router(system=system, component=mav.MAV_COMP_ID_AUTOPILOT1,
                             tlog=self._tlog)
        try:
            for i, c in enumerate(conns):
                sign = signing if signing is not None and (
                    signed_links is None or i in signed_links) else None
                self.router.add(c, signing=sign)
        except BaseException:
            self.router.close()
            if self._tlog is not None:
                self._tlog.close()
            raise
        self.mav_conn: Any = self.router.links[0].conn
        self.mav: Any = _Sender(self.router)
        self.can = can
        self.telemetry_period = 1.0 / telemetry_hz if telemetry_hz > 0 else math.inf
        self.keepalive = keepalive
        self.expect_nodes = expect_nodes
        self.node_timeout_s = node_timeout_s
        self.packets_rx = 0
        self.commands_executed = 0
        self.command_retries = 0
        self.param_rounded = 0  # accepted PARAM_SETs held as the nearest fixed-point value
        self.texts_dropped = 0
        self.table_retries = 0  # parameter-table loads tried again (see _load_table)
        self._table_retry: dict[int, float] = {}  # node → monotonic s of its next attempt
        self.commanded: dict[int, int] = {}
        self._motor_test_until: dict[int, float] = {}
        self._texts: deque[tuple[int, str, int, int]] = deque()
        self._text_id = 0
        self._max_texts = 64
        self._recent_cmds: dict[tuple[int, int, int], tuple[tuple[float, ...], int, float]] = {}
        self._param_queue: deque[int] = deque()
        self._after_ack: list[Callable[[], None]] = []
        self.ftp = FtpServer(self._ftp_file)
        self.forwarder = CanForwarder()
        can.raw_listeners.append(self.forwarder.on_bus_frame)
        self.sensor_health: list[Callable[[], tuple[int, int, int]]] = []
        now = time.monotonic()
        self._boot = now
        self._next_probe = now
        self._probe_gap_s = PROBE_FIRST_S
        self._probed = False
        self._ready_sent = False  # the readiness the last HEARTBEAT announced
        self._heard: set[tuple[int, int]] = set()  # (system, component) heartbeats came from
        self._next_keepalive = now
        self._next_text = now
        self.streams: dict[int, Stream] = {}
        self.register_stream(mav.MAVLINK_MSG_ID_HEARTBEAT, self._heartbeat, 1.0)
        self.register_stream(mav.MAVLINK_MSG_ID_SYS_STATUS, self._sys_status, 1.0)
        self.register_stream(mav.MAVLINK_MSG_ID_SYSTEM_TIME, self._system_time, 1.0)
        self.register_stream(mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT, self._named_values,
                             self.telemetry_period)
        self.register_stream(mav.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET, self._controls,
                             self.telemetry_period)
        self.register_stream(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, self._autopilot_version)
        self.compmeta: ComponentMetadata | None = None
        if defs is not None:  # parameter metadata for QGroundControl and MAVSDK
            meta = self.compmeta = ComponentMetadata(defs, param_encoding,
                                                     component=mav.MAV_COMP_ID_AUTOPILOT1)
            self.register_stream(MSG_ID_COMPONENT_METADATA,
                                 lambda: self.mav.send(meta.message(self._time_ms())))
            self.register_stream(MSG_ID_COMPONENT_INFORMATION,
                                 lambda: self.mav.send(meta.information(self._time_ms())))
        can.on_event = self.statustext
        self.extensions = extensions(self)
        for ext in self.extensions:
            can.add_listener(ext.on_frame, ext.claims)

    def stats(self) -> dict[str, Any]:
        """Link, command, forwarding and CAN counters (JSON-able)."""
        fw = self.forwarder
        return {
            "links": self.router.stats(),
            "errors_comm": self.errors_comm,
            "nodes": {str(nid): {"state": int(n.state), **n.totals}
                      for nid, n in sorted(self.can.nodes.items())},
            "extensions": {ext.name: ext.stats() for ext in self.extensions},
            "commands_executed": self.commands_executed,
            "command_retries": self.command_retries,
            "param_rounded": self.param_rounded,
            "texts_dropped": self.texts_dropped,
            "can_forward": {"forwarded": fw.forwarded, "dropped": fw.dropped,
                            "to_bus": fw.to_bus, "refused": fw.refused},
            "can": {"frames_rx": self.can.frames_rx, "malformed": self.can.malformed,
                    "bad_values": self.can.bad_values,
                    "bad_descriptors": self.can.bad_descriptors,
                    "param_retries": self.can.param_retries,
                    "table_retries": self.table_retries,
                    "foreign": self.can.foreign},
        }

    def poll(self) -> int:
        """Handle the MAVLink packets waiting (bounded per link), then the periodic duties;
        returns how many packets arrived (handled, forwarded or dropped)."""
        before = self.router.received
        for link, msg in self.router.poll():
            self.packets_rx += 1
            self._handle(link, msg)
        for nid in self.can.take_new_nodes():
            self._load_table(nid)
        now = time.monotonic()
        for nid, when in list(self._table_retry.items()):
            if nid not in self.can.nodes:
                del self._table_retry[nid]  # vanished; found anew if it speaks again
            elif now >= when:
                self._load_table(nid)
        self._periodic(now)
        for ext in self.extensions:
            ext.periodic(now)
        return self.router.received - before

    def _load_table(self, nid: int) -> None:
        """Load node ``nid``'s parameter table; when it does not answer (a node still starting,
        a loaded machine), try again every :data:`TABLE_RETRY_S` while the node is alive, so
        the gateway leaves BOOT once it answers. The first failure is a STATUSTEXT."""
        try:
            self.can.load_params(nid)
        except PeerTimeoutError as exc:
            if nid not in self._table_retry:
                self.statustext(4, f"node {nid}: param table: {exc}; retrying")
            self.table_retries += 1
            self._table_retry[nid] = time.monotonic() + TABLE_RETRY_S
        else:
            if self._table_retry.pop(nid, None) is not None:
                self.statustext(6, f"node {nid}: param table loaded")

    def _handle(self, link: Link, msg: Any) -> None:
        mtype = msg.get_type()
        handler = getattr(self, f"_on_{mtype.lower()}", None)
        try:
            if handler is not None:
                handler(msg)
            else:
                for ext in self.extensions:
                    if ext.on_message(msg):
                        break
        except PeerTimeoutError as exc:
            self.statustext(3, f"CAN timeout: {exc}")

    def _periodic(self, now: float) -> None:
        ready = self.ready  # a count over the nodes: once per pass
        if (not ready or not self._probed) and now >= self._next_probe:
            # nodes started with the gateway may miss the first probe: ask again soon, then
            # at most every PROBE_MAX_S
            self._next_probe = now + self._probe_gap_s
            self._probe_gap_s = min(2.0 * self._probe_gap_s, PROBE_MAX_S)
            self._probed = True
            self.can.probe()
        if self.node_timeout_s is not None:
            self.can.expire_nodes(now, self.node_timeout_s)
            ready = self.ready  # an expired node counts no more
        if ready != self._ready_sent:  # BOOT -> STANDBY (or back) goes out at once, not up to
            self._ready_sent = ready  # a heartbeat period later
            self._beat_now(now)
        for s in list(self.streams.values()):
            if now >= s.next_due and math.isfinite(s.interval_s):
                # absolute schedule; after a stall, resynchronise instead of bursting
                s.next_due = max(s.next_due + s.interval_s, now) if s.interval_s > 0 else now
                s.sender()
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
            sev, text, tid, seq = self._texts.popleft()
            self.mav.statustext_send(sev, text.encode(), tid, seq)
        if self._param_queue:
            params = self._params()
            for _ in range(min(_PARAM_BURST, len(self._param_queue))):
                i = self._param_queue.popleft()
                if i < len(params):
                    self._send_param(*params[i], i, len(params))
        self.forwarder.expire(now)
        if self.forwarder.queue:
            send = self.mav._enc
            for f in self.forwarder.take(1024):
                data = f.data.ljust(64 if f.fd else 8, b"\0")
                if f.fd:
                    m = send.canfd_frame_encode(f.target_system, f.target_component, f.bus,
                                                len(f.data), f.id, data)
                else:
                    m = send.can_frame_encode(f.target_system, f.target_component, f.bus,
                                              len(f.data), f.id, data)
                self.router.send(m)

    def _beat_now(self, now: float) -> None:
        beat = self.streams.get(mav.MAVLINK_MSG_ID_HEARTBEAT)
        if beat is not None:
            beat.next_due = min(beat.next_due, now)

    def _on_heartbeat(self, msg: Any) -> None:
        """A system heard for the first time (a ground station connecting) gets the vehicle's
        HEARTBEAT at once rather than up to a period later (at most :data:`HEARD_MAX` systems
        are remembered; beyond them the 1 Hz schedule alone applies)."""
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src not in self._heard and len(self._heard) < HEARD_MAX:
            self._heard.add(src)
            self._beat_now(time.monotonic())

    def _on_timesync(self, msg: Any) -> None:
        if msg.tc1 != 0:
            return  # an answer to someone's request, not a request
        now_ns = time.monotonic_ns()
        self.mav.send(self.mav._enc.timesync_encode(now_ns, msg.ts1),
                      to=(msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_can_frame(self, msg: Any) -> None:
        self._frame_to_bus(msg, fd=False)

    def _on_canfd_frame(self, msg: Any) -> None:
        self._frame_to_bus(msg, fd=True)

    def _frame_to_bus(self, msg: Any, *, fd: bool) -> None:
        frame = self.forwarder.to_can(msg.bus, msg.id, msg.len, bytes(msg.data), fd)
        if frame is not None:
            try:
                self.can.bus.send(frame)
            except can.CanError as exc:  # the bus refuses it (FD on a classic bus...)
                self.forwarder.refused += 1
                self.forwarder.to_bus -= 1
                log.debug("CAN_FRAME not sent: %s", exc)

    def _on_can_filter_modify(self, msg: Any) -> None:
        self.forwarder.filter_modify(msg.operation, list(msg.ids), msg.num_ids)

    def flush_texts(self) -> int:
        """Send every queued STATUSTEXT now (at a stop, where the 10-per-second pacing would
        lose them); returns how many were sent."""
        n = 0
        while self._texts:
            sev, text, tid, seq = self._texts.popleft()
            with contextlib.suppress(OSError, ValueError):
                self.mav.statustext_send(sev, text.encode(), tid, seq)
                n += 1
        return n

    def close(self) -> None:
        """Close every endpoint and the tlog (idempotent)."""
        self.router.close()
        if self._tlog is not None:
            self._tlog.close()

