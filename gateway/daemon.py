"""The gateway daemon: one loop serving the CAN side and the MAVLink side.

``hil gateway --bus CONN --mavlink CONN`` runs :func:`main_gateway` until SIGTERM/SIGINT.
"""

from __future__ import annotations

import contextlib
import json
import logging
import select
import signal
import time
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

import can

from gateway.canside import CanSide
from gateway.mavside import MavlinkService
from gateway.signing import SigningConfig, key_from_passphrase, load_key
from hil.bus.connection import open_bus
from hil.bus.wakeable import with_descriptor
from hil.errors import ConfigError

__all__ = ["Gateway", "check_gateway_args", "main_gateway", "signing_config"]

log = logging.getLogger(__name__)

#: Lockstep: after draining CAN frames, wait this long (s) for more before the next pass,
#: unless MAVLink traffic arrives or an extension waits for CAN answers. At 10x real time a
#: 1 kHz rig sends ~20 frames per ms; taking them one wake-up each cost the gateway about
#: as much CPU as the whole plant.
BATCH_PAUSE_S = 0.0005
#: Lockstep: before the packets of a MAVLink datagram are logged and handled, the frames
#: already on the bus are taken, up to this many batches of 256, so the simulated clock the
#: tlog stamps them with has caught up with the bus (a ground station acts while the plant is
#: paused, so the backlog is finite; the frames the packet follows are in the gateway's FIFO
#: before the ground station read the plant's pause and sent it).
CATCH_UP_BATCHES = 400


#: How long a CAN request (parameter read/write, node command) waits for the node's answer, s.
#: Real time: a node that misses it is treated as not answering (MAVLink clients retry).
REALTIME_REQUEST_TIMEOUT_S = 0.5
#: Lockstep: the answer comes once the node's process gets the CPU; on a loaded machine that
#: can take seconds, and a wall-clock timeout that fired would make the client retry and put a
#: second request on the bus: a ``can.log`` that differs between runs of the same scenario.
LOCKSTEP_REQUEST_TIMEOUT_S = 5.0


class Gateway:
    """The CAN side and the MAVLink side in one single-threaded loop.

    :param bus_conn: the bus connection string.
    :param mavlink_conn: one pymavlink endpoint or several (UDP in/out, TCP server, serial).
    :param lockstep: no wall-clock-timed CAN traffic (no setpoint keep-alives, no node
        vanishing on a wall-clock timeout) and a patient CAN request timeout
        (:data:`LOCKSTEP_REQUEST_TIMEOUT_S`).
    :param signing: MAVLink 2 signing of the links ``signed_links`` (indexes; default all).
    :param node_timeout_s: a node silent (no NODE_STATUS) this long vanishes (real time only).
    :param system: the MAVLink system ID the gateway presents (two gateways need two).
    :param tlog_epoch_us: lockstep: the tlog is stamped with this epoch (µs since the Unix
        epoch, the run's start) plus the simulated time (:mod:`gateway.tlog`); real time with
        ``tlog_monotonic_ns``: plus the monotonic time since ``tlog_monotonic_ns``.
    :param param_defs: the nodes' parameter tables, served as MAVLink component metadata.
    """

    def __init__(
        self,
        bus_conn: str,
        mavlink_conn: str | Sequence[str],
        *,
        lockstep: bool = False,
        tlog: Path | None = None,
        tlog_epoch_us: int | None = None,
        tlog_monotonic_ns: int | None = None,
        param_encoding: str = "c_cast",
        expect_nodes: int = 0,
        telemetry_hz: float = 10.0,
        signing: SigningConfig | None = None,
        signed_links: Sequence[int] | None = None,
        node_timeout_s: float = 3.0,
        system: int = 1,
        param_defs: Path | None = None,
    ) -> None:
        # a bus with no descriptor (virtual, remote) gets one: the loop then always selects
        self.can = CanSide(with_descriptor(open_bus(bus_conn)), request_timeout_s=(
            LOCKSTEP_REQUEST_TIMEOUT_S if lockstep else REALTIME_REQUEST_TIMEOUT_S))
        try:
            self.mav = MavlinkService(
                mavlink_conn, self.can, keepalive=not lockstep, tlog=tlog,
                tlog_epoch_us=tlog_epoch_us if lockstep or tlog_monotonic_ns is not None
                else None, tlog_monotonic_ns=None if lockstep else tlog_monotonic_ns,
                param_encoding=param_encoding,
                expect_nodes=expect_nodes, telemetry_hz=telemetry_hz, signing=signing,
                signed_links=signed_links, node_timeout_s=None if lockstep else node_timeout_s,
                system=system, param_defs=param_defs)
        except BaseException:
            self.can.bus.shutdown()
            raise
        self._stop = False
        self.lockstep = lockstep
        if lockstep:
            self.mav.router.on_read = self._catch_up

    def _catch_up(self) -> int:
        """Lockstep: take the CAN frames already waiting (at most :data:`CATCH_UP_BATCHES`
        batches); the router calls it as each MAVLink datagram is read."""
        got = 0
        for _ in range(CATCH_UP_BATCHES):
            n = self.can.drain(256)
            got += n
            if n < 256:
                break
        return got

    def stop(self, *_: object) -> None:
        """End the loop."""
        self._stop = True

    def run(self) -> None:
        """Serve until :meth:`stop`.

        Each pass drains the CAN side (bounded, so MAVLink is never starved), then MAVLink
        (bounded per link). In lockstep each MAVLink datagram read first lets the CAN side
        catch up (:meth:`_catch_up`): the tlog stamps its packets with the simulated time,
        which is only as recent as the frames drained. When both were idle it
        waits for either with ``select`` on the bus's and the links' descriptors (a bus
        without one, python-can virtual or remote, got one from
        :func:`hil.bus.wakeable.with_descriptor`). Only a bus whose descriptor still fails is
        polled, blocking up to 0.5 ms on it.
        """
        bus = self.can.bus
        try:
            bus_fd: int | None = bus.fileno()
        except (NotImplementedError, OSError, AttributeError):
            bus_fd = None
        if bus_fd is not None and bus_fd < 0:
            bus_fd = None
        batch = self.lockstep
        while not self._stop:
            got = self.can.drain(256)
            handled = self.mav.poll()
            if got and batch and not handled and not self._waiting_for_can():
                # lockstep: let CAN frames gather (one wake-up per batch, not per frame);
                # a MAVLink packet still ends the wait at once
                with contextlib.suppress(OSError, ValueError):
                    select.select(self.mav.router.fds(), [], [], BATCH_PAUSE_S)
                continue
            if got or handled:
                continue
            if bus_fd is None:
                self.can.poll(0.0005)
                continue
            fds = [bus_fd, *self.mav.router.fds()]
            try:
                select.select(fds, [], [], 0.002)
            except (OSError, ValueError):  # a link closed under us: next pass reopens
                time.sleep(0.001)

    def _waiting_for_can(self) -> bool:
        return any(ext.waiting_for_can() for ext in self.mav.extensions)

    def close(self) -> None:
        """Close both sides (idempotent). First the frames already on the bus are taken (a
        node's last NODE_STATUS, say that it stopped) and every queued STATUSTEXT is sent, so
        the ground station learns of a clean stop that came just before the gateway's own."""
        with contextlib.suppress(can.CanError, OSError, ValueError):
            self.can.drain(256)
        self.mav.flush_texts()
        self.mav.close()
        self.can.bus.shutdown()


def signing_config(key_file: Path | None = None, passphrase: str | None = None,
                   allow_unsigned: Sequence[int] | None = None) -> SigningConfig | None:
    """The signing configuration from a key file or a passphrase (None if neither).

    :raises ConfigError: both given, or a bad key file.
    """
    if key_file is not None and passphrase is not None:
        raise ConfigError("give a signing key file or a passphrase, not both")
    if key_file is None and passphrase is None:
        return None
    if key_file is not None:
        try:
            key = load_key(key_file)
        except OSError as exc:
            raise ConfigError(f"--signing-key {key_file}: cannot read: "
                              f"{exc.strerror or exc}") from None
    else:
        text = passphrase or ""
        if not text or not text.isascii() or not text.isprintable():
            raise ConfigError("--signing-passphrase must be printable ASCII (MAVProxy and "
                              "QGroundControl hash its ASCII bytes), and not empty")
        key = key_from_passphrase(text)
    if allow_unsigned is None:
        return SigningConfig(key)
    return SigningConfig(key, allow_unsigned=frozenset(allow_unsigned))


def check_gateway_args(endpoints: Sequence[str], *,
                       signed_links: Sequence[int] | None = None) -> None:
    """Check the endpoints before anything opens: each well formed and usable now (a port to
    listen on free, a TCP server answering), none twice, signed link indexes that exist.

    :raises ConfigError: one line naming the endpoint or index.
    """
    from hil.cliargs import check_mavlink

    seen: dict[tuple[str, str, int], str] = {}
    for i, conn in enumerate(endpoints):
        option = "--mavlink" if i == 0 else f"--mavlink-extra #{i}"
        ep = check_mavlink(conn, option=option)
        key = (ep.scheme if ep.scheme == "serial" else ep.scheme[:3], ep.host or ep.device,
               ep.port)
        if key in seen:
            raise ConfigError(f"{option} {conn}: the same endpoint as {seen[key]}")
        seen[key] = f"{option} {conn}"
    for idx in signed_links or ():
        if not 0 <= idx < len(endpoints):
            raise ConfigError(f"--signed-links {idx}: no such link (0 = --mavlink, 1.."
                              f"{len(endpoints) - 1} = --mavlink-extra)" if len(endpoints) > 1
                              else f"--signed-links {idx}: no such link (0 = --mavlink only)")


def main_gateway(
    bus_conn: str,
    mavlink_conn: str,
    *,
    lockstep: bool = False,
    tlog: Path | None = None,
    tlog_epoch_us: int | None = None,
    tlog_monotonic_ns: int | None = None,
    param_encoding: str = "c_cast",
    expect_nodes: int = 0,
    extra_mavlink: Sequence[str] = (),
    signing_key: Path | None = None,
    signing_passphrase: str | None = None,
    signed_links: Sequence[int] | None = None,
    allow_unsigned: Sequence[int] | None = None,
    stats: Path | None = None,
    system: int = 1,
    param_defs: Path | None = None,
) -> int:
    """Entry point of ``hil gateway``; returns the exit code.

    :param extra_mavlink: more endpoints besides ``mavlink_conn`` (link indexes 1, 2...).
    :param signing_key: a 32-byte (or 64 hex digit) key file; or ``signing_passphrase``.
    :param signed_links: link indexes that are signed (default: all, when a key is given).
    :param allow_unsigned: message IDs accepted unsigned on signed links (default RADIO_STATUS).
    :param stats: write the link and forwarding statistics here (JSON) at exit.
    :param system: the MAVLink system ID to present (1..255).
    :param tlog_epoch_us: stamp the tlog from this epoch (µs since 1970): plus the simulated
        time in lockstep, plus the monotonic time since ``tlog_monotonic_ns`` in real time.
    :param tlog_monotonic_ns: real time: CLOCK_MONOTONIC (ns) when the wall clock read
        ``tlog_epoch_us`` (the orchestrator's reading, so the tlog shares can.log's clock).
    :param param_encoding: integer parameters ``c_cast`` (MAVProxy, ArduPilot-style) or
        ``bytewise`` (MAVSDK, PX4-style); advertised in AUTOPILOT_VERSION.
    :param param_defs: ``param_defs.json`` (the nodes' ParamDef tables): serve their metadata
        as COMPONENT_METADATA + MAVLink FTP (:mod:`gateway.compmeta`).
    """
    if tlog_epoch_us is not None and not lockstep and tlog_monotonic_ns is None:
        raise ConfigError("--tlog-epoch-us needs --lockstep, or --tlog-monotonic-ns in real "
                          "time (the monotonic reading at that epoch)")
    if tlog_monotonic_ns is not None and (lockstep or tlog_epoch_us is None):
        raise ConfigError("--tlog-monotonic-ns is for real time, with --tlog-epoch-us")
    if not 1 <= system <= 255:
        raise ConfigError(f"--system must be 1..255, got {system}")
    sign = signing_config(signing_key, signing_passphrase, allow_unsigned)
    try:
        gw = Gateway(bus_conn, [mavlink_conn, *extra_mavlink], lockstep=lockstep, tlog=tlog,
                     tlog_epoch_us=tlog_epoch_us, tlog_monotonic_ns=tlog_monotonic_ns,
                     param_encoding=param_encoding,
                     expect_nodes=expect_nodes, signing=sign, signed_links=signed_links,
                     system=system, param_defs=param_defs)
    except (OSError, OverflowError, ValueError) as exc:  # an endpoint pymavlink could not open
        if isinstance(exc, ConfigError):
            raise
        ends = " + ".join([mavlink_conn, *extra_mavlink])
        raise ConfigError(f"cannot open MAVLink {ends}: {' '.join(str(exc).split())}") from None

    def on_signal(signum: int, frame: FrameType | None) -> None:
        gw.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    ends = " + ".join([mavlink_conn, *extra_mavlink])
    print(f"gateway: CAN {bus_conn} <-> MAVLink {ends}{' (signed)' if sign else ''}", flush=True)
    try:
        gw.run()
    finally:
        if stats is not None:
            stats.write_text(json.dumps(gw.mav.stats(), indent=2))
        gw.close()
    return 0
