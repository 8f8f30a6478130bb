# ECP Model 750 control-moment gyroscope, the procedure of seed paper 001 (§4–5) on the bus:
# the CMG controller node (firmware cmg_controller) spins the rotor to 400 rpm with an integer
# PI while gimbals 1 and 2 are braked, releases the brakes at 10 s (once at speed), switches
# bumplessly to the H∞ loop-shaping controller (fixed point, 24-bit state space in canonical
# block-modal coordinates, rigs/cmg/firmware.py) at 15 s;
# the ground station then steps the θ1 reference to 0.3 rad at 17 s and θ2 to 0.2 rad at 25 s,
# and two disturbance-torque pulses hit gimbal 1 (33 s) and gimbal 2 (39 s).
# Ts = 4.42 ms (ECP executive default; rate_hz = 1/Ts).
name: cmg_ecp750
description: ECP 750 CMG spin-up, brake release, H-infinity switch, reference steps, disturbances
mode: lockstep
rate_hz: 226.2443438914
duration_s: 44.0
bus: auto
mavlink: auto
plant:
  model: cmg_ecp750
  params:
    node: 1
    substeps: 2
    brakes: 3
    disturbance:
      - {t: 33.0, duration: 0.5, torque: [0.05, 0.0]}
      - {t: 39.0, duration: 0.5, torque: [0.0, 0.02]}
nodes:
  - id: 1
    firmware: cmg_controller
timeline:
  - t: 0.0
    param_read: [N1_REF1, N1_REF2, N1_CTRL, N1_T_BRK, N1_T_SW]
  - t: 0.0
    arm: true
  # bad input, end to end: releasing the brakes before the rotor is at speed is refused
  # (MAV_CMD_USER_1, param2 = 1 release; MAV_RESULT_DENIED = 2)
  - t: 2.0
    command: {command: 31010, params: [0, 1], expect: 2}
  - t: 17.0
    param_set: {N1_REF1: 0.3}
  - t: 25.0
    param_set: {N1_REF2: 0.2}
checks:
  # Derived from the linear closed loop (feedback of eq. (5) with K2d, prefilter form): θ1 step
  # overshoot ≈ 5 %, θ2 ≈ 9 %, 5 %-settling ≈ 2–3 s; the nonlinear plant and its cross
  # coupling (the θ2 step disturbs θ1 by a few mrad) add a little: limits with ~50 % margin.
  overshoot_pct: 15
  settle_time_s: 5.0
  # outside the 5 s after each step and 4 s after each pulse, the loop holds the references
  # to the encoder resolution (12 µrad) plus cross-coupling and the undamped nutation ripple
  # (frictionless model): 5 mrad RMS
  rms_error_rad: 0.005
  # 0.05 N·m·0.5 s on gimbal 1 → 2.4 mrad (T3 acts on θ1 through precession, strongly);
  # 0.02 N·m·0.5 s on gimbal 2 (impulse 0.01 N·m·s on ~0.069 kg·m²: 0.15 rad/s free) → ~60 mrad,
  # θ2 being held only through the rotor's reaction torque T4: limit 0.1 rad
  dist_peak_rad: 0.1
  # 24-bit canonical modal realization: open-loop DAC error <= 2 counts on the same inputs;
  # closed loop the float twin (same firmware, float H∞, in process) differs by 37 µrad at
  # most (2026-12-17; 32 µrad with the toolchain's own modal form before): 0.5 mrad
  fixed_vs_float_rad: 0.0005
  # bumpless: the speed loop's last command is held, H∞ starts at zero deviation
  switch_jump_dac: 200
  rotor_rpm_err: 2.0
  param_readback: 1
