"""The ECP Model 750 CMG as a bus plant: :class:`rigs.cmg.plant.CMGPlant` behind CAN frames.

Frames (``rigs/cmg/cmg.dbc``), all with the node ID of the CMG controller (``node``):

* sensor, each sample k: ``CMG_ENC12`` (encoders 1, 2: int32 counts), ``CMG_ENC34`` (encoder 3
  int32, encoder 4 = rotor modulo 2^32), then ``CMG_SAMPLE`` (seq = k mod 2^16, brake state);
  the MCU ticks on ``CMG_SAMPLE``, so both encoder frames are in its FIFO before it computes.
* actuator: ``CMG_DAC`` (seq, DAC counts for motor 2 → T3 and motor 1 → T4, brake command
  bits). The lockstep barrier waits for the ``CMG_DAC`` of sample k; its brake bits take effect
  at once (an engaged brake stops its gimbal), its DAC counts are held over the period.

Disturbance torques T1, T2 (N·m) on gimbals 1, 2 come from the plant parameters, in simulated
time, e.g. ``disturbance: [{t: 35, duration: 0.5, torque: [0.05, 0]}]``.

Sample period: the process's ``--rate`` (the scenario's ``rate_hz``, e.g. 226.2443 Hz for the
ECP executive's Ts = 4.42 ms); the model integrates ``substeps`` RK4 steps per period.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from hil.errors import ConfigError
from hil.plants.base import PlantModel, SensorFrame, check_substeps
from hil.protocol.codec import Frame
from rigs.cmg.plant import CMGFriction, CMGParams, CMGPlant

__all__ = ["BRAKE_G1", "BRAKE_G2", "BRAKE_G3", "CMGBusPlant", "Disturbance"]

BRAKE_G1, BRAKE_G2, BRAKE_G3 = 1, 2, 4
"""Brake bits of CMG_SAMPLE.brakes / CMG_DAC.brakes (1 = engaged)."""

_U32 = 1 << 32


def _wrap_i32(v: int) -> int:
    """Two's-complement int32 of ``v`` (a counter as the hardware register holds it)."""
    v &= _U32 - 1
    return v - _U32 if v >= 1 << 31 else v


@dataclass(frozen=True)
class Disturbance:
    """A torque pulse: from ``t`` (s) for ``duration`` (s), ``torque`` = (T1, T2) in N·m."""

    t: float
    duration: float
    torque: tuple[float, float]

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Disturbance:
        """From a scenario mapping ``{t, duration, torque: [T1, T2]}``.

        :raises ConfigError: missing/unknown keys or non-finite values.
        """
        extra = set(d) - {"t", "duration", "torque"}
        if extra:
            raise ConfigError(f"cmg disturbance: unknown keys {sorted(extra)}")
        try:
            t, dur = float(d["t"]), float(d["duration"])
            tq = tuple(float(x) for x in d["torque"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"cmg disturbance {dict(d)!r}: need t, duration, torque [T1, T2]"
                              ) from exc
        if len(tq) != 2 or not all(math.isfinite(x) for x in (t, dur, *tq)) or dur <= 0 or t < 0:
            raise ConfigError(f"cmg disturbance {dict(d)!r}: t >= 0, duration > 0, 2 finite "
                              "torques")
        return cls(t, dur, (tq[0], tq[1]))


class CMGBusPlant(PlantModel):
    """The CMG on the bus (see the module docstring).

    :param node: node ID of the CMG controller the frames go to / come from.
    :param substeps: RK4 sub-steps per sample period.
    :param brakes: initial brake bits (default 3: gimbals 1 and 2 braked, as at power-up in
        the paper's procedure).
    :param disturbance: torque pulses, a list of ``{t, duration, torque: [T1, T2]}``.
    :param friction: ``{viscous: [4], coulomb: [4], coulomb_velocity}`` (N·m·s/rad, N·m,
        rad/s) or None (frictionless, as the paper's model).
    :param params: overrides of :class:`rigs.cmg.plant.CMGParams` fields.
    :param state: initial state [θ1..θ4 (rad), ω1..ω4 (rad/s)].
    :param native: step through the C kernel when it builds (default; False: always the
        Python step, which gives the same bits).
    """

    name = "cmg_ecp750"

    def __init__(
        self,
        node: int = 1,
        substeps: int = 2,
        brakes: int = BRAKE_G1 | BRAKE_G2,
        disturbance: Sequence[Mapping[str, Any]] | None = None,
        friction: Mapping[str, Any] | None = None,
        params: Mapping[str, float] | None = None,
        state: Sequence[float] | None = None,
        native: bool = True,
    ) -> None:
        if not 1 <= node <= 15:
            raise ConfigError(f"cmg_ecp750: node must be 1..15, got {node}")
        check_substeps("cmg_ecp750", substeps)
        if not 0 <= brakes <= 7:
            raise ConfigError(f"cmg_ecp750: brakes must be 0..7 (bit mask), got {brakes}")
        try:
            p = CMGParams(**dict(params or {}))
            fr = None if friction is None else CMGFriction(
                viscous=tuple(friction.get("viscous", (0.0,) * 4)),
                coulomb=tuple(friction.get("coulomb", (0.0,) * 4)),
                coulomb_velocity=float(friction.get("coulomb_velocity", 0.05)),
            )
        except TypeError as exc:
            raise ConfigError(f"cmg_ecp750: {exc}") from exc
        self.node = node
        self.substeps = substeps
        self.plant = CMGPlant(p, friction=fr, state=state, native=native)
        self.disturbances = tuple(Disturbance.from_dict(d) for d in (disturbance or ()))
        self.dac3 = 0
        self.dac4 = 0
        self.torques = (0.0, 0.0)  # applied (T3, T4), N·m
        self.dist = (0.0, 0.0)  # applied (T1, T2), N·m
        self.t = 0.0  # simulated time at the start of the current step, s
        self._set_brakes(brakes)

    # --- brakes ------------------------------------------------------------------------
    @property
    def brake_bits(self) -> int:
        """Brake state as CMG_SAMPLE.brakes bits."""
        b = self.plant.brakes
        return (BRAKE_G1 if b[0] else 0) | (BRAKE_G2 if b[1] else 0) | (BRAKE_G3 if b[2] else 0)

    def _set_brakes(self, bits: int) -> None:
        for axis, bit in ((1, BRAKE_G1), (2, BRAKE_G2), (3, BRAKE_G3)):
            engaged = bool(bits & bit)
            if engaged != self.plant.brakes[axis - 1]:
                self.plant.set_brake(axis, engaged)

    # --- PlantModel ----------------------------------------------------------------------
    def actuator_keys(self) -> frozenset[tuple[str, int]]:
        return frozenset({("CMG_DAC", self.node)})

    def apply(self, frame: Frame) -> bool:
        if frame.name != "CMG_DAC" or frame.node != self.node:
            return False
        self.dac3 = int(frame["dac3"])
        self.dac4 = int(frame["dac4"])
        self._set_brakes(int(frame["brakes"]))
        return True

    def actuator_lost(self, name: str, node: int) -> bool:
        """The DAC frames went silent: both amplifier commands to 0 (the brakes stay as they
        were: the board's relays hold their last state)."""
        if name != "CMG_DAC" or node != self.node:
            return False
        self.dac3 = self.dac4 = 0
        return True

    def disturbance_at(self, t: float) -> tuple[float, float]:
        """Disturbance torques (T1, T2) in N·m at simulated time ``t`` s (pulses add up)."""
        d1 = d2 = 0.0
        for d in self.disturbances:
            if d.t <= t + 1e-12 and t < d.t + d.duration - 1e-12:
                d1 += d.torque[0]
                d2 += d.torque[1]
        return d1, d2

    def advance(self, dt_s: float) -> None:
        self.dist = self.disturbance_at(self.t)
        self.torques = self.plant.step_dac(self.dac3, self.dac4, dt_s, disturbance=self.dist,
                                           substeps=self.substeps)
        self.t += dt_s

    def sample(self, step: int) -> list[SensorFrame]:
        c1, c2, c3, c4 = self.plant.encoder_counts()
        n = self.node
        return [
            SensorFrame("CMG_ENC12", n, {"enc1": _wrap_i32(c1), "enc2": _wrap_i32(c2)}),
            SensorFrame("CMG_ENC34", n, {"enc3": _wrap_i32(c3), "enc4": c4 % _U32}),
            SensorFrame("CMG_SAMPLE", n, {"seq": step & 0xFFFF, "brakes": self.brake_bits,
                                          "flags": 0}),
        ]

    def truth(self) -> dict[str, float]:
        x = self.plant.state_values
        return {
            "theta1": x[0], "theta2": x[1], "theta3": x[2], "theta4": x[3],
            "omega1": x[4], "omega2": x[5], "omega3": x[6], "omega4": x[7],
            "dac3": float(self.dac3), "dac4": float(self.dac4),
            "T3": self.torques[0], "T4": self.torques[1],
            "T1": self.dist[0], "T2": self.dist[1],
            "brakes": float(self.brake_bits),
        }
