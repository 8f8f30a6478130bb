"""The OS4 float reference: eq. (9) and the attitude law in floating point, in-process.

The same plant equations as the rig (:func:`rigs.os4.plant.eq9_accel`,
:func:`rigs.os4.motor.motor_derivative`, RK4 with the plant's sub-steps), the same control
law as :class:`rigs.os4.attitude_node.AttitudeNode` (PD / PID / LQ at the IMU output
period, D on the rate, the roll/pitch-first saturating mix) and the same speed regulator as
:class:`rigs.os4.motor_module.MotorModule` (:class:`controllers.pid.FloatPID`), all in
float. Each modelled difference from the ideal loop has a switch in :class:`Fidelity`, so
a run with one switch off isolates that term:

``motor``         eq. (13) motor dynamics and the 1 kHz speed PID; off: each rotor is at its
                  commanded speed at once (ideal actuators).
``saturation``    the rotor-speed limits W_MIN/W_MAX with roll/pitch priority, PWM 0..1023;
                  off: unbounded rotor speeds (a rotor speed² below 0 is still impossible).
``mixing``        U2, U3, U4 → four rotor speeds → the forces eq. (9) sees; off: U2, U3, U4
                  drive eq. (9) directly and Ω_r = 0.
``gyro``          the rotor gyroscopic term J_r·Ω_r of eq. (9).
``body_rates``    D on the raw body rates (p, q, r) a gyro measures (the attitude firmware
                  before the fix of issue 21); off: D on the Euler rates (φ̇, θ̇, ψ̇) of the
                  paper's law, from the gyro and the estimated angles, as the rig now does.
``imu_delay``     the IMU's 115.2 kbps link: the estimate of sample n − 3 (6 ms) at output n.
``imu_filter``    the Mahony complementary filter (float, KP, KI of the IMU node) on the
                  accelerometer, magnetometer and gyro; off: true angles.
``imu_noise``     the IMU's sensor errors (:class:`rigs.os4.plant.IMUModel`: noise σ, seeded,
                  and the accelerometer/magnetometer biases; the gyro bias is calibrated away
                  at rest, as the IMU node does, so it is left out).
``quantization``  the firmware's number formats: angles Q13, rates Q11, gains Q12, U2/U3 Q10,
                  U4 Q14, rotor setpoints whole counts/tick, 10-bit PWM, encoder counts.

:func:`os4_reference` simulates one scenario; :func:`settling_2pct` is the papers' settling.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from controllers.pid import FloatPID
from hil.errors import ConfigError
from rigs.os4.attitude_node import (
    ANGLE_FRAC,
    CTRL_PID,
    GAIN_FRAC,
    MOTOR_US,
    RATE_FRAC,
    U4_FRAC,
    U_FRAC,
    AttitudeNode,
)
from rigs.os4.imu_node import IMUNode, serial_delay_samples
from rigs.os4.motor import TWO_PI, MotorParams, motor_derivative
from rigs.os4.motor_module import MotorModule, static_map
from rigs.os4.plant import (
    GRAVITY_MG,
    MAG_EARTH_MG,
    OS4Params,
    body_rates,
    eq9_accel,
    imu_model_from,
    rotation_rows,
    rotor_inputs,
    rows_to_body,
)

__all__ = ["IDEAL", "RIG", "Fidelity", "MahonyF", "os4_reference", "settling_2pct"]

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Fidelity:
    """Which rig effects the float reference models (see the module docstring)."""

    motor: bool = True
    saturation: bool = True
    mixing: bool = True
    gyro: bool = True
    body_rates: bool = False
    imu_delay: bool = True
    imu_filter: bool = True
    imu_noise: bool = False
    quantization: bool = False

    def without(self, *names: str) -> Fidelity:
        """A copy with the named effects switched off."""
        known = {f.name for f in fields(self)}
        bad = set(names) - known
        if bad:
            raise ConfigError(f"unknown fidelity switch(es): {sorted(bad)}")
        return replace(self, **dict.fromkeys(names, False))


#: The modelled rig in float (everything but quantization, noise and the pre-fix body-rate D).
RIG = Fidelity()
#: The paper's ideal loop: eq. (9) without J_r·Ω_r, ideal actuators and sensors, Euler-rate D.
IDEAL = Fidelity(motor=False, saturation=False, mixing=False, gyro=False, body_rates=False,
                 imu_delay=False, imu_filter=False, imu_noise=False, quantization=False)


class MahonyF:
    """The IMU node's complementary filter (Mahony 2008, MahonyAHRS form) in float.

    :param dt_s: sample period, s.
    :param kp: crossover gain, rad/s.
    :param ki: bias-tracking gain, 1/s².
    """

    def __init__(self, dt_s: float, kp: float, ki: float,
                 q0: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)) -> None:
        self.dt, self.kp, self.ki = dt_s, kp, ki
        self.q = np.array(q0, dtype=float)
        self.i_fb = np.zeros(3)

    def update(self, gyro: Sequence[float], acc: Sequence[float],
               mag: Sequence[float], kp: float | None = None, ki: float | None = None) -> None:
        """One step: body rates (rad/s), accelerometer and magnetometer (any unit); ``kp``,
        ``ki`` override the gains for this step (the calibration's fast alignment)."""
        kp = self.kp if kp is None else kp
        ki = self.ki if ki is None else ki
        w, x, y, z = self.q
        a = np.asarray(acc, dtype=float)
        a = a / np.linalg.norm(a)
        hv = np.array([x * z - w * y, w * x + y * z, w * w - 0.5 + z * z])
        e = np.cross(a, hv)
        m = np.asarray(mag, dtype=float)
        m = m / np.linalg.norm(m)
        mx, my, mz = m
        hx = 2 * (mx * (0.5 - y * y - z * z) + my * (x * y - w * z) + mz * (x * z + w * y))
        hy = 2 * (mx * (x * y + w * z) + my * (0.5 - x * x - z * z) + mz * (y * z - w * x))
        bx = math.hypot(hx, hy)
        bz = 2 * (mx * (x * z - w * y) + my * (y * z + w * x) + mz * (0.5 - x * x - y * y))
        hw = np.array([bx * (0.5 - y * y - z * z) + bz * (x * z - w * y),
                       bx * (x * y - w * z) + bz * (w * x + y * z),
                       bx * (w * y + x * z) + bz * (0.5 - x * x - y * y)])
        e = e + np.cross(m, hw)
        g = np.asarray(gyro, dtype=float).copy()
        if ki:
            self.i_fb += 2 * ki * e * self.dt
            g += self.i_fb
        g += 2 * kp * e
        gx, gy, gz = g
        dq = 0.5 * self.dt * np.array([-x * gx - y * gy - z * gz, w * gx + y * gz - z * gy,
                                       w * gy - x * gz + z * gx, w * gz + x * gy - y * gx])
        q = self.q + dq
        self.q = q / np.linalg.norm(q)

    def euler(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) ZYX Euler angles, rad."""
        w, x, y, z = self.q
        r32, r33 = 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
        r31 = 2 * (x * z - w * y)
        r21, r11 = 2 * (x * y + w * z), 1 - 2 * (y * y + z * z)
        return (math.atan2(r32, r33), math.atan2(-r31, math.hypot(r32, r33)),
                math.atan2(r21, r11))


def _defaults(table: Sequence[Any]) -> dict[str, float]:
    return {d.name: d.to_real(d.default) for d in table}


def _gains(att: Mapping[str, float]) -> list[tuple[float, float, float]]:
    """(P, I, D) of roll, pitch, yaw for the selected controller (real values)."""
    ctrl = int(att["CTRL"])
    if ctrl == 0:
        rp = (att["PD_RP_P"], 0.0, att["PD_RP_D"])
        y = (att["PD_Y_P"], 0.0, att["PD_Y_D"])
    elif ctrl == CTRL_PID:
        rp = (att["PID_RP_P"], att["PID_RP_I"], att["PID_RP_D"])
        y = (att["PID_Y_P"], att["PID_Y_I"], att["PID_Y_D"])
    else:
        rp = (att["LQ_RP_K1"], 0.0, att["LQ_RP_K2"])
        y = (att["LQ_Y_K1"], 0.0, att["LQ_Y_K2"])
    return [rp, rp, y]


def _exact_gains(att: Mapping[str, float], raw: Mapping[str, float]) -> dict[str, float]:
    """The scenario's real gains: the Q12 raw values replaced by the printed ones."""
    out = dict(att)
    out.update(raw)
    return out


def _euler_rates(ang: Sequence[float], w: Sequence[float]) -> tuple[float, float, float]:
    """ZYX Euler rates (rad/s) from body rates (rad/s) at the angles ``ang`` (rad)."""
    cf, sf = math.cos(ang[0]), math.sin(ang[0])
    ct = max(math.cos(ang[1]), math.cos(math.radians(85.0)))
    tt = math.sin(ang[1]) / ct
    a = sf * w[1] + cf * w[2]
    return (float(w[0] + tt * a), float(cf * w[1] - sf * w[2]), float(a / ct))


def _qround(x: float, frac: int) -> float:
    return round(x * (1 << frac)) / (1 << frac)


def settling_2pct(t: Array, y: Array, *, t0: float, initial: float,
                  fraction: float = 0.02) -> float | None:
    """Settling time (s after ``t0``) into ±``fraction``·|initial| of the setpoint 0 — the
    papers' 2 % settling of the initial error; None if the response never stays there."""
    m = t >= t0 - 1e-9
    tt, yy = t[m] - t0, y[m]
    band = fraction * abs(initial)
    outside = np.flatnonzero(np.abs(yy) > band)
    if outside.size == 0:
        return 0.0
    if outside[-1] + 1 < yy.size:
        return float(tt[outside[-1] + 1])
    return None


# the printed gains (the firmware stores them Q12; the float law uses these)
_PRINTED = {"PD_RP_P": 0.8, "PD_RP_D": 0.4, "PD_Y_P": 0.8, "PD_Y_D": 0.5,
            "PID_RP_P": 0.9, "PID_RP_I": 0.3, "PID_RP_D": 0.2, "PID_Y_P": 0.06,
            "PID_Y_I": 0.03, "PID_Y_D": 0.02}


def os4_reference(
    plant_params: Mapping[str, Any],
    node_params: Mapping[int, Mapping[str, float]] | None = None,
    *,
    duration_s: float = 5.0,
    period_s: float = 1e-3,
    fidelity: Fidelity = RIG,
    seed: int = 1,
    inline_derivative: bool = True,
) -> dict[str, Array]:
    """Simulate the OS4 recovery in float; arrays per plant step.

    :param plant_params: the scenario's ``os4_bench`` parameters (``initial_angles`` rad,
        ``hold_s`` s, ``substeps``, ``imu_div``, ``out_div``, ``speed_loop``, ``omega0``
        rad/s, ``airframe``, ``motor``).
    :param node_params: real parameter values per node ID (1..4 motor modules, 6 attitude),
        e.g. ``{6: {"CTRL": 0}}`` — what the scenario's timeline sets at t = 0.
    :param duration_s: simulated time, s.
    :param period_s: plant step, s (the motor modules' tick).
    :param fidelity: which rig effects are modelled.
    :param seed: the IMU noise seed.
    :param inline_derivative: False: every RK4 stage through the generic derivative (the
        inlined one gives the same bits; a test compares both).
    :returns: ``t`` (s), ``phi``, ``theta``, ``psi`` (rad), ``U2``, ``U3`` (N), ``U4``
        (N·m), ``Omega_r`` and ``Omega1..4`` (propeller rad/s).
    """
    fid = fidelity
    pp = dict(plant_params)
    known = {"initial_angles", "hold_s", "substeps", "seed", "imu_div", "out_div",
             "speed_loop", "imu_noise", "omega0", "airframe", "motor", "imu_node", "att_node",
             "motor_nodes", "imu_fault", "imu"}
    if set(pp) - known:
        raise ConfigError(f"os4 reference: unknown plant parameter(s) {sorted(set(pp) - known)}")
    if pp.get("imu_fault") is not None:
        raise ConfigError("os4 reference: IMU faults are not modelled")
    ap = OS4Params(**dict(pp.get("airframe") or {}))
    mp = MotorParams(**dict(pp.get("motor") or {}))
    eta0 = [float(a) for a in pp.get("initial_angles", (0.0, 0.0, 0.0))]
    hold = float(pp.get("hold_s", 0.5))
    substeps = int(pp.get("substeps", 4))
    imu_div, out_div = int(pp.get("imu_div", 2)), int(pp.get("out_div", 10))
    speed_loop = bool(pp.get("speed_loop", True))
    np_ = {k: dict(v) for k, v in (node_params or {}).items()}
    att = _exact_gains(_defaults(AttitudeNode.table()), _PRINTED)
    att.update(np_.get(6, {}))
    gains = _gains(att)
    if fid.quantization:
        gains = [tuple(_qround(g, GAIN_FRAC) for g in ax) for ax in gains]  # type: ignore[misc]
    ctrl = int(att["CTRL"])
    imu = _defaults(IMUNode.table())
    raw_s = imu["RAW_US"] * 1e-6
    delay_steps = serial_delay_samples(int(imu["RAW_US"])) * imu_div if fid.imu_delay else 0
    cal_steps = int(imu["CAL_N"]) * imu_div
    mot = [_defaults(MotorModule.table()) for _ in range(4)]
    for i in range(4):
        mot[i].update(np_.get(i + 1, {}))
    ol_map = static_map(mp, period_s)
    pids = [FloatPID(m["KP"], m["KI"], m["KD"], i_limit=m["I_LIM"], d_shift=int(m["D_SHIFT"]))
            for m in mot]
    # mixing constants in (counts/motor tick)², as the attitude node
    kc = TWO_PI / (mp.counts_per_rev * MOTOR_US * 1e-6 * mp.r)  # propeller rad/s per count
    c_b, c_d = 1.0 / (2.0 * mp.b * kc * kc), 1.0 / (4.0 * mp.d * kc * kc)
    if fid.quantization:
        c_b, c_d = float(round(c_b)), float(round(c_d))
    hover, w_min, w_max = att["HOVER"], att["W_MIN"], att["W_MAX"]
    i_lim = att["I_LIM"]
    j_r = mp.J_r if fid.gyro else 0.0
    noise = imu_model_from(pp.get("imu")) if fid.imu_noise else None
    rng = np.random.default_rng(seed)
    # the IMU node boots at the identity and aligns during its calibration (hold)
    filt = MahonyF(raw_s, imu["KP"], imu["KI"]) if fid.imu_filter else None

    n = round(duration_s / period_s)
    dt = period_s
    out = {k: np.zeros(n) for k in ("t", "phi", "theta", "psi", "U2", "U3", "U4", "Omega_r",
                                    "Omega1", "Omega2", "Omega3", "Omega4")}
    x = np.array([*eta0, 0.0, 0.0, 0.0, *([float(pp.get("omega0", 0.0))] * 4), 0.0, 0.0, 0.0,
                  0.0])
    hist: list[tuple[tuple[float, float, float], tuple[float, float, float]]] = []
    u_cmd = (0.0, 0.0, 0.0)  # U2, U3 (N), U4 (N·m) commanded
    sp = [0.0] * 4  # rotor setpoints, counts/tick
    i_acc = [0.0, 0.0, 0.0]
    saturated = False
    duty = [0.0] * 4
    theta_prev = [0.0] * 4
    vmax = mp.v_bat

    def deriv(xs: list[float], volts: Sequence[float], held: bool,
              u_direct: Sequence[float] | None, w_ideal: Sequence[float] | None) -> list[float]:
        wm = xs[6:10] if w_ideal is None else w_ideal
        if u_direct is not None:
            u, om_r = u_direct, 0.0
        else:
            u2, u3, u4, om_r = rotor_inputs(mp, [w / mp.r for w in wm])
            u = (u2, u3, u4)
        d = [0.0] * 6 if held else [*xs[3:6], *eq9_accel(ap, j_r, xs[3:6], u, om_r)]
        if w_ideal is None:
            d += [motor_derivative(mp, w, v) for w, v in zip(wm, volts, strict=True)]
        else:
            d += [0.0] * 4
        return d + list(wm)

    # deriv's usual case (the rotors on their motors, no direct U) inlined with its constants
    # hoisted: the same operations in the same order as deriv, rotor_inputs, eq9_accel and
    # motor_derivative, so the same bits (tests/test_os4_fidelity.py compares both)
    r_, b_, d_, tau, lc, km_tau = mp.r, mp.b, mp.d, mp.tau, mp.load_coeff, mp.k_m * mp.tau
    ix, iy, iz = ap.Ix, ap.Iy, ap.Iz
    cx, cy, cz = ap.Iy - ap.Iz, ap.Iz - ap.Ix, ap.Ix - ap.Iy
    gx, gy = j_r / ap.Ix, j_r / ap.Iy
    lx, ly = ap.l / ap.Ix, ap.l / ap.Iy
    zeros = [0.0] * 6

    def deriv_motors(xs: list[float], drive: Sequence[float], held: bool) -> list[float]:
        w1, w2, w3, w4 = xs[6], xs[7], xs[8], xs[9]
        if held:
            head = zeros
        else:
            p1, p2, p3, p4 = w1 / r_, w2 / r_, w3 / r_, w4 / r_
            s1, s2, s3, s4 = p1 * p1, p2 * p2, p3 * p3, p4 * p4
            om_r = p2 + p4 - p1 - p3
            dphi, dth, dpsi = xs[3], xs[4], xs[5]
            head = [dphi, dth, dpsi,
                    dth * dpsi * cx / ix - gx * dth * om_r + lx * (b_ * (s4 - s2)),
                    dphi * dpsi * cy / iy + gy * dphi * om_r + ly * (b_ * (s3 - s1)),
                    dphi * dth * cz / iz + d_ * (s1 + s3 - s2 - s4) / iz]
        v1, v2, v3, v4 = drive
        return [*head,
                -w1 / tau - lc * w1 * abs(w1) + v1, -w2 / tau - lc * w2 * abs(w2) + v2,
                -w3 / tau - lc * w3 * abs(w3) + v3, -w4 / tau - lc * w4 * abs(w4) + v4,
                w1, w2, w3, w4]

    for k in range(n):
        t = k * dt
        held = t < hold - 1e-12
        eta, eta_dot = [float(v) for v in x[0:3]], [float(v) for v in x[3:6]]
        # --- IMU (raw samples every imu_div steps) --------------------------------------
        if k % imu_div == 0:
            w_b = (0.0, 0.0, 0.0) if held else body_rates(eta, eta_dot)
            gyr = [float(v) for v in w_b]
            if noise is not None:
                gyr = [g + noise.gyro_sigma * float(z)
                       for g, z in zip(gyr, rng.standard_normal(3), strict=True)]
            if filt is not None:
                rows = rotation_rows(eta[0], eta[1], eta[2])
                acc = np.array(rows_to_body(rows, GRAVITY_MG))
                mag = np.array(rows_to_body(rows, MAG_EARTH_MG))
                if noise is not None:
                    acc = acc + np.array(noise.accel_bias) \
                        + noise.accel_sigma * rng.standard_normal(3)
                    mag = mag + np.array(noise.mag_bias) + noise.mag_sigma * rng.standard_normal(3)
                if k < cal_steps:  # calibrating at rest: align fast on accel/mag alone
                    filt.update([0.0, 0.0, 0.0], list(acc), list(mag), imu["KP_CAL"], 0.0)
                else:
                    filt.update(gyr, list(acc), list(mag))
                ang = filt.euler()
            else:
                ang = (eta[0], eta[1], eta[2])
            rate = (gyr[0], gyr[1], gyr[2]) if fid.body_rates else _euler_rates(ang, gyr)
            hist.append((ang, rate))
            if len(hist) > delay_steps // imu_div + 1:
                hist.pop(0)
        # --- attitude law at the IMU output period ---------------------------------------
        if k % out_div == 0:
            valid = k >= cal_steps
            ang, rate = hist[0]
            if fid.quantization:
                ang = tuple(_qround(a, ANGLE_FRAC) for a in ang)  # type: ignore[assignment]
                rate = tuple(_qround(r, RATE_FRAC) for r in rate)  # type: ignore[assignment]
            if not valid:
                u_cmd = (0.0, 0.0, 0.0)
                sp = [hover] * 4
                saturated = False
            else:
                us = []
                errs = []
                for axis in range(3):
                    kp, ki, kd = gains[axis]
                    e = -ang[axis]
                    if axis == 2:
                        e = (e + math.pi) % (2 * math.pi) - math.pi
                    errs.append(e)
                    u = kp * e - kd * rate[axis]
                    if ctrl == CTRL_PID and ki:
                        u += i_acc[axis]
                    if fid.quantization:
                        u = _qround(u, U4_FRAC if axis == 2 else U_FRAC)
                    us.append(u)
                u_cmd = (us[0], us[1], us[2])
                sp, saturated, u_cmd = _mix(u_cmd, c_b, c_d, hover, w_min, w_max,
                                            fid.saturation, fid.quantization, fid.mixing)
                if ctrl == CTRL_PID and not saturated:
                    dtc = out_div * dt
                    for axis in range(3):
                        lim = i_lim if axis < 2 else i_lim * 2.0 ** (U_FRAC - U4_FRAC)
                        i_acc[axis] = min(lim, max(-lim, i_acc[axis]
                                                   + gains[axis][1] * errs[axis] * dtc))
        # --- actuators --------------------------------------------------------------------
        w_ideal: list[float] | None = None
        u_direct: tuple[float, float, float] | None = None
        if not fid.mixing:
            u_direct = u_cmd
            w_ideal = [hover / kc * mp.r] * 4
        elif not fid.motor:
            w_ideal = [s * kc * mp.r for s in sp]
        else:
            scale = mp.counts_per_rev / TWO_PI
            for i in range(4):
                th = x[10 + i]
                if fid.quantization:
                    y = float(math.floor(th * scale) - math.floor(theta_prev[i] * scale))
                else:
                    y = (th - theta_prev[i]) * scale
                theta_prev[i] = th
                meas = y if speed_loop else 0.0
                if mot[i]["OPEN_LOOP"]:  # the static map, exact (Q10/Q16 when quantized)
                    c1, c2 = (mot[i]["OL_K1"], mot[i]["OL_K2"]) if fid.quantization else ol_map
                    d = min(float(mp.pwm_max), c1 * sp[i] + c2 * sp[i] * sp[i])
                else:
                    d = pids[i].step(sp[i], meas if k else 0.0)
                if fid.quantization:
                    d = float(round(d))
                if not fid.saturation:
                    d = max(0.0, d)  # the bridge cannot reverse the motor
                duty[i] = d
        volts = [vmax * d / mp.pwm_max for d in duty]
        wm_now = x[6:10] if w_ideal is None else np.asarray(w_ideal)
        u2, u3, u4, om_r = rotor_inputs(mp, [w / mp.r for w in wm_now])
        if u_direct is not None:
            u2, u3, u4 = u_direct
            om_r = 0.0
        out["t"][k] = t
        out["phi"][k], out["theta"][k], out["psi"][k] = x[0], x[1], x[2]
        out["U2"][k], out["U3"][k], out["U4"][k], out["Omega_r"][k] = u2, u3, u4, om_r
        for i in range(4):
            out[f"Omega{i + 1}"][k] = wm_now[i] / mp.r
        # --- plant: RK4 with the plant's sub-steps ----------------------------------------
        h = dt / substeps
        xl = [float(v) for v in x]
        if inline_derivative and u_direct is None and w_ideal is None:
            drive = [v / km_tau for v in volts]
            hh, h6 = 0.5 * h, h / 6.0
            for _ in range(substeps):
                k1 = deriv_motors(xl, drive, held)
                k2 = deriv_motors([a + hh * b for a, b in zip(xl, k1, strict=True)], drive,
                                  held)
                k3 = deriv_motors([a + hh * b for a, b in zip(xl, k2, strict=True)], drive,
                                  held)
                k4 = deriv_motors([a + h * b for a, b in zip(xl, k3, strict=True)], drive,
                                  held)
                xl = [a + h6 * (b1 + 2 * b2 + 2 * b3 + b4)
                      for a, b1, b2, b3, b4 in zip(xl, k1, k2, k3, k4, strict=True)]
        else:
            for _ in range(substeps):
                k1 = deriv(xl, volts, held, u_direct, w_ideal)
                k2 = deriv([a + 0.5 * h * b for a, b in zip(xl, k1, strict=True)], volts,
                           held, u_direct, w_ideal)
                k3 = deriv([a + 0.5 * h * b for a, b in zip(xl, k2, strict=True)], volts,
                           held, u_direct, w_ideal)
                k4 = deriv([a + h * b for a, b in zip(xl, k3, strict=True)], volts, held,
                           u_direct, w_ideal)
                xl = [a + h / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4)
                      for a, b1, b2, b3, b4 in zip(xl, k1, k2, k3, k4, strict=True)]
        if w_ideal is not None:
            xl[6:10] = list(w_ideal)
        x = np.array(xl)
    return out


def _mix(u: tuple[float, float, float], c_b: float, c_d: float, hover: float, w_min: float,
         w_max: float, saturation: bool, quantized: bool,
         mixing: bool) -> tuple[list[float], bool, tuple[float, float, float]]:
    """The attitude node's mix in float: rotor setpoints (counts/tick), saturated, and the
    U2, U3 (N), U4 (N·m) the setpoints deliver (the command when nothing saturates)."""
    if not mixing:
        return [hover] * 4, False, u
    h2 = hover * hover
    lo, hi = w_min * w_min, w_max * w_max
    r, p, y = u[0] * c_b, u[1] * c_b, u[2] * c_d
    if quantized:
        r, p, y = float(round(r)), float(round(p)), float(round(y))
    sat = False
    if saturation:
        room = max(0.0, min(h2 - lo, hi - h2))
        sat = abs(r) > room or abs(p) > room
        r, p = max(-room, min(room, r)), max(-room, min(room, p))
    s1, s3, s2, s4 = h2 - p, h2 + p, h2 - r, h2 + r
    if saturation:
        y_hi = min(hi - max(s1, s3), min(s2, s4) - lo)
        y_lo = max(lo - min(s1, s3), max(s2, s4) - hi)
        if y > y_hi or y < y_lo:
            sat = True
            y = max(y_lo, min(y_hi, y))
    sq = (s1 + y, s2 - y, s3 + y, s4 - y)
    if quantized:
        w = [float(min(w_max, (math.isqrt(4 * max(0, int(v))) + 1) >> 1)) for v in sq]
    else:
        w = [math.sqrt(max(0.0, v)) for v in sq]
        if saturation:
            w = [min(w_max, v) for v in w]
    return w, sat, (r / c_b, p / c_b, y / c_d)
