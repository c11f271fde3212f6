"""Many OAT-AUVs stepped at once (Monte-Carlo runs, sweeps): one kernel call for the whole fleet.

Same physics and the same numba kernel as :class:`hil.plant.Plant`; vehicle ``i``
draws its disturbance phases from seed ``config.seed + i`` (all zero when the seed is
None), so vehicle 0 of a batch runs exactly like a single :class:`Plant` with ``config``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.actuators import check_pwm, esc_thrust_target, servo_angle_target
from hil.disturbances import realize
from hil.dynamics import (
    B_ANGLE,
    B_NU_DOT,
    B_THRUST,
    B_X,
    PlantConfigError,
    advance,
    euler_from_quaternion,
    new_buffer,
    plant_model,
)
from hil.plant import PlantConfig, PlantState, kernel_inputs
from protocol.vehicle import VehicleDescription

__all__ = ["BatchPlant"]

FloatArray = NDArray[np.float64]


class BatchPlant:
    """``n_vehicles`` independent vehicles sharing one model, commanded with (N, 4) PWM arrays."""

    def __init__(
        self,
        vehicle: VehicleDescription,
        config: PlantConfig,
        n_vehicles: int,
        initial: PlantState | Sequence[PlantState] | None = None,
    ) -> None:
        if n_vehicles < 1:
            raise PlantConfigError(f"n_vehicles must be >= 1, got {n_vehicles}")
        self.vehicle = vehicle
        self.config = config
        self.n_vehicles = n_vehicles
        self.model = plant_model(
            vehicle,
            neutral_buoyancy=config.neutral_buoyancy,
            damping=config.damping,
            restoring=config.restoring,
        )
        dists = [
            realize(config.current, config.waves, None if config.seed is None else config.seed + i)
            for i in range(n_vehicles)
        ]
        self._p = kernel_inputs(self.model, dists[0], config.dt_s)
        self._phases = np.stack([d.phases_rad for d in dists])
        if initial is None or isinstance(initial, PlantState):
            inits = [initial if initial is not None else PlantState.from_eta(np.zeros(6))] * n_vehicles
        else:
            inits = list(initial)
            if len(inits) != n_vehicles:
                raise PlantConfigError(f"expected {n_vehicles} initial states, got {len(inits)}")
        if len({s.t_s for s in inits}) != 1:
            raise PlantConfigError("all initial states must share t_s")
        self._buf = new_buffer(n_vehicles)
        self._buf[:, B_X : B_X + 13] = [np.concatenate([s.position_m, s.quaternion, s.nu]) for s in inits]
        self._buf[:, B_THRUST : B_THRUST + 4] = [s.thrust_n for s in inits]
        self._buf[:, B_ANGLE : B_ANGLE + 4] = [s.angle_rad for s in inits]
        self._x = self._buf[:, B_X : B_X + 13]
        self._thrust = self._buf[:, B_THRUST : B_THRUST + 4]
        self._angle = self._buf[:, B_ANGLE : B_ANGLE + 4]
        servo = vehicle.servo
        self._servo_cmd_us = np.array(
            [[servo.pwm_from_angle(i, float(a)) for i, a in enumerate(s.angle_rad)] for s in inits]
        )
        self._last_servo_us: FloatArray | None = None
        self._targets = np.zeros((n_vehicles, 8))
        self._t0_s = inits[0].t_s
        self._k = 0
        self.pwm_clamped = 0
        self.pwm_nan = 0

    @property
    def t_s(self) -> float:
        """Common plant time of the batch (s)."""
        return self._t0_s + self._k * self.config.dt_s

    @property
    def position_m(self) -> FloatArray:
        """Positions NED, (N, 3) (a copy)."""
        return self._x[:, :3].copy()

    @property
    def quaternion(self) -> FloatArray:
        """Attitude quaternions w x y z body -> NED, (N, 4) (a copy)."""
        return self._x[:, 3:7].copy()

    @property
    def nu(self) -> FloatArray:
        """Body velocities, (N, 6) (a copy)."""
        return self._x[:, 7:].copy()

    @property
    def thrust_n(self) -> FloatArray:
        """Thrust produced, (N, 4) (a copy)."""
        return self._thrust.copy()

    @property
    def angle_rad(self) -> FloatArray:
        """Servo angles reached, (N, 4) (a copy)."""
        return self._angle.copy()

    def state(self, i: int) -> PlantState:
        """Vehicle ``i`` as a :class:`PlantState`."""
        x = self._x[i]
        return PlantState(self.t_s, x[:3], x[3:7], x[7:], self._thrust[i], self._angle[i])

    def eta(self) -> FloatArray:
        """Poses [x y z roll pitch yaw], (N, 6)."""
        euler = np.array([euler_from_quaternion(q) for q in self._x[:, 3:7]])
        return np.concatenate([self._x[:, :3], euler], axis=1)

    def step(self, esc_pwm_us: ArrayLike, servo_pwm_us: ArrayLike, n_steps: int = 1) -> None:
        """Hold (N, 4) ESC and servo pulses (or one row for all) for ``n_steps`` steps of ``dt_s``."""
        if n_steps < 0:
            raise PlantConfigError(f"n_steps must be >= 0, got {n_steps}")
        n = self.n_vehicles
        esc, servo = self.vehicle.esc, self.vehicle.servo
        esc_in = np.broadcast_to(np.asarray(esc_pwm_us, dtype=np.float64), (n, 4))
        servo_in = np.broadcast_to(np.asarray(servo_pwm_us, dtype=np.float64), (n, 4))
        e = check_pwm(esc_in, esc.pwm_min_us, esc.pwm_max_us, float(esc.pwm_neutral_us))
        s = check_pwm(servo_in, servo.pwm_min_us, servo.pwm_max_us, self._servo_cmd_us.reshape(-1))
        self.pwm_clamped += e.n_clamped + s.n_clamped
        self.pwm_nan += e.n_nan + s.n_nan
        servo_us = s.pwm_us.reshape(n, 4)
        self._servo_cmd_us = servo_us
        self._targets[:, :4] = esc_thrust_target(esc, e.pwm_us).reshape(n, 4)
        if self._last_servo_us is None or not np.array_equal(servo_us, self._last_servo_us):
            # the description's map is per-thruster scalar code: evaluate it only when commands change
            self._targets[:, 4:] = np.stack([servo_angle_target(servo, row) for row in servo_us])
            self._last_servo_us = servo_us
        if n_steps:
            advance(self._buf, self._targets, self.t_s, n_steps, self._p, self._phases)
            self._k += n_steps

    def body_acceleration(self) -> FloatArray:
        """The last nu' of every vehicle, (N, 6)."""
        return self._buf[:, B_NU_DOT : B_NU_DOT + 6].copy()
