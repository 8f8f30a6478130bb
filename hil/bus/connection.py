"""Connection strings → python-can buses, through one table (no if-chain).

A connection string is ``SCHEME:CHANNEL[?key=value&...]``:

==========================  ================================================================
``socketcan:vcan0``         Linux SocketCAN (kernel CAN, ``vcan0`` / ``can0``)
``remote:ws://H:P/``        python-can-remote relay (``hil bus`` starts one on 127.0.0.1)
``virtual:NAME``            python-can's in-process virtual bus (tests in one process)
``hilbus:NAME``             hilgate's loopback bus with a hub process (one global order)
``hilmesh:NAME``            hilgate's hub-less loopback bus (fastest lockstep, no server)
``pcan:PCAN_USBBUS1``       any other python-can interface, by its name
==========================  ================================================================

Query options are passed to ``can.Bus`` as keyword arguments; integers and booleans are
converted (``?bitrate=500000&fd=true``). One option is hilgate's own: ``rcvbuf=BYTES`` sets the
socket receive buffer of a SocketCAN bus (python-can has no option for it, and the kernel
default drops frames in bursts: 10-19 % of a 10,000-frame burst measured in a guest).
"""

from __future__ import annotations

import socket
import urllib.parse
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can

from hil.errors import BusError, ConfigError

__all__ = ["BusSpec", "batch_sender", "open_bus", "parse_connection"]

_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)


@dataclass(frozen=True)
class BusSpec:
    """A parsed connection string: python-can interface name, channel and options."""

    interface: str
    channel: str
    options: dict[str, Any] = field(default_factory=dict)

    def __str__(self) -> str:
        q = "&".join(f"{k}={v}" for k, v in sorted(self.options.items()))
        return f"{self.interface}:{self.channel}" + (f"?{q}" if q else "")


def _convert(value: str) -> Any:
    low = value.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    try:
        return int(value, 0)
    except ValueError:
        pass
    try:
        return float(value)
    except ValueError:
        return value


def _remote_channel(channel: str) -> str:
    if not channel.startswith(("ws://", "wss://")):
        raise ConfigError(f"remote: channel must be a ws:// URL, got {channel!r}")
    return channel


def _plain(channel: str) -> str:
    if not channel:
        raise ConfigError("a channel name is required after the scheme (e.g. socketcan:vcan0)")
    return channel


# Scheme → (python-can interface name, channel validator, default options).
# Anything not in the table is passed to python-can as an interface name, so every installed
# backend (pcan, kvaser, slcan, gs_usb, ...) works without code here.
_SCHEMES: dict[str, tuple[str, Callable[[str], str], dict[str, Any]]] = {
    "socketcan": ("socketcan", _plain, {}),
    "remote": ("remote", _remote_channel, {}),
    "virtual": ("virtual", _plain, {}),
    "hilbus": ("hilbus", _plain, {}),
    "hilmesh": ("hilmesh", _plain, {}),
}


def parse_connection(conn: str) -> BusSpec:
    """Parse ``SCHEME:CHANNEL[?opts]`` into a :class:`BusSpec`.

    :raises ConfigError: the string has no scheme or names an unknown python-can interface.
    """
    if ":" not in conn:
        raise ConfigError(
            f"bus connection {conn!r} has no scheme; use e.g. socketcan:vcan0, "
            "remote:ws://127.0.0.1:54701/, virtual:test"
        )
    scheme, rest = conn.split(":", 1)
    scheme = scheme.strip().lower()
    query = ""
    if "?" in rest:
        rest, query = rest.split("?", 1)
    options = {k: _convert(v) for k, v in urllib.parse.parse_qsl(query, keep_blank_values=True)}
    if scheme in _SCHEMES:
        interface, check, defaults = _SCHEMES[scheme]
        return BusSpec(interface, check(rest), {**defaults, **options})
    if scheme not in can.VALID_INTERFACES:
        known = ", ".join(sorted(set(_SCHEMES) | set(can.VALID_INTERFACES)))
        raise ConfigError(f"unknown bus scheme {scheme!r}; known: {known}")
    return BusSpec(scheme, _plain(rest), options)


def open_bus(conn: str | BusSpec, **kwargs: Any) -> can.BusABC:
    """Open the bus a connection string names.

    Extra keyword arguments (e.g. ``receive_own_messages``) override the string's options.

    :raises ConfigError: malformed connection string.
    :raises BusError: python-can could not open the interface (the cause is chained).
    """
    spec = conn if isinstance(conn, BusSpec) else parse_connection(conn)
    options = {**spec.options, **kwargs}
    rcvbuf = options.pop("rcvbuf", None)
    try:
        bus = can.Bus(interface=spec.interface, channel=spec.channel, **options)
    except (can.CanError, OSError, ImportError, ValueError) as exc:
        raise BusError(f"cannot open bus {spec}: {exc}") from exc
    if rcvbuf is not None:
        _set_rcvbuf(bus, int(rcvbuf), spec)
    return bus


def _set_rcvbuf(bus: can.BusABC, size: int, spec: BusSpec) -> None:
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        bus.shutdown()
        raise ConfigError(f"{spec}: rcvbuf applies to socket-based buses (socketcan) only")
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_RCVBUFFORCE, size)  # root: past rmem_max
    except PermissionError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)


def batch_sender(bus: can.BusABC) -> Callable[[Sequence[can.Message]], None] | None:
    """The bus's own way to send a list of frames in order at once, or None where it has
    none (then send them one by one): hilmesh's ``send_many`` takes the channel lock once
    and writes once per member for the whole list (:meth:`hil.bus.mesh.MeshBus.send_many`)."""
    many = getattr(bus, "send_many", None)
    return many if callable(many) else None
