"""The mixer against the vehicle description's curves, and its limits under any input."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.mixer import ActuatorOutputs, OutputLimits, mix, neutral_outputs
from firmware_sim.params import ParamTable, default_param_specs
from protocol.vehicle import VehicleDescription


def _limits(vehicle: VehicleDescription, **changes: float) -> OutputLimits:
    table = ParamTable(default_param_specs(vehicle))
    for k, v in changes.items():
        table.set(k, v)
    return OutputLimits.from_params(vehicle, table)


def test_force_gives_the_pwm_of_the_inverse_curve(vehicle: VehicleDescription) -> None:
    limits = _limits(vehicle)
    forces = [2.0, -1.5, 0.01, -0.01]
    out = mix(vehicle, limits, forces, [0.0] * 4).outputs
    for f, pwm in zip(forces, out.esc_pwm_us, strict=True):
        assert pwm == round(vehicle.esc.pwm_from_thrust(f))
        # and the plant's forward curve maps it back to the force asked for, within 1/2 us of slope
        assert abs(float(vehicle.esc.thrust_from_pwm(pwm)) - f) < 0.05
    lo, hi = vehicle.esc.dead_band_us
    assert out.esc_pwm_us[2] >= hi and out.esc_pwm_us[3] <= lo  # the dead band is jumped, not crawled


def test_angle_gives_the_servo_map_pwm_with_trim_and_reversal(vehicle: VehicleDescription) -> None:
    angles = [0.5, -0.5, 1.0, 0.0]
    plain = mix(vehicle, _limits(vehicle), [0.0] * 4, angles).outputs
    for i, (a, pwm) in enumerate(zip(angles, plain.servo_pwm_us, strict=True)):
        assert pwm == round(vehicle.servo.pwm_from_angle(i, a))
    ch = vehicle.thrusters[0].servo_channel + 1
    tweaked = mix(vehicle, _limits(vehicle, **{f"SERVO{ch}_TRIM": 1520, f"SERVO{ch}_REVERSED": 1}),
                  [0.0] * 4, angles).outputs
    mid = 0.5 * (vehicle.servo.pwm_min_us + vehicle.servo.pwm_max_us)
    assert tweaked.servo_pwm_us[0] == round(1520 - (plain.servo_pwm_us[0] - mid))
    assert tweaked.servo_pwm_us[1:] == plain.servo_pwm_us[1:]


def test_limits_and_saturation(vehicle: VehicleDescription) -> None:
    ch = vehicle.thrusters[2].servo_channel + 1
    limits = _limits(vehicle, MOT_PWM_MAX=1700, **{f"SERVO{ch}_MAX": 2000})
    res = mix(vehicle, limits, [100.0, -100.0, 0.0, 0.0], [0.0, 0.0, 1.5, 0.0])
    assert res.outputs.esc_pwm_us[0] == 1700
    assert res.outputs.esc_pwm_us[1] == round(vehicle.esc.pwm_from_thrust(-vehicle.force_max_n))
    assert res.outputs.servo_pwm_us[2] == 2000
    assert res.clamped >= 3


def test_neutral_holds_servos(vehicle: VehicleDescription) -> None:
    limits = _limits(vehicle)
    held = ActuatorOutputs((1600,) * 4, (900, 1000, 2000, 2100))
    n = neutral_outputs(vehicle, limits, held)
    assert n.esc_pwm_us == (vehicle.esc.pwm_neutral_us,) * 4
    assert n.servo_pwm_us == held.servo_pwm_us
    assert neutral_outputs(vehicle, limits).servo_pwm_us == (1500,) * 4


_any_float = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-10.0, 10.0),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e38, -1e38, 0.0, -0.0]),
)


@settings(max_examples=200, deadline=None)
@given(
    forces=st.lists(_any_float, min_size=4, max_size=4),
    angles=st.lists(_any_float, min_size=4, max_size=4),
    mot_min=st.integers(1000, 1499),
    mot_max=st.integers(1501, 2000),
)
def test_outputs_always_within_limits(
    vehicle: VehicleDescription, forces: list[float], angles: list[float], mot_min: int, mot_max: int
) -> None:
    limits = _limits(vehicle, MOT_PWM_MIN=mot_min, MOT_PWM_MAX=mot_max)
    res = mix(vehicle, limits, forces, angles)
    assert res.outputs.within(limits)
    for f, pwm in zip(forces, res.outputs.esc_pwm_us, strict=True):
        if not math.isfinite(f) or f == 0.0:
            assert pwm == vehicle.esc.pwm_neutral_us
