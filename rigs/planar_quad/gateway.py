"""Gateway extension for the planar quadrotor rig (``rigs.planar_quad``).

From the bus (the plant's sensor frames and the nodes' telemetry):

* ``LOCAL_POSITION_NED`` (10 Hz): x north = the rig's x, y = 0, down = −z (the rig's z is up),
  velocities likewise (m, m/s), from PQ_POS / PQ_VEL;
* ``ATTITUDE`` (10 Hz): roll 0, pitch = −θ, pitchspeed = −θ̇ (rad, rad/s; θ > 0 tilts the
  thrust toward +x, which is nose-down in the FRD/NED convention), yaw 0, from PQ_ATT;
* ``NAMED_VALUE_FLOAT`` (5 Hz): ``PQ_TL``, ``PQ_TR`` rotor thrusts the ESCs measure (N, from
  PQ_ESC_TLM), ``PQ_TLD``, ``PQ_TRD`` the flight controller's commands (N, PQ_THR_SP),
  ``PQ_AO1``, ``PQ_AO2``, ``PQ_AI1``, ``PQ_AI2`` the estimates â_out,1 (kg), â_out,2 (kg/m),
  â_in,1 (kg·m²), â_in,2 (N·m) (PQ_EST), ``PQ_XD``, ``PQ_ZD`` the reference (m, PQ_REF),
  ``PQ_FLAGS`` (PQ_FC_TLM flags: 1 armed, 2 float twin, 4 projection, 8 mixer clamped).

The gains and the projection switch are the flight controller's node parameters
(``N<fc>_K_TH``, ``N<fc>_LAM_X`` …, ``N<fc>_PROJ``), served by the core's parameter protocol:
PARAM_SET writes them over CAN and the node's store decides (a refused value, e.g. Φ = 0 or a
negative gain, comes back as PARAM_VALUE with the old value plus a STATUSTEXT).

The streams are registered when the first planar-quadrotor frame is seen, so the extension
claims ATTITUDE and LOCAL_POSITION_NED only on a bus that carries this rig.
"""

from __future__ import annotations

import time

from pymavlink.dialects.v20 import common as mav

from gateway.api import GatewayServiceAPI
from gateway.extensions import GatewayExtension
from hil.protocol.codec import Frame

__all__ = ["PlanarQuadExtension"]

Q16 = 1.0 / 65536.0
Q20 = 1.0 / (1 << 20)
Q18 = 1.0 / (1 << 18)
Q9 = 1.0 / 512.0
EST_FRAC = {"a_out1": 9, "a_out2": 11, "a_in1": 12, "a_in2": 8}  # PQ_EST words (DBC units)
EST_KEYS = {"a_out1": "PQ_AO1", "a_out2": "PQ_AO2", "a_in1": "PQ_AI1", "a_in2": "PQ_AI2"}


class PlanarQuadExtension(GatewayExtension):
    """Planar-quadrotor telemetry (see the module docstring).

    :param esc_nodes: node IDs of the left and right ESCs.
    """

    name = "planar_quad"

    def __init__(self, svc: GatewayServiceAPI, *, esc_nodes: tuple[int, int] = (1, 2),
                 values_period_s: float = 0.2) -> None:
        super().__init__(svc)
        self.esc_nodes = esc_nodes
        self.values_period_s = values_period_s
        self.pos = (0.0, 0.0)  # x, z, m
        self.vel = (0.0, 0.0)  # ẋ, ż, m/s
        self.att = (0.0, 0.0)  # θ rad, θ̇ rad/s
        self.values: dict[str, float] = {}
        self.seen = False
        self.frames = 0
        self._boot = time.monotonic()

    def _ms(self) -> int:
        return int((time.monotonic() - self._boot) * 1000) & 0xFFFFFFFF

    def _start_streams(self) -> None:
        self.seen = True
        svc = self.svc
        svc.register_stream(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, self.send_position, 0.1)
        svc.register_stream(mav.MAVLINK_MSG_ID_ATTITUDE, self.send_attitude, 0.1)
        svc.register_stream(mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT, self.send_values,
                            self.values_period_s)

    # --- CAN side ---------------------------------------------------------------------------
    def claims(self, name: str) -> bool:
        return name.startswith("PQ_")

    def on_frame(self, frame: Frame) -> None:
        n = frame.name
        if not n.startswith("PQ_"):
            return
        self.frames += 1
        if not self.seen:
            self._start_streams()
        if n == "PQ_POS":
            self.pos = (frame["x"] * Q16, frame["z"] * Q16)
        elif n == "PQ_VEL":
            self.vel = (frame["vx"] * Q16, frame["vz"] * Q16)
        elif n == "PQ_ATT":
            self.att = (frame["theta"] * Q20, frame["q"] * Q18)
        elif n == "PQ_ESC_TLM" and frame.node in self.esc_nodes:
            key = "PQ_TL" if frame.node == self.esc_nodes[0] else "PQ_TR"
            self.values[key] = frame["thrust"] * Q9
        elif n == "PQ_THR_SP" and frame.node in self.esc_nodes:
            key = "PQ_TLD" if frame.node == self.esc_nodes[0] else "PQ_TRD"
            self.values[key] = frame["thrust"] * Q9
        elif n == "PQ_EST":
            for sig, key in EST_KEYS.items():
                self.values[key] = frame[sig] / (1 << EST_FRAC[sig])
        elif n == "PQ_REF":
            self.values["PQ_XD"] = frame["x_d"] * Q16
            self.values["PQ_ZD"] = frame["z_d"] * Q16
        elif n == "PQ_FC_TLM":
            self.values["PQ_FLAGS"] = float(frame["flags"])

    # --- MAVLink ----------------------------------------------------------------------------
    def send_position(self) -> None:
        """One LOCAL_POSITION_NED (NED: x, 0, −z)."""
        (x, z), (vx, vz) = self.pos, self.vel
        self.svc.mav.local_position_ned_send(self._ms(), x, 0.0, -z, vx, 0.0, -vz)

    def send_attitude(self) -> None:
        """One ATTITUDE (pitch = −θ)."""
        th, w = self.att
        self.svc.mav.attitude_send(self._ms(), 0.0, -th, 0.0, 0.0, -w, 0.0)

    def send_values(self) -> None:
        """The NAMED_VALUE_FLOATs seen so far."""
        t = self._ms()
        for key, v in self.values.items():
            self.svc.mav.named_value_float_send(t, key.encode(), float(v))

    def stats(self) -> dict[str, int]:
        return {"pq_frames": self.frames}
