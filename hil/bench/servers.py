"""Start the server a bus connection string needs (``--start``): a hilbus hub or a relay."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import urllib.parse
from types import TracebackType
from typing import Protocol

from hil.bus.connection import parse_connection
from hil.bus.loopback import HubProcess
from hil.bus.mesh import MeshChannel
from hil.bus.relay import LOOPBACK, RelayProcess, wait_for_port
from hil.errors import ConfigError

__all__ = ["ChildRelay", "Server", "resolve_bus", "start_server"]


class Server(Protocol):
    """A started bus server."""

    conn: str

    def close(self) -> None:
        """Stop it (idempotent)."""


class ChildRelay:
    """The python-can-remote relay in a child process, without the ``hil`` command.

    :param port: TCP port on 127.0.0.1.
    :raises BusTimeoutError: the port did not open within ``start_timeout_s`` s.
    """

    def __init__(self, port: int, *, start_timeout_s: float = 15.0) -> None:
        self.port = port
        self.conn = f"remote:ws://{LOOPBACK}:{port}/"
        self._proc: subprocess.Popen[bytes] | None = subprocess.Popen(
            [sys.executable, "-c",
             "import sys; from hil.bus.relay import serve; serve(port=int(sys.argv[1]))",
             str(port)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            wait_for_port(LOOPBACK, port, start_timeout_s)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """SIGTERM, wait, SIGKILL if needed. Idempotent."""
        proc, self._proc = self._proc, None
        if proc is None or proc.poll() is not None:
            return
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    def __enter__(self) -> ChildRelay:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def start_server(conn: str) -> Server:
    """Start what ``conn`` needs: ``hilbus:NAME`` → a hub; ``remote:ws://127.0.0.1:PORT/`` →
    a relay on that port; ``hilmesh:NAME`` → nothing (members create the channel; its files
    are removed at close).

    :raises ConfigError: the scheme has no server to start, or the relay is not on loopback.
    :raises BusError: the server could not start.
    """
    spec = parse_connection(conn)
    if spec.interface == "hilbus":
        runtime_dir = spec.options.get("runtime_dir")
        hub = HubProcess(spec.channel, runtime_dir=runtime_dir).start()
        hub.conn = conn
        return hub
    if spec.interface == "hilmesh":
        mesh = MeshChannel(spec.channel, runtime_dir=spec.options.get("runtime_dir"))
        mesh.conn = conn
        return mesh
    if spec.interface == "remote":
        url = urllib.parse.urlparse(spec.channel)
        if url.hostname not in ("127.0.0.1", "localhost") or url.port is None:
            raise ConfigError(f"--start needs remote:ws://127.0.0.1:PORT/, got {conn}")
        if importlib.util.find_spec("hil.cli") is not None:
            relay = RelayProcess(url.port).start()
            relay.conn = conn
            return relay
        child = ChildRelay(url.port)
        child.conn = conn
        return child
    raise ConfigError(f"--start: nothing to start for a {spec.interface} bus")


def resolve_bus(bus: str, *, start: bool = False) -> tuple[str, Server | None]:
    """The connection string a bench uses, and the server it started for it (or None).

    ``mesh`` names a fresh hilmesh channel (nothing to start; its files are removed at close),
    ``hub`` starts a fresh hilbus hub, ``relay`` a python-can-remote relay on a free loopback
    port (as ``hil run --bus mesh|hub|relay`` does); any other string is a connection string,
    whose server is started only with ``start`` (see :func:`start_server`).

    :raises ConfigError: malformed connection string, or nothing to start for it.
    :raises BusError: the server could not be started.
    """
    if bus == "mesh":
        mesh = MeshChannel()
        return mesh.conn, mesh
    if bus == "hub":
        hub = HubProcess().start()
        return hub.conn, hub
    if bus == "relay":
        relay = RelayProcess().start()
        return relay.conn, relay
    parse_connection(bus)  # a malformed string is a ConfigError now, not in a child
    if start:
        server = start_server(bus)
        return server.conn, server
    return bus, None
