"""Sensor models on the plant's truth: IMU, pressure (+ temperature), magnetometer, pool camera.

Truth as pure functions of the plant state (``imu_truth``, ``pressure_truth``,
``magnetic_field_truth``), noise from a seeded :class:`SensorSuite` that gives each
sensor its own random stream (so sampling one sensor more often never changes the
noise of another). Units: SI, magnetic field in gauss (1 G = 100 uT).

Noise figures and their sources (defaults of :class:`SensorNoise`):

- IMU = InvenSense MPU-9250 (datasheet PS-MPU-9250A-01 rev 1.1, Table 1 and 2):
  gyro total RMS noise 0.1 deg/s at the 92 Hz DLPF; accelerometer noise density
  300 ug/sqrt(Hz), x sqrt(92 Hz) = 2.9 mg = 0.028 m/s^2 RMS. Bias random walks are not
  in that datasheet: 1e-5 rad/s/sqrt(s) and 1e-4 m/s^2/sqrt(s) are typical of MEMS
  Allan-deviation analyses of this part class (our assumption, stated as such).
- Pressure = TE MS5837-30BA (the Blue Robotics Bar30; datasheet: RMS resolution
  0.2 mbar = 20 Pa at OSR 8192, temperature resolution < 0.01 degC).
- Magnetometer = AK8963 inside the MPU-9250 (0.15 uT/LSB at 16 bit); we take 2 LSB
  RMS = 0.3 uT = 0.003 G (our assumption). Field: 0.2 G north, 0.45 G down (mid-latitude
  order of magnitude; set the real site's field in :class:`SensorConfig`).
- Pool camera: 5 mm RMS per axis, 0.01 rad yaw (the issue's figure; our assumption for yaw).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil.dynamics import PlantConfigError, rotation_matrix
from hil.plant import PlantState
from protocol.units import FRESH_WATER_DENSITY_KG_M3, STANDARD_ATMOSPHERE_PA, STANDARD_GRAVITY_M_S2
from protocol.vehicle import VehicleDescription

__all__ = [
    "ImuSample",
    "MagSample",
    "PressureSample",
    "SensorConfig",
    "SensorNoise",
    "SensorSuite",
    "VisionFix",
    "imu_truth",
    "magnetic_field_truth",
    "pressure_truth",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ImuSample:
    """Gyro (rad/s) and accelerometer specific force (m/s^2), body frame."""

    t_s: float
    gyro_rad_s: FloatArray
    accel_m_s2: FloatArray


@dataclass(frozen=True)
class PressureSample:
    """Absolute pressure (Pa) and water temperature (K) at the pressure port."""

    t_s: float
    pressure_pa: float
    temperature_k: float


@dataclass(frozen=True)
class MagSample:
    """Magnetic field in the body frame (gauss)."""

    t_s: float
    field_gauss: FloatArray


@dataclass(frozen=True)
class VisionFix:
    """A pool-camera fix: NED position (m) and yaw (rad)."""

    t_s: float
    position_m: FloatArray
    yaw_rad: float


@dataclass(frozen=True)
class SensorNoise:
    """Noise figures, per sample unless stated (sources in the module docstring)."""

    gyro_rad_s: float = math.radians(0.1)  # MPU-9250 total RMS noise, 92 Hz DLPF
    gyro_bias_walk_rad_s_sqrt_s: float = 1e-5  # assumption (typical MEMS Allan analysis)
    accel_m_s2: float = 300e-6 * STANDARD_GRAVITY_M_S2 * math.sqrt(92.0)  # MPU-9250 300 ug/sqrt(Hz), 92 Hz
    accel_bias_walk_m_s2_sqrt_s: float = 1e-4  # assumption (typical MEMS Allan analysis)
    pressure_pa: float = 20.0  # MS5837-30BA RMS resolution at OSR 8192 (0.2 mbar)
    temperature_k: float = 0.01  # MS5837-30BA temperature resolution order
    mag_gauss: float = 0.003  # 2 LSB of the AK8963's 0.15 uT/LSB (assumption)
    vision_position_m: float = 0.005  # pool camera, the issue's ~5 mm
    vision_yaw_rad: float = 0.01  # assumption

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not (math.isfinite(value) and value >= 0.0):
                raise PlantConfigError(f"sensor noise {name} must be finite and >= 0, got {value}")

    @classmethod
    def noiseless(cls) -> SensorNoise:
        """Every figure zero: the sensors report the truth."""
        return cls(**{k: 0.0 for k in cls.__dataclass_fields__})


def _vec3(values: ArrayLike) -> FloatArray:
    arr = np.array(values, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise PlantConfigError(f"expected 3 finite values, got {values!r}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class SensorConfig:
    """Sensor placement and environment; ``noise`` holds the noise figures."""

    noise: SensorNoise = field(default_factory=SensorNoise)
    gravity_m_s2: float = 9.81  # same value as the vehicle description's restoring.gravity_m_s2
    water_density_kg_m3: float = FRESH_WATER_DENSITY_KG_M3
    surface_pressure_pa: float = STANDARD_ATMOSPHERE_PA
    water_temperature_k: float = 293.15  # a 20 degC pool (assumption)
    field_ned_gauss: FloatArray = field(default_factory=lambda: _vec3([0.2, 0.0, 0.45]))
    imu_position_m: FloatArray = field(default_factory=lambda: _vec3([0.0, 0.0, 0.0]))
    pressure_position_m: FloatArray = field(default_factory=lambda: _vec3([0.0, 0.0, 0.0]))

    def __post_init__(self) -> None:
        object.__setattr__(self, "field_ned_gauss", _vec3(self.field_ned_gauss))
        object.__setattr__(self, "imu_position_m", _vec3(self.imu_position_m))
        object.__setattr__(self, "pressure_position_m", _vec3(self.pressure_position_m))
        for name in ("gravity_m_s2", "water_density_kg_m3", "surface_pressure_pa", "water_temperature_k"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise PlantConfigError(f"{name} must be > 0, got {v}")

    @classmethod
    def for_vehicle(cls, vehicle: VehicleDescription, **overrides: Any) -> SensorConfig:
        """A configuration whose gravity is the vehicle description's."""
        return cls(gravity_m_s2=vehicle.gravity_m_s2, **overrides)


# ------------------------------------------------------------------ truth


def imu_truth(
    quaternion: ArrayLike,
    nu: ArrayLike,
    nu_dot: ArrayLike,
    gravity_m_s2: float,
    imu_position_m: ArrayLike = (0.0, 0.0, 0.0),
) -> tuple[FloatArray, FloatArray]:
    """True (gyro rad/s, specific force m/s^2) in the body frame.

    Specific force at the IMU = inertial acceleration of that point minus gravity:
    ``v' + w x v + w' x r + w x (w x r) - R^T [0, 0, g]`` (``nu'`` is the body-frame
    derivative, so ``w x v`` turns it into the inertial acceleration). Level and at
    rest it reads [0, 0, -g].
    """
    gyro, accel = _imu_truth_values(quaternion, nu, nu_dot, gravity_m_s2, imu_position_m)
    return np.array(gyro), np.array(accel)


Vec3 = tuple[float, float, float]


def _imu_truth_values(
    quaternion: ArrayLike, nu: ArrayLike, nu_dot: ArrayLike, gravity_m_s2: float, imu_position_m: ArrayLike
) -> tuple[Vec3, Vec3]:
    """:func:`imu_truth` on floats (the lockstep plant calls it at 100 Hz)."""
    u, v, w_, p, q, r_ = np.asarray(nu, dtype=np.float64).tolist()
    rx, ry, rz = np.asarray(imu_position_m, dtype=np.float64).tolist()
    n0, n1, n2, dp, dq, dr = np.asarray(nu_dot, dtype=np.float64).tolist()
    qw, qx, qy, qz = np.asarray(quaternion, dtype=np.float64).tolist()
    # The cross products written out on floats: np.cross on 3-vectors costs ~15 us a call and
    # this runs at 100 Hz in the plant's lockstep loop (4 calls were 0.2 ms of its 0.66 ms a step).
    wxr = (q * rz - r_ * ry, r_ * rx - p * rz, p * ry - q * rx)
    ax = n0 + (q * w_ - r_ * v) + (dq * rz - dr * ry) + (q * wxr[2] - r_ * wxr[1])
    ay = n1 + (r_ * u - p * w_) + (dr * rx - dp * rz) + (r_ * wxr[0] - p * wxr[2])
    az = n2 + (p * v - q * u) + (dp * ry - dq * rx) + (p * wxr[1] - q * wxr[0])
    # R^T [0, 0, g] = g times the third row of R (hil.dynamics.rotation_matrix, same expressions)
    g0 = 2 * (qx * qz - qw * qy) * gravity_m_s2
    g1 = 2 * (qy * qz + qw * qx) * gravity_m_s2
    g2 = (1 - 2 * (qx * qx + qy * qy)) * gravity_m_s2
    return (p, q, r_), (ax - g0, ay - g1, az - g2)


def pressure_truth(
    depth_m: float, water_density_kg_m3: float, gravity_m_s2: float, surface_pressure_pa: float
) -> float:
    """Absolute hydrostatic pressure (Pa) at ``depth_m`` below the surface."""
    return surface_pressure_pa + water_density_kg_m3 * gravity_m_s2 * depth_m


def magnetic_field_truth(quaternion: ArrayLike, field_ned_gauss: ArrayLike) -> FloatArray:
    """The NED field rotated into the body frame, ``R^T m``."""
    return rotation_matrix(quaternion).T @ np.asarray(field_ned_gauss, dtype=np.float64)


# ------------------------------------------------------------------ sampler


class SensorSuite:
    """Seeded noisy sensors; each call samples one sensor at the state's time."""

    def __init__(self, config: SensorConfig | None = None, seed: int | None = None) -> None:
        self.config = config if config is not None else SensorConfig()
        streams = np.random.SeedSequence(seed).spawn(4)
        self._rng_imu, self._rng_baro, self._rng_mag, self._rng_vision = (
            np.random.default_rng(s) for s in streams
        )
        self.gyro_bias_rad_s = np.zeros(3)
        self.accel_bias_m_s2 = np.zeros(3)
        self._imu_t_s: float | None = None
        px, py, pz = self.config.pressure_position_m.tolist()
        self._pressure_port = (px, py, pz)
        fx, fy, fz = self.config.field_ned_gauss.tolist()
        self._field = (fx, fy, fz)

    def snapshot(self) -> tuple[Any, ...]:
        """The noise streams' positions and the bias walks, for :meth:`restore`."""
        rngs = (self._rng_imu, self._rng_baro, self._rng_mag, self._rng_vision)
        return (tuple(r.bit_generator.state for r in rngs), self.gyro_bias_rad_s, self.accel_bias_m_s2,
                self._imu_t_s)  # fmt: skip

    def restore(self, snap: tuple[Any, ...]) -> None:
        """Back to the moment of :meth:`snapshot`: the same draws come out again."""
        states, self.gyro_bias_rad_s, self.accel_bias_m_s2, self._imu_t_s = snap
        rngs = (self._rng_imu, self._rng_baro, self._rng_mag, self._rng_vision)
        for r, st in zip(rngs, states, strict=True):
            r.bit_generator.state = st

    def imu(self, state: PlantState, nu_dot: ArrayLike) -> ImuSample:
        """An IMU sample; the biases random-walk over the time since the previous IMU sample."""
        gyro, accel = self.imu_values(state, nu_dot)
        return ImuSample(state.t_s, np.array(gyro), np.array(accel))

    def imu_values(self, state: PlantState, nu_dot: ArrayLike) -> tuple[Vec3, Vec3]:
        """:meth:`imu` as plain floats (gyro rad/s, specific force m/s^2), the same numbers bit for bit.

        Why floats: :meth:`imu` on 3-element arrays (a rotation matrix, four noise draws, six
        array additions) was ~56 us of the plant node's ~450 us lockstep step; this is the same
        arithmetic in the same order on floats, the noise in one draw of the same stream
        (numpy's Generator gives the same values for one draw of 12 as for four of 3).
        """
        c, n = self.config, self.config.noise
        walk = self._imu_t_s is not None
        d = self._rng_imu.standard_normal(12 if walk else 6).tolist()
        gb = self.gyro_bias_rad_s.tolist()
        ab = self.accel_bias_m_s2.tolist()
        if walk:
            assert self._imu_t_s is not None
            sq = math.sqrt(max(0.0, state.t_s - self._imu_t_s))
            kg = n.gyro_bias_walk_rad_s_sqrt_s * sq
            ka = n.accel_bias_walk_m_s2_sqrt_s * sq
            gb = [gb[0] + kg * d[0], gb[1] + kg * d[1], gb[2] + kg * d[2]]
            ab = [ab[0] + ka * d[3], ab[1] + ka * d[4], ab[2] + ka * d[5]]
            self.gyro_bias_rad_s = np.array(gb)
            self.accel_bias_m_s2 = np.array(ab)
            d = d[6:]
        self._imu_t_s = state.t_s
        tg, ta = _imu_truth_values(state.quaternion, state.nu, nu_dot, c.gravity_m_s2, c.imu_position_m)
        sg, sa = n.gyro_rad_s, n.accel_m_s2
        gyro = (tg[0] + gb[0] + sg * d[0], tg[1] + gb[1] + sg * d[1], tg[2] + gb[2] + sg * d[2])
        accel = (ta[0] + ab[0] + sa * d[3], ta[1] + ab[1] + sa * d[4], ta[2] + ab[2] + sa * d[5])
        return gyro, accel

    def pressure(self, state: PlantState) -> PressureSample:
        """A pressure + temperature sample at the pressure port's depth."""
        c, n = self.config, self.config.noise
        rx, ry, rz = self._pressure_port
        depth = float(state.position_m[2])
        if rx or ry or rz:
            # the third row of R (hil.dynamics.rotation_matrix) times the port's offset, on floats
            qw, qx, qy, qz = state.quaternion.tolist()
            r20, r21, r22 = 2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)
            depth += r20 * rx + r21 * ry + r22 * rz
        p = pressure_truth(depth, c.water_density_kg_m3, c.gravity_m_s2, c.surface_pressure_pa)
        n0, n1 = self._rng_baro.standard_normal(2).tolist()
        return PressureSample(state.t_s, p + n.pressure_pa * n0, c.water_temperature_k + n.temperature_k * n1)

    def mag(self, state: PlantState) -> MagSample:
        """A magnetometer sample (gauss, body frame)."""
        return MagSample(state.t_s, np.array(self.mag_values(state)))

    def mag_values(self, state: PlantState) -> Vec3:
        """:meth:`mag` as three floats: ``R^T m`` plus noise, written out (3-vector numpy was ~20 us)."""
        qw, qx, qy, qz = state.quaternion.tolist()
        m0, m1, m2 = self._field
        s = self.config.noise.mag_gauss
        d0, d1, d2 = self._rng_mag.standard_normal(3).tolist()
        b0 = (1 - 2 * (qy * qy + qz * qz)) * m0 + 2 * (qx * qy + qw * qz) * m1 + 2 * (qx * qz - qw * qy) * m2
        b1 = 2 * (qx * qy - qw * qz) * m0 + (1 - 2 * (qx * qx + qz * qz)) * m1 + 2 * (qy * qz + qw * qx) * m2
        b2 = 2 * (qx * qz + qw * qy) * m0 + 2 * (qy * qz - qw * qx) * m1 + (1 - 2 * (qx * qx + qy * qy)) * m2
        return (b0 + s * d0, b1 + s * d1, b2 + s * d2)

    def vision(self, state: PlantState) -> VisionFix:
        """A pool-camera fix: position and yaw with noise (yaw wrapped to (-pi, pi])."""
        n = self.config.noise
        noise = self._rng_vision.standard_normal(4)
        yaw = float(state.euler_rad[2]) + n.vision_yaw_rad * float(noise[3])
        yaw = math.atan2(math.sin(yaw), math.cos(yaw))
        return VisionFix(state.t_s, state.position_m + n.vision_position_m * noise[:3], yaw)
