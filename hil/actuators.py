"""Actuator models: ESC + thruster (curve, first-order lag) and tilt servo (slew, dead band).

The static maps are the vehicle description's (``vehicle.esc.thrust_from_pwm``,
``vehicle.servo.angle_from_pwm``), never re-implemented here. The dynamic parts are
scalar pure functions compiled with numba so that the plant kernel in
:mod:`hil.dynamics` calls exactly this code (one piece of code per fact) and Python
callers can too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from protocol.vehicle import EscCurve, ServoMap

__all__ = [
    "PwmCheck",
    "check_pwm",
    "esc_lag_step",
    "esc_thrust_target",
    "servo_angle_target",
    "servo_step",
]

FloatArray = NDArray[np.float64]


@numba.njit(cache=True)
def esc_lag_step(thrust_n: float, target_n: float, dt_s: float, time_constant_s: float) -> float:
    """Thrust after ``dt_s`` of the first-order motor lag towards ``target_n`` (exact for a held target)."""
    return target_n + (thrust_n - target_n) * math.exp(-dt_s / time_constant_s)


@numba.njit(cache=True)
def servo_step(
    angle_rad: float, target_rad: float, dt_s: float, slew_rate_rad_s: float, dead_band_rad: float
) -> float:
    """Servo angle after ``dt_s``: no motion while the error is inside the dead band, else slew-limited.

    A servo outside its dead band drives towards the commanded angle at most at
    ``slew_rate_rad_s`` and stops once inside the dead band (so it may rest up to a
    dead band short of the command); a command change smaller than the dead band
    does not move it.
    """
    err = target_rad - angle_rad
    if abs(err) <= dead_band_rad:
        return angle_rad
    step = slew_rate_rad_s * dt_s
    if abs(err) <= step:
        return target_rad
    return angle_rad + step if err > 0.0 else angle_rad - step


@dataclass(frozen=True)
class PwmCheck:
    """Pulse widths made safe to apply, with what had to be changed."""

    pwm_us: FloatArray
    n_clamped: int
    n_nan: int


def check_pwm(pwm_us: ArrayLike, lo_us: float, hi_us: float, fallback_us: ArrayLike) -> PwmCheck:
    """Clamp pulse widths to [lo_us, hi_us]; non-finite entries take ``fallback_us`` (counted apart)."""
    if isinstance(pwm_us, tuple | list) and len(pwm_us) <= 8:
        return _check_pwm_small(pwm_us, lo_us, hi_us, fallback_us)
    pwm = np.array(pwm_us, dtype=np.float64, copy=True).reshape(-1)
    bad = ~np.isfinite(pwm)
    n_nan = int(bad.sum())
    if n_nan:
        pwm[bad] = np.broadcast_to(np.asarray(fallback_us, dtype=np.float64), pwm.shape)[bad]
    out = np.clip(pwm, lo_us, hi_us)
    n_clamped = int(np.count_nonzero(out != pwm))
    return PwmCheck(out, n_clamped, n_nan)


def _check_pwm_small(
    pwm_us: tuple[float, ...] | list[float], lo_us: float, hi_us: float, fallback_us: ArrayLike
) -> PwmCheck:
    # Same rule as the numpy path, in plain Python: for one vehicle's four pulses this is
    # several times faster than numpy's per-call overhead, and the plant runs it at up to 1 kHz.
    out = []
    n_nan = n_clamped = 0
    for i, raw in enumerate(pwm_us):
        v = float(raw)
        if not math.isfinite(v):
            n_nan += 1
            v = float(np.broadcast_to(np.asarray(fallback_us, dtype=np.float64), (len(pwm_us),))[i])
        c = min(max(v, lo_us), hi_us)
        n_clamped += c != v
        out.append(c)
    return PwmCheck(np.array(out), int(n_clamped), n_nan)


def esc_thrust_target(esc: EscCurve, pwm_us: FloatArray) -> FloatArray:
    """Static thrust each ESC pulse asks for (the description's curve table)."""
    return np.asarray(esc.thrust_from_pwm(pwm_us), dtype=np.float64)


def servo_angle_target(servo: ServoMap, pwm_us: FloatArray) -> FloatArray:
    """The angle each servo pulse commands (the description's map, per thruster index)."""
    return np.array([servo.angle_from_pwm(i, float(v)) for i, v in enumerate(pwm_us)])
