"""Gateway extensions: MAVLink behaviour for one family of nodes (CMG, OS4 bench...).

An extension sees every decoded CAN frame it claims (:meth:`GatewayExtension.claims`), may
handle MAVLink messages and COMMAND_LONGs the core does not, and runs periodic duties
(telemetry). The core loads every extension in
:data:`EXTENSIONS`; each acts only on its own frames, so loading all is harmless.
"""

from __future__ import annotations

import importlib
import logging
from typing import Any

from gateway.api import GatewayServiceAPI
from hil.protocol.codec import Frame
from hil.registry import plugin_table

__all__ = ["EXTENSIONS", "GatewayExtension", "known_extensions", "load_extensions"]

log = logging.getLogger(__name__)

# name → "module:Class" of the shipped rigs; third-party rigs add theirs through the
# ``hilgate.rigs`` entry points (their manifest's ``EXTENSIONS``), see :func:`known_extensions`.
EXTENSIONS: dict[str, str] = {
    "cmg": "rigs.cmg.gateway:CMGExtension",
    "os4": "rigs.os4.gateway:OS4Extension",
    "planar_quad": "rigs.planar_quad.gateway:PlanarQuadExtension",
    "ugv": "rigs.ugv.gateway:UGVExtension",
}


class GatewayExtension:
    """Base class; override what the family needs.

    ``self.svc`` is the MAVLink service (typed as :class:`gateway.api.GatewayServiceAPI`, so
    extensions never import :mod:`gateway.mavside`): ``svc.mav`` sends MAVLink
    (``svc.mav.attitude_send``), ``svc.can`` is the CAN side (``svc.can.send(name, node,
    **signals)``, ``svc.can.nodes``, ``svc.can.param_request``...),
    ``svc.statustext(severity, text)`` queues a STATUSTEXT.

    Periodic messages: rather than timing them in :meth:`periodic`, register them with
    ``svc.register_stream(msg_id, sender, default_interval_s)`` (``sender()`` sends one
    message): ground stations can then change their rate with MAV_CMD_SET_MESSAGE_INTERVAL,
    read it with MAV_CMD_GET_MESSAGE_INTERVAL, and ask for one with MAV_CMD_REQUEST_MESSAGE
    (``default_interval_s=math.inf``: sent only on request). SYS_STATUS health: append a
    callable returning ``(present, enabled, healthy)`` MAV_SYS_STATUS_SENSOR bits to
    ``svc.sensor_health``.

    :meth:`on_command` receives COMMAND_INT as well, converted to a COMMAND_LONG message
    (param5/6 = x/y as floats, param7 = z); a retry (``confirmation`` > 0) of a command that
    was already executed is answered by the core and never reaches an extension.
    """

    name = ""

    def __init__(self, svc: GatewayServiceAPI) -> None:
        self.svc = svc

    def on_frame(self, frame: Frame) -> None:
        """Every decoded CAN frame the gateway receives (of the names :meth:`claims`)."""

    def claims(self, name: str) -> bool:
        """True when :meth:`on_frame` may act on frames of DBC message ``name``: the gateway
        hands it only those (asked once per name; the default: every frame). A claim wider
        than what ``on_frame`` acts on is harmless, a narrower one loses frames
        (``tests/test_frame_fastpaths.py`` checks the shipped extensions)."""
        return True

    def on_message(self, msg: Any) -> bool:
        """A MAVLink message the core did not handle; True if handled."""
        return False

    def on_command(self, msg: Any) -> int | None:
        """A COMMAND_LONG the core does not know: return the MAV_RESULT, or None if not ours."""
        return None

    def periodic(self, now: float) -> None:
        """Called every loop pass with the monotonic time, s."""

    def stats(self) -> dict[str, int]:
        """The extension's counters (JSON-able), for the gateway's statistics."""
        return {}

    def waiting_for_can(self) -> bool:
        """True while this extension waits for CAN frames to answer MAVLink (the gateway
        then takes frames as they come instead of in batches)."""
        return False


def known_extensions() -> dict[str, str]:
    """:data:`EXTENSIONS` and the gateway extensions of the third-party rigs."""
    return {**plugin_table("EXTENSIONS"), **EXTENSIONS}


def load_extensions(svc: GatewayServiceAPI, names: list[str] | None = None
                    ) -> list[GatewayExtension]:
    """Instantiate the extensions ``names`` (default: all whose module exists)."""
    out: list[GatewayExtension] = []
    for name, target in known_extensions().items():
        if names is not None and name not in names:
            continue
        module, cls_name = target.split(":")
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name == module and names is None:
                continue  # not part of this build
            raise
        out.append(getattr(mod, cls_name)(svc))
    return out
