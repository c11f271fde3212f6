"""The plant: one OAT-AUV stepped at a fixed rate under ESC and servo PWM commands.

A small stepping object around the pure physics of :mod:`hil.dynamics`,
:mod:`hil.actuators` and :mod:`hil.disturbances`::

    plant = Plant(load_vehicle(), PlantConfig(dt_s=0.001))
    state = plant.step(esc_pwm_us=[1600] * 4, servo_pwm_us=[1500] * 4, n_steps=50)
    state.eta, state.nu, state.t_s
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.actuators import check_pwm, esc_thrust_target, servo_angle_target
from hil.disturbances import CurrentConfig, Disturbance, WaveConfig, realize
from hil.dynamics import (
    B_ANGLE,
    B_NU_DOT,
    B_THRUST,
    B_X,
    PlantConfigError,
    PlantError,
    PlantModel,
    advance,
    euler_from_quaternion,
    new_buffer,
    pack_params,
    plant_model,
    quaternion_from_euler,
)
from protocol.vehicle import VehicleDescription

__all__ = [
    "CurrentConfig",
    "Plant",
    "PlantConfig",
    "PlantConfigError",
    "PlantError",
    "PlantState",
    "WaveConfig",
]

FloatArray = NDArray[np.float64]


def _frozen(values: ArrayLike, n: int, name: str) -> FloatArray:
    arr = np.array(values, dtype=np.float64, copy=True)
    if arr.shape != (n,):
        raise PlantConfigError(f"{name}: expected shape ({n},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise PlantConfigError(f"{name}: values must be finite")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class PlantState:
    """The plant's truth at ``t_s``: pose, body velocity and what the actuators produce."""

    t_s: float
    position_m: FloatArray
    quaternion: FloatArray
    nu: FloatArray
    thrust_n: FloatArray = field(default_factory=lambda: np.zeros(4))
    angle_rad: FloatArray = field(default_factory=lambda: np.zeros(4))

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_m", _frozen(self.position_m, 3, "position_m"))
        q = _frozen(self.quaternion, 4, "quaternion")
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > 1e-6:
            raise PlantConfigError(f"quaternion must be unit, |q| = {norm}")
        object.__setattr__(self, "quaternion", q)
        object.__setattr__(self, "nu", _frozen(self.nu, 6, "nu"))
        object.__setattr__(self, "thrust_n", _frozen(self.thrust_n, 4, "thrust_n"))
        object.__setattr__(self, "angle_rad", _frozen(self.angle_rad, 4, "angle_rad"))

    @property
    def euler_rad(self) -> FloatArray:
        """Roll, pitch, yaw (ZYX convention, rad)."""
        return euler_from_quaternion(self.quaternion)

    @property
    def eta(self) -> FloatArray:
        """Pose [x, y, z, roll, pitch, yaw] in NED (m, rad)."""
        return np.concatenate([self.position_m, self.euler_rad])

    @classmethod
    def from_eta(cls, eta: ArrayLike, nu: ArrayLike | None = None, t_s: float = 0.0) -> PlantState:
        """A state at rest (or at ``nu``) from a pose [x, y, z, roll, pitch, yaw]."""
        e = np.asarray(eta, dtype=np.float64)
        if e.shape != (6,):
            raise PlantConfigError(f"eta: expected shape (6,), got {e.shape}")
        return cls(
            t_s=float(t_s),
            position_m=e[:3],
            quaternion=quaternion_from_euler(e[3:]),
            nu=np.zeros(6) if nu is None else np.asarray(nu, dtype=np.float64),
        )


@dataclass(frozen=True)
class PlantConfig:
    """How the plant runs: step, which physics is on, disturbances and their seed."""

    dt_s: float = 0.001
    neutral_buoyancy: bool = True
    damping: bool = True
    restoring: bool = True
    current: CurrentConfig = field(default_factory=CurrentConfig)
    waves: WaveConfig = field(default_factory=WaveConfig)
    seed: int | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt_s) and 0.0 < self.dt_s <= 0.1):
            raise PlantConfigError(f"dt_s must be in (0, 0.1] s, got {self.dt_s}")
        s = self.seed  # numpy's SeedSequence takes integers >= 0 only; refused here, not mid-start
        if s is not None and (isinstance(s, bool) or not isinstance(s, numbers.Integral) or s < 0):
            raise PlantConfigError(f"seed must be an integer >= 0 (or None), got {s!r}")


def kernel_inputs(model: PlantModel, disturbance: Disturbance, dt_s: float) -> FloatArray:
    """The packed kernel parameters of a model with a realised disturbance."""
    return pack_params(
        model,
        dt_s,
        current_mean_ned_m_s=disturbance.current_mean_ned_m_s,
        current_amplitude_ned_m_s=disturbance.current_amplitude_ned_m_s,
        current_omega_rad_s=disturbance.current_omega_rad_s,
        wave_amplitude=disturbance.wave_amplitude,
        wave_omega_rad_s=disturbance.wave_omega_rad_s,
    )


class Plant:
    """One vehicle: holds the state, applies PWM commands, integrates at ``config.dt_s``.

    Out-of-range PWM is clamped and counted (``pwm_clamped``); a NaN ESC pulse means
    neutral, a NaN servo pulse holds the last valid servo command (``pwm_nan``).
    """

    def __init__(
        self,
        vehicle: VehicleDescription,
        config: PlantConfig = PlantConfig(),  # frozen, so safe as a default
        initial: PlantState | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.config = config
        self.model = plant_model(
            vehicle,
            neutral_buoyancy=config.neutral_buoyancy,
            damping=config.damping,
            restoring=config.restoring,
        )
        self.disturbance = realize(config.current, config.waves, config.seed)
        self._p = kernel_inputs(self.model, self.disturbance, config.dt_s)
        self._phases = self.disturbance.phases_rad.reshape(1, -1).copy()
        init = initial if initial is not None else PlantState.from_eta(np.zeros(6))
        self._buf = new_buffer(1)
        self._buf[0, B_X : B_X + 3] = init.position_m
        self._buf[0, B_X + 3 : B_X + 7] = init.quaternion
        self._buf[0, B_X + 7 : B_X + 13] = init.nu
        self._buf[0, B_THRUST : B_THRUST + 4] = init.thrust_n
        self._buf[0, B_ANGLE : B_ANGLE + 4] = init.angle_rad
        self._servo_cmd_us = np.array(
            [vehicle.servo.pwm_from_angle(i, float(a)) for i, a in enumerate(init.angle_rad)]
        )
        self._esc_neutral_us = float(vehicle.esc.pwm_neutral_us)
        self._targets = np.zeros((1, 8))
        # the last finite command and what it mapped to: held commands skip the maps
        self._last_cmd: tuple[tuple[float, ...], tuple[float, ...]] | None = None
        self._last_counts = (0, 0)
        self._t0_s = init.t_s
        self._dt_s = config.dt_s
        self._k = 0
        self._state: PlantState | None = init
        self.pwm_clamped = 0
        self.pwm_nan = 0
        advance(self._buf, self._targets, init.t_s, 0, self._p, self._phases)  # nu' at the initial state

    @property
    def t_s(self) -> float:
        """Current plant time (s)."""
        return self._t0_s + self._k * self.config.dt_s

    @property
    def state(self) -> PlantState:
        """The current state (a frozen copy)."""
        if self._state is None:
            self._state = _trusted_state(self.t_s, self._buf[0])
        return self._state

    def _set_targets(self, key: tuple[tuple[float, ...], tuple[float, ...]]) -> None:
        if len(key[0]) != 4 or len(key[1]) != 4:
            raise PlantConfigError("expected 4 ESC and 4 servo pulse widths")
        esc, servo = self.vehicle.esc, self.vehicle.servo
        e = check_pwm(key[0], esc.pwm_min_us, esc.pwm_max_us, self._esc_neutral_us)
        s = check_pwm(key[1], servo.pwm_min_us, servo.pwm_max_us, self._servo_cmd_us)
        self.pwm_clamped += e.n_clamped + s.n_clamped
        self.pwm_nan += e.n_nan + s.n_nan
        self._servo_cmd_us = s.pwm_us
        self._targets[0, :4] = esc_thrust_target(esc, e.pwm_us)
        self._targets[0, 4:] = servo_angle_target(servo, s.pwm_us)
        self._last_cmd = key
        self._last_counts = (e.n_clamped + s.n_clamped, e.n_nan + s.n_nan)

    def step(self, esc_pwm_us: ArrayLike, servo_pwm_us: ArrayLike, n_steps: int = 1) -> PlantState:
        """Hold the four ESC and four servo pulses for ``n_steps`` steps of ``dt_s``; the new state."""
        if n_steps < 0:
            raise PlantConfigError(f"n_steps must be >= 0, got {n_steps}")
        key = (_as_key(esc_pwm_us), _as_key(servo_pwm_us))
        if key == self._last_cmd:  # NaN never compares equal, so NaN commands always take the full path
            self.pwm_clamped += self._last_counts[0]
            self.pwm_nan += self._last_counts[1]  # inf == inf: a held inf is counted again
        else:
            self._set_targets(key)
        if n_steps:
            t_s = self._t0_s + self._k * self._dt_s
            advance(self._buf, self._targets, t_s, n_steps, self._p, self._phases)
            self._k += n_steps
            self._state = _trusted_state(self._t0_s + self._k * self._dt_s, self._buf[0])
        return self.state

    def snapshot(self) -> tuple[Any, ...]:
        """Everything :meth:`step` changes, for :meth:`restore` (the lockstep plant's work done ahead)."""
        return (self._buf.copy(), self._targets.copy(), self._servo_cmd_us.copy(), self._last_cmd,
                self._last_counts, self._k, self._state, self.pwm_clamped, self.pwm_nan)  # fmt: skip

    def restore(self, snap: tuple[Any, ...]) -> None:
        """Back to the moment of :meth:`snapshot`, bit for bit."""
        buf, targets, servo_cmd, self._last_cmd, self._last_counts, self._k, self._state, clamped, nan = snap
        self._buf[...] = buf
        self._targets[...] = targets
        self._servo_cmd_us = servo_cmd.copy()
        self.pwm_clamped, self.pwm_nan = clamped, nan

    def body_acceleration(self) -> FloatArray:
        """The last nu' [u' v' w' p' q' r'] (body-frame derivative; inertial acceleration adds omega x v)."""
        return self._buf[0, B_NU_DOT : B_NU_DOT + 6].copy()


def _as_key(pwm_us: ArrayLike) -> tuple[float, ...]:
    if isinstance(pwm_us, np.ndarray):
        return tuple(pwm_us.ravel().tolist())
    return tuple(map(float, pwm_us))  # type: ignore[arg-type]


def _trusted_state(t_s: float, row: FloatArray) -> PlantState:
    # The kernel's output needs no validation (and this path runs at 1 kHz): build the
    # frozen state from one read-only copy, bypassing __post_init__.
    c = row.copy()
    c.setflags(write=False)
    st = object.__new__(PlantState)
    st.__dict__.update(
        t_s=t_s,
        position_m=c[B_X : B_X + 3],
        quaternion=c[B_X + 3 : B_X + 7],
        nu=c[B_X + 7 : B_X + 13],
        thrust_n=c[B_THRUST : B_THRUST + 4],
        angle_rad=c[B_ANGLE : B_ANGLE + 4],
    )
    return st
