"""State estimation for the ground station: attitude, depth, position and velocity.

Three small filters share one :class:`StateEstimator`:

- attitude: a multiplicative EKF (error state: 3 attitude angles + 3 gyro biases)
  driven by the gyro, corrected by the accelerometer's gravity direction and by a
  magnetometer heading (tilt-compensated, yaw only);
- depth: from absolute pressure, ``depth = (p - p0) / (rho g)``, with the surface
  pressure ``p0`` taken at start (mean of the first samples) unless given;
- position/velocity: a linear Kalman filter on [p_NED, v_NED, a_bias_NED] driven by
  the accelerometer rotated to NED and corrected by pool-camera fixes and depth.

Every correction is chi-square gated and its normalised innovation squared (NIS)
is kept for :class:`EstimatorHealth`, with the age of every sensor stream. The
equations run as numba kernels (``_nb_*``, the default); the numpy methods are the
reference they are tested against (``StateEstimator(fast=False)``), and decide every
correction a gate rejects.
:class:`PerfectState` passes a known state through the same interface, for
experiments only. Units: SI floats in the core API; the ``*_from_*`` adapters
convert decoded pymavlink messages (SCALED_IMU: mG, mrad/s, mgauss;
SCALED_PRESSURE: hPa; VISION_POSITION_ESTIMATE / ATT_POS_MOCAP: m).

Frames (Fossen): NED inertial, body x forward, y starboard, z down; the attitude
quaternion ``q = [w, x, y, z]`` (Hamilton, scalar first) maps body to NED.
The accelerometer measures specific force ``f = R^T (a_NED - g_NED)``, so a level
vehicle at rest reads ``[0, 0, -g]``.

Why not the ``ahrs`` package (0.4.0, checked 2026-12): its Madgwick and EKF carry no
gyro-bias state (the Madgwick docstring mentions drift compensation, the code has
none), its EKF raises on a magnetometer sample unless a reference field is
configured, its Madgwick returns NaN when a sample agrees exactly with the
estimate (zero gradient normalised), none exposes innovations or covariance for the
health report, and one Madgwick MARG update costs about 280 us here. The MEKF
below is the textbook form (Markley & Crassidis, "Fundamentals of Spacecraft
Attitude Determination and Control", 2014, sec. 6.2) with numbers tested against
synthetic truth in ``tests/test_estimation.py``.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numba
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from groundstation.control_types import VehicleState
from groundstation.errors import EstimationError
from protocol.units import FRESH_WATER_DENSITY_KG_M3, STANDARD_GRAVITY_M_S2  # the g of MAVLink's mG

__all__ = [
    "STANDARD_GRAVITY_M_S2",
    "EstimationError",
    "EstimatorConfig",
    "EstimatorHealth",
    "ImuSample",
    "PerfectState",
    "PositionFix",
    "PressureSample",
    "StateEstimator",
    "StateSource",
    "compile_kernels",
    "euler_from_quat",
    "fix_from_att_pos_mocap",
    "fix_from_vision_position_estimate",
    "imu_from_highres_imu",
    "imu_from_scaled_imu",
    "pressure_from_scaled_pressure",
    "quat_from_euler",
    "rotation_from_quat",
]

_log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

_MG_TO_M_S2 = STANDARD_GRAVITY_M_S2 * 1e-3  # MAVLink common.xml: SCALED_IMU xacc in mG
_MRAD_TO_RAD = 1e-3  # SCALED_IMU xgyro in mrad/s
_MGAUSS_TO_GAUSS = 1e-3  # SCALED_IMU xmag in mgauss
_HPA_TO_PA = 100.0  # SCALED_PRESSURE press_abs in hPa
_CDEG_TO_DEG = 1e-2  # SCALED_PRESSURE temperature in cdegC


# ---------------------------------------------------------------- samples


@dataclass(frozen=True)
class ImuSample:
    """One IMU sample in SI units, body frame: rad/s, m/s^2 (specific force), gauss."""

    t_s: float
    gyro_rad_s: FloatArray
    accel_m_s2: FloatArray
    mag_gauss: FloatArray | None = None


@dataclass(frozen=True)
class PressureSample:
    """One absolute pressure sample (Pa) and the sensor's temperature (deg C)."""

    t_s: float
    pressure_pa: float
    temperature_c: float | None = None


@dataclass(frozen=True)
class PositionFix:
    """One pool-camera fix: NED position of the vehicle (m), optionally its yaw (rad)."""

    t_s: float
    position_m: FloatArray
    yaw_rad: float | None = None


def _vec3(values: Sequence[float] | FloatArray, what: str) -> FloatArray:
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    if arr.shape != (3,):
        raise EstimationError(f"{what}: expected 3 values, got shape {arr.shape}")
    return arr


# ---------------------------------------------------------------- adapters (pymavlink messages)


def imu_from_scaled_imu(msg: Any, t_s: float | None = None) -> ImuSample:
    """An :class:`ImuSample` from a decoded SCALED_IMU/2/3 (mG, mrad/s, mgauss; time_boot_ms)."""
    t = msg.time_boot_ms * 1e-3 if t_s is None else t_s
    return ImuSample(
        t_s=float(t),
        gyro_rad_s=np.array([msg.xgyro * _MRAD_TO_RAD, msg.ygyro * _MRAD_TO_RAD, msg.zgyro * _MRAD_TO_RAD]),
        accel_m_s2=np.array([msg.xacc * _MG_TO_M_S2, msg.yacc * _MG_TO_M_S2, msg.zacc * _MG_TO_M_S2]),
        mag_gauss=np.array(
            [msg.xmag * _MGAUSS_TO_GAUSS, msg.ymag * _MGAUSS_TO_GAUSS, msg.zmag * _MGAUSS_TO_GAUSS]
        ),
    )


def imu_from_highres_imu(msg: Any, t_s: float | None = None) -> ImuSample:
    """An :class:`ImuSample` from a decoded HIGHRES_IMU (already SI: m/s^2, rad/s, gauss)."""
    t = msg.time_usec * 1e-6 if t_s is None else t_s
    return ImuSample(
        t_s=float(t),
        gyro_rad_s=np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=np.float64),
        accel_m_s2=np.array([msg.xacc, msg.yacc, msg.zacc], dtype=np.float64),
        mag_gauss=np.array([msg.xmag, msg.ymag, msg.zmag], dtype=np.float64),
    )


def pressure_from_scaled_pressure(msg: Any, t_s: float | None = None) -> PressureSample:
    """A :class:`PressureSample` from a decoded SCALED_PRESSURE/2/3 (hPa, cdegC)."""
    t = msg.time_boot_ms * 1e-3 if t_s is None else t_s
    return PressureSample(
        t_s=float(t),
        pressure_pa=float(msg.press_abs) * _HPA_TO_PA,
        temperature_c=float(msg.temperature) * _CDEG_TO_DEG,
    )


def fix_from_vision_position_estimate(msg: Any, t_s: float | None = None) -> PositionFix:
    """A :class:`PositionFix` from a decoded VISION_POSITION_ESTIMATE (m, rad; usec)."""
    t = msg.usec * 1e-6 if t_s is None else t_s
    return PositionFix(
        t_s=float(t),
        position_m=np.array([msg.x, msg.y, msg.z], dtype=np.float64),
        yaw_rad=float(msg.yaw),
    )


def fix_from_att_pos_mocap(msg: Any, t_s: float | None = None) -> PositionFix:
    """A :class:`PositionFix` from a decoded ATT_POS_MOCAP (m; q = [w, x, y, z]; time_usec)."""
    t = msg.time_usec * 1e-6 if t_s is None else t_s
    q = np.asarray(msg.q, dtype=np.float64)
    yaw = float(euler_from_quat(q)[2]) if np.all(np.isfinite(q)) and np.linalg.norm(q) > 0.5 else None
    return PositionFix(
        t_s=float(t), position_m=np.array([msg.x, msg.y, msg.z], dtype=np.float64), yaw_rad=yaw
    )


# ---------------------------------------------------------------- quaternion helpers
# Hand-written on purpose: scipy's Rotation costs several microseconds per object
# built, and the filter builds a few per IMU sample; these are the standard
# Hamilton-convention formulas. scipy serves the conversions off the hot path.


def _quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def _quat_exp(rotvec: FloatArray) -> FloatArray:
    """The unit quaternion of a rotation vector (rad)."""
    angle = math.sqrt(float(rotvec @ rotvec))
    if angle < 1e-12:
        return np.array([1.0, 0.5 * rotvec[0], 0.5 * rotvec[1], 0.5 * rotvec[2]])
    s = math.sin(0.5 * angle) / angle
    return np.array([math.cos(0.5 * angle), s * rotvec[0], s * rotvec[1], s * rotvec[2]])


def rotation_from_quat(q: FloatArray) -> FloatArray:
    """The 3x3 rotation matrix (body to NED) of a unit quaternion [w, x, y, z]."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def euler_from_quat(q: FloatArray) -> FloatArray:
    """[roll, pitch, yaw] (rad, ZYX convention as in Fossen's eta) of a quaternion [w, x, y, z]."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """The quaternion [w, x, y, z] of ZYX Euler angles (yaw, then pitch, then roll)."""
    x, y, z, w = Rotation.from_euler("ZYX", [yaw_rad, pitch_rad, roll_rad]).as_quat()
    return np.array([w, x, y, z])


def _constant(a: FloatArray) -> FloatArray:
    a.setflags(write=False)
    return a


_I3 = _constant(np.eye(3))
_I6 = _constant(np.eye(6))
_I9 = _constant(np.eye(9))
_H_FIX = _constant(np.hstack([np.eye(3), np.zeros((3, 6))]))


def _skew(v: FloatArray) -> FloatArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _all_finite(v: FloatArray) -> bool:
    return all(map(math.isfinite, v.tolist()))


def _wrap_pi(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


# ---------------------------------------------------------------- configuration and health


@dataclass(frozen=True)
class EstimatorConfig:
    """Noise figures, environment and gates of the :class:`StateEstimator`, validated once.

    Noise defaults are those of an InvenSense MPU-9250 (datasheet PS-MPU-9250A-01
    rev 1.1: gyro 0.01 deg/s/sqrt(Hz), accel 300 ug/sqrt(Hz)) sampled at 100 Hz with
    a ~50 Hz bandwidth, an MS5837-30BA / Blue Robotics Bar30 (0.2 mbar resolution at
    OSR 8192, MS5837-30BA datasheet) and a pool camera of ~5 mm accuracy.
    """

    #: gravity (m/s^2); callers pass ``load_vehicle().gravity_m_s2`` (the vehicle TOML is its source)
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2
    #: water density (kg/m^3): fresh water at 25 deg C (protocol.units); sea water ~1025
    water_density_kg_m3: float = FRESH_WATER_DENSITY_KG_M3
    #: surface (atmospheric) pressure in Pa; None: the mean of the first pressure samples less
    #: rho g z of the camera's depth (after the first fix when ``require_fix``; else at the surface)
    surface_pressure_pa: float | None = None
    surface_samples: int = 10
    #: after p0 is taken, keep refining it (running mean) from this many (pressure sample, camera
    #: fix) pairs taken within ``surface_pair_s`` of each other, then freeze it; 0: never. One
    #: pair carries the camera's 5 mm as a depth bias (lockstep takes p0 from one sample: the
    #: board holds its first), 200 pairs 0.35 mm.
    surface_refine_pairs: int = 200
    surface_pair_s: float = 0.05
    #: magnetic field in NED (gauss); only its horizontal direction is used (declination)
    mag_ned_gauss: tuple[float, float, float] = (0.2, 0.0, 0.45)
    gyro_noise_rad_s: float = 1.3e-3  # 0.01 deg/s/sqrt(Hz) * sqrt(50 Hz), MPU-9250
    gyro_bias_walk_rad_s2: float = 2e-5
    accel_noise_m_s2: float = 0.03  # 300 ug/sqrt(Hz) * sqrt(50 Hz) ~ 0.02, MPU-9250; rounded up
    accel_bias_walk_m_s3: float = 2e-3
    mag_noise_gauss: float = 5e-3  # AK8963 in the MPU-9250: 0.15 uT/LSB, a few LSB of noise
    pressure_noise_pa: float = 30.0  # MS5837-30BA: 0.2 mbar = 20 Pa resolution at OSR 8192
    fix_noise_m: float = 0.005  # pool camera, ~5 mm
    #: extra velocity random walk absorbing unmodelled acceleration (attitude error x g): north, east
    velocity_walk_m_s2: float = 0.05
    #: the same for down: an attitude error d tilts gravity by g sin(d) sideways but shortens it
    #: only by g (1 - cos(d)) ~ g d^2 / 2 (1 mm/s^2 at 0.8 deg), so the vertical walk is much smaller
    vertical_velocity_walk_m_s2: float = 0.005
    #: initial standard deviations of the gyro bias (rad/s) and attitude (rad)
    gyro_bias_init_rad_s: float = 0.02
    attitude_init_rad: float = 0.1
    #: chi-square gates (99.9 %): 3 dof 16.27, 1 dof 10.83
    gate_3dof: float = 16.27
    gate_1dof: float = 10.83
    #: after this many rejections in a row of one sensor, the filter (not the sensor) is taken
    #: to be wrong (e.g. after a telemetry gap): its covariance is inflated until the
    #: measurement passes the gate, and it is accepted. Without this, a filter pushed off by a
    #: gap gates out every later correction and never comes back.
    max_consecutive_rejects: int = 10
    #: staleness limits (s) beyond which health reports the stream stale
    imu_timeout_s: float = 0.2
    pressure_timeout_s: float = 1.0
    fix_timeout_s: float = 0.5
    #: largest IMU step integrated (s); longer gaps restart the prediction
    max_imu_dt_s: float = 0.2
    #: how far back (s) a late camera fix or depth sample is applied at its own time
    history_s: float = 0.5
    #: camera fixes expected: p0 waits for the first fix, and no fix makes the health not ok
    #: (False: fixes are used and watched once they come; p0 assumes the surface until then)
    require_fix: bool = False
    #: fuse the camera's yaw as a heading measurement when a fix carries one
    fuse_fix_yaw: bool = False
    fix_yaw_noise_rad: float = math.radians(2.0)
    #: an IMU sample's acceleration is the mean over the interval since the previous sample (the
    #: board's ``INS_ACC_MEAN``), not a point sample: the velocity integrates it by the rectangle
    #: rule (rotated to NED at both ends' attitudes) instead of the trapezoid, right for two point
    #: samples but half an interval late on two means
    accel_interval_mean: bool = False
    #: how many bus samples an IMU message's acceleration is the mean of (INS_RATE_HZ / SR0_RAW_SENS
    #: with the board's INS_ACC_MEAN; 1: one sample): the velocity integration's noise is
    #: ``accel_noise_m_s2 / sqrt(accel_mean_of)``; the gravity-direction correction keeps the one-sample
    #: figure (the mean's direction also carries the attitude's change over the interval)
    accel_mean_of: float = 1.0
    #: the interval one message's mean covers (1 / SR0_RAW_SENS; 0: the whole step). After a lost
    #: message the step is longer: the mean is used over its own interval and the gap before it gets
    #: the trapezoid of the means on both sides, not the newest mean over the whole step
    accel_interval_s: float = 0.0
    #: how many bus samples a pressure message is the mean of (BARO_RATE_HZ / SR0_PRESSURE with the
    #: board's BARO_MEAN; 1: one sample): its depth's noise is ``pressure_noise_pa / sqrt(pressure_mean_of)``
    pressure_mean_of: float = 1.0

    def __post_init__(self) -> None:
        positives = {
            "gravity_m_s2": self.gravity_m_s2,
            "water_density_kg_m3": self.water_density_kg_m3,
            "gyro_noise_rad_s": self.gyro_noise_rad_s,
            "accel_noise_m_s2": self.accel_noise_m_s2,
            "mag_noise_gauss": self.mag_noise_gauss,
            "pressure_noise_pa": self.pressure_noise_pa,
            "fix_noise_m": self.fix_noise_m,
            "max_imu_dt_s": self.max_imu_dt_s,
            "accel_mean_of": self.accel_mean_of,
            "pressure_mean_of": self.pressure_mean_of,
        }
        for name, value in positives.items():
            if not (math.isfinite(value) and value > 0.0):
                raise EstimationError(f"EstimatorConfig.{name} must be finite and > 0, got {value}")
        if self.surface_samples < 1:
            raise EstimationError("EstimatorConfig.surface_samples must be >= 1")
        if self.surface_refine_pairs < 0 or not (self.surface_pair_s >= 0.0):
            raise EstimationError("EstimatorConfig.surface_refine_pairs and surface_pair_s must be >= 0")
        if self.max_consecutive_rejects < 1:
            raise EstimationError("EstimatorConfig.max_consecutive_rejects must be >= 1")
        if math.hypot(self.mag_ned_gauss[0], self.mag_ned_gauss[1]) <= 0.0:
            raise EstimationError("EstimatorConfig.mag_ned_gauss needs a horizontal component")


@dataclass(frozen=True)
class EstimatorHealth:
    """How much to trust the estimate: stream ages (s), innovation statistics, rejections.

    ``nis`` holds an exponential moving average of each correction's normalised
    innovation squared (about its dimension when the noise figures are right);
    ``innovation`` the last raw innovation of each (m for fixes/depth, rad for
    heading, unit-vector components for the accelerometer).
    """

    t_s: float
    ok: bool
    reasons: tuple[str, ...]
    age_s: dict[str, float]
    nis: dict[str, float]
    innovation: dict[str, FloatArray]
    accepted: dict[str, int]
    rejected: dict[str, int]
    invalid: int
    surface_pressure_pa: float | None
    gyro_bias_rad_s: FloatArray
    attitude_std_rad: FloatArray
    position_std_m: FloatArray
    #: measurements older than the replay window, applied at arrival instead
    late: dict[str, int] = field(default_factory=dict)


class StateSource(Protocol):
    """Anything that answers the controller's question "where is the vehicle now"."""

    def state(self) -> VehicleState:
        """The latest state (its ``t_s`` is the time of the data it answers)."""
        ...

    def health(self, now_s: float) -> EstimatorHealth:
        """The health of that state seen at ``now_s``."""
        ...


# ---------------------------------------------------------------- numba fast path
# The filter works on 3-vectors and 6x6/9x9 matrices, where numpy's per-call overhead
# (~1-2 us an operation, ~150 operations per IMU sample) is nearly all of the cost: one
# IMU update took ~0.47 ms. These kernels are the same equations as the numpy methods of
# StateEstimator (kept as the reference; tests/test_estimation.py checks the two agree to
# 1e-10 on whole runs) compiled by numba, updating the filter's arrays in place. Only the
# common path is here: a correction that fails its gate, or a singular innovation
# covariance, leaves the arrays as they were and the numpy reference takes over.


@numba.njit(cache=True)
def _nb_quat_rotate(q: FloatArray, v0: float, v1: float, v2: float) -> None:
    """q <- normalise(q * exp(v)) in place (rotation vector v, body frame)."""
    angle = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if angle < 1e-12:
        ew, ex, ey, ez = 1.0, 0.5 * v0, 0.5 * v1, 0.5 * v2
    else:
        s = math.sin(0.5 * angle) / angle
        ew, ex, ey, ez = math.cos(0.5 * angle), s * v0, s * v1, s * v2
    aw, ax, ay, az = q[0], q[1], q[2], q[3]
    w = aw * ew - ax * ex - ay * ey - az * ez
    x = aw * ex + ax * ew + ay * ez - az * ey
    y = aw * ey - ax * ez + ay * ew + az * ex
    z = aw * ez + ax * ey - ay * ex + az * ew
    n = math.sqrt(w * w + x * x + y * y + z * z)
    q[0], q[1], q[2], q[3] = w / n, x / n, y / n, z / n


@numba.njit(cache=True)
def _nb_rotation(q: FloatArray) -> FloatArray:
    w, x, y, z = q[0], q[1], q[2], q[3]
    r = np.empty((3, 3))
    r[0, 0] = 1 - 2 * (y * y + z * z)
    r[0, 1] = 2 * (x * y - w * z)
    r[0, 2] = 2 * (x * z + w * y)
    r[1, 0] = 2 * (x * y + w * z)
    r[1, 1] = 1 - 2 * (x * x + z * z)
    r[1, 2] = 2 * (y * z - w * x)
    r[2, 0] = 2 * (x * z - w * y)
    r[2, 1] = 2 * (y * z + w * x)
    r[2, 2] = 1 - 2 * (x * x + y * y)
    return r


@numba.njit(cache=True)
def _nb_yaw(q: FloatArray) -> float:
    w, x, y, z = q[0], q[1], q[2], q[3]
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


@numba.njit(cache=True)
def _nb_wrap_pi(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@numba.njit(cache=True)
def _nb_inv_small(s: FloatArray) -> tuple[FloatArray, bool]:
    """Inverse of a 1x1 or 3x3 matrix (adjugate); False when singular or another size."""
    m = s.shape[0]
    out = np.zeros((m, m))
    if m == 1:
        if s[0, 0] == 0.0 or not math.isfinite(s[0, 0]):
            return out, False
        out[0, 0] = 1.0 / s[0, 0]
        return out, True
    if m != 3:
        return out, False
    a, b, c = s[0, 0], s[0, 1], s[0, 2]
    d, e, f = s[1, 0], s[1, 1], s[1, 2]
    g, h, i = s[2, 0], s[2, 1], s[2, 2]
    c00, c01, c02 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * c00 + b * c01 + c * c02
    if det == 0.0 or not math.isfinite(det):
        return out, False
    out[0, 0], out[1, 0], out[2, 0] = c00 / det, c01 / det, c02 / det
    out[0, 1] = (c * h - b * i) / det
    out[1, 1] = (a * i - c * g) / det
    out[2, 1] = (b * g - a * h) / det
    out[0, 2] = (b * f - c * e) / det
    out[1, 2] = (c * d - a * f) / det
    out[2, 2] = (a * e - b * d) / det
    return out, True


@numba.njit(cache=True)
def _nb_kalman(
    p: FloatArray, h: FloatArray, innovation: FloatArray, r: FloatArray, gate: float, always: bool
) -> tuple[float, FloatArray, bool]:
    """NIS; if within ``gate`` (or ``always``): Joseph-form update of ``p`` in place, the correction."""
    n = p.shape[0]
    s = h @ p @ h.T + r
    s_inv, ok = _nb_inv_small(s)
    dx = np.zeros(n)
    if not ok:
        return math.inf, dx, False
    nis = float(innovation @ (s_inv @ innovation))
    if nis > gate and not always:
        return nis, dx, False
    k = p @ h.T @ s_inv
    i_kh = np.eye(n) - k @ h
    p[:, :] = i_kh @ p @ i_kh.T + k @ r @ k.T
    dx = k @ innovation
    return nis, dx, True


@numba.njit(cache=True)
def _nb_attitude_update(
    q: FloatArray, bias: FloatArray, p: FloatArray, h: FloatArray, innovation: FloatArray, r: FloatArray,
    gate: float,
) -> tuple[float, bool]:  # fmt: skip
    nis, dx, ok = _nb_kalman(p, h, innovation, r, gate, False)
    if ok:
        _nb_quat_rotate(q, dx[0], dx[1], dx[2])
        bias[0] += dx[3]
        bias[1] += dx[4]
        bias[2] += dx[5]
    return nis, ok


@numba.njit(cache=True)
def _nb_propagate_position(x: FloatArray, p: FloatArray, f_n: FloatArray, dt: float, par: FloatArray) -> None:
    """The position KF's prediction (``StateEstimator._propagate_position``) in place."""
    for i in range(3):
        a = f_n[i] - x[6 + i]
        x[i] += x[3 + i] * dt + 0.5 * a * dt * dt
        x[3 + i] += a * dt
    f = np.eye(9)
    for i in range(3):
        f[i, 3 + i] = dt
        f[i, 6 + i] = -0.5 * dt * dt
        f[3 + i, 6 + i] = -dt
    fp = f @ p @ f.T
    for i in range(3):
        walk = par[_P_VEL_WALK_Z] if i == 2 else par[_P_VEL_WALK]
        q_v = (par[_P_ACCEL_NOISE_INT] * dt) ** 2 + walk**2 * dt
        fp[i, i] += q_v * dt * dt / 3.0
        fp[3 + i, 3 + i] += q_v
        fp[6 + i, 6 + i] += par[_P_ACCEL_BIAS_WALK] ** 2 * dt
    p[:, :] = fp


@numba.njit(cache=True)
def _nb_correct_position(
    x: FloatArray, p: FloatArray, h: FloatArray, z: FloatArray, r: FloatArray, gate: float, always: bool
) -> tuple[float, FloatArray, bool]:
    """The position KF's correction (``StateEstimator._correct_position``) in place when accepted."""
    innovation = z - h @ x
    nis, dx, ok = _nb_kalman(p, h, innovation, r, gate, always)
    if ok:
        x += dx
    return nis, innovation, ok


# indices into the parameter vector of the kernels (StateEstimator._par)
_P_GYRO_NOISE, _P_BIAS_WALK, _P_ACCEL_NOISE, _P_VEL_WALK, _P_ACCEL_BIAS_WALK = 0, 1, 2, 3, 4
_P_GRAVITY, _P_GATE3, _P_GATE1, _P_MAG_DECL, _P_MAG_NOISE = 5, 6, 7, 8, 9
_P_VEL_WALK_Z, _P_ACCEL_NOISE_INT, _P_ACCEL_MEAN, _P_ACCEL_T = 10, 11, 12, 13
#: kernel outcomes: everything applied / the gravity correction not applied / the heading one not
_NB_DONE, _NB_GRAVITY_LEFT, _NB_HEADING_LEFT = 0, 1, 2


@numba.njit(cache=True)
def _nb_imu_update(
    q: FloatArray, bias: FloatArray, p_att: FloatArray, x: FloatArray, p_pos: FloatArray,
    last_gyro: FloatArray, last_f_ned: FloatArray, gyro: FloatArray, accel: FloatArray, mag: FloatArray,
    has_mag: bool, dt: float, par: FloatArray, x_before: FloatArray, p_before: FloatArray, f_n: FloatArray,
    out: FloatArray,
) -> int:  # fmt: skip
    """One IMU sample (``StateEstimator.update_imu`` after its checks), arrays updated in place.

    Writes the position KF's state before the prediction to ``x_before``/``p_before`` and the
    prediction's input to ``f_n`` (the history), the accelerometer's NIS and innovation to
    ``out[0:4]``, the heading's to ``out[4:6]``; returns one of the ``_NB_*`` outcomes.
    """
    if par[_P_ACCEL_MEAN] > 0.0:  # an interval mean (StateEstimator._interval_mean_f_ned)
        f_cur = _nb_rotation(q) @ accel
        t_mean = dt if par[_P_ACCEL_T] <= 0.0 else min(par[_P_ACCEL_T], dt)
        gap = dt - t_mean
        if gap > 1e-6:
            for i in range(3):
                target = (gap * 0.5 * (last_f_ned[i] + f_cur[i]) + t_mean * f_cur[i]) / dt
                last_f_ned[i] = 2.0 * target - f_cur[i]
        else:
            last_f_ned[:] = f_cur
    # attitude prediction with the trapezoidal gyro (update_imu, _predict_attitude)
    w0 = 0.5 * (gyro[0] + last_gyro[0]) - bias[0]
    w1 = 0.5 * (gyro[1] + last_gyro[1]) - bias[1]
    w2 = 0.5 * (gyro[2] + last_gyro[2]) - bias[2]
    last_gyro[:] = gyro
    _nb_quat_rotate(q, w0 * dt, w1 * dt, w2 * dt)
    phi = np.eye(6)
    phi[0, 1], phi[0, 2] = w2 * dt, -w1 * dt
    phi[1, 0], phi[1, 2] = -w2 * dt, w0 * dt
    phi[2, 0], phi[2, 1] = w1 * dt, -w0 * dt
    for i in range(3):
        phi[i, 3 + i] = -dt
    pp = phi @ p_att @ phi.T
    for i in range(3):
        pp[i, i] += par[_P_GYRO_NOISE] ** 2 * dt
        pp[3 + i, 3 + i] += par[_P_BIAS_WALK] ** 2 * dt
    p_att[:, :] = pp
    # position prediction with the trapezoidal specific force in NED
    rot = _nb_rotation(q)
    f_ned = rot @ accel
    for i in range(3):
        f_n[i] = 0.5 * (f_ned[i] + last_f_ned[i])
    f_n[2] += par[_P_GRAVITY]
    last_f_ned[:] = f_ned
    x_before[:] = x
    p_before[:, :] = p_pos
    _nb_propagate_position(x, p_pos, f_n, dt, par)
    # gravity direction (_correct_gravity)
    norm = math.sqrt(accel[0] ** 2 + accel[1] ** 2 + accel[2] ** 2)
    if norm < 1e-6:
        return _NB_GRAVITY_LEFT
    predicted = -rot[2, :]  # R^T [0, 0, -1]
    h = np.zeros((3, 6))
    h[0, 1], h[0, 2] = -predicted[2], predicted[1]
    h[1, 0], h[1, 2] = predicted[2], -predicted[0]
    h[2, 0], h[2, 1] = -predicted[1], predicted[0]
    innovation = accel / norm - predicted
    sigma = math.hypot(par[_P_ACCEL_NOISE], 2.0 * (norm - par[_P_GRAVITY])) / par[_P_GRAVITY]
    r = np.eye(3) * sigma**2
    nis, ok = _nb_attitude_update(q, bias, p_att, h, innovation, r, par[_P_GATE3])
    out[0] = nis
    out[1:4] = innovation
    if not ok:
        return _NB_GRAVITY_LEFT
    if not has_mag:
        return _NB_DONE
    # magnetometer heading (_mag_heading, _mag_heading_var, _correct_heading)
    rot = _nb_rotation(q)
    m_n = rot @ mag
    yaw = _nb_yaw(q)
    yaw_meas = _nb_wrap_pi(yaw - (math.atan2(m_n[1], m_n[0]) - par[_P_MAG_DECL]))
    horiz = max(math.hypot(m_n[0], m_n[1]), 1e-6)
    h1 = np.zeros((1, 6))
    h1[0, 0:3] = rot[2, :]
    innovation1 = np.array([_nb_wrap_pi(yaw_meas - yaw)])
    r1 = np.array([[(par[_P_MAG_NOISE] / horiz) ** 2]])
    nis, ok = _nb_attitude_update(q, bias, p_att, h1, innovation1, r1, par[_P_GATE1])
    out[4] = nis
    out[5] = innovation1[0]
    return _NB_DONE if ok else _NB_HEADING_LEFT


@numba.njit(cache=True)
def _nb_state(q: FloatArray, x: FloatArray, omega: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``StateEstimator.state``'s eta and nu."""
    rot = _nb_rotation(q)
    w, qx, qy, qz = q[0], q[1], q[2], q[3]
    eta = np.empty(6)
    eta[0:3] = x[0:3]
    eta[3] = math.atan2(2 * (w * qx + qy * qz), 1 - 2 * (qx * qx + qy * qy))
    eta[4] = math.asin(max(-1.0, min(1.0, 2 * (w * qy - qz * qx))))
    eta[5] = math.atan2(2 * (w * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    nu = np.empty(6)
    nu[0:3] = rot.T @ x[3:6]
    nu[3:6] = omega
    return eta, nu


# ---------------------------------------------------------------- the estimator

_SENSORS = ("imu", "accel", "mag", "pressure", "depth", "fix", "fix_yaw")


@dataclass(frozen=True)
class _PosEvent:
    """One position-KF event and the state before it (for replay after a late measurement)."""

    t_s: float
    kind: str
    args: tuple[Any, ...]
    x_before: FloatArray
    p_before: FloatArray


@dataclass
class _Stats:
    accepted: dict[str, int] = field(default_factory=lambda: dict.fromkeys(_SENSORS, 0))
    rejected: dict[str, int] = field(default_factory=lambda: dict.fromkeys(_SENSORS, 0))
    nis: dict[str, float] = field(default_factory=dict)
    innovation: dict[str, FloatArray] = field(default_factory=dict)
    last_t_s: dict[str, float] = field(default_factory=dict)
    #: rejections in a row per sensor, and how often the covariance was re-opened for one
    rejects_in_row: dict[str, int] = field(default_factory=dict)
    recoveries: dict[str, int] = field(default_factory=dict)
    late: dict[str, int] = field(default_factory=dict)
    invalid: int = 0


class StateEstimator:
    """Attitude MEKF + depth + position/velocity KF behind one step-style interface.

    Feed samples in time order with :meth:`update_imu`, :meth:`update_pressure`,
    :meth:`update_fix` (or :meth:`handle_message` for decoded pymavlink messages);
    read :meth:`state` and :meth:`health`. Bad samples (NaN, wrong shape) are
    counted and dropped, never raised: the link may carry garbage (DESIGN sec. 11).
    ``fast=False`` runs the numpy reference equations only (the numba kernels, default,
    compute the same to rounding: checked to 1e-10 in ``tests/test_estimation.py``).
    """

    _NIS_ALPHA = 0.05

    def __init__(self, config: EstimatorConfig | None = None, *, fast: bool = True) -> None:
        self.config = config if config is not None else EstimatorConfig()
        c = self.config
        mag = np.asarray(c.mag_ned_gauss, dtype=np.float64)
        self._mag_declination_rad = math.atan2(mag[1], mag[0])
        self.fast = fast
        par = np.zeros(14)
        par[_P_GYRO_NOISE] = c.gyro_noise_rad_s
        par[_P_BIAS_WALK] = c.gyro_bias_walk_rad_s2
        par[_P_ACCEL_NOISE] = c.accel_noise_m_s2
        par[_P_VEL_WALK] = c.velocity_walk_m_s2
        par[_P_VEL_WALK_Z] = c.vertical_velocity_walk_m_s2
        par[_P_ACCEL_NOISE_INT] = c.accel_noise_m_s2 / math.sqrt(c.accel_mean_of)
        par[_P_ACCEL_MEAN] = 1.0 if c.accel_interval_mean else 0.0
        par[_P_ACCEL_T] = c.accel_interval_s
        par[_P_ACCEL_BIAS_WALK] = c.accel_bias_walk_m_s3
        par[_P_GRAVITY] = c.gravity_m_s2
        par[_P_GATE3] = c.gate_3dof
        par[_P_GATE1] = c.gate_1dof
        par[_P_MAG_DECL] = self._mag_declination_rad
        par[_P_MAG_NOISE] = c.mag_noise_gauss
        self._par = par
        self._g_ned = np.array([0.0, 0.0, c.gravity_m_s2])
        self._p0_pa: float | None = c.surface_pressure_pa
        self._p0_samples: list[float] = []
        # p0 refinement from (pressure, camera fix) pairs: the offsets so far, the unpaired samples
        self._p0_pairs: list[float] = []
        self._p0_refining = c.surface_pressure_pa is None and c.surface_refine_pairs > 0
        self._unpaired_pressure: tuple[float, float] | None = None
        self._unpaired_fix_z: tuple[float, float] | None = None
        self._stats = _Stats()
        # attitude MEKF: nominal q, bias b; error-state covariance (6x6)
        self._q: FloatArray | None = None
        self._bias = np.zeros(3)
        self._p_att = np.diag([c.attitude_init_rad**2] * 3 + [c.gyro_bias_init_rad_s**2] * 3)
        self._last_imu_t: float | None = None
        self._omega = np.zeros(3)
        self._last_gyro: FloatArray | None = None
        self._last_f_ned: FloatArray | None = None
        # position KF: [p(3), v(3), accel bias NED (3)]
        self._x = np.zeros(9)
        self._p_pos = np.diag([1e4] * 2 + [1e2] + [1.0] * 3 + [0.1**2] * 3)
        self._position_known = False
        self._history: deque[_PosEvent] = deque()
        self._t_s = 0.0

    # ------------------------------------------------------------ inputs

    def handle_message(self, msg: Any, t_s: float | None = None) -> bool:
        """Feed a decoded pymavlink message; True when it was a sensor message used.

        ``t_s`` overrides the message's own timestamp (time_boot_ms / usec), for
        callers that put every stream on one clock.
        """
        kind = msg.get_type()
        if kind in ("SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3"):
            self.update_imu(imu_from_scaled_imu(msg, t_s))
        elif kind == "HIGHRES_IMU":
            self.update_imu(imu_from_highres_imu(msg, t_s))
        elif kind in ("SCALED_PRESSURE", "SCALED_PRESSURE2", "SCALED_PRESSURE3"):
            self.update_pressure(pressure_from_scaled_pressure(msg, t_s))
        elif kind == "VISION_POSITION_ESTIMATE":
            self.update_fix(fix_from_vision_position_estimate(msg, t_s))
        elif kind == "ATT_POS_MOCAP":
            self.update_fix(fix_from_att_pos_mocap(msg, t_s))
        else:
            return False
        return True

    def update_imu(self, sample: ImuSample) -> None:
        """Propagate attitude and position with one IMU sample, then correct with it."""
        gyro = np.asarray(sample.gyro_rad_s, dtype=np.float64)
        accel = np.asarray(sample.accel_m_s2, dtype=np.float64)
        # (math on the 3 values: np.isfinite + np.all cost ~5 us a vector, most of the check)
        if (
            gyro.shape != (3,)
            or accel.shape != (3,)
            or not (math.isfinite(sample.t_s) and _all_finite(gyro) and _all_finite(accel))
        ):
            self._stats.invalid += 1
            return
        mag = None
        if sample.mag_gauss is not None:
            mag = np.asarray(sample.mag_gauss, dtype=np.float64)
            if mag.shape != (3,) or not _all_finite(mag) or float(mag @ mag) == 0.0:
                mag = None
        if self._last_imu_t is not None and sample.t_s <= self._last_imu_t:
            self._stats.invalid += 1  # duplicate or out of order
            return
        self._stats.accepted["imu"] += 1
        self._stats.last_t_s["imu"] = sample.t_s
        if self._q is None:
            if not self._initialise_attitude(accel, mag):
                self._stats.invalid += 1
                return
            self._last_imu_t = sample.t_s
            self._t_s = sample.t_s
            self._omega = gyro - self._bias
            self._last_gyro = gyro.copy()  # owned: the fast path updates it in place
            assert self._q is not None
            self._last_f_ned = rotation_from_quat(self._q) @ accel
            return
        assert self._last_imu_t is not None
        dt = sample.t_s - self._last_imu_t
        self._last_imu_t = sample.t_s
        if dt > self.config.max_imu_dt_s:
            _log.warning("IMU gap of %.3f s: prediction restarted", dt)
            dt = self.config.max_imu_dt_s
        if self.fast and self._last_gyro is not None and self._last_f_ned is not None:
            self._update_imu_fast(gyro, accel, mag, dt, sample.t_s)  # (the kernel does the interval mean)
            self._omega = gyro - self._bias
            self._t_s = sample.t_s
            return
        if self.config.accel_interval_mean and self._last_f_ned is not None:
            self._last_f_ned = self._interval_mean_f_ned(accel, dt)
        # Trapezoidal integration over [t_prev, t]: the telemetry IMU stream is a point
        # sample at 20 Hz or so, and the mean of the two ends halves the error of the
        # rectangle rule on a rotating vehicle.
        gyro_mid = 0.5 * (gyro + self._last_gyro) if self._last_gyro is not None else gyro
        self._last_gyro = gyro.copy()
        self._predict_attitude(gyro_mid, dt)
        f_ned = rotation_from_quat(self._q) @ accel
        f_mid = 0.5 * (f_ned + self._last_f_ned) if self._last_f_ned is not None else f_ned
        self._last_f_ned = f_ned
        self._predict_position(f_mid, dt, sample.t_s)
        self._correct_gravity(accel)
        if mag is not None:
            self._correct_heading(self._mag_heading(mag), self._mag_heading_var(mag), "mag")
        self._omega = gyro - self._bias
        self._t_s = sample.t_s

    def _interval_mean_f_ned(self, accel: FloatArray, dt: float) -> FloatArray:
        """The ``last_f_ned`` that makes the step's trapezoid 0.5 (f_new + last) integrate an interval mean.

        The mean covers the last T = ``accel_interval_s`` (the whole step when T is 0 or longer): over
        [t - T, t] the mean itself and, over a gap before it (a lost message), the trapezoid of the
        previous mean and this one. With T = dt this is the rectangle rule at both ends' attitudes,
        0.5 (R_prev + R_new) a_mean. (The fast path's kernel does the same in place.)
        """
        assert self._q is not None and self._last_f_ned is not None
        c = self.config
        f_cur = rotation_from_quat(self._q) @ accel
        t_mean = dt if c.accel_interval_s <= 0.0 else min(c.accel_interval_s, dt)
        gap = dt - t_mean
        if gap > 1e-6:  # (not the rounding of a step on the grid)
            f_target = (gap * 0.5 * (self._last_f_ned + f_cur) + t_mean * f_cur) / dt
            return 2.0 * f_target - f_cur
        return f_cur

    def _update_imu_fast(self, gyro: FloatArray, accel: FloatArray, mag: FloatArray | None, dt: float,
                         t_s: float) -> None:  # fmt: skip
        """:meth:`update_imu`'s filter steps through the numba kernel; gated corrections by the reference."""
        assert self._q is not None and self._last_gyro is not None and self._last_f_ned is not None
        x_before, p_before, f_n, out = np.empty(9), np.empty((9, 9)), np.empty(3), np.empty(6)
        code = _nb_imu_update(
            self._q, self._bias, self._p_att, self._x, self._p_pos, self._last_gyro, self._last_f_ned,
            gyro, accel, mag if mag is not None else np.zeros(3), mag is not None, dt, self._par,
            x_before, p_before, f_n, out,
        )  # fmt: skip
        self._history.append(_PosEvent(t_s, "predict", (f_n, dt), x_before, p_before))
        horizon = t_s - self.config.history_s
        while self._history and self._history[0].t_s < horizon:
            self._history.popleft()
        if code == _NB_GRAVITY_LEFT:  # gated out or degenerate: the reference decides (and counts)
            self._correct_gravity(accel)
            if mag is not None:
                self._correct_heading(self._mag_heading(mag), self._mag_heading_var(mag), "mag")
            return
        self._accepted("accel", out[1:4], float(out[0]))
        if mag is None:
            return
        if code == _NB_HEADING_LEFT:
            self._correct_heading(self._mag_heading(mag), self._mag_heading_var(mag), "mag")
        else:
            self._accepted("mag", out[4:5], float(out[4]))

    def _accepted(self, name: str, innovation: FloatArray, nis: float) -> None:
        """Book-keeping of a correction the fast path applied (as :meth:`_attitude_update` does)."""
        self._record(name, innovation, nis)
        self._stats.rejects_in_row[name] = 0
        self._stats.accepted[name] += 1

    def update_pressure(self, sample: PressureSample) -> None:
        """Correct depth with an absolute pressure sample (Pa); the first ones set p0."""
        p = sample.pressure_pa
        if not (math.isfinite(p) and math.isfinite(sample.t_s)) or p <= 0.0:
            self._stats.invalid += 1
            return
        self._stats.accepted["pressure"] += 1
        self._stats.last_t_s["pressure"] = sample.t_s
        c = self.config
        if self._p0_pa is None:
            # Surface pressure at start: when the camera sees the vehicle, referenced to its
            # depth (the vehicle need not start at the surface); with a camera expected
            # (require_fix) nothing is taken before its first fix; without one the vehicle
            # is taken to be at the surface.
            if c.require_fix and not self._position_known:
                return
            z0 = self._x[2] if self._position_known else 0.0
            self._p0_samples.append(p - c.water_density_kg_m3 * c.gravity_m_s2 * z0)
            if len(self._p0_samples) >= c.surface_samples:
                self._p0_pa = float(np.mean(self._p0_samples))
                _log.info("surface pressure taken: %.1f Pa", self._p0_pa)
                if self._position_known:  # referenced to the camera: these samples are pairs too
                    self._p0_pairs = list(self._p0_samples)
            return
        if self._p0_refining:
            fix = self._unpaired_fix_z
            if fix is not None and abs(sample.t_s - fix[0]) <= c.surface_pair_s:
                self._refine_p0(sample.t_s, p, fix[0], fix[1])
            else:
                self._unpaired_pressure = (sample.t_s, p)
        depth_m = (p - self._p0_pa) / (c.water_density_kg_m3 * c.gravity_m_s2)
        var = (c.pressure_noise_pa / (c.water_density_kg_m3 * c.gravity_m_s2)) ** 2 / c.pressure_mean_of
        h = np.zeros((1, 9))
        h[0, 2] = 1.0
        self._position_measurement(sample.t_s, h, np.array([depth_m]), np.array([[var]]), "depth")

    def _refine_p0(self, t_p: float, p: float, t_fix: float, z_fix: float) -> None:
        """One (pressure, camera depth) pair into the running mean of p0; frozen after enough pairs."""
        c = self.config
        z_at_p = z_fix + self._x[5] * (t_p - t_fix)  # the camera's depth carried to the pressure's time
        self._p0_pairs.append(p - c.water_density_kg_m3 * c.gravity_m_s2 * z_at_p)
        self._p0_pa = float(np.mean(self._p0_pairs))
        self._unpaired_pressure = self._unpaired_fix_z = None
        if len(self._p0_pairs) >= c.surface_refine_pairs:
            self._p0_refining = False
            _log.info("surface pressure refined over %d camera fixes: %.1f Pa", len(self._p0_pairs),
                      self._p0_pa)  # fmt: skip

    def update_fix(self, fix: PositionFix) -> None:
        """Correct position with a pool-camera fix (NED, m)."""
        pos = np.asarray(fix.position_m, dtype=np.float64)
        if pos.shape != (3,) or not (np.all(np.isfinite(pos)) and math.isfinite(fix.t_s)):
            self._stats.invalid += 1
            return
        self._stats.last_t_s["fix"] = fix.t_s
        accepted_before = self._stats.accepted["fix"]
        if not self._position_known:
            self._x[0:3] = pos
            self._p_pos[0:3, 0:3] = _I3 * self.config.fix_noise_m**2
            self._position_known = True
            if self._p0_pa is None:
                self._p0_samples.clear()  # taken as at the surface: referenced to the camera instead
            self._stats.accepted["fix"] += 1
        else:
            # (a writable copy: the kernels are compiled for writable arrays, a read-only one
            # would compile a second variant of them, ~5 s once)
            h = _H_FIX.copy()
            self._position_measurement(fix.t_s, h, np.array(pos), _I3 * self.config.fix_noise_m**2, "fix")
        if self._p0_refining and self._p0_pa is not None and self._stats.accepted["fix"] > accepted_before:
            press = self._unpaired_pressure
            if press is not None and abs(press[0] - fix.t_s) <= self.config.surface_pair_s:
                self._refine_p0(press[0], press[1], fix.t_s, float(pos[2]))
            else:
                self._unpaired_fix_z = (fix.t_s, float(pos[2]))
        if self.config.fuse_fix_yaw and fix.yaw_rad is not None and math.isfinite(fix.yaw_rad):
            if self._q is not None:
                self._correct_heading(fix.yaw_rad, self.config.fix_yaw_noise_rad**2, "fix_yaw")

    def set_surface_pressure(self, pressure_pa: float | None) -> None:
        """Set p0 (Pa), or with None take it again from the next samples."""
        if pressure_pa is not None and not (math.isfinite(pressure_pa) and pressure_pa > 0.0):
            raise EstimationError(f"surface pressure must be finite and > 0, got {pressure_pa}")
        self._p0_pa = pressure_pa
        self._p0_samples = []
        self._p0_pairs = []
        self._p0_refining = pressure_pa is None and self.config.surface_refine_pairs > 0
        self._unpaired_pressure = self._unpaired_fix_z = None

    # ------------------------------------------------------------ outputs

    @property
    def time_s(self) -> float | None:
        """The filter's time: that of the last IMU sample used (None before the first); cheap."""
        return self._t_s if self._q is not None else None

    @property
    def initialised(self) -> bool:
        """True once the attitude has been initialised from the first IMU sample."""
        return self._q is not None

    @property
    def quaternion(self) -> FloatArray:
        """The attitude quaternion [w, x, y, z] (body to NED)."""
        if self._q is None:
            raise EstimationError("no IMU sample yet: attitude unknown")
        return self._q.copy()

    def state(self) -> VehicleState:
        """The estimate as the controllers' :class:`VehicleState` at the last IMU time."""
        if self._q is None:
            raise EstimationError("no IMU sample yet: state unknown")
        if self.fast:
            eta_nb, nu_nb = _nb_state(self._q, self._x, self._omega)
            return VehicleState(t_s=self._t_s, eta=eta_nb, nu=nu_nb)
        r = rotation_from_quat(self._q)
        eta = np.concatenate([self._x[0:3], euler_from_quat(self._q)])
        nu = np.concatenate([r.T @ self._x[3:6], self._omega])
        return VehicleState(t_s=self._t_s, eta=eta, nu=nu)

    def predict(self, t_s: float, max_horizon_s: float = 0.2) -> VehicleState:
        """The state extrapolated to ``t_s`` (latency compensation), without changing the filter.

        Constant acceleration for position/velocity (the last specific force in NED, less
        the bias), constant body rates for attitude; at most ``max_horizon_s`` ahead, and
        never backwards (an earlier ``t_s`` returns :meth:`state`).
        """
        if self._q is None:
            raise EstimationError("no IMU sample yet: state unknown")
        dt = min(max(t_s - self._t_s, 0.0), max_horizon_s)
        if dt == 0.0:
            return self.state()
        f_ned = self._last_f_ned if self._last_f_ned is not None else -self._g_ned
        a_n = f_ned + self._g_ned - self._x[6:9]
        pos = self._x[0:3] + self._x[3:6] * dt + 0.5 * a_n * dt * dt
        vel = self._x[3:6] + a_n * dt
        q = _quat_mul(self._q, _quat_exp(self._omega * dt))
        q /= np.linalg.norm(q)
        r = rotation_from_quat(q)
        eta = np.concatenate([pos, euler_from_quat(q)])
        return VehicleState(t_s=self._t_s + dt, eta=eta, nu=np.concatenate([r.T @ vel, self._omega]))

    def health(self, now_s: float) -> EstimatorHealth:
        """Ages of the streams seen at ``now_s``, NIS averages, rejections and a verdict."""
        c = self.config
        s = self._stats
        ages: dict[str, float] = {
            k: now_s - s.last_t_s[k] for k in ("imu", "pressure", "fix") if k in s.last_t_s
        }
        reasons: list[str] = []
        limits = {"imu": c.imu_timeout_s, "pressure": c.pressure_timeout_s}
        if c.require_fix or "fix" in s.last_t_s:
            limits["fix"] = c.fix_timeout_s
        for name, limit in limits.items():
            age = ages.get(name, math.inf)
            if age > limit:
                reasons.append(f"{name} stale ({age:.2f} s > {limit:.2f} s)")
        if self._q is None:
            reasons.append("attitude not initialised")
        if self._p0_pa is None:
            reasons.append("surface pressure not taken yet")
        for name, dim in (("accel", 3), ("depth", 1), ("fix", 3), ("mag", 1)):
            nis = s.nis.get(name)
            if nis is not None and nis > 5.0 * dim:
                reasons.append(f"{name} innovations too large (NIS {nis:.1f} for {dim} dof)")
        att_std = np.sqrt(np.diag(self._p_att)[0:3])
        return EstimatorHealth(
            t_s=now_s,
            ok=not reasons,
            reasons=tuple(reasons),
            age_s=ages,
            nis=dict(s.nis),
            innovation={k: v.copy() for k, v in s.innovation.items()},
            accepted=dict(s.accepted),
            rejected=dict(s.rejected),
            invalid=s.invalid,
            late=dict(s.late),
            surface_pressure_pa=self._p0_pa,
            gyro_bias_rad_s=self._bias.copy(),
            attitude_std_rad=att_std,
            position_std_m=np.sqrt(np.diag(self._p_pos)[0:3]),
        )

    # ------------------------------------------------------------ attitude MEKF

    def _initialise_attitude(self, accel: FloatArray, mag: FloatArray | None) -> bool:
        """Solve Wahba's problem (scipy's align_vectors) on gravity and, if any, the field."""
        if float(accel @ accel) < (0.5 * self.config.gravity_m_s2) ** 2:
            return False
        up_b = accel / np.linalg.norm(accel)  # specific force at rest points up (-z body)
        up_n = np.array([0.0, 0.0, -1.0])
        if mag is None:
            rot, _ = Rotation.align_vectors([up_n], [up_b])
        else:
            # horizontal field direction in NED from the declination; body field as measured
            north_n = np.array(
                [math.cos(self._mag_declination_rad), math.sin(self._mag_declination_rad), 0.0]
            )
            m_b = mag - (mag @ up_b) * up_b  # horizontal part in body axes
            if float(m_b @ m_b) == 0.0:
                rot, _ = Rotation.align_vectors([up_n], [up_b])
            else:
                rot, _ = Rotation.align_vectors(
                    [up_n, north_n], [up_b, m_b / np.linalg.norm(m_b)], weights=[np.inf, 1.0]
                )
        x, y, z, w = rot.as_quat()
        self._q = np.array([w, x, y, z])
        if mag is None:
            # no heading reference yet: yaw unknown (pi rad std about NED z), so the first
            # heading measurement (camera yaw, a later magnetometer) is accepted, not gated out
            r_nb = rotation_from_quat(self._q)
            a = self.config.attitude_init_rad
            self._p_att[0:3, 0:3] = r_nb.T @ np.diag([a * a, a * a, math.pi**2]) @ r_nb
        return True

    def _predict_attitude(self, gyro: FloatArray, dt: float) -> None:
        assert self._q is not None
        c = self.config
        omega = gyro - self._bias
        self._q = _quat_mul(self._q, _quat_exp(omega * dt))
        self._q /= np.linalg.norm(self._q)
        phi = _I6.copy()
        phi[0:3, 0:3] -= _skew(omega) * dt
        phi[0:3, 3:6] = -_I3 * dt
        q_d = np.diag([c.gyro_noise_rad_s**2 * dt] * 3 + [c.gyro_bias_walk_rad_s2**2 * dt] * 3)
        self._p_att = phi @ self._p_att @ phi.T + q_d

    def _apply_attitude_correction(self, dx: FloatArray) -> None:
        assert self._q is not None
        self._q = _quat_mul(self._q, _quat_exp(dx[0:3]))
        self._q /= np.linalg.norm(self._q)
        self._bias = self._bias + dx[3:6]

    def _attitude_update(
        self, h: FloatArray, innovation: FloatArray, r: FloatArray, gate: float, name: str
    ) -> bool:
        p = self._p_att
        s = h @ p @ h.T + r
        try:
            s_inv = np.linalg.inv(s)
        except np.linalg.LinAlgError:
            self._stats.rejected[name] += 1
            return False
        nis = float(innovation @ s_inv @ innovation)
        self._record(name, innovation, nis)
        if nis > gate:
            if not self._persistent_reject(name):
                return False
            p, s_inv = self._reopen(p, h, r, innovation, gate)
            self._p_att = p
        self._stats.rejects_in_row[name] = 0
        k = p @ h.T @ s_inv
        i_kh = _I6 - k @ h
        self._p_att = i_kh @ p @ i_kh.T + k @ r @ k.T  # Joseph form: stays symmetric positive
        self._apply_attitude_correction(k @ innovation)
        self._stats.accepted[name] += 1
        return True

    def _correct_gravity(self, accel: FloatArray) -> None:
        """Accelerometer as a gravity-direction sensor, noise inflated by dynamic acceleration."""
        assert self._q is not None
        c = self.config
        norm = float(np.linalg.norm(accel))
        if norm < 1e-6:
            self._stats.rejected["accel"] += 1
            return
        r_bn = rotation_from_quat(self._q).T
        predicted = r_bn @ np.array([0.0, 0.0, -1.0])  # unit specific force direction at rest
        measured = accel / norm
        # body-frame error d: R_true^T v = R^T v + [R^T v x] d (Markley & Crassidis eq. 6.49 form)
        h = np.hstack([_skew(predicted), np.zeros((3, 3))])
        dyn = norm - c.gravity_m_s2
        sigma = math.hypot(c.accel_noise_m_s2, 2.0 * dyn) / c.gravity_m_s2
        self._attitude_update(h, measured - predicted, _I3 * sigma**2, c.gate_3dof, "accel")

    def _mag_heading(self, mag: FloatArray) -> float:
        """Tilt-compensated heading (rad) of the measured field, minus the declination."""
        assert self._q is not None
        m_n = rotation_from_quat(self._q) @ mag
        field_yaw = math.atan2(m_n[1], m_n[0])  # the field's direction seen in NED with our yaw
        yaw = euler_from_quat(self._q)[2]
        # field_yaw = declination + (our yaw - true yaw): the true yaw follows
        return _wrap_pi(yaw - (field_yaw - self._mag_declination_rad))

    def _mag_heading_var(self, mag: FloatArray) -> float:
        assert self._q is not None
        m_n = rotation_from_quat(self._q) @ mag
        horiz = max(math.hypot(m_n[0], m_n[1]), 1e-6)
        return (self.config.mag_noise_gauss / horiz) ** 2

    def _correct_heading(self, yaw_meas_rad: float, var: float, name: str) -> None:
        """Scalar heading update: yaw changes by e_z . (R d) for a body-frame error d."""
        assert self._q is not None
        r_nb = rotation_from_quat(self._q)
        h = np.zeros((1, 6))
        h[0, 0:3] = r_nb[2, :]
        yaw = euler_from_quat(self._q)[2]
        innovation = np.array([_wrap_pi(yaw_meas_rad - yaw)])
        self._attitude_update(h, innovation, np.array([[var]]), self.config.gate_1dof, name)

    # ------------------------------------------------------------ position KF

    # Measurements (camera fixes, depth) are stamped with the time they were taken and
    # may arrive after IMU samples taken later (camera latency, different rates). The
    # KF keeps a short history of its events with the state before each; a late
    # measurement rewinds to its time, is applied there, and the later events are
    # replayed ("retrodiction"), so latency costs no accuracy within the window.

    def _predict_position(self, f_ned: FloatArray, dt: float, t_s: float) -> None:
        """Predict with the specific force in NED (the vehicle's accel bias still in it)."""
        f_n = f_ned + self._g_ned  # a_NED + accel bias (NED)
        self._history.append(_PosEvent(t_s, "predict", (f_n, dt), self._x.copy(), self._p_pos.copy()))
        horizon = t_s - self.config.history_s
        while self._history and self._history[0].t_s < horizon:
            self._history.popleft()
        self._propagate_position(f_n, dt)

    def _position_measurement(
        self, t_s: float, h: FloatArray, z: FloatArray, r: FloatArray, name: str
    ) -> None:
        """Apply a position-KF measurement at its own time, replaying later events."""
        hist = self._history
        if not hist or t_s >= hist[-1].t_s:
            hist.append(_PosEvent(t_s, "update", (h, z, r, name), self._x.copy(), self._p_pos.copy()))
            self._correct_position(h, z, r, name)
            return
        if t_s < hist[0].t_s:
            self._stats.late[name] = self._stats.late.get(name, 0) + 1  # older than the window
            self._correct_position(h, z, r, name)
            return
        idx = next(i for i, e in enumerate(hist) if e.t_s > t_s)
        later = [hist[i] for i in range(idx, len(hist))]
        for _ in later:
            hist.pop()
        self._x, self._p_pos = later[0].x_before.copy(), later[0].p_before.copy()
        hist.append(_PosEvent(t_s, "update", (h, z, r, name), self._x.copy(), self._p_pos.copy()))
        self._correct_position(h, z, r, name)
        for e in later:
            hist.append(_PosEvent(e.t_s, e.kind, e.args, self._x.copy(), self._p_pos.copy()))
            if e.kind == "predict":
                self._propagate_position(*e.args)
            else:
                h_e, z_e, r_e, name_e = e.args
                self._correct_position(h_e, z_e, r_e, name_e, replay=True)

    def _propagate_position(self, f_n: FloatArray, dt: float) -> None:
        if self.fast:
            _nb_propagate_position(self._x, self._p_pos, f_n, dt, self._par)
            return
        c = self.config
        a_n = f_n - self._x[6:9]
        x = self._x
        x[0:3] += x[3:6] * dt + 0.5 * a_n * dt * dt
        x[3:6] += a_n * dt
        f = _I9.copy()
        f[0:3, 3:6] = _I3 * dt
        f[0:3, 6:9] = -_I3 * 0.5 * dt * dt
        f[3:6, 6:9] = -_I3 * dt
        # one message's noise integrated over its step (a mean of accel_mean_of bus samples)
        noise = (c.accel_noise_m_s2 / math.sqrt(c.accel_mean_of) * dt) ** 2
        q_h = noise + c.velocity_walk_m_s2**2 * dt  # north, east
        q_z = noise + c.vertical_velocity_walk_m_s2**2 * dt  # down
        q_v = np.array([q_h, q_h, q_z])
        q_d = np.diag(np.concatenate([q_v * dt * dt / 3.0, q_v, [c.accel_bias_walk_m_s3**2 * dt] * 3]))
        self._p_pos = f @ self._p_pos @ f.T + q_d

    def _correct_position(
        self, h: FloatArray, z: FloatArray, r: FloatArray, name: str, replay: bool = False
    ) -> None:
        gate = self.config.gate_1dof if len(z) == 1 else self.config.gate_3dof
        if self.fast:
            nis_nb, innovation_nb, ok = _nb_correct_position(
                self._x, self._p_pos, h, z, r, gate, not self._position_known
            )
            if ok:
                if not replay:
                    self._accepted(name, innovation_nb, nis_nb)
                return
            # gated out (or singular): nothing changed; the reference below decides and counts
        p = self._p_pos
        innovation = z - h @ self._x
        s = h @ p @ h.T + r
        s_inv = np.linalg.inv(s)
        nis = float(innovation @ s_inv @ innovation)
        if not replay:
            self._record(name, innovation, nis)
        if nis > gate and self._position_known:
            if replay:
                return
            if not self._persistent_reject(name):
                return
            p, s_inv = self._reopen(p, h, r, innovation, gate)
            self._p_pos = p
        if not replay:
            self._stats.rejects_in_row[name] = 0
        k = p @ h.T @ s_inv
        i_kh = _I9 - k @ h
        self._p_pos = i_kh @ p @ i_kh.T + k @ r @ k.T
        self._x = self._x + k @ innovation
        if not replay:
            self._stats.accepted[name] += 1

    def _persistent_reject(self, name: str) -> bool:
        """Count a gated-out measurement; True when ``name`` has been rejected too often in a row."""
        s = self._stats
        s.rejected[name] += 1
        s.rejects_in_row[name] = s.rejects_in_row.get(name, 0) + 1
        if s.rejects_in_row[name] < self.config.max_consecutive_rejects:
            return False
        s.recoveries[name] = s.recoveries.get(name, 0) + 1
        _log.warning("%s rejected %d times in a row: covariance re-opened", name, s.rejects_in_row[name])
        return True

    @staticmethod
    def _reopen(
        p: FloatArray, h: FloatArray, r: FloatArray, innovation: FloatArray, gate: float
    ) -> tuple[FloatArray, FloatArray]:
        """Inflate ``p`` (x4 per round, at most 12 rounds) until the innovation passes the gate."""
        for _ in range(12):
            p = 4.0 * p
            s_inv: FloatArray = np.asarray(np.linalg.inv(h @ p @ h.T + r), dtype=np.float64)
            if float(innovation @ s_inv @ innovation) <= gate:
                break
        return p, s_inv

    def _record(self, name: str, innovation: FloatArray, nis: float) -> None:
        s = self._stats
        s.innovation[name] = innovation.copy()
        prev = s.nis.get(name)
        s.nis[name] = nis if prev is None else (1 - self._NIS_ALPHA) * prev + self._NIS_ALPHA * nis


def compile_kernels() -> float:
    """Compile (or load from numba's cache) the fast path's kernels now; returns the wall time (s).

    The first call of a numba kernel compiles it (tens of seconds on a clean checkout, a few
    tenths of a second from the cache); a caller with deadlines (``oat-gcs``) does it before
    it opens its links rather than on the first IMU sample.
    """
    import time

    t0 = time.perf_counter()
    est = StateEstimator(EstimatorConfig(surface_samples=1))
    g = STANDARD_GRAVITY_M_S2
    for i in range(4):
        t = 0.05 * i
        gyro, accel, mag = np.array([0.01, 0.0, 0.0]), np.array([0.0, 0.0, -g]), np.array([0.2, 0.0, 0.45])
        est.update_imu(ImuSample(t, gyro, accel, mag))
        est.update_pressure(PressureSample(t, 101_325.0 + 10.0 * i))
        est.update_fix(PositionFix(t - 0.06, np.zeros(3)))  # late: the replay path
        est.update_fix(PositionFix(t, np.zeros(3)))
    est.state()
    return time.perf_counter() - t0


# ---------------------------------------------------------------- perfect state


class PerfectState:
    """Pass a known state through (experiments only: the controller is told the truth).

    DESIGN section 2: a scenario that says "perfect state" hands the controller an
    explicit copy of the plant's state through this object; nothing else may.
    """

    def __init__(self, initial: VehicleState | None = None) -> None:
        _log.warning("PerfectState in use: the controller sees the true state (experiments only)")
        self._state = initial

    def update(self, state: VehicleState) -> None:
        """Replace the state with an explicit copy of ``state``."""
        self._state = VehicleState(
            t_s=float(state.t_s),
            eta=np.array(state.eta, dtype=np.float64),
            nu=np.array(state.nu, dtype=np.float64),
        )

    def state(self) -> VehicleState:
        """The last state given."""
        if self._state is None:
            raise EstimationError("PerfectState has not been given a state yet")
        return self._state

    def health(self, now_s: float) -> EstimatorHealth:
        """Always healthy once a state has been given; ages measured from its time."""
        known = self._state is not None
        age = now_s - self._state.t_s if self._state is not None else math.inf
        zeros = np.zeros(3)
        return EstimatorHealth(
            t_s=now_s,
            ok=known,
            reasons=() if known else ("no state given",),
            age_s={"truth": age},
            nis={},
            innovation={},
            accepted={},
            rejected={},
            invalid=0,
            surface_pressure_pa=None,
            gyro_bias_rad_s=zeros,
            attitude_std_rad=zeros,
            position_std_m=zeros,
        )
