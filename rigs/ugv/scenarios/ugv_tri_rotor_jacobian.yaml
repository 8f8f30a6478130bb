# Tri-rotor single-wheel UGV (seed paper 000, §5): balance in roll from 0.18 rad with the H∞
# loop-shaping controller designed on the Jacobian linearization, no outer law
# (CTRL = 1), fixed point on the balance-controller node (1), three arm nodes (2–4: ESC +
# servo each). Disturbances as the paper: a 0.13 rad (peak) half-sine output disturbance on
# the measured roll over 10–12 s; BLDC +10.5 rad/s and servo +0.09 rad output disturbances
# times (1 + U(−0.5, 0.5)), seeded, over 15–17 s. The paper's 20 s horizon at 200 Hz (4000
# lockstep samples; each sample is 4 MCU ticks and 8 frames across 5 processes).
name: ugv_tri_rotor_jacobian
description: UGV roll balance, Jacobian law, fixed-point H-infinity, paper disturbances
mode: lockstep
rate_hz: 200
duration_s: 20.0
bus: auto
mavlink: auto
plant:
  model: ugv_tri_rotor
  params:
    phi0: 0.18
    substeps: 4
    disturbance: {out_peak: 0.13, out_t0: 10.0, out_t1: 12.0, bl: 10.5, servo: 0.09,
                  act_t0: 15.0, act_t1: 17.0, noise: 0.5, seed: 1}
nodes:
  - {id: 1, firmware: ugv_balance}
  - {id: 2, firmware: ugv_arm}
  - {id: 3, firmware: ugv_arm}
  - {id: 4, firmware: ugv_arm}
timeline:
  - t: 0.0
    param_set: {N1_CTRL: 1}
  - t: 0.0
    arm: true
  # bad input, end to end: switching law while the rotors are saturated (the recovery from
  # 0.18 rad clamps rotor 1 at 900 rad/s) is refused by the node (MAV_CMD_USER_2 = 31011,
  # param1 1 select law, param2 0 RFL; MAV_RESULT_DENIED = 2)
  - t: 0.05
    command: {command: 31011, params: [1, 0], expect: 2}
  # an output disturbance beyond the paper's 0.13 rad is refused by the gateway
  - t: 5.0
    command: {command: 31011, params: [2, 0.2], expect: 2}
  - t: 5.0
    param_read: [N1_CTRL, N1_KSCALE, N1_TAU_MAX]
checks:
  # Limits from the in-process twin of this scenario (rigs/ugv/twin.py, same firmware and plant,
  # 2026-12-17), with margin. Settling (2 % band, 3.6 mrad): 1.505 s, the paper's < 2 s (design
  # objective 1), with the shipped margin-reading design (b(Ps, C) = 0.4465; rigs/ugv/README.md).
  # The rotors saturate for ~0.6 s first (4.7 N·m against gravity's 2.2 N·m at 0.18 rad), and
  # φ grows to 0.32 rad before it turns.
  settle_s: 2.0
  # the loop drives the measured y = φ + d to 0, so φ follows −d (0.13 rad) and overshoots: 0.21
  out_dist_peak_rad: 0.25
  # 10.5 rad/s and 0.09 rad (±50 % noise) on the actuators: 5.0 mrad
  act_dist_peak_rad: 0.01
  # last second: 0.01 mrad
  final_abs_rad: 0.005
  # rotor 1 reaches 893 rad/s in the recovery (ν clamped at TAU_MAX = 4.7 N·m)
  omega_max_rad_s: 900.0
  servo_max_rad: 3.1416
  # 24-bit canonical balanced realization of the law's 9 states with σ >= 1e-6·σ₁ (of 14;
  # rigs/ugv/realize.py): the float twin (all 14 states) differs by 2.4e-4 rad (2026-12-17 21:45 UTC)
  fixed_vs_float_rad: 0.0005
  param_readback: 1
