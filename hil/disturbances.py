"""Seeded environmental disturbances: ocean current and wave forces.

Both are analytic functions of time, so the integrator evaluates them exactly at
every Runge-Kutta stage, and a seed fixes the random phases:

- current in NED: ``v_c(t) = mean + amplitude * sin(omega t + phase)`` per axis;
- waves: body-frame forces and moments ``tau_E,i(t) = A_i sin(omega_i t + phase_i)``.

Everything is off by default. The numba kernel in :mod:`hil.dynamics` inlines the
same formulas; ``tests/test_plant_physics.py`` checks it against these functions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from hil.dynamics import PlantConfigError

__all__ = [
    "CurrentConfig",
    "Disturbance",
    "WaveConfig",
    "current_ned",
    "current_ned_rate",
    "realize",
    "wave_wrench",
]

FloatArray = NDArray[np.float64]


def _vec(values: Sequence[float] | FloatArray, n: int, name: str) -> tuple[float, ...]:
    out = tuple(float(v) for v in np.broadcast_to(np.asarray(values, dtype=np.float64), (n,)))
    if not all(math.isfinite(v) for v in out):
        raise PlantConfigError(f"{name}: values must be finite, got {out}")
    return out


@dataclass(frozen=True)
class CurrentConfig:
    """Ocean current in NED: a constant plus a sinusoid on each axis (m/s)."""

    mean_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    amplitude_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    period_s: float = 10.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "mean_ned_m_s", _vec(self.mean_ned_m_s, 3, "current.mean_ned_m_s"))
        object.__setattr__(
            self, "amplitude_ned_m_s", _vec(self.amplitude_ned_m_s, 3, "current.amplitude_ned_m_s")
        )
        if not (math.isfinite(self.period_s) and self.period_s > 0.0):
            raise PlantConfigError(f"current.period_s must be > 0, got {self.period_s}")


@dataclass(frozen=True)
class WaveConfig:
    """Sinusoidal wave forces and moments in the body frame, per DOF [X Y Z K M N] (N, N m)."""

    amplitude: tuple[float, ...] = (0.0,) * 6
    period_s: tuple[float, ...] = (5.0,) * 6

    def __post_init__(self) -> None:
        object.__setattr__(self, "amplitude", _vec(self.amplitude, 6, "waves.amplitude"))
        periods = _vec(self.period_s, 6, "waves.period_s")
        if any(p <= 0.0 for p in periods):
            raise PlantConfigError(f"waves.period_s must all be > 0, got {periods}")
        object.__setattr__(self, "period_s", periods)


@dataclass(frozen=True)
class Disturbance:
    """A realised disturbance: configuration plus the phases drawn from the seed."""

    current_mean_ned_m_s: FloatArray
    current_amplitude_ned_m_s: FloatArray
    current_omega_rad_s: float
    current_phase_rad: FloatArray
    wave_amplitude: FloatArray
    wave_omega_rad_s: FloatArray
    wave_phase_rad: FloatArray = field(default_factory=lambda: np.zeros(6))

    @property
    def phases_rad(self) -> FloatArray:
        """The 9 phases [current x y z, wave X Y Z K M N], the per-vehicle part of the kernel input."""
        return np.concatenate([self.current_phase_rad, self.wave_phase_rad])


def realize(current: CurrentConfig, waves: WaveConfig, seed: int | None) -> Disturbance:
    """Draw the phases for a configuration: uniform on [0, 2 pi) from ``seed``; all zero if None."""
    if seed is None:
        phases = np.zeros(9)
    else:
        phases = np.random.default_rng(seed).uniform(0.0, 2.0 * math.pi, size=9)
    return Disturbance(
        current_mean_ned_m_s=np.array(current.mean_ned_m_s),
        current_amplitude_ned_m_s=np.array(current.amplitude_ned_m_s),
        current_omega_rad_s=2.0 * math.pi / current.period_s,
        current_phase_rad=phases[:3].copy(),
        wave_amplitude=np.array(waves.amplitude),
        wave_omega_rad_s=2.0 * math.pi / np.array(waves.period_s),
        wave_phase_rad=phases[3:].copy(),
    )


def current_ned(d: Disturbance, t_s: float) -> FloatArray:
    """Current velocity in NED at ``t_s`` (m/s)."""
    return d.current_mean_ned_m_s + d.current_amplitude_ned_m_s * np.sin(
        d.current_omega_rad_s * t_s + d.current_phase_rad
    )


def current_ned_rate(d: Disturbance, t_s: float) -> FloatArray:
    """Time derivative of the NED current at ``t_s`` (m/s^2)."""
    return (
        d.current_amplitude_ned_m_s
        * d.current_omega_rad_s
        * np.cos(d.current_omega_rad_s * t_s + d.current_phase_rad)
    )


def wave_wrench(d: Disturbance, t_s: float) -> FloatArray:
    """Wave forces and moments in the body frame at ``t_s``, [X Y Z K M N]."""
    return d.wave_amplitude * np.sin(d.wave_omega_rad_s * t_s + d.wave_phase_rad)
