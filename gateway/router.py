"""MAVLink endpoints and routing: several links, one vehicle, no loops.

A :class:`Link` is one endpoint — any pymavlink connection string: ``udpin:HOST:PORT`` (a
server; answers every client that sent to it), ``udpout:HOST:PORT``, ``tcpin:HOST:PORT`` (a
TCP server), ``tcp:HOST:PORT``, or a serial device (``/dev/ttyUSB0,57600``). Each link has its own
parser, its own outgoing sequence numbers, optionally its own signing (:mod:`gateway.signing`),
and its own statistics (:class:`LinkStats`).

The :class:`Router` follows the MAVLink routing rules: it learns which link each
``(system, component)`` was heard on; a packet with a target goes only to the links that reach
that target (all others, when the target is unknown yet), a broadcast goes to every other
link; nothing is sent back on the link it came from. Packets are forwarded byte for byte, so a
signed packet stays verifiable downstream.

Loops between two gateways (two links joining the same pair of routers) are broken in two ways:
a packet claiming to come from the gateway itself is dropped, and a packet already seen on
another link within :attr:`Router.dedupe_window_s` (same source, sequence, message ID and
checksum) is dropped. Both are counted in ``loops``.

Bad input never reaches the handlers: undecodable bytes (bad prefix, truncated packets, wrong
length, CRC errors, bad signatures) come back from pymavlink as BAD_DATA and are counted by
kind; packets with message IDs outside the dialect are counted in ``unknown_ids`` and dropped
(their CRC cannot be checked without the dialect, so they are not forwarded either). A flood is
bounded per poll (:attr:`Router.max_per_poll` packets per link), so the CAN side keeps being
served; what the kernel drops beyond its socket buffer is the OS's count.
"""

from __future__ import annotations

import logging
import socket
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

from gateway.signing import SignatureGuard, SigningConfig
from gateway.tlog import TlogWriter
from hil.mavlink import connect

__all__ = ["Link", "LinkStats", "Router"]

log = logging.getLogger(__name__)

_DATAGRAM_SCHEMES = ("udpin:", "udpout:", "udp:", "udpbcast:")


@dataclass
class LinkStats:
    """Counters of one link (packets unless stated)."""

    packets_rx: int = 0
    packets_tx: int = 0
    bytes_rx: int = 0
    bytes_tx: int = 0
    forwarded_in: int = 0  # received here and forwarded to another link
    bad_data: int = 0  # every BAD_DATA (includes the kinds below)
    crc_errors: int = 0
    bad_length: int = 0
    bad_prefix: int = 0
    truncated: int = 0  # a datagram ending in an unfinished packet
    bad_signature: int = 0
    unknown_ids: int = 0
    seq_gaps: int = 0  # packets missing from the sequence numbers of each sender
    loops: int = 0
    flood_deferred: int = 0  # polls that stopped at max_per_poll with more waiting
    last_seq: dict[tuple[int, int], int] = field(default_factory=dict, repr=False)

    def as_dict(self) -> dict[str, int]:
        """The counters as a JSON-able dict."""
        d = asdict(self)
        d.pop("last_seq")
        return d


class Link:
    """One MAVLink endpoint (see the module docstring).

    :param conn: pymavlink connection string.
    :param system: our system ID (what we send as).
    :param component: our component ID.
    :param signing: sign this link (and require signatures on it), or None.
    :param name: a label for logs and statistics (default: the connection string).
    :param sign_streams: replay-protection state shared with other links (same key).
    """

    def __init__(self, conn: str, *, system: int, component: int,
                 signing: SigningConfig | None = None, name: str = "",
                 sign_streams: dict[tuple[int, int, int], int] | None = None) -> None:
        self.name = name or conn
        self.conn_str = conn
        scheme, _, rest = conn.partition(":")
        if scheme in ("udpin", "tcpin") and not rest.startswith(("127.", "localhost:")):
            log.warning("%s: listening beyond loopback, as asked", conn)
        self.conn: Any = connect(conn, system=system, component=component)
        self.mav: Any = self.conn.mav
        self.mav.robust_parsing = True
        self.datagram = conn.startswith(_DATAGRAM_SCHEMES)
        if self.datagram:  # room for bursts while the loop is busy on the CAN side
            port = getattr(self.conn, "port", None)
            if isinstance(port, socket.socket):
                port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.stats = LinkStats()
        self.guard = (SignatureGuard(self.mav, signing, sign_streams)
                      if signing is not None else None)
        if self.datagram:
            # hil.mavlink.connect wraps recv to reset the parser per datagram; we do that here
            # with better accounting, so take the raw recv back
            self._recv: Callable[..., Any] = type(self.conn).recv.__get__(self.conn)
        else:
            self._recv = self.conn.recv

    def _reset_parser(self) -> None:
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = 8  # HEADER_LEN_V1 + 2, as the parser starts
        mav.have_prefix_error = False

    def receive(self, limit: int) -> Iterator[Any]:
        """Yield up to ``limit`` parsed packets (BAD_DATA included) waiting on the link."""
        n = 0
        mav = self.mav
        while n < limit:
            try:
                data = self._recv(65536 if not self.datagram else None)
            except OSError as exc:  # a TCP peer gone: pymavlink reconnects on the next call
                log.info("%s: %s", self.name, exc)
                return
            if not data:
                if mav.buf_len() == 0:
                    return
                m = mav.parse_char(b"")  # packets still buffered from a stream read
                if m is None:
                    return
                n += 1
                yield m
                continue
            self.stats.bytes_rx += len(data)
            msgs = mav.parse_buffer(data) or []
            if self.datagram and mav.buf_len() > 0:
                # a datagram holds whole packets: what is left is a truncated one
                self.stats.truncated += 1
                self._reset_parser()
            for m in msgs:
                n += 1
                yield m
        self.stats.flood_deferred += 1

    def write(self, buf: bytes) -> None:
        """Send raw bytes (one or more whole packets)."""
        self.conn.write(buf)
        self.stats.packets_tx += 1
        self.stats.bytes_tx += len(buf)

    def send(self, msg: Any) -> bytes:
        """Pack ``msg`` as this link's (sequence, signing) and send it; returns the bytes."""
        buf: bytes = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.write(buf)
        return buf

    def close(self) -> None:
        """Close the endpoint (idempotent)."""
        if self.conn is not None:
            self.conn.close()
            self.conn = None


class Router:
    """Links plus the routing table (see the module docstring).

    :param system: the gateway's system ID.
    :param component: the gateway's component ID.
    :param tlog: log every packet received and sent here.
    """

    max_per_poll = 256
    dedupe_window_s = 2.0

    def __init__(self, *, system: int, component: int, tlog: TlogWriter | None = None) -> None:
        self.system = system
        self.component = component
        self.links: list[Link] = []
        self.tlog = tlog
        self.routes: dict[tuple[int, int], set[int]] = {}
        self.sent = 0  # our own messages sent (each to one or more links)
        self._sign_streams: dict[bytes, dict[tuple[int, int, int], int]] = {}
        self.received = 0  # packets received on all links, good or bad
        self._seen: dict[tuple[int, int, int, int, int], tuple[float, int]] = {}
        self._seen_order: deque[tuple[float, tuple[int, int, int, int, int]]] = deque()

    def add(self, conn: str, *, signing: SigningConfig | None = None, name: str = "") -> Link:
        """Open and add an endpoint (links signed with the same key share replay state)."""
        streams = self._sign_streams.setdefault(signing.key, {}) if signing else None
        link = Link(conn, system=self.system, component=self.component, signing=signing,
                    name=name, sign_streams=streams)
        self.links.append(link)
        return link

    # --- sending our own messages --------------------------------------------------------
    def send(self, msg: Any, to: tuple[int, int] | None = None) -> None:
        """Send one of our messages: to the links that reach its target — ``to`` (system,
        component), else the message's own target fields — or to all when unknown."""
        self.sent += 1
        first: bytes | None = None
        if to is None:
            to = (getattr(msg, "target_system", 0), getattr(msg, "target_component", 0))
        for i in self._targets(to[0], to[1], exclude=-1):
            buf = self.links[i].send(msg)
            if first is None:
                first = buf
        if first is not None and self.tlog is not None:
            self.tlog.write(first)

    def _targets(self, system: int, component: int, exclude: int) -> list[int]:
        if system and system != self.system:
            hit: set[int] = set()
            for (s, c), links in self.routes.items():
                if s == system and (component == 0 or c == component):
                    hit |= links
            if hit:
                return sorted(i for i in hit if i != exclude)
        return [i for i in range(len(self.links)) if i != exclude]

    # --- receiving -----------------------------------------------------------------------
    def poll(self, now: float | None = None) -> Iterator[tuple[Link, Any]]:
        """Receive on every link; forward what is for others; yield ``(link, msg)`` for every
        good packet addressed to the gateway (or broadcast)."""
        now = time.monotonic() if now is None else now
        self._expire(now)
        for idx, link in enumerate(self.links):
            for msg in link.receive(self.max_per_poll):
                if self._accept(idx, link, msg, now):
                    yield link, msg

    def _accept(self, idx: int, link: Link, msg: Any, now: float) -> bool:
        self.received += 1
        st = link.stats
        st.packets_rx += 1
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            st.bad_data += 1
            reason = str(getattr(msg, "reason", "")).lower()
            if "crc" in reason:
                st.crc_errors += 1
            elif "signature" in reason:
                st.bad_signature += 1
            elif "length" in reason:
                st.bad_length += 1
            else:
                st.bad_prefix += 1
            return False
        if mtype.startswith("UNKNOWN_"):
            st.unknown_ids += 1
            return False
        raw = bytes(msg.get_msgbuf())
        if self.tlog is not None:
            self.tlog.write(raw)
        hdr = msg.get_header()
        src = (hdr.srcSystem, hdr.srcComponent)
        if src == (self.system, self.component):
            st.loops += 1  # our own packet came back: a loop through another router
            return False
        key = (hdr.srcSystem, hdr.srcComponent, hdr.seq, hdr.msgId, msg.get_crc())
        seen = self._seen.get(key)
        if seen is not None and seen[1] != idx:
            st.loops += 1  # the same packet already arrived on another link
            return False
        self._seen[key] = (now, idx)
        self._seen_order.append((now, key))
        last = st.last_seq.get(src)
        if last is not None:
            gap = (hdr.seq - last - 1) & 0xFF
            if gap < 128:  # larger: a reordered or repeated packet, not a loss
                st.seq_gaps += gap
        st.last_seq[src] = hdr.seq
        self.routes.setdefault(src, set()).add(idx)
        tsys = getattr(msg, "target_system", 0)
        tcomp = getattr(msg, "target_component", 0)
        if tsys != self.system or (tcomp not in (0, self.component)):
            for i in self._targets(tsys, tcomp, exclude=idx):
                self.links[i].write(raw)
                st.forwarded_in += 1
        return tsys in (0, self.system) and tcomp in (0, self.component)

    def _expire(self, now: float) -> None:
        horizon = now - self.dedupe_window_s
        order, seen = self._seen_order, self._seen
        while order and order[0][0] < horizon:
            t, key = order.popleft()
            if seen.get(key, (None,))[0] == t:
                del seen[key]

    def fds(self) -> list[int]:
        """The descriptors to wait on for incoming packets (for ``select``)."""
        out = []
        for link in self.links:
            fd = getattr(link.conn, "fd", None) if link.conn is not None else None
            if isinstance(fd, int) and fd >= 0:
                out.append(fd)
        return out

    def stats(self) -> dict[str, dict[str, int]]:
        """Every link's counters (JSON-able), keyed by link name."""
        out: dict[str, dict[str, int]] = {}
        for link in self.links:
            d = link.stats.as_dict()
            if link.guard is not None:
                g = link.guard.stats
                d.update(sig_good=g.good, sig_unsigned_rejected=g.unsigned_rejected,
                         sig_forged=g.forged, sig_replayed=g.replayed,
                         sig_unsigned_accepted=g.unsigned_accepted)
            out[link.name] = d
        return out

    def close(self) -> None:
        """Close every link (idempotent)."""
        for link in self.links:
            link.close()
