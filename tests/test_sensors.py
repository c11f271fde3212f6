"""Sensor models: gravity in the accelerometer, hydrostatics, field rotation, noise statistics, seeds."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from hil.dynamics import rotation_matrix
from hil.plant import Plant, PlantConfig, PlantState
from hil.sensors import SensorConfig, SensorNoise, SensorSuite, imu_truth, pressure_truth
from protocol.errors import OatError
from protocol.units import FRESH_WATER_DENSITY_KG_M3, STANDARD_ATMOSPHERE_PA
from protocol.vehicle import VehicleDescription

G = 9.81
N_SAMPLES = 4000


def _noiseless() -> SensorConfig:
    return SensorConfig(noise=SensorNoise.noiseless())


@pytest.mark.parametrize(
    ("euler_deg", "expected"),
    [
        ((0, 0, 0), (0.0, 0.0, -G)),  # level: z (down) axis reads -g
        ((0, 0, 135), (0.0, 0.0, -G)),  # yaw does not change it
        ((90, 0, 0), (0.0, -G, 0.0)),  # rolled right 90 deg: y axis points down
        ((-90, 0, 0), (0.0, G, 0.0)),
        ((0, 90, 0), (G, 0.0, 0.0)),  # nose straight up: x axis points up, reads +g
        ((0, -30, 0), (-G * 0.5, 0.0, -G * math.cos(math.radians(30)))),
        ((180, 0, 0), (0.0, 0.0, G)),  # upside down
    ],
)
def test_gravity_in_accelerometer_at_rest(
    vehicle: VehicleDescription, euler_deg: tuple[float, float, float], expected: tuple[float, float, float]
) -> None:
    init = PlantState.from_eta([0.0, 0.0, 1.0, *np.radians(euler_deg)])
    plant = Plant(vehicle, PlantConfig(), init)
    state = plant.step([1500] * 4, [1500] * 4, 100)  # neutral, at rest: nu' = 0
    np.testing.assert_allclose(plant.body_acceleration(), 0.0, atol=1e-12)
    sample = SensorSuite(SensorConfig.for_vehicle(vehicle, noise=SensorNoise.noiseless())).imu(
        state, plant.body_acceleration()
    )
    np.testing.assert_allclose(sample.accel_m_s2, expected, atol=1e-9)
    np.testing.assert_allclose(sample.gyro_rad_s, 0.0, atol=1e-12)
    assert np.linalg.norm(sample.accel_m_s2) == pytest.approx(vehicle.gravity_m_s2)


def test_accelerometer_sees_the_plant_acceleration(vehicle: VehicleDescription) -> None:
    """Released positively buoyant: at t = 0+ it accelerates up at (B - W) / (m + Z_w')."""
    plant = Plant(vehicle, PlantConfig(neutral_buoyancy=False))
    state = plant.step([1500] * 4, [1500] * 4, 1)
    a_up = (vehicle.buoyancy_n - vehicle.weight_n) / (vehicle.mass_kg + vehicle.added_mass[2])
    sample = SensorSuite(_noiseless()).imu(state, plant.body_acceleration())
    assert sample.accel_m_s2[2] == pytest.approx(-G - a_up, rel=1e-4)


def test_centripetal_term_in_a_steady_turn() -> None:
    q = np.array([1.0, 0.0, 0.0, 0.0])
    nu = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.5])  # 1 m/s forward, turning right at 0.5 rad/s
    _, f = imu_truth(q, nu, np.zeros(6), G)
    np.testing.assert_allclose(f, [0.0, 0.5, -G], atol=1e-12)  # centripetal towards starboard
    _, f_arm = imu_truth(q, np.array([0, 0, 0, 0, 0, 2.0]), np.zeros(6), G, (0.1, 0.0, 0.0))
    np.testing.assert_allclose(f_arm, [-0.4, 0.0, -G], atol=1e-12)  # w^2 r towards the axis


def test_pressure_from_depth_with_parameters() -> None:
    state = PlantState.from_eta([0.0, 0.0, 2.0, 0.0, 0.0, 0.0])
    s = SensorSuite(_noiseless()).pressure(state)
    assert s.pressure_pa == pytest.approx(STANDARD_ATMOSPHERE_PA + FRESH_WATER_DENSITY_KG_M3 * G * 2.0)
    assert s.temperature_k == pytest.approx(293.15)
    sea = dataclasses.replace(_noiseless(), water_density_kg_m3=1025.0, surface_pressure_pa=100000.0)
    assert SensorSuite(sea).pressure(state).pressure_pa == pytest.approx(100000.0 + 1025.0 * G * 2.0)
    # a port 10 cm behind the CG, pitched nose-up 30 deg, sits 5 cm deeper
    port = dataclasses.replace(_noiseless(), pressure_position_m=np.array([-0.1, 0.0, 0.0]))
    pitched = PlantState.from_eta([0.0, 0.0, 2.0, 0.0, math.radians(30), 0.0])
    expected = pressure_truth(2.05, FRESH_WATER_DENSITY_KG_M3, G, STANDARD_ATMOSPHERE_PA)
    assert SensorSuite(port).pressure(pitched).pressure_pa == pytest.approx(expected)


def test_magnetometer_rotates_the_ned_field() -> None:
    suite = SensorSuite(_noiseless())
    east = PlantState.from_eta([0, 0, 0, 0, 0, math.pi / 2])  # nose east: north is to port (-y)
    np.testing.assert_allclose(suite.mag(east).field_gauss, [0.0, -0.2, 0.45], atol=1e-12)
    level = PlantState.from_eta(np.zeros(6))
    np.testing.assert_allclose(suite.mag(level).field_gauss, [0.2, 0.0, 0.45], atol=1e-12)


def _many(suite: SensorSuite, kind: str, state: PlantState) -> np.ndarray:
    out: list[Any] = []
    for k in range(N_SAMPLES):
        s = dataclasses.replace(state, t_s=0.01 * k)
        if kind == "imu":
            m = suite.imu(s, np.zeros(6))
            out.append(np.concatenate([m.gyro_rad_s, m.accel_m_s2]))
        elif kind == "pressure":
            p = suite.pressure(s)
            out.append([p.pressure_pa, p.temperature_k])
        elif kind == "mag":
            out.append(suite.mag(s).field_gauss)
        else:
            v = suite.vision(s)
            out.append([*v.position_m, v.yaw_rad])
    return np.array(out)


def _check_stats(x: np.ndarray, mean: np.ndarray, sigma: np.ndarray) -> None:
    n = x.shape[0]
    np.testing.assert_array_less(np.abs(x.mean(axis=0) - mean), 5.0 * sigma / math.sqrt(n))
    # sample variance: relative standard error sqrt(2 / n) = 2.2 % at n = 4000; allow 10 % (4.5 sigma)
    np.testing.assert_allclose(x.var(axis=0, ddof=1), sigma**2, rtol=0.10)


def test_white_noise_means_and_variances_match_config() -> None:
    noise = dataclasses.replace(
        SensorNoise(), gyro_bias_walk_rad_s_sqrt_s=0.0, accel_bias_walk_m_s2_sqrt_s=0.0
    )
    suite = SensorSuite(SensorConfig(noise=noise), seed=5)
    state = PlantState.from_eta([1.0, 2.0, 3.0, 0.0, 0.0, 0.5])
    imu = _many(suite, "imu", state)
    _check_stats(
        imu,
        np.array([0.0, 0.0, 0.0, 0.0, 0.0, -G]),
        np.array([noise.gyro_rad_s] * 3 + [noise.accel_m_s2] * 3),
    )
    p = _many(suite, "pressure", state)
    _check_stats(
        p,
        np.array([STANDARD_ATMOSPHERE_PA + FRESH_WATER_DENSITY_KG_M3 * G * 3.0, 293.15]),
        np.array([noise.pressure_pa, noise.temperature_k]),
    )
    m = _many(suite, "mag", PlantState.from_eta(np.zeros(6)))
    _check_stats(m, np.array([0.2, 0.0, 0.45]), np.full(3, noise.mag_gauss))
    v = _many(suite, "vision", state)
    _check_stats(
        v, np.array([1.0, 2.0, 3.0, 0.5]), np.array([noise.vision_position_m] * 3 + [noise.vision_yaw_rad])
    )


def test_bias_random_walk_grows_with_time() -> None:
    rw_g, rw_a = 2e-3, 5e-3
    noise = dataclasses.replace(
        SensorNoise.noiseless(), gyro_bias_walk_rad_s_sqrt_s=rw_g, accel_bias_walk_m_s2_sqrt_s=rw_a
    )
    suite = SensorSuite(SensorConfig(noise=noise), seed=9)
    x = _many(suite, "imu", PlantState.from_eta(np.zeros(6)))
    steps = np.diff(x, axis=0)  # bias increments over dt = 0.01 s
    dt = 0.01
    _check_stats(steps, np.zeros(6), np.array([rw_g * math.sqrt(dt)] * 3 + [rw_a * math.sqrt(dt)] * 3))
    assert np.any(np.abs(x[-1] - x[0]) > 3.0 * rw_g * math.sqrt(dt))  # it wandered off


def test_same_seed_same_samples_independent_streams() -> None:
    state = PlantState.from_eta([0.0, 0.0, 1.0, 0.1, 0.2, 0.3])
    a, b = SensorSuite(seed=1), SensorSuite(seed=1)
    assert np.array_equal(a.imu(state, np.zeros(6)).accel_m_s2, b.imu(state, np.zeros(6)).accel_m_s2)
    # sampling the IMU again on `a` must not shift the pressure noise
    a.imu(state, np.zeros(6))
    assert a.pressure(state).pressure_pa == b.pressure(state).pressure_pa
    assert SensorSuite(seed=2).pressure(state).pressure_pa != SensorSuite(seed=1).pressure(state).pressure_pa


def test_bad_sensor_config_is_refused() -> None:
    with pytest.raises(OatError):
        SensorNoise(gyro_rad_s=-1.0)
    with pytest.raises(ValueError):
        SensorConfig(water_density_kg_m3=0.0)
    with pytest.raises(ValueError):
        SensorConfig(field_ned_gauss=np.array([0.2, 0.0]))


def test_imu_truth_equals_the_vector_formula_on_random_states() -> None:
    # imu_truth writes the cross products out on floats (speed); this is the formula with np.cross.
    from hil.dynamics import rotation_matrix

    rng = np.random.default_rng(7)
    for _ in range(500):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        nu, nu_dot, r = rng.normal(size=6), rng.normal(size=6), rng.normal(size=3)
        w = nu[3:]
        accel = nu_dot[:3] + np.cross(w, nu[:3]) + np.cross(nu_dot[3:], r) + np.cross(w, np.cross(w, r))
        accel -= rotation_matrix(q).T @ np.array([0.0, 0.0, G])
        gyro_got, accel_got = imu_truth(q, nu, nu_dot, G, r)
        np.testing.assert_allclose(gyro_got, w, rtol=0, atol=1e-12)
        np.testing.assert_allclose(accel_got, accel, rtol=0, atol=1e-12)


def test_imu_values_are_the_array_formula_bit_for_bit() -> None:
    """The float fast path (what the plant node publishes) against the sampler written on arrays."""
    config = SensorConfig(imu_position_m=np.array([0.1, -0.05, 0.02]))
    fast = SensorSuite(config, seed=3)
    ref_rng = np.random.default_rng(np.random.SeedSequence(3).spawn(4)[0])  # SensorSuite's IMU stream
    n = config.noise
    gyro_bias, accel_bias = np.zeros(3), np.zeros(3)
    rng = np.random.default_rng(11)
    for i in range(300):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        state = PlantState(t_s=0.01 * i, position_m=rng.normal(size=3), quaternion=q, nu=rng.normal(size=6))
        nu_dot = rng.normal(size=6)
        if i:
            sq = math.sqrt(0.01 * i - 0.01 * (i - 1))
            gyro_bias = gyro_bias + n.gyro_bias_walk_rad_s_sqrt_s * sq * ref_rng.standard_normal(3)
            accel_bias = accel_bias + n.accel_bias_walk_m_s2_sqrt_s * sq * ref_rng.standard_normal(3)
        nu_, nd = state.nu, nu_dot
        omega = nu_[3:]
        r = config.imu_position_m
        transport = np.cross(omega, nu_[:3]) + np.cross(nd[3:], r) + np.cross(omega, np.cross(omega, r))
        specific = nd[:3] + transport - rotation_matrix(q).T @ np.array([0.0, 0.0, config.gravity_m_s2])
        want_gyro = omega + gyro_bias + n.gyro_rad_s * ref_rng.standard_normal(3)
        want_accel = specific + accel_bias + n.accel_m_s2 * ref_rng.standard_normal(3)
        gyro, accel = fast.imu_values(state, nu_dot)
        assert gyro == tuple(want_gyro.tolist())  # the same draws, the same additions: exactly
        np.testing.assert_allclose(accel, want_accel, rtol=0.0, atol=1e-12)  # np.cross sums in its own order


def test_pressure_and_field_on_floats_are_the_matrix_formula() -> None:
    """The float paths of pressure() and mag_values() against R from hil.dynamics and numpy."""
    port = np.array([0.1, -0.2, 0.05])
    config = SensorConfig(pressure_position_m=port)
    fast = SensorSuite(config, seed=5)
    baro_rng, mag_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(5).spawn(4)[1:3])
    rng = np.random.default_rng(12)
    for i in range(300):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        state = PlantState(t_s=0.01 * i, position_m=rng.normal(size=3), quaternion=q, nu=np.zeros(6))
        r = rotation_matrix(q)
        depth = state.position_m[2] + (r @ port)[2]
        noise = baro_rng.standard_normal(2)
        want_p = pressure_truth(depth, config.water_density_kg_m3, config.gravity_m_s2,
                                config.surface_pressure_pa) + config.noise.pressure_pa * noise[0]  # fmt: skip
        got = fast.pressure(state)
        assert got.pressure_pa == pytest.approx(want_p, rel=0.0, abs=1e-9)
        assert got.temperature_k == config.water_temperature_k + config.noise.temperature_k * noise[1]
        want_b = r.T @ config.field_ned_gauss + config.noise.mag_gauss * mag_rng.standard_normal(3)
        np.testing.assert_allclose(fast.mag_values(state), want_b, rtol=0.0, atol=1e-14)


def test_restore_brings_back_the_same_draws() -> None:
    s = SensorSuite(SensorConfig(), seed=5)
    st = PlantState.from_eta(np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.3]))
    s.imu_values(st, np.zeros(6))
    snap = s.snapshot()
    later = dataclasses.replace(st, t_s=0.01)
    first = (s.imu_values(later, np.zeros(6)), s.pressure(later), s.mag_values(later), s.vision(later))
    s.restore(snap)
    again = (s.imu_values(later, np.zeros(6)), s.pressure(later), s.mag_values(later), s.vision(later))
    assert first[:3] == again[:3]
    assert np.array_equal(first[3].position_m, again[3].position_m) and first[3].yaw_rad == again[3].yaw_rad
    assert s.imu_values(later, np.zeros(6)) != first[0]  # and the streams go on from there
