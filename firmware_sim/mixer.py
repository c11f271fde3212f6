"""The mixer: per-thruster (force N, angle rad) setpoints to ESC and servo pulse widths.

Pure functions. The curves are the vehicle description's (``EscCurve.pwm_from_thrust``,
the inverse of the ESC table with its dead band skipped; ``ServoMap.pwm_from_angle``),
never re-derived here; the board's parameters only add trim, reversal and limits.
Pulses are whole microseconds, as a timer peripheral outputs them, and always inside
the configured limits whatever the input (NaN force gives neutral, NaN angle holds).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from firmware_sim.params import ParamTable, servo_param_prefix
from protocol.vehicle import ServoMap, VehicleDescription

__all__ = [
    "ActuatorOutputs",
    "MixResult",
    "OutputLimits",
    "mix",
    "neutral_outputs",
    "outputs_from_channels",
    "trim_outputs",
]


@dataclass(frozen=True)
class OutputLimits:
    """Limits, trims and reversal of the outputs, per thruster (in thruster order)."""

    esc_min_us: int
    esc_max_us: int
    esc_neutral_us: int
    servo_min_us: tuple[int, ...]
    servo_max_us: tuple[int, ...]
    servo_trim_us: tuple[int, ...]
    servo_reversed: tuple[bool, ...]

    @classmethod
    def from_params(cls, vehicle: VehicleDescription, params: ParamTable) -> OutputLimits:
        """Read MOT_PWM_MIN/MAX and SERVOn_MIN/MAX/TRIM/REVERSED from the table."""
        prefixes = [servo_param_prefix(t.servo_channel) for t in vehicle.thrusters]
        return cls(
            esc_min_us=params.get_int("MOT_PWM_MIN"),
            esc_max_us=params.get_int("MOT_PWM_MAX"),
            esc_neutral_us=vehicle.esc.pwm_neutral_us,
            servo_min_us=tuple(params.get_int(p + "MIN") for p in prefixes),
            servo_max_us=tuple(params.get_int(p + "MAX") for p in prefixes),
            servo_trim_us=tuple(params.get_int(p + "TRIM") for p in prefixes),
            servo_reversed=tuple(bool(params.get_int(p + "REVERSED")) for p in prefixes),
        )

    def servo_map(self, vehicle: VehicleDescription) -> ServoMap:
        """The vehicle's servo map with this board's trim (as an offset from mid) and reversal."""
        base = vehicle.servo
        mid_us = 0.5 * (base.pwm_min_us + base.pwm_max_us)
        return dataclasses.replace(
            base,
            trim_us=tuple(round(t - mid_us) for t in self.servo_trim_us),
            reversed=self.servo_reversed,
        )

    def esc_in_limits(self, pwm_us: int) -> bool:
        """Whether an ESC pulse respects MOT_PWM_MIN/MAX."""
        return self.esc_min_us <= pwm_us <= self.esc_max_us

    def servo_in_limits(self, index: int, pwm_us: int) -> bool:
        """Whether servo ``index``'s pulse respects its SERVOn_MIN/MAX."""
        return self.servo_min_us[index] <= pwm_us <= self.servo_max_us[index]


@dataclass(frozen=True)
class ActuatorOutputs:
    """Pulse widths in us, per thruster: ESCs and servos."""

    esc_pwm_us: tuple[int, ...]
    servo_pwm_us: tuple[int, ...]

    def by_channel(self, vehicle: VehicleDescription) -> dict[int, int]:
        """The pulses keyed by output channel (the vehicle description's channel map)."""
        out: dict[int, int] = {}
        for t, esc, servo in zip(vehicle.thrusters, self.esc_pwm_us, self.servo_pwm_us, strict=True):
            out[t.esc_channel] = esc
            out[t.servo_channel] = servo
        return out

    def within(self, limits: OutputLimits) -> bool:
        """Whether every pulse is inside ``limits``."""
        return all(limits.esc_in_limits(p) for p in self.esc_pwm_us) and all(
            limits.servo_in_limits(i, p) for i, p in enumerate(self.servo_pwm_us)
        )


@dataclass(frozen=True)
class MixResult:
    """The outputs and how many inputs had to be clamped or replaced to produce them."""

    outputs: ActuatorOutputs
    clamped: int


def _clamp_int(value: float, lo: int, hi: int) -> int:
    return min(max(round(value), lo), hi)


def _clip(value: float, bound: float) -> tuple[float, bool]:
    if value > bound:
        return bound, True
    if value < -bound:
        return -bound, True
    return value, False


def trim_outputs(vehicle: VehicleDescription, limits: OutputLimits) -> tuple[int, ...]:
    """Servo pulses at zero tilt (the power-on position)."""
    smap = limits.servo_map(vehicle)
    return tuple(
        _clamp_int(smap.pwm_from_angle(i, 0.0), limits.servo_min_us[i], limits.servo_max_us[i])
        for i in range(len(vehicle.thrusters))
    )


def neutral_outputs(
    vehicle: VehicleDescription, limits: OutputLimits, held: ActuatorOutputs | None = None
) -> ActuatorOutputs:
    """Neutral ESCs; servos held where they were (at trim when nothing was output yet)."""
    n = len(vehicle.thrusters)
    esc = _clamp_int(limits.esc_neutral_us, limits.esc_min_us, limits.esc_max_us)
    if held is None:
        servo = trim_outputs(vehicle, limits)
    else:
        servo = tuple(
            _clamp_int(p, limits.servo_min_us[i], limits.servo_max_us[i])
            for i, p in enumerate(held.servo_pwm_us)
        )
    return ActuatorOutputs(esc_pwm_us=(esc,) * n, servo_pwm_us=servo)


def mix(
    vehicle: VehicleDescription,
    limits: OutputLimits,
    force_n: Sequence[float],
    angle_rad: Sequence[float],
    held: ActuatorOutputs | None = None,
    servo_map: ServoMap | None = None,
) -> MixResult:
    """Pulses for per-thruster forces and tilt angles, within ``limits``.

    Forces are clipped to the vehicle's +-force_max_n and angles to +-angle_max_rad
    before the curves; a non-finite force gives neutral, a non-finite angle holds the
    servo (``held``, or trim). ``servo_map`` may be passed pre-built (it is
    ``limits.servo_map(vehicle)``) to save the rebuild in the 100 Hz loop.
    """
    n = len(vehicle.thrusters)
    if len(force_n) != n or len(angle_rad) != n:
        raise ValueError(f"expected {n} forces and {n} angles, got {len(force_n)} and {len(angle_rad)}")
    smap = servo_map if servo_map is not None else limits.servo_map(vehicle)
    fallback = neutral_outputs(vehicle, limits, held)
    clamped = 0
    esc: list[int] = []
    servo: list[int] = []
    for i in range(n):
        f = float(force_n[i])
        if math.isfinite(f):
            f, hit = _clip(f, vehicle.force_max_n)
            clamped += hit
            pwm = vehicle.esc.pwm_from_thrust(f)
            out = _clamp_int(pwm, limits.esc_min_us, limits.esc_max_us)
            clamped += out != round(pwm)
            esc.append(out)
        else:
            clamped += 1
            esc.append(fallback.esc_pwm_us[i])
        a = float(angle_rad[i])
        if math.isfinite(a):
            a, hit = _clip(a, vehicle.angle_max_rad)
            clamped += hit
            pwm = smap.pwm_from_angle(i, a)
            out = _clamp_int(pwm, limits.servo_min_us[i], limits.servo_max_us[i])
            clamped += out != round(pwm)
            servo.append(out)
        else:
            clamped += 1
            servo.append(fallback.servo_pwm_us[i])
    return MixResult(ActuatorOutputs(tuple(esc), tuple(servo)), clamped)


def outputs_from_channels(vehicle: VehicleDescription, channels: Mapping[int, float]) -> ActuatorOutputs:
    """Inverse of :meth:`ActuatorOutputs.by_channel` (for tests and telemetry readers)."""
    return ActuatorOutputs(
        esc_pwm_us=tuple(round(channels[t.esc_channel]) for t in vehicle.thrusters),
        servo_pwm_us=tuple(round(channels[t.servo_channel]) for t in vehicle.thrusters),
    )
