"""Command-line input checked before anything starts: buses, MAVLink endpoints, paths, numbers.

The ``hil`` rule (see :mod:`hil.cli`) is that bad input is one line and exit status 2, and
that it loses nothing and leaves nothing behind. So every value a command takes is checked
here, in the process that parsed it, before a directory is created or a child is started:

* a bus a *separate process* must reach (``run``, ``up``, ``plant``, ``mcu``, ``gateway``):
  python-can's ``virtual`` bus lives inside one process, so it is refused with what to use
  instead (:func:`check_process_bus`);
* a MAVLink endpoint: its scheme, host and port, and whether it can work now — a port to
  listen on is free, a TCP server to connect to answers (:func:`check_mavlink`);
* a run directory: not a file, creatable, writable (:func:`check_out_dir`), created and
  removed again if the rig fails to start (:class:`RunDir`);
* numbers with a physical range (:func:`bounded`).

>>> parse_endpoint("udpin:127.0.0.1:14550")
Endpoint(scheme='udpin', host='127.0.0.1', port=14550, device='', baud=0)
>>> gcs_master("udpout:127.0.0.1:14551")
'udpin:127.0.0.1:14551'
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import ipaddress
import json
import math
import os
import re
import socket
import stat
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from hil.errors import ConfigError

__all__ = [
    "Endpoint",
    "RunDir",
    "bounded",
    "check_channel_name",
    "check_mavlink",
    "check_out_dir",
    "check_process_bus",
    "file_arg",
    "gcs_master",
    "json_object",
    "parse_endpoint",
    "path_arg",
]

#: Bus names ``hil run``/``hil up`` resolve themselves (a fresh channel or server).
RIG_BUS_WORDS = frozenset({"auto", "mesh", "hub", "relay"})

#: pymavlink schemes the gateway takes; for each, the scheme its peer (a GCS) uses.
_PEER = {"udpin": "udpout", "udp": "udpout", "udpout": "udpin", "tcpin": "tcp", "tcp": "tcpin"}
_LISTEN = frozenset({"udpin", "udp", "tcpin"})
_BAUDS = (50, 4_000_000)
_FORMS = "udpin:HOST:PORT, udpout:HOST:PORT, tcpin:HOST:PORT, tcp:HOST:PORT or DEVICE[,BAUD]"


def check_process_bus(conn: str, *, option: str = "--bus", rig: bool = False) -> str:
    """Refuse a bus that separate processes cannot share; returns ``conn``.

    :param rig: also accept the words ``hil run``/``hil up`` resolve (auto, mesh, hub, relay).
    :raises ConfigError: malformed string, unknown scheme, or python-can's ``virtual`` bus.
    """
    from hil.bus.connection import parse_connection

    if rig and conn in RIG_BUS_WORDS:
        return conn
    spec = parse_connection(conn)
    if spec.interface in ("hilbus", "hilmesh"):
        check_channel_name(spec.channel, option=f"{option} {conn}: channel")
    if spec.interface == "socketcan" and not Path("/sys/class/net", spec.channel).exists():
        raise ConfigError(f"{option} {conn}: this machine has no CAN interface "
                          f"{spec.channel!r} (create it: ip link add dev {spec.channel} type "
                          "vcan && ip link set up " + spec.channel
                          + (", or use mesh)" if rig else ", or use hilmesh:NAME)"))
    if spec.interface == "virtual":
        instead = "mesh (a fresh channel) or hilmesh:NAME" if rig else "hilmesh:NAME"
        raise ConfigError(f"{option} {conn}: python-can's virtual bus exists only inside one "
                          f"process and the rig's parts are separate processes; use {instead}")
    return conn


_CHANNEL = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,63}")


def check_channel_name(name: str, *, option: str = "--channel") -> str:
    """A hilbus/hilmesh channel name: it names a directory, so one path component that does
    not start with a dot (``..`` would be the parent directory).

    :raises ConfigError: anything else.
    """
    if not _CHANNEL.fullmatch(name):
        raise ConfigError(f"{option} {name!r}: 1-64 letters, digits, '_', '-' or '.', not "
                          "starting with '.'")
    return name


def path_arg(text: str) -> Path:
    """An argparse type: a non-empty path (``Path("")`` would silently be ``.``)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("empty path")
    return Path(text)


@dataclass(frozen=True)
class Endpoint:
    """A parsed MAVLink endpoint: a network one (scheme, host, port) or a serial device."""

    scheme: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0


def parse_endpoint(conn: str, *, option: str = "--mavlink") -> Endpoint:
    """Parse a gateway endpoint (``SCHEME:HOST:PORT`` or ``DEVICE[,BAUD]``) without I/O.

    :raises ConfigError: unknown scheme, missing host, port not 1..65535, bad baud rate.
    """
    head = f"{option} {conn!r}"
    if not conn or conn != conn.strip() or any(ord(c) < 32 for c in conn):
        raise ConfigError(f"{head}: empty or with blanks/control characters; use {_FORMS}")
    scheme, sep, rest = conn.partition(":")
    if not sep or "/" in scheme:  # a serial device, as MAVProxy writes it: DEVICE[,BAUD]
        device, comma, baud_text = conn.partition(",")
        baud = 115200
        if comma:
            if not baud_text.isdigit() or not _BAUDS[0] <= int(baud_text) <= _BAUDS[1]:
                raise ConfigError(f"{head}: baud rate must be {_BAUDS[0]}..{_BAUDS[1]}, got "
                                  f"{baud_text!r}")
            baud = int(baud_text)
        return Endpoint("serial", device=device, baud=baud)
    if scheme not in _PEER:
        raise ConfigError(f"{head}: unknown scheme {scheme!r}; use {_FORMS}")
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise ConfigError(f"{head}: needs HOST:PORT after {scheme}:, e.g. {scheme}:127.0.0.1:"
                          "14550")
    if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise ConfigError(f"{head}: port must be 1..65535, got {port_text!r}")
    return Endpoint(scheme, host=host, port=int(port_text))


def check_mavlink(conn: str, *, option: str = "--mavlink", probe: bool = True) -> Endpoint:
    """Check that a gateway endpoint is well formed and, with ``probe``, usable now.

    Probing: a host must resolve; a port to listen on (udpin, udp, tcpin) must be free (a
    bind without address reuse, released at once); a TCP server (tcp) must accept a
    connection (closed at once); a serial device must exist and be a character device.

    :raises ConfigError: one line naming the endpoint and what is wrong.
    """
    ep = parse_endpoint(conn, option=option)
    if not probe:
        return ep
    head = f"{option} {conn}"
    if ep.scheme == "serial":
        try:
            mode = os.stat(ep.device).st_mode
        except OSError as exc:
            raise ConfigError(f"{head}: no serial device {ep.device!r} ({exc.strerror}); use "
                              f"{_FORMS}") from None
        if not stat.S_ISCHR(mode):
            raise ConfigError(f"{head}: {ep.device} is not a serial (character) device")
        return ep
    kind = socket.SOCK_STREAM if ep.scheme.startswith("tcp") else socket.SOCK_DGRAM
    proto = "TCP" if kind == socket.SOCK_STREAM else "UDP"
    try:
        infos = socket.getaddrinfo(ep.host, ep.port, type=kind)
    except (socket.gaierror, UnicodeError) as exc:
        raise ConfigError(f"{head}: unknown host {ep.host!r} ({exc})") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, kind) as s:
        if ep.scheme in _LISTEN:
            try:
                s.bind(addr)
            except OSError as exc:
                if exc.errno == errno.EADDRINUSE:
                    raise ConfigError(f"{head}: {proto} port {ep.port} on {ep.host} is already "
                                      "in use (another gateway or ground station?)") from None
                if exc.errno == errno.EADDRNOTAVAIL:
                    raise ConfigError(f"{head}: {ep.host} is not an address of this machine, "
                                      "so the gateway cannot listen on it") from None
                raise ConfigError(f"{head}: cannot listen on {proto} {ep.host}:{ep.port}: "
                                  f"{exc.strerror or exc}") from None
        elif ep.scheme == "tcp":
            s.settimeout(2.0)
            try:
                s.connect(addr)
            except OSError as exc:
                why = "connection refused" if exc.errno == errno.ECONNREFUSED else (
                    exc.strerror or str(exc) or type(exc).__name__)
                raise ConfigError(f"{head}: no TCP server answers at {ep.host}:{ep.port} "
                                  f"({why}); start it first, or let the gateway listen with "
                                  f"tcpin:{ep.host}:{ep.port}") from None
    return ep


def _unspecified(host: str) -> bool:
    """True for an empty host or the IPv4/IPv6 wildcard address (a listener on every
    interface): a ground station on this machine reaches it on loopback."""
    if not host:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_unspecified
    except ValueError:
        return False  # a host name


def gcs_master(gateway_conn: str) -> str:
    """What a ground station passes as ``mavproxy.py --master=...`` to reach this gateway.

    The gateway listening (``udpin``/``tcpin``) means the GCS sends or connects there (a
    wildcard address becomes 127.0.0.1); the gateway sending (``udpout``) means the GCS
    listens on that address; a serial gateway means the other end of its cable.
    """
    ep = parse_endpoint(gateway_conn)
    if ep.scheme == "serial":
        return f"<the other end of {ep.device}> --baudrate {ep.baud}"
    host = ep.host
    if ep.scheme in _LISTEN and _unspecified(host):
        host = "127.0.0.1"
    return f"{_PEER[ep.scheme]}:{host}:{ep.port}"


def check_out_dir(path: Path, *, option: str = "--out") -> None:
    """Check that a run directory can be created (or used) without creating anything.

    :raises ConfigError: the path is a file, sits under a file, or cannot be written.
    """
    head = f"{option} {path}"
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{head}: exists and is not a directory")
    probe = path
    while not probe.exists():  # the nearest existing ancestor decides
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise ConfigError(f"{head}: {probe} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ConfigError(f"{head}: {probe} is not writable")
    with contextlib.suppress(OSError):
        if os.statvfs(probe).f_flag & os.ST_RDONLY:
            raise ConfigError(f"{head}: {probe} is on a read-only file system")


def file_arg(path: Path | None, option: str) -> None:
    """An output file's directory must exist (or be creatable) and the path not be a dir
    (None: the option was not given).

    :raises ConfigError: the path is a directory, or its directory cannot be made or written.
    """
    if path is None:
        return
    if path.is_dir():
        raise ConfigError(f"{option} {path}: is a directory; give a file name")
    check_out_dir(path.parent, option=f"{option} {path}: directory")


class RunDir:
    """A run directory this process creates, and removes again if the run never started.

    :meth:`create` makes the directory and any missing parents (remembering which);
    :meth:`discard` removes what was made — empty files the run wrote, then the directories
    it created — but only where nothing else is left, so a directory that held anything
    before, or a child's log with something in it, is kept.
    """

    def __init__(self, path: Path, *, option: str = "--out") -> None:
        self.path = path
        self.option = option
        self.created: list[Path] = []  # outermost first
        self._before: set[str] = set()

    def create(self) -> Path:
        """Create the directory.

        :raises ConfigError: it cannot be created (nothing is left behind).
        """
        check_out_dir(self.path, option=self.option)
        missing = []
        p = self.path
        while not p.exists():
            missing.append(p)
            if p.parent == p:
                break
            p = p.parent
        if self.path.is_dir():
            self._before = set(os.listdir(self.path))
        for d in reversed(missing):
            try:
                d.mkdir()
            except FileExistsError:
                continue
            except OSError as exc:
                self.discard()
                raise ConfigError(f"{self.option} {self.path}: cannot create {d}: "
                                  f"{exc.strerror or exc}") from None
            self.created.append(d)
        return self.path

    def discard(self) -> bool:
        """Remove what the run created where nothing else is left; True if the directory
        itself is gone (or never was)."""
        with contextlib.suppress(OSError):
            for name in set(os.listdir(self.path)) - self._before:
                f = self.path / name
                if f.is_file() and not f.is_symlink() and f.stat().st_size == 0:
                    f.unlink()
        for d in reversed(self.created):
            try:
                d.rmdir()
            except OSError:
                break
        return not self.path.exists()


def bounded(lo: float, hi: float, unit: str = "", *, integer: bool = False,
            lo_open: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite number in ``lo..hi`` (``lo`` excluded with ``lo_open``)."""
    u = f" {unit}" if unit else ""
    rng = f"> {lo:g} and <= {hi:g}{u}" if lo_open else f"{lo:g}..{hi:g}{u}"

    def parse(text: str) -> float:
        try:
            v = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"not {'an integer' if integer else 'a number'}: {text!r}") from None
        if not math.isfinite(v) or v > hi or v < lo or (lo_open and v == lo):
            raise argparse.ArgumentTypeError(f"must be {rng}, got {text}")
        return v

    parse.__name__ = "integer" if integer else "number"
    return parse


def json_object(text: str, option: str) -> dict[str, object]:
    """A JSON object from the command line (finite numbers only, bounded size).

    :raises ConfigError: not JSON, not an object, a non-finite number, too long or deep.
    """
    if len(text) > 64 * 1024:
        raise ConfigError(f"{option}: longer than 65536 characters")

    def no_constant(name: str) -> float:
        raise ConfigError(f"{option}: {name} is not a number JSON allows")

    try:
        value = json.loads(text, parse_constant=no_constant)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{option}: not JSON: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{option}: nested too deeply") from None
    if not isinstance(value, dict):
        raise ConfigError(f"{option} must be a JSON object")
    return value
