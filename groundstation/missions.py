"""Missions as data: reference trajectories, set-points, initial state and disturbances.

A :class:`Mission` says what the vehicle should do (a reference ``eta(t)`` as a pure
function of time, on a subset of DOF), from where it starts, and what the world does
to it (disturbance and model-error settings). The same objects serve the offline
runner (``oat-hil run``) and the ground station (``oat-gcs --mission``).

Built-ins live as TOML files in ``protocol/data/missions/`` (the plant reads the same
files: :mod:`protocol.scenario` holds the parts both processes read); any file of the
same form (TOML or JSON) loads with :func:`load_mission`. A bad file is refused with a
:class:`MissionError` naming the field and the reason.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from groundstation.control_types import DOF_NAMES, ReferenceWindow
from groundstation.errors import MissionError
from protocol.datafile import TableReader, frozen_array
from protocol.scenario import (
    BUILTIN_MISSIONS,
    MODEL_ERROR_PCT_RANGE,
    DisturbanceSpec,
    InitialState,
    Scenario,
    builtin_mission_path,
    mission_file_data,
    scenario_from_mapping,
)

__all__ = [
    "BUILTIN_MISSIONS",
    "MODEL_ERROR_PCT_RANGE",
    "DisturbanceSpec",
    "HelixTrajectory",
    "InitialState",
    "Mission",
    "MissionError",
    "SetpointTrajectory",
    "SineTrajectory",
    "Trajectory",
    "builtin_mission_path",
    "load_mission",
    "mission_from_mapping",
]

FloatArray = NDArray[np.float64]

TrajectoryKind = Literal["sine", "helix", "setpoints"]


_frozen = frozen_array  # the trajectories below store read-only arrays


# ---------------------------------------------------------------- trajectories


class Trajectory(Protocol):
    """A reference pose as a pure function of time."""

    kind: TrajectoryKind

    def eta(self, t_s: float | FloatArray) -> FloatArray:
        """Desired pose [x, y, z, roll, pitch, yaw] (m, rad) at ``t_s``: (6,) or (n, 6)."""
        ...

    def eta_dot(self, t_s: float | FloatArray) -> FloatArray:
        """Time derivative of :meth:`eta` at ``t_s``."""
        ...


@dataclass(frozen=True)
class SineTrajectory:
    """Per DOF ``offset + amplitude sin(2 pi t / period + phase) + rate t``.

    A zero amplitude or an infinite period gives no sine term; ``rate`` adds a ramp
    (surge at constant speed, a roll at constant rate).
    """

    offset: FloatArray
    amplitude: FloatArray
    period_s: FloatArray
    phase_rad: FloatArray
    rate: FloatArray
    kind: TrajectoryKind = "sine"

    def _omega(self) -> FloatArray:
        with np.errstate(divide="ignore"):
            return np.where(np.isfinite(self.period_s), 2.0 * math.pi / self.period_s, 0.0)

    def eta(self, t_s: float | FloatArray) -> FloatArray:
        """Desired pose at ``t_s``: (6,) for a scalar time, (n, 6) for n times."""
        t = np.asarray(t_s, dtype=np.float64)[..., None]
        w = self._omega()
        return self.offset + self.amplitude * np.sin(w * t + self.phase_rad) + self.rate * t

    def eta_dot(self, t_s: float | FloatArray) -> FloatArray:
        """Its analytic time derivative, same shape as :meth:`eta`."""
        t = np.asarray(t_s, dtype=np.float64)[..., None]
        w = self._omega()
        return self.amplitude * w * np.cos(w * t + self.phase_rad) + self.rate * np.ones_like(t)


@dataclass(frozen=True)
class HelixTrajectory:
    """A circle of radius ``r(t) = radius_m + radius_rate_m_s t`` round ``center_m``, heading tangent.

    Position ``c + r(t) [sin wt, -cos wt]`` in the horizontal NED plane (so it starts at
    ``c - [0, r0]`` heading north), depth ``c_z + heave_rate_m_s t``, yaw the direction of
    the horizontal velocity, roll and pitch held. ``radius_rate_m_s = 0`` is a helix
    (with heave), ``> 0`` a spiral of growing radius.
    """

    center_m: FloatArray
    radius_m: float
    radius_rate_m_s: float
    period_s: float
    heave_rate_m_s: float
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    kind: TrajectoryKind = "helix"

    def eta(self, t_s: float | FloatArray) -> FloatArray:
        """Desired pose at ``t_s``: (6,) for a scalar time, (n, 6) for n times."""
        t = np.asarray(t_s, dtype=np.float64)
        w = 2.0 * math.pi / self.period_s
        r = self.radius_m + self.radius_rate_m_s * t
        # heading of v = r' e_r + r w e_t, e_t at angle wt, e_r at wt - pi/2
        yaw = w * t - np.arctan2(self.radius_rate_m_s, r * w)
        ones = np.ones_like(t)
        return np.stack(
            [
                self.center_m[0] + r * np.sin(w * t),
                self.center_m[1] - r * np.cos(w * t),
                self.center_m[2] + self.heave_rate_m_s * t,
                self.roll_rad * ones,
                self.pitch_rad * ones,
                yaw,
            ],
            axis=-1,
        )

    def eta_dot(self, t_s: float | FloatArray) -> FloatArray:
        """Its analytic time derivative, same shape as :meth:`eta`."""
        t = np.asarray(t_s, dtype=np.float64)
        w = 2.0 * math.pi / self.period_s
        rd = self.radius_rate_m_s
        r = self.radius_m + rd * t
        s, c = np.sin(w * t), np.cos(w * t)
        yaw_rate = w + rd * rd * w / ((r * w) ** 2 + rd * rd)
        zeros = np.zeros_like(t)
        return np.stack(
            [rd * s + r * w * c, -rd * c + r * w * s, self.heave_rate_m_s + zeros, zeros, zeros, yaw_rate],
            axis=-1,
        )


@dataclass(frozen=True)
class SetpointTrajectory:
    """A list of timed set-points, held (``hold``) or linearly interpolated (``linear``).

    Before the first time the first set-point applies, after the last the last one.
    """

    t_s: FloatArray
    points: FloatArray
    interpolation: Literal["hold", "linear"] = "hold"
    kind: TrajectoryKind = "setpoints"

    def eta(self, t_s: float | FloatArray) -> FloatArray:
        """Desired pose at ``t_s``: (6,) for a scalar time, (n, 6) for n times."""
        t = np.asarray(t_s, dtype=np.float64)
        if self.interpolation == "linear":
            return np.stack([np.interp(t, self.t_s, self.points[:, j]) for j in range(6)], axis=-1)
        i = np.maximum(np.searchsorted(self.t_s, t, side="right") - 1, 0)
        return self.points[i].copy()

    def eta_dot(self, t_s: float | FloatArray) -> FloatArray:
        """Zero when held; the segment's slope when interpolated."""
        t = np.asarray(t_s, dtype=np.float64)
        out = np.zeros((*t.shape, 6))
        if self.interpolation == "hold" or len(self.t_s) < 2:
            return out
        i = np.searchsorted(self.t_s, t, side="right") - 1
        inside = (i >= 0) & (i < len(self.t_s) - 1)
        ii = np.clip(i, 0, len(self.t_s) - 2)
        slope = (self.points[ii + 1] - self.points[ii]) / (self.t_s[ii + 1] - self.t_s[ii])[..., None]
        return np.where(inside[..., None], slope, out)


# ---------------------------------------------------------------- mission


@dataclass(frozen=True)
class Mission(Scenario):
    """One experiment: the :class:`~protocol.scenario.Scenario` (DOF, start, world) and its reference."""

    trajectory: SineTrajectory | HelixTrajectory | SetpointTrajectory = field(kw_only=True)

    @property
    def kind(self) -> TrajectoryKind:
        """The trajectory kind: ``sine``, ``helix`` or ``setpoints``."""
        return self.trajectory.kind

    @property
    def dof_names(self) -> tuple[str, ...]:
        """Names of the controlled DOF, in order."""
        return tuple(DOF_NAMES[i] for i in self.dofs)

    @property
    def control_dt_s(self) -> float:
        """The control period."""
        return 1.0 / self.control_rate_hz

    def reference(self, t_s: float | FloatArray) -> tuple[FloatArray, FloatArray]:
        """The desired pose and its time derivative at ``t_s``: (6,) each, or (n, 6) for n times."""
        return self.trajectory.eta(t_s), self.trajectory.eta_dot(t_s)

    def window(self, t0_s: float, horizon: int, dt_s: float) -> ReferenceWindow:
        """The reference at ``t0_s + j dt_s``, j = 0..horizon, as the controller wants it."""
        t = t0_s + dt_s * np.arange(horizon + 1, dtype=np.float64)
        return ReferenceWindow(t_s=t, eta=self.trajectory.eta(t), eta_dot=self.trajectory.eta_dot(t))

    def controller_initial_eta(self) -> FloatArray:
        """The pose the controller is reset with (the true one, off by ``controller_error``)."""
        ref0 = self.trajectory.eta(0.0)
        return ref0 + (1.0 + self.initial.controller_error) * (self.initial.eta - ref0)


# ---------------------------------------------------------------- parsing


def _parse_trajectory(r: TableReader) -> SineTrajectory | HelixTrajectory | SetpointTrajectory:
    kind = r.string("kind", ("sine", "helix", "setpoints"))
    if kind == "sine":
        r.check_keys(("kind", "offset", "amplitude", "period_s", "phase_rad", "rate"))
        zeros = [0.0] * 6
        return SineTrajectory(
            offset=r.vector("offset", 6, zeros),
            amplitude=r.vector("amplitude", 6, zeros),
            period_s=r.vector("period_s", 6, [math.inf] * 6, positive=True, allow_inf=True, scalar_ok=True),
            phase_rad=r.vector("phase_rad", 6, zeros),
            rate=r.vector("rate", 6, zeros),
        )
    if kind == "helix":
        r.check_keys(
            (
                "kind",
                "center_m",
                "radius_m",
                "radius_rate_m_s",
                "period_s",
                "heave_rate_m_s",
                "roll_rad",
                "pitch_rad",
            )
        )
        pitch = r.number("pitch_rad", 0.0)
        if abs(pitch) >= math.pi / 2:
            raise r.fail("pitch_rad", "must be within (-pi/2, pi/2) (ZYX Euler singularity)")
        return HelixTrajectory(
            center_m=r.vector("center_m", 3),
            radius_m=r.number("radius_m", positive=True),
            radius_rate_m_s=r.number("radius_rate_m_s", 0.0, nonneg=True),
            period_s=r.number("period_s", positive=True),
            heave_rate_m_s=r.number("heave_rate_m_s", 0.0),
            roll_rad=r.number("roll_rad", 0.0),
            pitch_rad=pitch,
        )
    r.check_keys(("kind", "interpolation", "points"))
    interp = r.string("interpolation", ("hold", "linear"), default="hold")
    pts = r.raw("points")
    if not isinstance(pts, list) or not pts:
        raise r.fail("points", "expected a non-empty list of [t_s, x, y, z, roll, pitch, yaw] rows")
    rows = []
    for i, row in enumerate(pts):
        if not isinstance(row, list) or len(row) != 7:
            raise r.fail(f"points[{i}]", f"expected 7 numbers [t_s, x, y, z, roll, pitch, yaw], got {row!r}")
        rows.append(
            [
                r.check_number(f"points[{i}][{j}]", v, positive=False, nonneg=j == 0, allow_inf=False)
                for j, v in enumerate(row)
            ]
        )
    arr = np.array(rows)
    if np.any(np.diff(arr[:, 0]) <= 0.0):
        raise r.fail("points", "set-point times must be strictly increasing")
    return SetpointTrajectory(t_s=_frozen(arr[:, 0]), points=_frozen(arr[:, 1:]), interpolation=interp)  # type: ignore[arg-type]


def mission_from_mapping(data: Mapping[str, Any], source: str = "<memory>") -> Mission:
    """Validate a parsed TOML/JSON mapping into a :class:`Mission` (MissionError names the field).

    The parts the plant reads too (name, DOF, duration, start, disturbance, model error)
    are checked by :func:`protocol.scenario.scenario_from_mapping`; the trajectory here.
    """
    sc, top = scenario_from_mapping(data, source, MissionError)
    trajectory = _parse_trajectory(top.table("trajectory"))
    shared = {f.name: getattr(sc, f.name) for f in fields(Scenario)}
    return Mission(**shared, trajectory=trajectory)


def load_mission(name_or_path: str | Path) -> Mission:
    """A built-in mission by name, or a mission file (``.toml`` or ``.json``) by path."""
    data, source = mission_file_data(name_or_path, MissionError)
    return mission_from_mapping(data, source)
