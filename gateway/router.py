"""MAVLink endpoints and routing: several links, one vehicle, no loops.

A :class:`Link` is one endpoint — any pymavlink connection string: ``udpin:HOST:PORT`` (a
server, :class:`gateway.udp.UdpServer`: an exclusive port; it answers the clients whose
datagrams held a good packet, and forgets them when they fall silent), ``udpout:HOST:PORT``,
``tcpin:HOST:PORT`` (a TCP server), ``tcp:HOST:PORT``, or a serial device
(``/dev/ttyUSB0,57600``). Each link has its own parser, its own outgoing sequence numbers,
optionally its own signing (:mod:`gateway.signing`), and its own statistics
(:class:`LinkStats`).

The :class:`Router` follows the MAVLink routing rules: it learns which link each
``(system, component)`` was heard on; a packet with a target goes only to the links that reach
that target (all others, when the target is unknown yet), a broadcast goes to every other
link, and a packet for component 0 of the gateway's own system is handled by the gateway and
also goes to the links where other components of that system were heard (none: nowhere);
nothing is sent back on the link it came from. Packets are forwarded byte for byte, so a
signed packet stays verifiable downstream.

Loops between two gateways (two links joining the same pair of routers) are broken in two ways:
a packet claiming to come from the gateway itself is dropped, and a packet already seen on
another link within :attr:`Router.dedupe_window_s` (same source, sequence, message ID and
checksum) is dropped. Both are counted in ``loops``.

Packets are read on the fast path (:mod:`gateway.fastpath`): each is framed, its CRC checked
and its target read from the raw bytes, and only the packets the gateway handles itself (for
its system and component, or broadcast) are decoded by pymavlink. The checks are pymavlink's,
so bad input never reaches the handlers: bytes that are no packet, CRC errors, bad signatures
(checked as pymavlink's ``MAVLink.decode`` does, through the link's
:class:`gateway.signing.SignatureGuard`) are counted by kind in ``bad_data``; a datagram ending
inside a packet in ``truncated``; packets with message IDs outside the dialect are counted in
``unknown_ids`` and dropped (their CRC cannot be checked without the dialect, so they are not
forwarded either). A flood is bounded per poll (:attr:`Router.max_per_poll` packets per link),
so the CAN side keeps being served; what the kernel drops beyond its socket buffer is the OS's
count. Route lookups are cached per source link; the cache is cleared whenever the routing
table learns a new ``(system, component)`` or link, so change :attr:`Router.routes` only
through the router.
"""

from __future__ import annotations

import logging
import socket
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

from gateway.fastpath import (
    BAD_FLAGS,
    BAD_PREFIX,
    CRC_ERROR,
    GOOD,
    TRUNCATED,
    UNKNOWN_ID,
    DecodeError,
    FrameParser,
)
from gateway.signing import SignatureGuard, SigningConfig, TimestampStore
from gateway.tlog import TlogWriter
from gateway.udp import UdpServer
from hil.protocol.mavlink import connect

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
    bad_prefix: int = 0  # bytes that start no packet (and unknown incompatibility flags)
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
        #: the UDP server endpoint (``udpin:``), whose clients the router confirms
        self.server: UdpServer | None = None
        if scheme == "udpin":
            self.server = UdpServer(rest, system=system, component=component)
            self.conn: Any = self.server
        else:
            self.conn = connect(conn, system=system, component=component)
        self.mav: Any = self.conn.mav  # encoder, and the signing state (its parser is unused)
        self.datagram = conn.startswith(_DATAGRAM_SCHEMES)
        if self.datagram:  # room for bursts while the loop is busy on the CAN side
            port = getattr(self.conn, "port", None)
            if isinstance(port, socket.socket):
                port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.stats = LinkStats()
        self.guard = (SignatureGuard(self.mav, signing, sign_streams)
                      if signing is not None else None)
        self.parser = FrameParser(sys.modules[type(self.mav).__module__],
                                  datagram=self.datagram)
        if self.server is not None:
            self._recv: Callable[..., Any] = self.server.recv
        elif self.datagram:
            # hil.protocol.mavlink.connect wraps recv to reset pymavlink's parser per datagram; the
            # FrameParser frames each datagram on its own, so take the raw recv back
            self._recv = type(self.conn).recv.__get__(self.conn)
        else:
            self._recv = self.conn.recv

    def read(self) -> bytes:
        """The next datagram, or the bytes waiting on a stream (empty: nothing waiting)."""
        try:
            data = self._recv(None if self.datagram else 65536)
        except OSError as exc:  # a TCP peer gone: pymavlink reconnects on the next call
            log.info("%s: %s", self.name, exc)
            return b""
        return data if data else b""  # pymavlink returns "" when nothing is waiting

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

    :attr:`on_read`, when set, is called after each datagram (or stream chunk) is read and
    before its packets are logged and handled: the lockstep gateway takes the CAN frames that
    came before it there, so the tlog's simulated-time stamp has caught up with the bus.
    """

    max_per_poll = 256
    dedupe_window_s = 2.0
    _route_cache_max = 4096  # cached (target, source link) lookups, per link

    def __init__(self, *, system: int, component: int, tlog: TlogWriter | None = None) -> None:
        self.system = system
        self.component = component
        self.links: list[Link] = []
        self.tlog = tlog
        self.on_read: Callable[[], object] | None = None
        self.routes: dict[tuple[int, int], set[int]] = {}
        self.sent = 0  # our own messages sent (each to one or more links)
        self._sign_streams: dict[bytes, dict[tuple[int, int, int], int]] = {}
        #: per signing key, the file its stream timestamps are kept in across restarts
        self.sign_stores: dict[bytes, TimestampStore] = {}
        self.received = 0  # packets received on all links, good or bad
        # dedupe: packet key -> (time seen, link index); keys in order of arrival, per poll
        self._seen: dict[int, tuple[float, int]] = {}
        self._seen_order: deque[tuple[float, list[int]]] = deque()
        # per source link: (target_system << 8 | target_component) -> the links to send to;
        # cleared whenever the routing table or the links change
        self._route_cache: list[dict[int, tuple[Link, ...]]] = []

    def add(self, conn: str, *, signing: SigningConfig | None = None, name: str = "") -> Link:
        """Open and add an endpoint (links signed with the same key share replay state)."""
        streams = None
        if signing is not None:
            streams = self._sign_streams.get(signing.key)
            if streams is None:
                store = self.sign_stores[signing.key] = TimestampStore(signing.key)
                streams = self._sign_streams[signing.key] = store.load()
        link = Link(conn, system=self.system, component=self.component, signing=signing,
                    name=name, sign_streams=streams)
        self.links.append(link)
        self._route_cache = [{} for _ in self.links]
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
        if system == self.system and component == 0:
            # every component of our own system: the others are where they were heard
            own: set[int] = set()
            for (s, c), links in self.routes.items():
                if s == system and c != self.component:
                    own |= links
            return sorted(i for i in own if i != exclude)
        if system and system != self.system:
            hit: set[int] = set()
            for (s, c), links in self.routes.items():
                if s == system and (component == 0 or c == component):
                    hit |= links
            if hit:
                return sorted(i for i in hit if i != exclude)
        return [i for i in range(len(self.links)) if i != exclude]

    def _forward_links(self, system: int, component: int, source: int) -> tuple[Link, ...]:
        """:meth:`_targets` as links, cached per source link."""
        cache = self._route_cache[source]
        key = system << 8 | component
        out = cache.get(key)
        if out is None:
            if len(cache) >= self._route_cache_max:
                cache.clear()
            out = cache[key] = tuple(self.links[i] for i in self._targets(system, component,
                                                                          source))
        return out

    def _learn(self, src: tuple[int, int], idx: int) -> None:
        self.routes.setdefault(src, set()).add(idx)
        for cache in self._route_cache:
            cache.clear()

    # --- receiving -----------------------------------------------------------------------
    def poll(self, now: float | None = None) -> Iterator[tuple[Link, Any]]:
        """Receive on every link; forward what is for others; yield ``(link, msg)`` for every
        good packet addressed to the gateway (or broadcast)."""
        now = time.monotonic() if now is None else now
        self._expire(now)
        order = self._seen_order
        if order and not order[-1][1]:
            order.pop()  # the last poll saw no packet: drop its empty batch
        keys: list[int] = []  # dedupe keys first seen in this poll
        order.append((now, keys))
        for idx, link in enumerate(self.links):
            yield from self._poll_link(idx, link, now, keys)
        for key, store in self.sign_stores.items():
            store.maybe_save(self._sign_streams[key], now)

    def _poll_link(self, idx: int, link: Link, now: float, keys: list[int]
                   ) -> Iterator[tuple[Link, Any]]:
        """Read datagrams (or stream bytes) until nothing waits or ``max_per_poll`` packets
        were handled, and handle each packet (the fast path: see :mod:`gateway.fastpath`)."""
        st = link.stats
        parser = link.parser
        mav = link.mav
        signing = mav.signing
        seen = self._seen
        routes = self.routes
        last_seq = st.last_seq
        tlog = self.tlog
        system, component = self.system, self.component
        limit = self.max_per_poll
        server = link.server
        if server is not None:
            server.expire(now)
        on_read = self.on_read
        n = 0
        while n < limit:
            data = link.read()
            if not data:
                return
            if on_read is not None:
                on_read()
            confirmed = server is None
            st.bytes_rx += len(data)
            for kind, raw, sysid, compid, seq, msg_id, crc, signed, tsys, tcomp in \
                    parser.feed(data):
                if kind == TRUNCATED:
                    st.truncated += 1  # a datagram ending in an unfinished packet
                    continue
                n += 1
                self.received += 1
                st.packets_rx += 1
                if kind != GOOD:
                    _count_bad(st, kind)
                    continue
                sig_ok = False
                if signing.secret_key is not None:  # as pymavlink's MAVLink.decode checks
                    accept = False
                    if signed:
                        sig_ok = accept = bool(mav.check_signature(raw, sysid, compid))
                    if not accept and signing.allow_unsigned_callback is not None:
                        accept = bool(signing.allow_unsigned_callback(mav, msg_id))
                    if not accept:
                        st.bad_data += 1
                        st.bad_signature += 1
                        continue
                if not confirmed:  # a good packet: its sender is a client of the server
                    assert server is not None
                    server.confirm(now)
                    confirmed = True
                local = (tsys == 0 or tsys == system) and (tcomp == 0 or tcomp == component)
                msg = None
                if local:  # the gateway handles it: decode it in full
                    try:
                        msg = parser.decode(raw, sig_ok)
                    except DecodeError as exc:
                        _count_bad_reason(st, exc.reason)
                        continue
                if tlog is not None:
                    tlog.write(raw)
                if sysid == system and compid == component:
                    st.loops += 1  # our own packet came back: a loop through another router
                    continue
                key = crc << 48 | msg_id << 24 | sysid << 16 | compid << 8 | seq
                prev = seen.get(key)
                if prev is not None and prev[1] != idx:
                    st.loops += 1  # the same packet already arrived on another link
                    continue
                seen[key] = (now, idx)
                keys.append(key)
                src = (sysid, compid)
                last = last_seq.get(src)
                if last is not None:
                    gap = (seq - last - 1) & 0xFF
                    if gap < 128:  # larger: a reordered or repeated packet, not a loss
                        st.seq_gaps += gap
                last_seq[src] = seq
                heard = routes.get(src)
                if heard is None or idx not in heard:
                    self._learn(src, idx)
                if tsys != system or tcomp != component:  # (ours, 0): our other components
                    for out in self._forward_links(tsys, tcomp, idx):
                        out.write(raw)
                        st.forwarded_in += 1
                if msg is not None:
                    yield link, msg
        st.flood_deferred += 1

    def _expire(self, now: float) -> None:
        horizon = now - self.dedupe_window_s
        order, seen = self._seen_order, self._seen
        while order and order[0][0] < horizon:
            t, keys = order.popleft()
            for key in keys:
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
            if link.server is not None:
                d.update(link.server.stats.as_dict())
            out[link.name] = d
        return out

    def close(self) -> None:
        """Save the signing timestamps; close every link (idempotent)."""
        for key, store in self.sign_stores.items():
            store.save(self._sign_streams[key])
        self.sign_stores.clear()
        for link in self.links:
            link.close()


def _count_bad(st: LinkStats, kind: int) -> None:
    """Count a packet the fast path refused (kinds of :mod:`gateway.fastpath`)."""
    if kind == UNKNOWN_ID:
        st.unknown_ids += 1
        return
    st.bad_data += 1
    if kind == CRC_ERROR:
        st.crc_errors += 1
    elif kind in (BAD_PREFIX, BAD_FLAGS):  # bad flags: pymavlink's reason is counted so too
        st.bad_prefix += 1


def _count_bad_reason(st: LinkStats, reason: str) -> None:
    """Count a packet pymavlink refused, by its BAD_DATA reason."""
    st.bad_data += 1
    reason = reason.lower()
    if "crc" in reason:
        st.crc_errors += 1
    elif "signature" in reason:
        st.bad_signature += 1
    elif "length" in reason:
        st.bad_length += 1
    else:
        st.bad_prefix += 1
