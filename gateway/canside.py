"""The gateway's CAN side: the node registry and request/response over the bus.

Single-threaded by design: :meth:`CanSide.poll` receives and dispatches frames; a request
(:meth:`CanSide.param_request`, :meth:`CanSide.command`) sends a frame and keeps polling —
dispatching everything else that arrives meanwhile — until its answer comes or the timeout
(monotonic clock) passes. No locks, no races between the MAVLink and CAN sides.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from firmware_sim.eeprom import ParamStatus
from firmware_sim.node import AckResult, Fault, NodeCommand, NodeState
from hil.errors import PeerTimeoutError
from hil.protocol.codec import BadFrame, BadReason, Codec, EncodedMessage, Frame

__all__ = ["CanSide", "NodeInfo", "ParamEntry", "SimClock"]

log = logging.getLogger(__name__)

#: The signals of received frames that name an enum member: a value outside the enum makes the
#: frame malformed (counted in :attr:`CanSide.malformed` and :attr:`CanSide.bad_values`, dropped).
ENUM_SIGNALS: dict[tuple[str, str], frozenset[int]] = {
    ("NODE_STATUS", "state"): frozenset(int(s) for s in NodeState),
    ("CMD_ACK", "result"): frozenset(int(r) for r in AckResult),
    ("PARAM_RESP", "status"): frozenset(range(ParamStatus.BAD_OP + 1)),
}
_ENUMS_BY_FRAME: dict[str, list[tuple[str, frozenset[int]]]] = {}
for (_frame, _sig), _allowed in ENUM_SIGNALS.items():
    _ENUMS_BY_FRAME.setdefault(_frame, []).append((_sig, _allowed))

#: MAV_PARAM_TYPE values a parameter descriptor may carry (UINT8..REAL64).
PARAM_TYPES = frozenset(range(1, 11))
#: Q fraction bits a descriptor may carry: raw · 2^-frac of an int32 stays a finite float32
#: (|value| < 2^63) and keeps integer resolution (frac ≥ -32).
FRAC_BITS = range(-32, 33)


class SimClock:
    """Simulated time as the bus shows it (lockstep): the plant's step from ``SIM_STATUS`` and
    from the 16-bit ``seq`` of the plant's sensor frames (every frame the PLANT sends whose
    ``seq`` is its first 16 bits, unwrapped), times ``SIM_STATUS.period_us``. The same rule
    as the orchestrator's CAN logger, so ``can.log``'s ``step · period`` and this agree."""

    def __init__(self, codec: Codec) -> None:
        self.step = 0
        self.period_us = 0  # unknown until the first SIM_STATUS
        self._status_id = codec.frame_id("SIM_STATUS", 0)
        self._seq_bases: set[int] = set()
        for m in codec.messages:
            sig = next((s for s in m.signals if s.name == "seq"), None)
            if "PLANT" in (m.senders or []) and sig is not None and sig.start == 0 \
                    and sig.length == 16 and not m.is_extended_frame:
                self._seq_bases.add(m.frame_id & ~0xF)

    def take(self, msg: can.Message) -> None:
        """Account for one received frame."""
        aid = msg.arbitration_id
        if msg.is_extended_id:
            return
        if aid == self._status_id and len(msg.data) >= 7:
            self.step = int.from_bytes(bytes(msg.data[1:5]), "little")
            self.period_us = msg.data[5] | msg.data[6] << 8
        elif aid & ~0xF in self._seq_bases and len(msg.data) >= 2:
            seq = msg.data[0] | msg.data[1] << 8
            delta = (seq - self.step) & 0xFFFF
            self.step += delta if delta < 0x8000 else delta - 0x10000

    def time_us(self) -> int:
        """Simulated µs since step 0."""
        return max(0, self.step) * self.period_us


@dataclass
class ParamEntry:
    """One node parameter as the gateway knows it (raw value, Q fraction bits, MAV type)."""

    name: str
    index: int
    ptype: int
    frac_bits: int
    raw: int

    @property
    def value(self) -> float:
        """Real value (raw · 2^-frac_bits)."""
        if self.frac_bits >= 0:
            return self.raw / (1 << self.frac_bits)
        return float(self.raw * (1 << -self.frac_bits))


@dataclass
class NodeInfo:
    """What the gateway knows of a node."""

    node_id: int
    state: NodeState = NodeState.BOOT
    fault: Fault = Fault.NONE
    cpu_load: int = 0
    rx_overflow: int = 0  # as on the wire (16 bits, wrapping)
    overruns: int = 0
    malformed: int = 0
    #: true totals of the three counters above, unwrapped from successive NODE_STATUS frames
    #: (exact while fewer than 65,536 counts pass between two of them)
    totals: dict[str, int] = field(default_factory=dict)
    last_seen: float = 0.0
    last_status: float | None = None  # monotonic s of the last NODE_STATUS (None: never)
    params: list[ParamEntry] = field(default_factory=list)
    params_loaded: bool = False
    setpoint: int = 0
    speed: int = 0
    duty: int = 0

    def param(self, name: str) -> ParamEntry | None:
        """The parameter called ``name`` (node-local name), or None."""
        for p in self.params:
            if p.name == name:
                return p
        return None


class CanSide:
    """Node registry and request/response on one bus.

    :param bus: an open python-can bus.
    :param on_event: called with a text line for the GCS (fault transitions, node found).
    :param request_timeout_s: how long a request waits for its answer, s.
    :param table_timeout_s: how long one descriptor of a node's parameter table waits, s
        (asked up to 3 times, the whole table again later: :meth:`load_params`). Short also
        in lockstep, where ``request_timeout_s`` is long: the table loads before the run, and
        a node still starting must not hold the gateway's MAVLink side for seconds.
    """

    def __init__(
        self,
        bus: can.BusABC,
        *,
        on_event: Callable[[int, str], None] | None = None,
        request_timeout_s: float = 0.5,
        table_timeout_s: float = 0.5,
    ) -> None:
        self.bus = bus
        self.codec = Codec()
        self.sim = SimClock(self.codec)  # simulated time (lockstep) from the plant frames
        self.nodes: dict[int, NodeInfo] = {}
        self.on_event = on_event or (lambda severity, text: None)
        self.request_timeout_s = request_timeout_s
        self.table_timeout_s = table_timeout_s
        self.malformed = 0
        self.bad_values = 0  # malformed: an enum signal out of its enum (see ENUM_SIGNALS)
        self.bad_descriptors = 0  # parameter descriptors skipped (impossible type or Q format)
        self.param_retries = 0  # parameter descriptors asked again after no answer in time
        self.foreign = 0
        self.frames_rx = 0
        self._seq: dict[int, int] = {}
        self._pending: deque[Frame] = deque()
        self._new_nodes: deque[int] = deque()
        #: called with every decoded frame, after the listeners of :meth:`add_listener`
        self.listeners: list[Callable[[Frame], None]] = []
        self._subscribers: list[tuple[Callable[[Frame], None], Callable[[str], bool] | None]] = []
        #: frame name → the subscribers that claim it, in the order they were added
        self._routes: dict[str, tuple[Callable[[Frame], None], ...]] = {}
        self.raw_listeners: list[Callable[[can.Message], None]] = []
        self.vanished: list[int] = []

    def add_listener(self, listener: Callable[[Frame], None],
                     claims: Callable[[str], bool] | None = None) -> None:
        """Call ``listener`` with each decoded frame whose DBC name ``claims`` accepts
        (asked once per name; None: every frame), in the order listeners were added."""
        self._subscribers.append((listener, claims))
        self._routes.clear()

    def _route(self, name: str) -> tuple[Callable[[Frame], None], ...]:
        route = self._routes[name] = tuple(
            fn for fn, claims in self._subscribers if claims is None or claims(name))
        return route

    def _next_seq(self, node: int) -> int:
        """Per-node request sequence numbers: a node's traffic never depends on another's."""
        seq = self._seq[node] = (self._seq.get(node, 0) + 1) & 0xFF
        return seq

    def send(self, name: str, node: int, **signals: int) -> None:
        """Encode and send one frame."""
        self.bus.send(self.codec.encode(name, node, **signals))

    # --- receiving --------------------------------------------------------------------------
    def poll(self, timeout_s: float = 0.0) -> Frame | None:
        """Receive one frame (waiting up to ``timeout_s``), dispatch it, and return it (None
        when nothing came, or what came was not a protocol frame)."""
        msg = self.bus.recv(timeout=timeout_s)
        if msg is None:
            return None
        return self._receive(msg)

    def drain(self, limit: int = 256) -> int:
        """Receive and dispatch the frames already waiting (at most ``limit``); returns how
        many arrived (protocol frames or not)."""
        n = 0
        recv = self.bus.recv
        while n < limit:
            msg = recv(timeout=0.0)
            if msg is None:
                break
            n += 1
            self._receive(msg)
        return n

    def _receive(self, msg: can.Message) -> Frame | None:
        self.frames_rx += 1
        self.sim.take(msg)
        for raw in self.raw_listeners:
            raw(msg)
        f = self.codec.decode(msg)
        if type(msg) is EncodedMessage:
            msg.drop_view()  # the in-process rig's last reader: see EncodedMessage.drop_view
        if isinstance(f, BadFrame):
            if f.reason == BadReason.EXTENDED_ID:
                self.foreign += 1  # 29-bit traffic (DroneCAN...): not ours, maybe forwarded
            else:
                self.malformed += 1
            return None
        for sig, allowed in _ENUMS_BY_FRAME.get(f.name, ()):
            if f[sig] not in allowed:
                self.malformed += 1
                self.bad_values += 1
                log.debug("dropped %s from node %d: %s=%d", f.name, f.node, sig, f[sig])
                return None
        self._dispatch(f)
        route = self._routes.get(f.name)
        if route is None:
            route = self._route(f.name)
        for listener in route:
            listener(f)
        for listener in self.listeners:
            listener(f)
        return f

    def _dispatch(self, f: Frame) -> None:
        if f.node == 0:
            return
        info = self.nodes.get(f.node)
        if info is None and f.name in ("NODE_STATUS", "PARAM_RESP"):
            info = self.nodes[f.node] = NodeInfo(f.node)
            self._new_nodes.append(f.node)
            self.on_event(6, f"node {f.node} online")
        if f.name == "NODE_STATUS":
            assert info is not None
            state, fault = NodeState(f["state"]), Fault(f["fault"])
            if fault & ~info.fault:
                names = ", ".join(str(x.name).lower().replace("_", " ") for x in Fault
                                  if x and fault & x and not info.fault & x)
                self.on_event(2, f"node {f.node} FAULT: {names}")
            elif state == NodeState.FAULT and (info.state != NodeState.FAULT
                                               or (not fault and info.fault)):
                # into FAULT without a new fault bit (or a faulted node's bits all dropped):
                # the node's clean stop (SIGTERM, a commanded stop), which drives its outputs
                # to the safe value before saying so
                self.on_event(4, f"node {f.node} stopped: outputs driven safe")
            info.state, info.fault = state, fault
            first = info.last_status is None
            for key in ("rx_overflow", "overruns", "malformed"):
                wire, prev = f[key], getattr(info, key)
                info.totals[key] = wire if first else (
                    info.totals.get(key, 0) + ((wire - prev) & 0xFFFF))
                setattr(info, key, wire)
            info.cpu_load = f["cpu_load"]
            info.last_seen = info.last_status = time.monotonic()
        elif info is None:
            return
        elif f.name == "MOTOR_TLM":
            info.setpoint, info.speed, info.duty = f["setpoint"], f["speed"], f["duty"]
            info.last_seen = time.monotonic()

    def expire_nodes(self, now: float, timeout_s: float) -> list[int]:
        """Forget nodes whose NODE_STATUS heartbeat stopped ``timeout_s`` ago (monotonic s).

        Only nodes that have sent NODE_STATUS at least once can vanish; a vanished node that
        speaks again is found anew (and its parameters reloaded). Returns the IDs removed.
        """
        gone = [nid for nid, info in self.nodes.items()
                if info.last_status is not None and now - info.last_status > timeout_s]
        for nid in gone:
            del self.nodes[nid]
            self.vanished.append(nid)
            self.on_event(3, f"node {nid} lost (no NODE_STATUS for {timeout_s:g} s)")
        return gone

    def probe(self) -> None:
        """Ask every node ID not yet known for parameter 0: nodes answer, and are found even
        when their boot heartbeat went out before the gateway listened."""
        for nid in range(1, 16):
            if nid not in self.nodes:
                self.send("PARAM_REQ", nid, op=0, index=0, seq=0, value=0)

    def take_new_nodes(self) -> list[int]:
        """Nodes seen for the first time since the last call."""
        out = list(self._new_nodes)
        self._new_nodes.clear()
        return out

    def _await(self, pred: Callable[[Frame], bool], what: str,
               timeout_s: float | None = None) -> Frame:
        timeout_s = self.request_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise PeerTimeoutError(f"no {what} within {timeout_s:g} s")
            f = self.poll(min(remaining, 0.05))
            if f is not None and pred(f):
                return f

    # --- requests -------------------------------------------------------------------------
    def param_request(self, node: int, op: int, index: int, value: int = 0) -> Frame:
        """Send PARAM_REQ and return the node's PARAM_RESP.

        :raises PeerTimeoutError: no answer in time.
        """
        self.send("PARAM_REQ", node, op=op, index=index, seq=self._next_seq(node), value=value)
        return self._await(
            lambda f: f.name == "PARAM_RESP" and f.node == node and f["index"] == index,
            f"PARAM_RESP from node {node} index {index}",
        )

    def load_params(self, node: int, *, attempts: int = 3) -> list[ParamEntry]:
        """Fetch the whole parameter table (names, types, values) of ``node``.

        Each descriptor is asked for up to ``attempts`` times (a node that is busy or a frame
        lost is asked again, counted in :attr:`param_retries`) before giving up.

        :raises PeerTimeoutError: a descriptor went unanswered ``attempts`` times.
        """
        info = self.nodes.setdefault(node, NodeInfo(node))
        entries: list[ParamEntry] = []
        index, count = 0, 1
        while index < count:
            for attempt in range(attempts):
                try:
                    resp, name = self._descriptor(node, index)
                    break
                except PeerTimeoutError:
                    if attempt == attempts - 1:
                        raise
                    self.param_retries += 1
            if resp["status"] != ParamStatus.OK:
                break
            count = resp["count"]
            text = "".join(chr(b) if 0x20 < b < 0x7F else "?" for b in name)
            if resp["ptype"] not in PARAM_TYPES or resp["frac_bits"] not in FRAC_BITS:
                self.bad_descriptors += 1
                self.on_event(4, f"node {node} parameter {index} ({text}): impossible "
                                 f"descriptor (type {resp['ptype']}, frac_bits "
                                 f"{resp['frac_bits']}): skipped")
            else:
                entries.append(ParamEntry(text, index, resp["ptype"], resp["frac_bits"],
                                          resp["value"]))
            index += 1
        info.params = entries
        info.params_loaded = True
        return entries

    def _descriptor(self, node: int, index: int) -> tuple[Frame, bytes]:
        """PARAM_REQ read-name of parameter ``index``: its PARAM_RESP and its name (bytes)."""
        parts: dict[int, bytes] = {}
        self.send("PARAM_REQ", node, op=2, index=index, seq=self._next_seq(node), value=0)

        def is_answer(f: Frame) -> bool:
            if f.node != node or f.name not in ("PARAM_NAME", "PARAM_RESP") or \
                    f["index"] != index:
                return False
            if f.name == "PARAM_NAME":
                parts[f["part"]] = bytes(f[f"c{k}"] for k in range(6))
                return False
            # op 2 sends the name first: a PARAM_RESP without it answers something else
            # (a discovery probe), not this request
            return f.name == "PARAM_RESP" and (len(parts) == 3 or f["status"] != 0)

        resp = self._await(is_answer, f"parameter {index} of node {node}",
                           self.table_timeout_s)
        name = b"".join(parts.get(k, b"") for k in range(3)).split(b"\0", 1)[0]
        return resp, name

    def param_write(self, node: int, index: int, raw: int) -> tuple[int, int]:
        """Write a parameter; returns (status, value now stored) from the node's answer."""
        resp = self.param_request(node, 1, index, raw)
        info = self.nodes.get(node)
        for p in info.params if info is not None else ():
            if p.index == index:
                p.raw = resp["value"]
        return resp["status"], resp["value"]

    def command(self, node: int, command: int, arg: int = 0) -> AckResult:
        """Send NODE_CMD and return the node's CMD_ACK result."""
        seq = self._next_seq(node)
        self.send("NODE_CMD", node, command=command, seq=seq, arg=arg)
        f = self._await(
            lambda f: f.name == "CMD_ACK" and f.node == node and f["seq"] == seq
            and f["command"] == command,
            f"CMD_ACK from node {node}",
        )
        result = AckResult(f["result"])
        info = self.nodes.get(node)
        if info is not None and result == AckResult.ACCEPTED:
            if command == NodeCommand.ARM:
                info.state = NodeState.ARMED
            elif command in (NodeCommand.DISARM, NodeCommand.CLEAR_FAULT):
                info.state = NodeState.DISARMED
        return result

    def setpoint(self, node: int, setpoint: int, *, ack: bool = True) -> AckResult | None:
        """Send a speed setpoint (counts/tick); with ``ack`` wait for the node's CMD_ACK."""
        seq = self._next_seq(node)
        self.send("MOTOR_SETPOINT", node, setpoint=setpoint, seq=seq, ack_req=int(ack))
        info = self.nodes.get(node)
        if info is not None:
            info.setpoint = setpoint
        if not ack:
            return None
        f = self._await(
            lambda f: f.name == "CMD_ACK" and f.node == node and f["seq"] == seq
            and f["command"] == NodeCommand.SETPOINT,
            f"setpoint ack from node {node}",
        )
        return AckResult(f["result"])
