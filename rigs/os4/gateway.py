"""Gateway extension for the OS4 bench: attitude telemetry, setpoints, PX4's HIL contract.

Telemetry: ATTITUDE (the IMU node's IMU_EULER/IMU_RATE estimate, rad, rad/s) and RAW_RPM (one
per rotor, index 0..3, propeller rpm from the encoders' MOTOR_SPEED), 10 Hz each by default,
changed by MAV_CMD_SET_MESSAGE_INTERVAL (param1 message id, param2 interval µs; −1 stops, 0
restores the default), answered with COMMAND_ACK (DENIED for a negative interval other than
−1; other message ids are not ours: the core answers UNSUPPORTED).

Setpoints: SET_ATTITUDE_TARGET's quaternion → ZYX Euler → the attitude node's ``SP_ROLL``,
``SP_PITCH``, ``SP_YAW`` parameters (written over CAN; the node's answer decides).

HIL (PX4's simulator contract, the built-in plant replaced by a MAVLink simulator): each
HIL_SENSOR (FRD body axes, m/s², rad/s, gauss) becomes the IMU node's raw frames (this bench's
body axes are x forward, y left, z up: y and z change sign) on every ``imu_div``-th sample, as
the built-in plant does; the simulator's rotor speeds (RAW_RPM, index 0..3, propeller rpm)
become the motor modules' MOTOR_SPEED counts. The cascade then runs exactly as in the staged
lockstep barrier: at orientation-output samples wait for the attitude node's four
MOTOR_SETPOINT, then send the four MOTOR_SPEED and wait for the four MOTOR_PWM with that
sample's seq; then answer with **one** HIL_ACTUATOR_CONTROLS (controls[i] = duty/1023, ``mode``
MAV_MODE_FLAG_HIL_ENABLED (+ SAFETY_ARMED when armed), ``flags`` HIL_ACTUATOR_CONTROLS_FLAGS_
LOCKSTEP when the gateway runs in lockstep). A simulator that gives no rotor speeds gets the
attitude node's setpoints (/ 120 counts) instead of duties. A cascade that does not complete
within ``hil_timeout_s`` is answered with the last outputs (counted: ``hil_timeouts``), so every
accepted HIL_SENSOR gets exactly one answer. A HIL_SENSOR whose time_usec is not after the
previous one is refused: counted (``hil_refused``), a STATUSTEXT, no answer. HIL_SENSORs that
arrive while one is in flight wait in a queue of at most 64; beyond that they are dropped and
counted (``hil_dropped``), unanswered.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mav

from firmware_sim.node import NodeState
from gateway.extensions import GatewayExtension
from hil.protocol.codec import Frame

__all__ = ["OS4Extension"]

ATTITUDE_ID = mav.MAVLINK_MSG_ID_ATTITUDE
RAW_RPM_ID = mav.MAVLINK_MSG_ID_RAW_RPM
DEFAULT_INTERVAL_S = 0.1
Q13 = 1.0 / 8192.0
Q11 = 1.0 / 2048.0
G0 = 9.80665
COUNTS_PER_REV = 512  # motor encoder (rigs.os4.motor.MotorParams default)
GEAR = 4.0  # motor:propeller (MotorParams default)
SPD_MAX = 120
HIL_QUEUE_MAX = 64  # HIL_SENSORs waiting behind the one in flight; more are dropped, counted
MAX_RPM = 1e6  # RAW_RPM.frequency is clamped to ±this (rpm): the encoder sums stay finite


@dataclass
class _Pending:
    """One HIL_SENSOR in flight through the CAN cascade."""

    step: int
    time_usec: int
    started: float
    need_setpoints: bool
    speeds_sent: bool = False
    setpoints: set[int] = field(default_factory=set)
    pwm: set[int] = field(default_factory=set)


#: the frames :meth:`OS4Extension.on_frame` acts on
_CLAIMED = frozenset({"IMU_EULER", "IMU_RATE", "MOTOR_SPEED", "SIM_STATUS", "MOTOR_SETPOINT",
                      "MOTOR_PWM"})


class OS4Extension(GatewayExtension):
    """See the module docstring."""

    name = "os4"

    def __init__(self, svc: Any, *, imu_node: int = 5, motor_nodes: tuple[int, ...] = (1, 2, 3, 4),
                 imu_div: int = 2, hil_timeout_s: float = 0.5) -> None:
        super().__init__(svc)
        self.imu_node = imu_node
        self.motor_nodes = motor_nodes
        self.imu_div = imu_div
        self.hil_timeout_s = hil_timeout_s
        self.intervals = {ATTITUDE_ID: DEFAULT_INTERVAL_S, RAW_RPM_ID: DEFAULT_INTERVAL_S}
        self._next: dict[int, float] = {ATTITUDE_ID: 0.0, RAW_RPM_ID: 0.0}
        self.euler: tuple[float, float, float] | None = None
        self.rates = (0.0, 0.0, 0.0)
        self.speed_counts = {n: 0 for n in motor_nodes}
        self.duty = {n: 0 for n in motor_nodes}
        self.setpoint = {n: 0 for n in motor_nodes}
        self.period_s = 1e-3
        self._boot = time.monotonic()
        # HIL
        self.hil_step = 0
        self.hil_last_usec: int | None = None
        self.hil_refused = 0
        self.hil_timeouts = 0
        self.hil_sent = 0
        self.hil_dropped = 0
        self.hil_queue_max = HIL_QUEUE_MAX
        self.rpm: dict[int, float] = {}
        self._angle = [0.0] * len(motor_nodes)  # simulated encoder angles, counts
        self._count = [0] * len(motor_nodes)
        self._pending: _Pending | None = None
        self._queue: deque[Any] = deque()

    # --- CAN side ---------------------------------------------------------------------------
    def claims(self, name: str) -> bool:
        return name in _CLAIMED

    def on_frame(self, frame: Frame) -> None:
        n = frame.name
        if n == "IMU_EULER":
            self.euler = (frame["roll"] * Q13, frame["pitch"] * Q13, frame["yaw"] * Q13)
        elif n == "IMU_RATE":
            self.rates = (frame["p"] * Q11, frame["q"] * Q11, frame["r"] * Q11)
        elif n == "MOTOR_SPEED" and frame.node in self.speed_counts:
            self.speed_counts[frame.node] = frame["counts"]
        elif n == "SIM_STATUS" and frame["period_us"]:
            self.period_s = frame["period_us"] * 1e-6
        elif n == "MOTOR_SETPOINT" and frame.node in self.setpoint:
            self.setpoint[frame.node] = frame["setpoint"]
            p = self._pending
            if p is not None and frame["seq"] == p.step & 0xFF:
                p.setpoints.add(frame.node)
                self._advance()
        elif n == "MOTOR_PWM" and frame.node in self.duty:
            self.duty[frame.node] = frame["duty"]
            p = self._pending
            if p is not None and p.speeds_sent and frame["seq"] == p.step & 0xFFFF:
                p.pwm.add(frame.node)
                self._advance()

    def stats(self) -> dict[str, int]:
        return {"hil_sent": self.hil_sent, "hil_refused": self.hil_refused,
                "hil_timeouts": self.hil_timeouts, "hil_dropped": self.hil_dropped,
                "hil_queued": len(self._queue)}

    def waiting_for_can(self) -> bool:
        return self._pending is not None  # a HIL_SENSOR cascade in flight

    # --- MAVLink side -------------------------------------------------------------------------
    def on_command(self, msg: Any) -> int | None:
        if msg.command != mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            return None
        mid = int(msg.param1) if math.isfinite(msg.param1) else -1
        if mid not in self.intervals:
            return None
        us = float(msg.param2)
        if us == -1:
            self.intervals[mid] = math.inf
        elif us == 0:
            self.intervals[mid] = DEFAULT_INTERVAL_S
        elif us > 0 and math.isfinite(us):
            self.intervals[mid] = us * 1e-6
        else:
            return int(mav.MAV_RESULT_DENIED)
        self._next[mid] = time.monotonic()
        return int(mav.MAV_RESULT_ACCEPTED)

    def on_message(self, msg: Any) -> bool:
        mtype = msg.get_type()
        if mtype == "HIL_SENSOR":
            self._on_hil_sensor(msg)
            return True
        if mtype == "RAW_RPM":
            if 0 <= msg.index < len(self.motor_nodes) and math.isfinite(msg.frequency):
                self.rpm[int(msg.index)] = max(-MAX_RPM, min(MAX_RPM, float(msg.frequency)))
            return True
        if mtype == "SET_ATTITUDE_TARGET":
            self._on_attitude_target(msg)
            return True
        return False

    def _attitude_node(self) -> int | None:
        for nid, info in sorted(self.svc.can.nodes.items()):
            if info.param("SP_ROLL") is not None:
                return int(nid)
        return None

    def _on_attitude_target(self, msg: Any) -> None:
        w, x, y, z = (float(c) for c in msg.q)
        n = math.sqrt(w * w + x * x + y * y + z * z)
        node = self._attitude_node()
        if not (math.isfinite(n) and n > 0.5) or node is None:
            self.svc.statustext(4, "SET_ATTITUDE_TARGET: bad quaternion or no attitude node")
            return
        w, x, y, z = w / n, x / n, y / n, z / n
        roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - x * z))))
        yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        info = self.svc.can.nodes[node]
        for name, v in (("SP_ROLL", roll), ("SP_PITCH", pitch), ("SP_YAW", yaw)):
            p = info.param(name)
            if p is None:
                continue
            status, stored = self.svc.can.param_write(node, p.index, round(v * (1 << 13)))
            p.raw = stored
            if status != 0:
                self.svc.statustext(4, f"{name}={v:.3f} refused by node {node}")

    # --- HIL --------------------------------------------------------------------------------
    def _on_hil_sensor(self, msg: Any) -> None:
        t = int(msg.time_usec)
        if self.hil_last_usec is not None and t <= self.hil_last_usec:
            self.hil_refused += 1
            self.svc.statustext(4, f"HIL_SENSOR refused: time {t} <= {self.hil_last_usec}")
            return
        dt_s = 1e-3 if self.hil_last_usec is None else (t - self.hil_last_usec) * 1e-6
        self.hil_last_usec = t
        if self._pending is not None:  # the simulator did not wait: queue it, in order
            if len(self._queue) >= self.hil_queue_max:
                self.hil_dropped += 1  # bounded: a flood costs counts, not memory
                return
            self._queue.append((msg, dt_s))
            return
        self._start(msg, dt_s)

    def _start(self, msg: Any, dt_s: float) -> None:
        k = self.hil_step
        self.hil_step += 1
        can = self.svc.can
        if k % self.imu_div == 0:
            seq = k & 0xFFFF

            def c(v: float, scale: float) -> int:
                return max(-32767, min(32767, round(v * scale))) if math.isfinite(v) else -32768

            # FRD (PX4) → this bench's x forward, y left, z up
            can.send("IMU_ACCEL", self.imu_node, seq=seq, x=c(msg.xacc, 1000 / G0),
                     y=c(-msg.yacc, 1000 / G0), z=c(-msg.zacc, 1000 / G0))
            can.send("IMU_MAG", self.imu_node, seq=seq, x=c(msg.xmag, 1000.0),
                     y=c(-msg.ymag, 1000.0), z=c(-msg.zmag, 1000.0))
            can.send("IMU_GYRO", self.imu_node, seq=seq, x=c(msg.xgyro, 2048.0),
                     y=c(-msg.ygyro, 2048.0), z=c(-msg.zgyro, 2048.0))
        out_steps = self.imu_div * self._imu_out_div()
        self._pending = _Pending(k, int(msg.time_usec), time.monotonic(),
                                 need_setpoints=k % out_steps == 0)
        self._dt = dt_s
        self._advance()

    def _imu_out_div(self) -> int:
        info = self.svc.can.nodes.get(self.imu_node)
        p = info.param("OUT_DIV") if info is not None else None
        return int(p.raw) if p is not None else 5

    def _advance(self) -> None:
        p = self._pending
        if p is None:
            return
        if p.need_setpoints and len(p.setpoints) < len(self.motor_nodes):
            return
        if not self.rpm:  # no rotor speeds from the simulator: answer with the setpoints
            self._answer([self.setpoint[n] / SPD_MAX for n in self.motor_nodes])
            return
        if not p.speeds_sent:
            p.speeds_sent = True
            for i, node in enumerate(self.motor_nodes):
                rev_s = self.rpm.get(i, 0.0) * GEAR / 60.0
                self._angle[i] += rev_s * COUNTS_PER_REV * self._dt
                count = math.floor(self._angle[i])
                delta = max(-32768, min(32767, count - self._count[i]))
                self._count[i] = count
                self.svc.can.send("MOTOR_SPEED", node, seq=p.step & 0xFFFF, counts=delta,
                                  flags=0)
            return
        if len(p.pwm) == len(self.motor_nodes):
            self._answer([self.duty[n] / 1023.0 for n in self.motor_nodes])

    def _answer(self, controls: list[float]) -> None:
        p = self._pending
        assert p is not None
        self._pending = None
        armed = any(n.state == NodeState.ARMED for n in self.svc.can.nodes.values())
        mode = mav.MAV_MODE_FLAG_HIL_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        lockstep = not getattr(self.svc, "keepalive", True)
        flags = mav.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP if lockstep else 0
        full = (controls + [0.0] * 16)[:16]
        self.svc.mav.hil_actuator_controls_send(p.time_usec, full, mode, flags)
        self.hil_sent += 1
        if self._queue:
            msg, dt = self._queue.popleft()
            self._start(msg, dt)

    # --- periodic -------------------------------------------------------------------------
    def periodic(self, now: float) -> None:
        p = self._pending
        if p is not None and now - p.started > self.hil_timeout_s:
            self.hil_timeouts += 1
            self.svc.statustext(4, f"HIL step {p.step}: CAN cascade timed out")
            self._answer([self.duty[n] / 1023.0 for n in self.motor_nodes])
        t_ms = int((now - self._boot) * 1000) & 0xFFFFFFFF
        if self.euler is not None and now >= self._next[ATTITUDE_ID]:
            self._next[ATTITUDE_ID] = now + self.intervals[ATTITUDE_ID]
            r, pt, y = self.euler
            self.svc.mav.attitude_send(t_ms, r, pt, y, *self.rates)
        if self.speed_counts and now >= self._next[RAW_RPM_ID] and self.svc.can.nodes:
            self._next[RAW_RPM_ID] = now + self.intervals[RAW_RPM_ID]
            for i, node in enumerate(self.motor_nodes):
                rpm = self.speed_counts[node] / self.period_s / COUNTS_PER_REV * 60.0 / GEAR
                self.svc.mav.raw_rpm_send(i, float(rpm))
