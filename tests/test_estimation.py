"""Estimator tests on synthetic sensor streams built from a known analytic 6-DOF truth.

Noise figures (per sample; IMU at 20 Hz, the board's SCALED_IMU default SR0_RAW_SENS, one test at 50 Hz;
20 Hz pressure and camera):
- IMU: InvenSense MPU-9250 (datasheet PS-MPU-9250A-01 rev 1.1): gyro 0.01 deg/s/sqrt(Hz)
  -> ~1.3e-3 rad/s in a ~20 Hz bandwidth; accel 300 ug/sqrt(Hz) -> ~0.02 m/s^2; a
  residual gyro bias of a few tenths of a deg/s after the start-up calibration
  (the raw zero-rate offset is +-5 deg/s), a residual accel bias of ~5 mg;
  magnetometer (AK8963 inside) a few mgauss;
- pressure: MS5837-30BA / Bar30, 0.2 mbar resolution at OSR 8192 -> 20 Pa;
- camera: a pool camera of ~5 mm per axis.
Streams go through the MAVLink units and integer quantisation of SCALED_IMU.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink
from scipy.spatial.transform import Rotation

from groundstation.control_types import VehicleState
from groundstation.estimation import (
    STANDARD_GRAVITY_M_S2,
    EstimationError,
    EstimatorConfig,
    ImuSample,
    PerfectState,
    PositionFix,
    PressureSample,
    StateEstimator,
    euler_from_quat,
    fix_from_att_pos_mocap,
    fix_from_vision_position_estimate,
    imu_from_scaled_imu,
    pressure_from_scaled_pressure,
    quat_from_euler,
    rotation_from_quat,
)

F = NDArray[np.float64]

G = 9.80665  # the vehicle TOML's gravity is checked against this in test_vehicle_description
RHO = 997.05  # fresh water, 25 deg C (CRC Handbook)
P0 = 101_325.0  # standard atmosphere (Pa)
MAG_NED = np.array([0.2, 0.0, 0.45])  # gauss, a mid-latitude field (inclination ~66 deg)

GYRO_SIGMA = 1.3e-3
ACCEL_SIGMA = 0.02
MAG_SIGMA = 4e-3
PRESSURE_SIGMA = 20.0
FIX_SIGMA = 0.005


# ---------------------------------------------------------------- the truth


@dataclass(frozen=True)
class Motion:
    """A smooth analytic 6-DOF motion: sums of sines on position and Euler angles."""

    still_s: float = 10.0
    roll_amp_rad: float = math.radians(20.0)
    pitch_amp_rad: float = math.radians(15.0)
    yaw_amp_rad: float = math.radians(60.0)
    #: a heave wave on top (m, s): the depth-orientation mission's 5 s disturbance, 0 by default
    heave_wave_m: float = 0.0
    heave_period_s: float = 5.0

    def _ramp(self, t: F) -> tuple[F, F, F]:
        """Smooth start after the still period: s(t) with s, s', s'' (C2)."""
        tau = np.clip((t - self.still_s) / 5.0, 0.0, 1.0)
        s = tau**3 * (10 - 15 * tau + 6 * tau**2)
        ds = np.where((tau > 0) & (tau < 1), 30 * tau**2 * (1 - tau) ** 2 / 5.0, 0.0)
        dds = np.where((tau > 0) & (tau < 1), 60 * tau * (1 - tau) * (1 - 2 * tau) / 25.0, 0.0)
        return s, ds, dds

    def _signals(self, t: F) -> tuple[F, F, F]:
        """Six signals (x, y, z, roll, pitch, yaw) with first and second derivatives."""
        amp = np.array([1.5, 1.0, 0.4, self.roll_amp_rad, self.pitch_amp_rad, self.yaw_amp_rad])
        w = np.array([0.21, 0.17, 0.13, 0.45, 0.37, 0.11])
        ph = np.array([0.0, 0.5, 1.0, 0.3, 1.1, 0.0])
        base = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.4])
        dive = np.array([0.0, 0.0, 1.2, 0.0, 0.0, 0.0])  # at the surface while still, then down
        tt = (t - self.still_s)[:, None]
        sn, cs = np.sin(w * tt + ph), np.cos(w * tt + ph)
        f, df, ddf = amp * (sn - np.sin(ph)) + dive, amp * w * cs, -amp * w**2 * sn
        s, ds, dds = (a[:, None] for a in self._ramp(t))
        val = base + s * f
        der = ds * f + s * df
        der2 = dds * f + 2 * ds * df + s * ddf
        if self.heave_wave_m:
            wz = 2.0 * math.pi / self.heave_period_s
            arg = wz * (t - self.still_s)
            a, da, dda = (np.where(t > self.still_s, x, 0.0) for x in (
                self.heave_wave_m * np.sin(arg), self.heave_wave_m * wz * np.cos(arg),
                -self.heave_wave_m * wz * wz * np.sin(arg)))  # fmt: skip
            val[:, 2] += s[:, 0] * a
            der[:, 2] += ds[:, 0] * a + s[:, 0] * da
            der2[:, 2] += dds[:, 0] * a + 2 * ds[:, 0] * da + s[:, 0] * dda
        return val, der, der2

    def truth(self, t: F) -> tuple[F, F, F, F, F]:
        """Position (NED), velocity, acceleration, Euler angles and body rates at times ``t``."""
        val, der, der2 = self._signals(t)
        phi, th = val[:, 3], val[:, 4]
        dphi, dth, dpsi = der[:, 3], der[:, 4], der[:, 5]
        # body rates from Euler rates (Fossen eq. 2.28 inverted)
        p = dphi - dpsi * np.sin(th)
        q = dth * np.cos(phi) + dpsi * np.cos(th) * np.sin(phi)
        r = -dth * np.sin(phi) + dpsi * np.cos(th) * np.cos(phi)
        return val[:, 0:3], der[:, 0:3], der2[:, 0:3], val[:, 3:6], np.stack([p, q, r], axis=1)


def rotations(euler: F) -> Rotation:
    """Body-to-NED rotations of ZYX Euler rows [roll, pitch, yaw]."""
    return Rotation.from_euler("ZYX", euler[:, ::-1])


@dataclass(frozen=True)
class Streams:
    t_imu: F
    imu: list[ImuSample]
    pressure: list[PressureSample]
    fixes: list[PositionFix]
    motion: Motion


def make_streams(
    motion: Motion, duration_s: float, seed: int, imu_hz: float = 20.0, fix_hz: float = 20.0,
    pressure_hz: float = 20.0, accel_sigma: float = ACCEL_SIGMA,
) -> Streams:  # fmt: skip
    """Sensor streams with MPU-9250 / Bar30 / camera noise, quantised as SCALED_IMU carries them."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1.0 / imu_hz)
    _pos, _vel, acc, euler, rates = motion.truth(t)
    rot = rotations(euler)
    gyro_bias = np.radians([0.3, -0.2, 0.25])  # residual after start-up calibration
    accel_bias = np.array([0.04, -0.03, 0.05])  # ~5 mg
    gyro = rates + gyro_bias + rng.normal(0, GYRO_SIGMA, rates.shape)
    g_ned = np.array([0.0, 0.0, G])
    accel = rot.inv().apply(acc - g_ned) + accel_bias + rng.normal(0, accel_sigma, acc.shape)
    mag = rot.inv().apply(np.tile(MAG_NED, (len(t), 1))) + rng.normal(0, MAG_SIGMA, acc.shape)
    # the MAVLink path: int16 mG, mrad/s, mgauss
    accel = np.round(accel / (G * 1e-3)) * (G * 1e-3)
    gyro = np.round(gyro / 1e-3) * 1e-3
    mag = np.round(mag / 1e-3) * 1e-3
    imu = [ImuSample(float(t[i]), gyro[i], accel[i], mag[i]) for i in range(len(t))]

    t_p = np.arange(0.0, duration_s, 1.0 / pressure_hz) + 0.003
    depth = motion.truth(t_p)[0][:, 2]
    p = P0 + RHO * G * depth + rng.normal(0, PRESSURE_SIGMA, t_p.shape)
    pressure = [PressureSample(float(t_p[i]), float(p[i]), 20.0) for i in range(len(t_p))]

    t_f = np.arange(0.0, duration_s, 1.0 / fix_hz) + 0.007
    pos_f = motion.truth(t_f)[0] + rng.normal(0, FIX_SIGMA, (len(t_f), 3))
    fixes = [PositionFix(float(t_f[i]), pos_f[i]) for i in range(len(t_f))]
    return Streams(t, imu, pressure, fixes, motion)


def default_config(**changes: Any) -> EstimatorConfig:
    return EstimatorConfig(gravity_m_s2=G, water_density_kg_m3=RHO, mag_ned_gauss=tuple(MAG_NED), **changes)


def run(
    streams: Streams, config: EstimatorConfig | None = None, fix_latency_s: float = 0.0, fast: bool = True
) -> tuple[StateEstimator, list[VehicleState]]:
    """Feed all streams in arrival order (fixes ``fix_latency_s`` late); one state per IMU sample."""
    est = StateEstimator(config or default_config(), fast=fast)
    events: list[tuple[float, int, object]] = [(s.t_s, 0, s) for s in streams.imu]
    events += [(s.t_s, 1, s) for s in streams.pressure]
    events += [(s.t_s + fix_latency_s, 2, s) for s in streams.fixes]
    events.sort(key=lambda e: (e[0], e[1]))
    states: list[VehicleState] = []
    for _, kind, sample in events:
        if kind == 0:
            assert isinstance(sample, ImuSample)
            est.update_imu(sample)
            states.append(est.state())
        elif kind == 1:
            assert isinstance(sample, PressureSample)
            est.update_pressure(sample)
        else:
            assert isinstance(sample, PositionFix)
            est.update_fix(sample)
    return est, states


def errors(streams: Streams, states: list[VehicleState], after_s: float) -> dict[str, F]:
    """Attitude (geodesic, rad), depth, position and velocity errors after ``after_s``."""
    t = np.array([s.t_s for s in states])
    sel = t >= after_s
    t = t[sel]
    pos, vel, _acc, euler, rates = streams.motion.truth(t)
    eta = np.array([s.eta for s in states])[sel]
    nu = np.array([s.nu for s in states])[sel]
    rot_true = rotations(euler)
    rot_est = rotations(eta[:, 3:6])
    att = (rot_true.inv() * rot_est).magnitude()
    vel_body_true = rot_true.inv().apply(vel)
    return {
        "attitude": att,
        "depth": eta[:, 2] - pos[:, 2],
        "position": np.linalg.norm(eta[:, 0:3] - pos, axis=1),
        "velocity": np.linalg.norm(nu[:, 0:3] - vel_body_true, axis=1),
        "heave": nu[:, 2] - vel_body_true[:, 2],
        "rates": np.linalg.norm(nu[:, 3:6] - rates, axis=1),
    }


def rms(x: F) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


# ---------------------------------------------------------------- accuracy on known truth


@pytest.fixture(scope="module")
def nominal() -> tuple[Streams, StateEstimator, list[VehicleState]]:
    streams = make_streams(Motion(), duration_s=60.0, seed=1)
    est, states = run(streams)
    return streams, est, states


def test_attitude_rms_within_one_degree(nominal: tuple[Streams, StateEstimator, list[VehicleState]]) -> None:
    streams, _, states = nominal
    err = errors(streams, states, after_s=streams.motion.still_s)
    assert math.degrees(rms(err["attitude"])) <= 1.0
    assert math.degrees(float(np.max(err["attitude"]))) <= 3.0


def test_depth_rms_within_one_centimetre(nominal: tuple[Streams, StateEstimator, list[VehicleState]]) -> None:
    streams, _, states = nominal
    err = errors(streams, states, after_s=streams.motion.still_s)
    assert rms(err["depth"]) <= 0.01


def test_position_rms_within_two_centimetres(
    nominal: tuple[Streams, StateEstimator, list[VehicleState]],
) -> None:
    streams, _, states = nominal
    err = errors(streams, states, after_s=streams.motion.still_s)
    assert rms(err["position"]) <= 0.02
    # velocity and rates are outputs too: they must track, not just exist
    assert rms(err["velocity"]) <= 0.05
    assert rms(err["rates"]) <= math.radians(0.5)


def test_gyro_bias_is_learned(nominal: tuple[Streams, StateEstimator, list[VehicleState]]) -> None:
    _, est, _ = nominal
    bias = est.health(est.state().t_s).gyro_bias_rad_s
    np.testing.assert_allclose(bias, np.radians([0.3, -0.2, 0.25]), atol=np.radians(0.05))


def test_health_is_ok_and_nis_consistent(nominal: tuple[Streams, StateEstimator, list[VehicleState]]) -> None:
    _, est, _ = nominal
    h = est.health(est.state().t_s)
    assert h.ok, h.reasons
    assert h.surface_pressure_pa == pytest.approx(P0, abs=3 * PRESSURE_SIGMA)
    # a consistent filter's NIS averages about the measurement dimension
    assert 0.2 < h.nis["fix"] < 3 * 3
    assert 0.1 < h.nis["depth"] < 3 * 1
    assert h.accepted["fix"] > 0.99 * 60 * 20 - 2


def test_heave_velocity_at_the_wire_rates_is_good_to_a_few_mm_per_second() -> None:
    """The body heave velocity the depth controller acts on (issue 6), at the board's default
    streams: SCALED_IMU 20 Hz, SCALED_PRESSURE 10 Hz, camera 20 Hz; near level with a 5 s heave
    wave, and the plant's accelerometer noise (hil/sensors.py: 300 ug/sqrt(Hz) x sqrt(92 Hz)).

    An attitude error tilts gravity sideways (first order) but not vertically (second order):
    the vertical velocity walk is 10x smaller than the horizontal one. With it isotropic (the old
    tuning, and the accelerometer's per-sample noise taken as a density) heave was 10 mm/s RMS.
    """
    motion = Motion(roll_amp_rad=math.radians(3.0), pitch_amp_rad=math.radians(3.0), heave_wave_m=0.05)
    streams = make_streams(motion, duration_s=60.0, seed=12, pressure_hz=10.0, accel_sigma=0.028)
    _, states = run(streams)
    err = errors(streams, states, after_s=motion.still_s)
    assert rms(err["heave"]) <= 0.007
    assert rms(err["depth"]) <= 0.003
    _, isotropic = run(streams, default_config(vertical_velocity_walk_m_s2=0.05))
    assert rms(errors(streams, isotropic, after_s=motion.still_s)["heave"]) > 1.5 * rms(err["heave"])


def test_surface_pressure_taken_from_one_sample_is_refined_against_the_camera() -> None:
    """Lockstep takes p0 from one pressure sample referenced to one camera fix (the board holds its
    first sample): that fix's error would stay in every depth. Later (pressure, fix) pairs refine it.
    """
    motion = Motion(still_s=5.0)
    streams = make_streams(motion, duration_s=30.0, seed=21)
    first = streams.fixes[0]
    off = PositionFix(first.t_s, first.position_m + np.array([0.0, 0.0, 0.015]))  # a 3 sigma fix
    biased = Streams(streams.t_imu, streams.imu, streams.pressure, [off, *streams.fixes[1:]], motion)
    est, refined = run(biased, default_config(surface_samples=1, require_fix=True))  # as oat-gcs
    _, frozen = run(biased, default_config(surface_samples=1, require_fix=True, surface_refine_pairs=0))
    bias_refined = float(np.mean(errors(biased, refined, after_s=15.0)["depth"]))
    bias_frozen = float(np.mean(errors(biased, frozen, after_s=15.0)["depth"]))
    assert abs(bias_refined) < 1e-3
    assert bias_frozen > 3e-3  # the first fix's error, less what the camera pulls back
    assert est.health(30.0).surface_pressure_pa == pytest.approx(P0, abs=RHO * G * 1e-3)


def test_late_camera_fixes_are_applied_at_their_own_time() -> None:
    """A pool camera's ~100 ms latency: fixes arrive after five newer IMU samples."""
    streams = make_streams(Motion(), duration_s=25.0, seed=7)
    _, on_time = run(streams)
    est, late = run(streams, fix_latency_s=0.1)
    _, naive = run(streams, default_config(history_s=1e-3), fix_latency_s=0.1)
    e_on = rms(errors(streams, on_time, after_s=10.0)["position"])
    e_late = rms(errors(streams, late, after_s=10.0)["position"])
    e_naive = rms(errors(streams, naive, after_s=10.0)["position"])
    assert e_late <= 0.02
    assert e_late < 1.5 * e_on  # retrodiction recovers the on-time accuracy
    assert e_naive > 3.0 * e_late  # applied at arrival, the same fixes do clearly worse
    assert est.health(est.state().t_s).late.get("fix", 0) == 0


def test_camera_yaw_replaces_a_missing_magnetometer() -> None:
    """No magnetometer (a steel-reinforced pool): the camera's yaw keeps heading, gyro drift does not."""
    streams = make_streams(Motion(), duration_s=40.0, seed=8)
    rng = np.random.default_rng(11)
    _, _, _, euler, _ = streams.motion.truth(np.array([f.t_s for f in streams.fixes]))
    yaw_noise = math.radians(1.0)
    fixes = [
        PositionFix(f.t_s, f.position_m, float(euler[i, 2] + rng.normal(0.0, yaw_noise)))
        for i, f in enumerate(streams.fixes)
    ]
    no_mag = [ImuSample(s.t_s, s.gyro_rad_s, s.accel_m_s2, None) for s in streams.imu]
    blind = Streams(streams.t_imu, no_mag, streams.pressure, fixes, streams.motion)
    est, with_yaw = run(blind, default_config(fuse_fix_yaw=True, fix_yaw_noise_rad=yaw_noise))
    # initialised without a heading, the first camera yaw is taken at once, not gated out
    # (a 99.9 % gate still drops the odd 3-sigma sample: about one in a thousand)
    assert est.health(est.state().t_s).rejected["fix_yaw"] <= 0.005 * len(fixes)
    first_fix = next(i for i, s in enumerate(with_yaw) if s.t_s > fixes[0].t_s)
    assert abs(with_yaw[first_fix].eta[5] - euler[0, 2]) < math.radians(3.0)
    _, without = run(blind)
    e_with = rms(errors(streams, with_yaw, after_s=10.0)["attitude"])
    e_without = rms(errors(streams, without, after_s=10.0)["attitude"])
    assert math.degrees(e_with) <= 1.0
    assert e_without > 3.0 * e_with  # heading drifts with the z gyro bias when nothing observes it


def test_prediction_compensates_latency(nominal: tuple[Streams, StateEstimator, list[VehicleState]]) -> None:
    """80 ms ahead of the last IMU sample: the prediction is closer to the truth then than the state."""
    streams, _, _ = nominal
    est = StateEstimator(default_config())
    stale: list[tuple[float, float]] = []
    ahead: list[tuple[float, float]] = []
    events = sorted(
        [(s.t_s, 0, s) for s in streams.imu] + [(s.t_s, 2, s) for s in streams.fixes]
        + [(s.t_s, 1, s) for s in streams.pressure], key=lambda e: (e[0], e[1]),
    )  # fmt: skip
    for t, kind, sample in events:
        [est.update_imu, est.update_pressure, est.update_fix][kind](sample)  # type: ignore[operator]
        if kind == 0 and t > 15.0:
            later = np.array([t + 0.08])
            pos, _, _, eul, _ = streams.motion.truth(later)
            truth = rotations(eul)
            for out, vs in ((stale, est.state()), (ahead, est.predict(t + 0.08))):
                att = (truth.inv() * rotations(vs.eta[None, 3:6])).magnitude()[0]
                out.append((float(np.linalg.norm(vs.eta[0:3] - pos[0])), float(att)))
    s, a = np.array(stale), np.array(ahead)
    assert rms(a[:, 0]) < 0.5 * rms(s[:, 0])
    assert rms(a[:, 1]) < 0.8 * rms(s[:, 1])
    assert est.predict(est.state().t_s - 1.0).t_s == est.state().t_s  # never backwards


def test_large_roll_through_ninety_degrees() -> None:
    streams = make_streams(Motion(roll_amp_rad=math.radians(110.0)), duration_s=30.0, seed=2, imu_hz=50.0)
    _, states = run(streams)
    err = errors(streams, states, after_s=streams.motion.still_s)
    assert math.degrees(rms(err["attitude"])) <= 1.0
    assert rms(err["position"]) <= 0.02


def test_noise_makes_a_difference() -> None:
    """The accuracy tests can fail: ten-times worse sensors break the attitude bound."""
    streams = make_streams(Motion(), duration_s=20.0, seed=3)
    rng = np.random.default_rng(9)
    noisy = [
        ImuSample(
            s.t_s, s.gyro_rad_s + rng.normal(0, 0.05, 3), s.accel_m_s2 + rng.normal(0, 1.0, 3), s.mag_gauss
        )
        for s in streams.imu
    ]
    _, states = run(Streams(streams.t_imu, noisy, streams.pressure, streams.fixes, streams.motion))
    err = errors(streams, states, after_s=streams.motion.still_s)
    assert math.degrees(rms(err["attitude"])) > 1.0


# ---------------------------------------------------------------- health and bad input


def test_staleness_and_garbage_are_reported() -> None:
    streams = make_streams(Motion(), duration_s=3.0, seed=4)
    est, _ = run(streams)
    t_last = est.state().t_s
    est.update_imu(ImuSample(t_last + 0.02, np.array([math.nan, 0, 0]), np.zeros(3)))
    est.update_fix(PositionFix(t_last + 0.02, np.array([1.0, math.inf, 0.0])))
    est.update_pressure(PressureSample(t_last + 0.02, -5.0))
    est.update_imu(ImuSample(t_last - 1.0, np.zeros(3), np.array([0, 0, -G])))  # out of order
    h = est.health(t_last + 2.0)
    assert h.invalid == 4
    assert not h.ok
    assert any("imu stale" in r for r in h.reasons)
    assert any("fix stale" in r for r in h.reasons)
    assert est.state().t_s == t_last  # nothing bad was integrated


def test_outlier_fix_is_gated() -> None:
    streams = make_streams(Motion(), duration_s=12.0, seed=5)
    est, _ = run(streams)
    before = est.state().eta[0:3].copy()
    est.update_fix(PositionFix(est.state().t_s, before + np.array([2.0, 0.0, 0.0])))
    assert est.health(est.state().t_s).rejected["fix"] == 1
    np.testing.assert_allclose(est.state().eta[0:3], before)


def test_surface_pressure_parameter_and_density() -> None:
    est = StateEstimator(EstimatorConfig(surface_pressure_pa=100_000.0, water_density_kg_m3=1025.0))
    est.update_imu(ImuSample(0.0, np.zeros(3), np.array([0.0, 0.0, -G]), MAG_NED))
    for k in range(200):
        t = 0.01 * (k + 1)
        est.update_imu(ImuSample(t, np.zeros(3), np.array([0.0, 0.0, -G]), MAG_NED))
        est.update_pressure(PressureSample(t, 100_000.0 + 1025.0 * STANDARD_GRAVITY_M_S2 * 2.0))
    assert est.state().eta[2] == pytest.approx(2.0, abs=0.01)
    with pytest.raises(EstimationError):
        est.set_surface_pressure(-1.0)


@pytest.mark.parametrize("mean_of", [1.0, 5.0])
def test_a_mean_pressure_weighs_as_its_samples_together(mean_of: float) -> None:
    """``pressure_mean_of`` n (the board's BARO_MEAN): one message's depth variance is one sample's over n,
    i.e. the Kalman gain of a depth correction is P / (P + R / n)."""
    rho = 1000.0
    cfg = EstimatorConfig(surface_pressure_pa=100_000.0, water_density_kg_m3=rho, pressure_mean_of=mean_of)
    est = StateEstimator(cfg)
    est.update_imu(ImuSample(0.0, np.zeros(3), np.array([0.0, 0.0, -G]), MAG_NED))
    for k in range(100):
        t = 0.01 * (k + 1)
        est.update_imu(ImuSample(t, np.zeros(3), np.array([0.0, 0.0, -G]), MAG_NED))
        if k % 10 == 9:
            est.update_pressure(PressureSample(t, 100_000.0 + rho * STANDARD_GRAVITY_M_S2 * 2.0))
    z_before, p_zz = float(est.state().eta[2]), float(est._p_pos[2, 2])
    est.update_pressure(PressureSample(1.0, 100_000.0 + rho * STANDARD_GRAVITY_M_S2 * 2.01))  # 10 mm deeper
    r = (cfg.pressure_noise_pa / (rho * STANDARD_GRAVITY_M_S2)) ** 2 / mean_of
    gain = p_zz / (p_zz + r)
    assert float(est.state().eta[2]) - z_before == pytest.approx(gain * (2.01 - z_before), rel=1e-6)


def test_surface_pressure_is_referenced_to_the_camera_when_starting_submerged() -> None:
    est = StateEstimator(default_config())
    depth = 1.25
    est.update_imu(ImuSample(0.0, np.zeros(3), np.array([0.0, 0.0, -G]), MAG_NED))
    for k in range(5):  # pressure before the first camera fix (the camera link is the faster one, or not)
        est.update_pressure(PressureSample(-0.1 + 0.01 * k, P0 + RHO * G * depth))
    est.update_fix(PositionFix(0.0, np.array([0.3, -0.2, depth])))
    for k in range(100):
        t = 0.02 * (k + 1)
        est.update_imu(ImuSample(t, np.zeros(3), np.array([0.0, 0.0, -G]), MAG_NED))
        est.update_pressure(PressureSample(t, P0 + RHO * G * depth))
        if k % 2 == 0:
            est.update_fix(PositionFix(t, np.array([0.3, -0.2, depth])))
    h = est.health(est.state().t_s)
    assert h.surface_pressure_pa == pytest.approx(P0, abs=1.0)
    assert h.rejected["depth"] == 0 and h.accepted["depth"] > 80
    assert est.state().eta[2] == pytest.approx(depth, abs=0.005)


def test_bad_config_is_refused() -> None:
    with pytest.raises(EstimationError, match="water_density"):
        EstimatorConfig(water_density_kg_m3=0.0)
    with pytest.raises(ValueError):
        EstimatorConfig(fix_noise_m=math.nan)


def test_state_before_any_imu_raises() -> None:
    with pytest.raises(EstimationError):
        StateEstimator().state()


def test_perfect_state_passes_an_explicit_copy() -> None:
    eta = np.arange(6.0)
    src = PerfectState()
    assert not src.health(0.0).ok
    src.update(VehicleState(1.0, eta, np.ones(6)))
    eta[0] = 99.0
    out = src.state()
    assert out.eta[0] == 0.0 and out.t_s == 1.0
    assert src.health(1.5).age_s["truth"] == pytest.approx(0.5)


# ---------------------------------------------------------------- MAVLink adapters


def _roundtrip(msg: mavlink.MAVLink_message) -> mavlink.MAVLink_message:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    decoded = mav.parse_buffer(msg.pack(mav))
    assert decoded is not None and len(decoded) == 1
    return decoded[0]


def test_scaled_imu_adapter_units() -> None:
    msg = _roundtrip(mavlink.MAVLink_scaled_imu_message(12_340, 10, -20, -1000, 5, -6, 7, 200, -3, 450, 2500))
    s = imu_from_scaled_imu(msg)
    assert s.t_s == pytest.approx(12.34)
    np.testing.assert_allclose(s.accel_m_s2, np.array([10, -20, -1000]) * 9.80665e-3)
    np.testing.assert_allclose(s.gyro_rad_s, [0.005, -0.006, 0.007])
    assert s.mag_gauss is not None
    np.testing.assert_allclose(s.mag_gauss, [0.2, -0.003, 0.45])
    assert imu_from_scaled_imu(msg, t_s=3.0).t_s == 3.0


def test_pressure_and_fix_adapters() -> None:
    p = pressure_from_scaled_pressure(
        _roundtrip(mavlink.MAVLink_scaled_pressure_message(500, 1013.25, 0.0, 2150, 0))
    )
    assert p.pressure_pa == pytest.approx(101_325.0, abs=0.01)
    assert p.temperature_c == pytest.approx(21.5) and p.t_s == pytest.approx(0.5)
    v = fix_from_vision_position_estimate(
        _roundtrip(mavlink.MAVLink_vision_position_estimate_message(2_000_000, 1.0, -2.0, 0.5, 0.0, 0.0, 0.3))
    )
    assert v.t_s == pytest.approx(2.0) and v.yaw_rad == pytest.approx(0.3)
    np.testing.assert_allclose(v.position_m, [1.0, -2.0, 0.5])
    q = quat_from_euler(0.0, 0.0, 0.7)
    m = fix_from_att_pos_mocap(
        _roundtrip(mavlink.MAVLink_att_pos_mocap_message(1_500_000, list(q), 3.0, 4.0, 1.0))
    )
    assert m.yaw_rad == pytest.approx(0.7, abs=1e-6)
    np.testing.assert_allclose(m.position_m, [3.0, 4.0, 1.0])


def test_estimator_runs_on_decoded_messages() -> None:
    """The same truth through real SCALED_IMU / SCALED_PRESSURE / ATT_POS_MOCAP bytes."""
    streams = make_streams(Motion(still_s=5.0), duration_s=20.0, seed=6)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    wire = bytearray()
    items: list[tuple[float, bytes]] = []
    for s in streams.imu:
        assert s.mag_gauss is not None
        a = np.round(s.accel_m_s2 / 9.80665e-3).astype(int)
        g = np.round(s.gyro_rad_s * 1e3).astype(int)
        m = np.round(s.mag_gauss * 1e3).astype(int)
        msg = mavlink.MAVLink_scaled_imu_message(round(s.t_s * 1e3), *a, *g, *m, 2000)
        items.append((s.t_s, msg.pack(mav)))
    for p in streams.pressure:
        msg = mavlink.MAVLink_scaled_pressure_message(round(p.t_s * 1e3), p.pressure_pa / 100.0, 0.0, 2000, 0)
        items.append((p.t_s, msg.pack(mav)))
    for f in streams.fixes:
        msg = mavlink.MAVLink_att_pos_mocap_message(round(f.t_s * 1e6), [1.0, 0.0, 0.0, 0.0], *f.position_m)
        items.append((f.t_s, msg.pack(mav)))
    for _, raw in sorted(items, key=lambda i: i[0]):
        wire += raw
    est = StateEstimator(
        EstimatorConfig(gravity_m_s2=G, water_density_kg_m3=RHO, mag_ned_gauss=tuple(MAG_NED))
    )
    rx = mavlink.MAVLink(None)
    states = []
    for msg in rx.parse_buffer(bytes(wire)) or []:
        assert est.handle_message(msg)
        if msg.get_type() == "SCALED_IMU":
            states.append(est.state())
    assert not est.handle_message(mavlink.MAVLink_heartbeat_message(6, 0, 0, 0, 0, 3))
    err = errors(streams, states, after_s=streams.motion.still_s)
    assert math.degrees(rms(err["attitude"])) <= 1.0
    assert rms(err["position"]) <= 0.02


# ---------------------------------------------------------------- helpers against scipy


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-math.pi, math.pi),
    st.floats(-1.5, 1.5),
    st.floats(-math.pi, math.pi),
)
def test_quaternion_helpers_agree_with_scipy(roll: float, pitch: float, yaw: float) -> None:
    q = quat_from_euler(roll, pitch, yaw)
    r = Rotation.from_euler("ZYX", [yaw, pitch, roll])
    np.testing.assert_allclose(rotation_from_quat(q), r.as_matrix(), atol=1e-12)
    back = euler_from_quat(q)
    np.testing.assert_allclose(rotation_from_quat(quat_from_euler(*back)), r.as_matrix(), atol=1e-9)


def test_a_filter_pushed_off_by_a_gap_recovers_instead_of_gating_everything_out() -> None:
    """After an unseen 30 deg roll (a telemetry gap), the accelerometer disagrees with the filter
    beyond its gate on every sample; the filter must re-open its covariance and follow, not
    reject the gravity direction forever (seen on the lossy-radio helix: the estimate diverged).
    """
    from groundstation.estimation import ImuSample, StateEstimator

    g = 9.81
    est = StateEstimator()
    field = np.array([0.2, 0.0, 0.45])  # NED, the estimator's default-like field
    t = 0.0
    for _ in range(100):  # level and still: a confident filter
        est.update_imu(ImuSample(t, np.zeros(3), np.array([0.0, 0.0, -g]), field))
        t += 0.05
    roll = math.radians(30.0)
    c, s = math.cos(roll), math.sin(roll)
    accel = np.array([0.0, -g * s, -g * c])  # R^T [0, 0, -g] for a roll about body x
    mag = np.array([field[0], c * field[1] + s * field[2], -s * field[1] + c * field[2]])
    for _ in range(100):  # the vehicle is now rolled 30 deg, the gyro saw nothing
        est.update_imu(ImuSample(t, np.zeros(3), accel, mag))
        t += 0.05
    health = est.health(t)
    assert math.degrees(abs(est.state().eta[3] - roll)) < 2.0, math.degrees(est.state().eta[3])
    assert health.rejected["accel"] >= 9  # it did gate the first disagreeing samples out


# ---------------------------------------------------------------- the numba fast path


def _assert_same_run(a: list[VehicleState], b: list[VehicleState], tol: float = 1e-10) -> None:
    assert len(a) == len(b) and a
    worst = max(
        max(float(np.abs(x.eta - y.eta).max()), float(np.abs(x.nu - y.nu).max()))
        for x, y in zip(a, b, strict=True)
    )
    assert worst <= tol, worst


@pytest.mark.parametrize("fix_latency_s", [0.0, 0.06])  # 0.06: late fixes, the replay path
def test_fast_path_equals_the_numpy_reference(fix_latency_s: float) -> None:
    """The numba kernels compute the numpy reference's equations: the same run to 1e-10, the same counts."""
    streams = make_streams(Motion(still_s=3.0), duration_s=20.0, seed=5)
    ref_est, ref = run(streams, fix_latency_s=fix_latency_s, fast=False)
    fast_est, fast = run(streams, fix_latency_s=fix_latency_s, fast=True)
    _assert_same_run(ref, fast)
    h_ref, h_fast = ref_est.health(20.0), fast_est.health(20.0)
    assert h_ref.accepted == h_fast.accepted and h_ref.rejected == h_fast.rejected
    assert h_ref.late == h_fast.late
    assert h_ref.accepted["accel"] > 300 and h_ref.accepted["fix"] > 300  # the paths ran
    for name, nis in h_ref.nis.items():
        assert h_fast.nis[name] == pytest.approx(nis, rel=1e-9, abs=1e-12)


def test_fast_path_hands_gated_corrections_to_the_reference() -> None:
    """Rejections and the covariance re-opening (the reference's code) give the same filter both ways."""
    g = 9.81
    field = np.array([0.2, 0.0, 0.45])
    roll = math.radians(30.0)
    c, s = math.cos(roll), math.sin(roll)
    rolled = (np.array([0.0, -g * s, -g * c]), np.array([field[0], s * field[2], c * field[2]]))
    samples = [ImuSample(0.05 * i, np.zeros(3), np.array([0.0, 0.0, -g]), field) for i in range(60)]
    samples += [ImuSample(0.05 * i, np.zeros(3), *rolled) for i in range(60, 120)]
    runs = []
    for fast in (False, True):
        est = StateEstimator(fast=fast)
        states = []
        for sample in samples:
            est.update_imu(sample)
            est.update_pressure(PressureSample(sample.t_s, 101_325.0))
            states.append(est.state())
        runs.append((est.health(6.0), states))
    (h_ref, ref), (h_fast, fast_states) = runs
    _assert_same_run(ref, fast_states)
    assert h_ref.rejected["accel"] >= 9 and h_fast.rejected == h_ref.rejected
    assert h_fast.accepted == h_ref.accepted


def test_fast_path_runs_the_common_case_in_the_kernel() -> None:
    """Not a timing target (those live in benchmarks/gcs.py): the kernels must not fall back every sample."""
    streams = make_streams(Motion(still_s=3.0), duration_s=5.0, seed=2)
    est = StateEstimator(default_config(), fast=True)
    calls = {"reference": 0}
    original = est._correct_gravity

    def counting(accel: F) -> None:
        calls["reference"] += 1
        original(accel)

    est._correct_gravity = counting  # type: ignore[method-assign]
    for sample in streams.imu:
        est.update_imu(sample)
    assert est.health(5.0).accepted["accel"] >= len(streams.imu) - 3
    assert calls["reference"] <= 2  # the gravity correction ran in the kernel, not in numpy


@pytest.mark.parametrize("fast", [True, False])
def test_an_interval_mean_acceleration_is_integrated_on_its_interval(fast: bool) -> None:
    """``accel_interval_mean``: a SCALED_IMU acceleration that is the mean over its 50 ms interval
    (the board's INS_ACC_MEAN) is integrated by the rectangle rule, and the velocity follows the
    truth; taken as a point sample (the trapezoid of two means) it lags half an interval."""
    g = 9.80665
    amp, w, dt = 0.5, 2.0 * math.pi / 2.0, 0.05  # heave acceleration 0.5 sin(pi t) m/s^2, level
    errors = {}
    for mean in (True, False):
        est = StateEstimator(EstimatorConfig(gravity_m_s2=g, accel_interval_mean=mean), fast=fast)
        worst = 0.0
        for k in range(0, 81):
            t = k * dt
            # the exact mean of a(t) over [t - dt, t]; the accelerometer reads a - g (NED down, level)
            a_mean = amp * (math.cos(w * (t - dt)) - math.cos(w * t)) / (w * dt) if k else 0.0
            est.update_imu(ImuSample(t, np.zeros(3), np.array([0.0, 0.0, a_mean - g])))
            v_true = amp / w * (1.0 - math.cos(w * t))
            worst = max(worst, abs(float(est.state().nu[2]) - v_true))
        errors[mean] = worst
    # the rectangle rule on exact means is exact; the trapezoid is half an interval late: ~a dt / 2
    assert errors[True] < 1e-4
    assert errors[False] == pytest.approx(amp * dt / 2.0, rel=0.2)  # 12.4 mm/s


def test_after_a_lost_message_the_gap_is_not_integrated_with_one_interval_mean() -> None:
    """``accel_interval_s``: a mean covers one interval; over a gap of two (a lost SCALED_IMU) the
    estimator takes the trapezoid of the means on both sides instead of the newest mean over both."""
    g = 9.80665
    amp, w, dt = 0.5, 2.0 * math.pi / 2.0, 0.05

    def worst_after_gap(interval_s: float) -> float:
        config = EstimatorConfig(gravity_m_s2=g, accel_interval_mean=True, accel_interval_s=interval_s)
        est = StateEstimator(config)
        worst = 0.0
        for k in range(0, 81):
            if k in (15, 35, 55):  # lost messages (near the acceleration's peaks)
                continue
            t = k * dt
            a_mean = amp * (math.cos(w * (t - dt)) - math.cos(w * t)) / (w * dt) if k else 0.0
            est.update_imu(ImuSample(t, np.zeros(3), np.array([0.0, 0.0, a_mean - g])))
            worst = max(worst, abs(float(est.state().nu[2]) - amp / w * (1.0 - math.cos(w * t))))
        return worst

    with_gap_rule, without = worst_after_gap(dt), worst_after_gap(0.0)
    assert with_gap_rule < 0.2 * without, (with_gap_rule, without)  # 0.23 vs 2.8 mm/s
