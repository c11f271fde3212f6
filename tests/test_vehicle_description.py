"""The vehicle description: loading, validation, the wrench, the actuator maps."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from protocol.errors import VehicleDescriptionError
from protocol.vehicle import default_vehicle_path, load_vehicle, parse_vehicle, wrench_matrix


def _data() -> dict:
    return tomllib.loads(default_vehicle_path().read_text())


def test_shipped_description_loads_with_paper_facts(vehicle):
    assert vehicle.mass_kg == 19.2
    assert vehicle.buoyancy_n == 192.0
    assert vehicle.force_max_n == 5.0
    assert vehicle.angle_max_rad == pytest.approx(np.pi / 2)
    assert [t.tilt_plane for t in vehicle.thrusters] == ["xz", "xz", "yz", "yz"]
    assert not vehicle.added_mass.flags.writeable


@pytest.mark.parametrize(
    ("mutate", "key", "reason"),
    [
        (lambda d: d["rigid_body"].pop("mass_kg"), "rigid_body.mass_kg", "missing"),
        (lambda d: d["rigid_body"].update(mass_kg=-1.0), "rigid_body.mass_kg", "> 0"),
        (lambda d: d["rigid_body"].update(mass_kg="heavy"), "rigid_body.mass_kg", "number"),
        (lambda d: d["hydrodynamics"].update(added_mass=[1, 2, 3]), "hydrodynamics.added_mass", "6 values"),
        (
            lambda d: d["hydrodynamics"].update(linear_damping=[-1, 0, 0, 0, 0, 0]),
            "hydrodynamics.linear_damping[0]",
            ">= 0",
        ),
        (lambda d: d["thrusters"][2].update(tilt_plane="xy"), "thrusters[2].tilt_plane", "one of"),
        (lambda d: d["thrusters"][1].update(esc_channel=0), "thrusters[1].esc_channel", "already used"),
        (lambda d: d["thrusters"].pop(), "thrusters", "exactly 4"),
        (
            lambda d: d["esc"].update(thrust_n=list(reversed(d["esc"]["thrust_n"]))),
            "esc.thrust_n",
            "monotone",
        ),
        (lambda d: d["esc"].update(pwm_neutral_us=1900), "esc.pwm_neutral_us", "strictly between"),
        (lambda d: d["servo"].update(trim_us=[0, 0]), "servo.trim_us", "4 integers"),
        (lambda d: d["limits"].update(angle_max_rad=3.0), "limits.angle_max_rad", "pi/2"),
        (lambda d: d["can"].update(imu_node_id=10), "can.board_node_id", "distinct"),
    ],
)
def test_bad_description_is_refused_with_key_and_reason(mutate, key, reason):
    data = _data()
    mutate(data)
    with pytest.raises(VehicleDescriptionError) as info:
        parse_vehicle(data, "bad.toml")
    assert info.value.key == key
    assert reason in str(info.value)
    assert "bad.toml" in str(info.value)


def test_unreadable_and_malformed_files_are_refused(tmp_path):
    with pytest.raises(VehicleDescriptionError, match="cannot read"):
        load_vehicle(tmp_path / "absent.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(VehicleDescriptionError, match="<toml>"):
        load_vehicle(bad)


def test_wrench_is_linear_in_the_in_plane_components(vehicle):
    rng = np.random.default_rng(3)
    B = wrench_matrix(vehicle.positions_m, vehicle.tilt_planes)
    for _ in range(50):
        f = rng.uniform(-5, 5, 4)
        th = rng.uniform(-np.pi / 2, np.pi / 2, 4)
        comps = np.ravel(np.column_stack([f * np.sin(th), f * np.cos(th)]))
        np.testing.assert_allclose(vehicle.wrench(f, th), B @ comps, atol=1e-12)


def test_wrench_decoupling_of_the_design(vehicle):
    # Fx only from the side pair, Fy only from the front/rear pair (DESIGN section 3).
    side = vehicle.wrench(np.array([2.0, 2.0, 0.0, 0.0]), np.full(4, np.pi / 2))
    np.testing.assert_allclose(side, [4.0, 0, 0, 0, 0, 0], atol=1e-12)
    fore = vehicle.wrench(np.array([0.0, 0.0, 3.0, 3.0]), np.full(4, np.pi / 2))
    np.testing.assert_allclose(fore, [0, 6.0, 0, 0, 0, 0], atol=1e-12)
    # Differential vertical thrust of the side pair is pure roll: K = d/2 (f2 - f1).
    roll = vehicle.wrench(np.array([-1.0, 1.0, 0.0, 0.0]), np.zeros(4))
    np.testing.assert_allclose(roll, [0, 0, 0, 0.57, 0, 0], atol=1e-12)


def test_esc_curve_inverse_round_trips_outside_the_dead_band(vehicle):
    esc = vehicle.esc
    for f in np.linspace(-5.0, 5.0, 41):
        pwm = esc.pwm_from_thrust(float(f))
        assert esc.pwm_min_us <= pwm <= esc.pwm_max_us
        assert esc.thrust_from_pwm(pwm) == pytest.approx(f, abs=1e-9)
    assert esc.pwm_from_thrust(0.0) == esc.pwm_neutral_us
    assert esc.pwm_from_thrust(float("nan")) == esc.pwm_neutral_us
    lo, hi = esc.dead_band_us
    assert esc.pwm_from_thrust(1e-4) > hi and esc.pwm_from_thrust(-1e-4) < lo


def test_servo_map_round_trips_and_clamps(vehicle):
    servo = vehicle.servo
    for a in np.linspace(-np.pi / 2, np.pi / 2, 19):
        pwm = servo.pwm_from_angle(0, float(a))
        assert servo.angle_from_pwm(0, pwm) == pytest.approx(a, abs=1e-12)
    assert servo.pwm_from_angle(0, 10.0) == servo.pwm_max_us
    assert servo.pwm_from_angle(0, -10.0) == servo.pwm_min_us
    assert servo.pwm_from_angle(0, 0.0) == pytest.approx(1500.0)
