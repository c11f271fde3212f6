"""Actuator models: ESC curve and lag, servo slew and dead band, PWM sanitising, as the plant applies them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil.actuators import check_pwm, esc_lag_step, servo_step
from hil.dynamics import reference_rhs
from hil.plant import Plant, PlantConfig, PlantState
from protocol.vehicle import VehicleDescription, thruster_wrench


def _neutral_servo(v: VehicleDescription) -> list[float]:
    return [v.servo.pwm_from_angle(i, 0.0) for i in range(4)]


def test_esc_lag_is_first_order(vehicle: VehicleDescription) -> None:
    tau_s = vehicle.esc.time_constant_s
    plant = Plant(vehicle, PlantConfig())
    pwm = vehicle.esc.pwm_from_thrust(4.0)
    n = round(tau_s / plant.config.dt_s)
    s = plant.step([pwm] * 4, _neutral_servo(vehicle), n)
    np.testing.assert_allclose(s.thrust_n, 4.0 * (1.0 - math.exp(-1.0)), rtol=1e-9)
    s = plant.step([pwm] * 4, _neutral_servo(vehicle), 20 * n)
    np.testing.assert_allclose(s.thrust_n, vehicle.esc.thrust_from_pwm(pwm), rtol=1e-8)


def test_steady_thrust_follows_the_curve_table(vehicle: VehicleDescription) -> None:
    pwm = np.array([1150.0, 1480.0, 1620.0, 1900.0])  # reverse, dead band, forward, max
    plant = Plant(vehicle, PlantConfig(damping=True))
    s = plant.step(pwm, _neutral_servo(vehicle), 2000)
    np.testing.assert_allclose(s.thrust_n, vehicle.esc.thrust_from_pwm(pwm), rtol=1e-9, atol=1e-12)
    assert s.thrust_n[1] == 0.0 and s.thrust_n[0] < 0.0 < s.thrust_n[2] < s.thrust_n[3]


def test_servo_slew_rate_limits_the_angle_reached(vehicle: VehicleDescription) -> None:
    plant = Plant(vehicle, PlantConfig())
    cmd = [vehicle.servo.pwm_from_angle(i, math.pi / 3) for i in range(4)]
    s = plant.step([1500] * 4, cmd, 50)  # 50 ms, slew limited to ~0.349 rad
    np.testing.assert_allclose(s.angle_rad, 50 * 1e-3 * vehicle.servo.slew_rate_rad_s, rtol=1e-12)
    # 60 deg takes 0.15 s at the datasheet slew; settles within the dead band of the command
    s = plant.step([1500] * 4, cmd, 110)
    assert np.all(np.abs(s.angle_rad - math.pi / 3) <= vehicle.servo.dead_band_rad)


def test_servo_dead_band_ignores_small_command_changes(vehicle: VehicleDescription) -> None:
    plant = Plant(vehicle, PlantConfig())
    small = vehicle.servo.pwm_from_angle(0, 0.0) + 0.5 * vehicle.servo.dead_band_us
    s = plant.step([1500] * 4, [small] * 4, 100)
    np.testing.assert_array_equal(s.angle_rad, 0.0)
    big = vehicle.servo.pwm_from_angle(0, 0.0) + 3.0 * vehicle.servo.dead_band_us
    s = plant.step([1500] * 4, [big] * 4, 100)
    assert np.all(s.angle_rad > 0.0)


def test_plant_pushes_with_the_angle_reached_not_commanded(vehicle: VehicleDescription) -> None:
    """nu' from the plant equals the model's at the reached (not the commanded) angles and thrusts."""
    plant = Plant(vehicle, PlantConfig())
    esc = [vehicle.esc.pwm_from_thrust(5.0)] * 4
    servo = [vehicle.servo.pwm_from_angle(i, math.pi / 2) for i in range(4)]
    s = plant.step(esc, servo, 30)
    assert np.all(s.angle_rad < 0.5) and np.all(s.thrust_n < 3.0)
    x = np.concatenate([s.position_m, s.quaternion, s.nu])
    tau = thruster_wrench(plant.model.positions_m, plant.model.tilt_planes, s.thrust_n, s.angle_rad)
    expected = reference_rhs(plant.model, x, tau, np.zeros(3), np.zeros(3))[7:]
    np.testing.assert_allclose(plant.body_acceleration(), expected, atol=1e-12)
    commanded = vehicle.wrench(np.full(4, 5.0), np.full(4, math.pi / 2))
    assert not np.allclose(tau, commanded, atol=0.1)


def test_out_of_range_and_nan_pwm_are_clamped_and_counted(vehicle: VehicleDescription) -> None:
    plant = Plant(vehicle, PlantConfig())
    hold = [vehicle.servo.pwm_from_angle(i, 0.3) for i in range(4)]
    s = plant.step([1500] * 4, hold, 200)
    held = s.angle_rad.copy()
    s = plant.step([3000, 0, float("nan"), 1500], [float("nan"), 9999, -5, float("inf")], 1000)
    assert plant.pwm_nan == 3  # nan ESC, nan servo, inf servo
    assert plant.pwm_clamped == 4  # 3000, 0, 9999, -5
    top, bottom = vehicle.esc.thrust_from_pwm(1900), vehicle.esc.thrust_from_pwm(1100)
    np.testing.assert_allclose(s.thrust_n, [top, bottom, 0.0, 0.0], rtol=1e-7, atol=1e-12)
    assert s.angle_rad[0] == held[0] and s.angle_rad[3] == held[3]  # NaN/inf: hold
    assert s.angle_rad[1] == pytest.approx(
        vehicle.servo.angle_from_pwm(1, 2500), abs=vehicle.servo.dead_band_rad
    )
    assert s.angle_rad[2] == pytest.approx(
        vehicle.servo.angle_from_pwm(2, 500), abs=vehicle.servo.dead_band_rad
    )


def test_zero_steps_keeps_the_state(vehicle: VehicleDescription) -> None:
    init = PlantState.from_eta([1, 2, 3, 0.1, 0.2, 0.3], nu=[0.1, 0, 0, 0, 0, 0.2], t_s=4.0)
    plant = Plant(vehicle, PlantConfig(), init)
    s = plant.step([1700] * 4, [2000] * 4, 0)
    assert s.t_s == 4.0
    np.testing.assert_array_equal(s.nu, init.nu)
    s = plant.step([1500] * 4, [1500] * 4, 250)
    assert s.t_s == pytest.approx(4.25)


def test_check_pwm_counts() -> None:
    c = check_pwm([1000, 1500, float("nan"), 2000], 1100, 1900, 1500)
    np.testing.assert_array_equal(c.pwm_us, [1100, 1500, 1500, 1900])
    assert (c.n_clamped, c.n_nan) == (2, 1)


@given(
    angle=st.floats(-1.6, 1.6),
    target=st.floats(-1.6, 1.6),
    dt=st.floats(1e-4, 0.05),
)
def test_servo_step_never_overshoots_nor_exceeds_slew(angle: float, target: float, dt: float) -> None:
    slew, dead = 6.981, 0.00628
    out = servo_step(angle, target, dt, slew, dead)
    assert abs(out - angle) <= slew * dt + 1e-12
    assert abs(target - out) <= abs(target - angle) + 1e-12
    if abs(target - angle) <= dead:
        assert out == angle


@given(f=st.floats(-6, 6), target=st.floats(-6, 6), dt=st.floats(1e-4, 0.2))
def test_esc_lag_moves_monotonically_towards_target(f: float, target: float, dt: float) -> None:
    out = esc_lag_step(f, target, dt, 0.05)
    assert min(f, target) - 1e-12 <= out <= max(f, target) + 1e-12
    assert abs(target - out) <= abs(target - f) * math.exp(-dt / 0.05) + 1e-12


@given(
    st.lists(
        st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-5000, 5000)),
        min_size=1,
        max_size=8,
    )
)
def test_check_pwm_small_and_numpy_paths_agree(values: list[float]) -> None:
    fallback = 1500.0
    small = check_pwm(values, 1100, 1900, fallback)
    big = check_pwm(np.array(values, dtype=np.float64), 1100, 1900, fallback)
    np.testing.assert_array_equal(small.pwm_us, big.pwm_us)
    assert (small.n_clamped, small.n_nan) == (big.n_clamped, big.n_nan)
    assert np.all((small.pwm_us >= 1100) & (small.pwm_us <= 1900))


def test_body_acceleration_is_valid_before_the_first_step(vehicle: VehicleDescription) -> None:
    init = PlantState(0.0, np.zeros(3), [1.0, 0.0, 0.0, 0.0], np.zeros(6), thrust_n=[2.0, 2.0, 0.0, 0.0])
    plant = Plant(vehicle, PlantConfig(), init)
    nu_dot = plant.body_acceleration()
    assert nu_dot[2] > 0.0  # thrust along +z (angle 0) pushes down
    np.testing.assert_allclose(nu_dot[2], 4.0 / (vehicle.mass_kg + vehicle.added_mass[2]), rtol=1e-12)
