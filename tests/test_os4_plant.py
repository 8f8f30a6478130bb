"""OS4 bench model checks: hover equilibrium, symmetry, gyroscopic coupling sign."""

from __future__ import annotations

import math

import pytest

from rigs.os4.plant import (
    GRAVITY_MG,
    MAG_EARTH_MG,
    OS4BenchPlant,
    body_rates,
    euler_to_quat,
    rotation,
    rotor_inputs,
    to_body,
)


def _hover_plant(**kw: object) -> OS4BenchPlant:
    p = OS4BenchPlant(hold_s=0.0, imu_noise=False, **kw)  # type: ignore[arg-type]
    p.duty = [282] * 4  # ≈ 3.3 V: the hover speed of the 240 g bench
    for _ in range(1500):  # rotors up to speed
        p.advance(1e-3)
    return p


def test_hover_equilibrium_equal_rotors_give_no_torque() -> None:
    p = _hover_plant()
    om = p.omega_prop
    assert om[0] == pytest.approx(137, rel=0.05)  # b·Ω² ≈ m·g/4 for 0.24 kg
    assert max(om) - min(om) == 0.0
    assert p.eta == [0.0, 0.0, 0.0] and p.eta_dot == [0.0, 0.0, 0.0]
    u2, u3, u4, om_r = rotor_inputs(p.mp, om)
    assert (u2, u3, u4, om_r) == (0.0, 0.0, 0.0, 0.0)


def test_symmetric_response_roll_and_pitch_mirror() -> None:
    a, b = _hover_plant(), _hover_plant()
    a.duty = [282, 282, 282, 330]  # rotor 4 (+y) faster: positive roll
    b.duty = [282, 282, 330, 282]  # rotor 3 (−x) faster: positive pitch
    for _ in range(300):
        a.advance(1e-3)
        b.advance(1e-3)
    assert a.eta[0] > 0.01 and b.eta[1] > 0.01
    assert a.eta[0] == pytest.approx(b.eta[1], rel=1e-6)  # I_x = I_y: the same response
    # the unbalanced drag torque of one rotor yaws both the same amount, opposite rotors
    # spinning the same way: 4 spins +z (drag −z), 3 spins −z (drag +z)
    assert a.eta[2] == pytest.approx(-b.eta[2], rel=1e-6)
    assert a.eta[2] < 0 < b.eta[2]


def test_gyroscopic_coupling_sign() -> None:
    """Rotors 2, 4 (spin +z) faster: net rotor momentum +z. A roll rate p then gives
    τ = −ω × (J_r Ω_r ẑ): +J_r·Ω_r·p about y, a positive pitch acceleration."""
    p = _hover_plant()
    p.duty = [250, 330, 250, 330]
    for _ in range(500):
        p.advance(1e-3)
    p.eta, p.eta_dot = [0.0, 0.0, 0.0], [0.5, 0.0, 0.0]
    om_r = rotor_inputs(p.mp, p.omega_prop)[3]
    assert om_r > 10
    d = p.derivative([*p.eta, *p.eta_dot, *p.omega_m, *p.theta_m], [0.0] * 4, False)
    assert d[4] == pytest.approx(p.mp.J_r * 0.5 * om_r / p.ap.Iy, rel=1e-9)
    assert d[4] > 0
    p.eta_dot = [0.0, 0.5, 0.0]  # a pitch rate gives a negative roll acceleration
    d = p.derivative([*p.eta, *p.eta_dot, *p.omega_m, *p.theta_m], [0.0] * 4, False)
    assert d[3] == pytest.approx(-p.mp.J_r * 0.5 * om_r / p.ap.Ix, rel=1e-9)


def test_kinematics_consistent() -> None:
    eta = (0.3, -0.4, 1.1)
    w, x, y, z = euler_to_quat(*eta)
    r = rotation(*eta)
    assert r[2, 0] == pytest.approx(2 * (x * z - w * y))
    assert body_rates((0.0, 0.0, 0.0), (0.1, 0.2, 0.3)) == pytest.approx((0.1, 0.2, 0.3))


def test_to_body_sums_the_rotation_in_a_fixed_order() -> None:
    """The IMU's gravity and field in the body frame: Rᵀ·v with R's entries as
    :func:`rotation` has them, each component summed left to right in doubles (bit for bit:
    no BLAS in between, whose order and fused multiply-adds may vary by machine); equal to
    the matrix product to rounding, and a rotation (lengths kept)."""
    import random

    import numpy as np

    rnd = random.Random(7)
    for _ in range(2000):
        e = (rnd.uniform(-3.2, 3.2), rnd.uniform(-1.6, 1.6), rnd.uniform(-3.2, 3.2))
        v = (rnd.uniform(-1e3, 1e3), rnd.uniform(-1e3, 1e3), rnd.uniform(-1e3, 1e3))
        r = rotation(*e).tolist()
        want = tuple((r[0][i] * v[0] + r[1][i] * v[1]) + r[2][i] * v[2] for i in range(3))
        got = to_body(*e, v)
        assert got == want
        assert got == pytest.approx(tuple(np.asarray(rotation(*e)).T @ np.array(v)),
                                    rel=1e-12, abs=1e-9)
        assert math.hypot(*got) == pytest.approx(math.hypot(*v), rel=1e-12)
    assert to_body(0.0, 0.0, 0.0, GRAVITY_MG) == (0.0, 0.0, 1000.0)
    # rolled by +90°: the earth's z (up) lies along the body's +y
    up = to_body(math.pi / 2, 0.0, 0.0, GRAVITY_MG)
    assert up == pytest.approx((0.0, 1000.0, 0.0), abs=1e-9)


def test_imu_frames_read_gravity_and_field_through_to_body() -> None:
    """A noise-free IMU at a fixed attitude reports to_body of gravity and of the field,
    rounded to counts (the bias of the IMU model added)."""
    p = OS4BenchPlant(initial_angles=(0.2, -0.3, 0.7), hold_s=1.0, imu_noise=False)
    acc, mag, _ = p.imu_frames(0)
    f_b, m_b = to_body(0.2, -0.3, 0.7, GRAVITY_MG), to_body(0.2, -0.3, 0.7, MAG_EARTH_MG)
    assert [acc.signals[k] for k in "xyz"] == [round(f_b[i] + p.imu.accel_bias[i])
                                               for i in range(3)]
    assert [mag.signals[k] for k in "xyz"] == [round(m_b[i] + p.imu.mag_bias[i])
                                               for i in range(3)]


def test_hold_keeps_the_joint_clamped() -> None:
    p = OS4BenchPlant(initial_angles=(0.785, 0.785, 0.785), hold_s=0.2, imu_noise=False)
    p.duty = [600, 100, 100, 600]
    for _ in range(200):
        p.advance(1e-3)
    assert p.eta == [0.785, 0.785, 0.785]
    p.advance(1e-3)
    assert p.eta != [0.785, 0.785, 0.785]


def test_imu_frames_bad_option_refused() -> None:
    from hil.errors import ConfigError

    with pytest.raises(ConfigError):
        OS4BenchPlant(imu_fault={"t": 1.0, "kind": "nan"})
    assert math.isfinite(OS4BenchPlant().imu_frames(0)[0].signals["z"])


def _gyro_spread(**kw: object) -> float:
    p = OS4BenchPlant(hold_s=10.0, seed=3, **kw)  # type: ignore[arg-type]
    xs = [p.imu_frames(k)[2].signals["x"] for k in range(400)]
    mean = sum(xs) / len(xs)
    return math.sqrt(sum((x - mean) ** 2 for x in xs) / len(xs))


def test_imu_noise_level_is_a_plant_parameter() -> None:
    """``imu: {gyro_sigma: ...}`` sets the gyro's noise σ (rad/s): the spread of the raw
    counts at rest scales with it; the default keeps the IMUModel's 0.01 rad/s."""
    base, low, high = _gyro_spread(), _gyro_spread(imu={"gyro_sigma": 0.005}), \
        _gyro_spread(imu={"gyro_sigma": 0.02})
    assert 0.4 < low / base < 0.6 and 1.8 < high / base < 2.2
    assert _gyro_spread(imu={"gyro_sigma": 0.02}, imu_noise=False) == 0.0


@pytest.mark.parametrize("imu, text", [
    ({"gyro_sigma": -0.1}, "imu.gyro_sigma must be a finite number >= 0"),
    ({"accel_sigma": float("nan")}, "imu.accel_sigma must be a finite number >= 0"),
    ({"mag_bias": [0.0, 1.0]}, "imu.mag_bias must be three finite numbers"),
    ({"gyro_bias": "abc"}, "imu.gyro_bias must be three finite numbers"),
    ({"gyro_sgima": 0.01}, "unexpected keyword argument 'gyro_sgima'"),
])
def test_bad_imu_model_fields_are_refused(imu: dict[str, object], text: str) -> None:
    from hil.errors import ConfigError

    with pytest.raises(ConfigError, match=text):
        OS4BenchPlant(imu=imu)


def _advance_by_derivative(p: OS4BenchPlant, dt_s: float) -> None:
    """The RK4 of :meth:`OS4BenchPlant.advance` written over :meth:`derivative` (how it was
    written before the derivative was inlined)."""
    volts = [p.mp.v_bat * d / p.mp.pwm_max for d in p.duty]
    held = p.t < p.hold_s - 1e-12
    x = [*p.eta, *p.eta_dot, *p.omega_m, *p.theta_m]
    h = dt_s / p.substeps
    for _ in range(p.substeps):
        k1 = p.derivative(x, volts, held)
        k2 = p.derivative([a + 0.5 * h * b for a, b in zip(x, k1, strict=True)], volts, held)
        k3 = p.derivative([a + 0.5 * h * b for a, b in zip(x, k2, strict=True)], volts, held)
        k4 = p.derivative([a + h * b for a, b in zip(x, k3, strict=True)], volts, held)
        x = [a + h / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4)
             for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)]
    p.eta, p.eta_dot = x[0:3], x[3:6]
    p.omega_m, p.theta_m = x[6:10], x[10:14]
    p.t += dt_s


def test_inlined_rk4_is_bit_identical_to_the_derivative() -> None:
    """Held, released, spinning up and with the gyroscopic term: the same floats, exactly."""
    import random

    rng = random.Random(5)
    a = OS4BenchPlant(initial_angles=(0.4, -0.3, 0.7), hold_s=0.05, omega0=300.0)
    b = OS4BenchPlant(initial_angles=(0.4, -0.3, 0.7), hold_s=0.05, omega0=300.0)
    for k in range(400):
        if k % 20 == 0:
            a.duty = b.duty = [rng.randrange(0, 1024) for _ in range(4)]
        a.advance(1e-3)
        _advance_by_derivative(b, 1e-3)
        state_a = [*a.eta, *a.eta_dot, *a.omega_m, *a.theta_m, a.t]
        state_b = [*b.eta, *b.eta_dot, *b.omega_m, *b.theta_m, b.t]
        assert [v.hex() for v in state_a] == [v.hex() for v in state_b], k  # bit for bit
    assert a.t > a.hold_s and a.eta_dot != [0.0, 0.0, 0.0]


@pytest.mark.parametrize("key", ["speed_loop", "imu_noise", "native"])
def test_switch_parameters_take_only_true_or_false(key: str) -> None:
    """A scenario's boolean plant parameters are refused unless true or false: ``"off"``,
    ``0`` or ``0.5`` would otherwise silently count as true (or false)."""
    from hil.errors import ConfigError
    from hil.plants.base import make_plant

    for bad in ("off", 0, 1, 0.5, None):
        with pytest.raises(ConfigError, match=f"{key} must be true or false"):
            make_plant("os4_bench", {key: bad})
    for good in (True, False):
        plant = make_plant("os4_bench", {key: good})
        assert isinstance(plant, OS4BenchPlant)
