"""Missions as data: reference trajectories, set-points, initial state and disturbances.

A :class:`Mission` says what the vehicle should do (a reference ``eta(t)`` as a pure
function of time, on a subset of DOF), from where it starts, and what the world does
to it (disturbance and model-error settings). The same objects serve the offline
runner (``oat-hil run``) and the ground station (``oat-gcs --mission``).

Built-ins live as TOML files in ``groundstation/data/missions/``; any file of the same
form (TOML or JSON) loads with :func:`load_mission`. A bad file is refused with a
:class:`MissionError` naming the field and the reason.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from groundstation.control_types import DOF_NAMES, ReferenceWindow
from groundstation.errors import MissionError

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

#: The shipped mission names (files ``groundstation/data/missions/NAME.toml``).
BUILTIN_MISSIONS: tuple[str, ...] = (
    "sine",
    "depth-orientation",
    "yaw-step",
    "surge-roll",
    "sway-pitch",
    "helix",
    "spiral",
)

TrajectoryKind = Literal["sine", "helix", "setpoints"]

#: Accepted bias of the controller's initial model, percent (a sanity range, ours: -100 %
#: would be a zero, singular model). Shared by mission files and ``oat-hil run --model-error``.
MODEL_ERROR_PCT_RANGE: tuple[float, float] = (-90.0, 500.0)


def _frozen(values: Sequence[float] | FloatArray) -> FloatArray:
    arr = np.array(values, dtype=np.float64)
    arr.setflags(write=False)
    return arr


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
class InitialState:
    """Where the vehicle starts, and how wrong the controller's first idea of it is.

    ``controller_error`` is relative: the controller is reset with
    ``eta_ref(0) + (1 + controller_error) (eta - eta_ref(0))`` (the paper's "10 % error
    introduced into the initial state" is 0.1).
    """

    eta: FloatArray
    nu: FloatArray
    controller_error: float = 0.0


@dataclass(frozen=True)
class DisturbanceSpec:
    """Disturbance settings of a mission; ``enabled`` is the mission's default.

    ``pose_amplitude`` (6,) is the peak pose excursion (m, rad) a sine disturbance of
    ``period_s`` (6,) would cause on the uncontrolled vehicle (the paper's
    ``eta_e``); the runner turns it into a wave force/moment amplitude from the
    vehicle's inertia and damping. ``current_ned_m_s`` (3,) is a constant current.
    """

    enabled: bool
    pose_amplitude: FloatArray
    period_s: FloatArray
    current_ned_m_s: FloatArray


def _no_disturbance() -> DisturbanceSpec:
    return DisturbanceSpec(False, _frozen([0.0] * 6), _frozen([5.0] * 6), _frozen([0.0] * 3))


@dataclass(frozen=True)
class Mission:
    """One experiment: reference on ``dofs``, initial state, disturbance and model error."""

    name: str
    dofs: tuple[int, ...]
    duration_s: float
    initial: InitialState
    trajectory: SineTrajectory | HelixTrajectory | SetpointTrajectory
    disturbance: DisturbanceSpec = field(default_factory=_no_disturbance)
    model_error_pct: float = 0.0
    control_rate_hz: float = 20.0
    description: str = ""
    source: str = "<memory>"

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


class _Reader:
    """Typed access to one table that names the dotted field on every failure."""

    def __init__(self, data: Mapping[str, Any], prefix: str, source: str) -> None:
        self.data = data
        self.prefix = prefix
        self.source = source

    def key(self, name: str) -> str:
        return f"{self.prefix}{name}"

    def fail(self, name: str, reason: str) -> MissionError:
        return MissionError(self.key(name), reason, self.source)

    def check_keys(self, allowed: Sequence[str]) -> None:
        for k in self.data:
            if k not in allowed:
                raise self.fail(str(k), f"unknown field (allowed: {', '.join(allowed)})")

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = ...) -> Any:
        if name not in self.data:
            if default is ...:
                raise self.fail(name, "missing")
            return default
        return self.data[name]

    def table(self, name: str, *, required: bool = True) -> _Reader:
        value = self.raw(name, ... if required else {})
        if not isinstance(value, Mapping):
            raise self.fail(name, f"expected a table, got {type(value).__name__}")
        return _Reader(value, f"{self.key(name)}.", self.source)

    def number(
        self,
        name: str,
        default: float | None = None,
        *,
        positive: bool = False,
        nonneg: bool = False,
        allow_inf: bool = False,
    ) -> float:
        value = self.raw(name, ... if default is None else default)
        return self._check_number(name, value, positive=positive, nonneg=nonneg, allow_inf=allow_inf)

    def _check_number(self, name: str, value: Any, *, positive: bool, nonneg: bool, allow_inf: bool) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(name, f"expected a number, got {value!r}")
        x = float(value)
        if math.isnan(x) or (math.isinf(x) and not allow_inf):
            raise self.fail(name, f"must be finite, got {x}")
        if positive and x <= 0.0:
            raise self.fail(name, f"must be > 0, got {x}")
        if nonneg and x < 0.0:
            raise self.fail(name, f"must be >= 0, got {x}")
        return x

    def vector(
        self,
        name: str,
        length: int,
        default: Sequence[float] | None = None,
        *,
        positive: bool = False,
        nonneg: bool = False,
        allow_inf: bool = False,
        scalar_ok: bool = False,
    ) -> FloatArray:
        value = self.raw(name, ... if default is None else list(default))
        if scalar_ok and isinstance(value, int | float) and not isinstance(value, bool):
            value = [value] * length
        if not isinstance(value, list):
            raise self.fail(name, f"expected a list of {length} numbers, got {value!r}")
        if len(value) != length:
            raise self.fail(name, f"expected {length} values, got {len(value)}")
        out = [
            self._check_number(f"{name}[{i}]", v, positive=positive, nonneg=nonneg, allow_inf=allow_inf)
            for i, v in enumerate(value)
        ]
        return _frozen(out)

    def string(self, name: str, choices: Sequence[str] | None = None, default: str | None = None) -> str:
        value = self.raw(name, ... if default is None else default)
        if not isinstance(value, str):
            raise self.fail(name, f"expected a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.fail(name, f"must be one of {', '.join(choices)}, got {value!r}")
        return value

    def boolean(self, name: str, default: bool) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.fail(name, f"expected true or false, got {value!r}")
        return value


def _parse_dofs(r: _Reader) -> tuple[int, ...]:
    value = r.raw("dofs")
    if not isinstance(value, list) or not value:
        raise r.fail("dofs", f"expected a non-empty list of DOF names ({', '.join(DOF_NAMES)}) or indices")
    out: list[int] = []
    for i, v in enumerate(value):
        if isinstance(v, str):
            if v not in DOF_NAMES:
                raise r.fail(f"dofs[{i}]", f"unknown DOF {v!r} (one of {', '.join(DOF_NAMES)})")
            idx = DOF_NAMES.index(v)
        elif isinstance(v, int) and not isinstance(v, bool):
            if not 0 <= v < 6:
                raise r.fail(f"dofs[{i}]", f"index must be in 0..5, got {v}")
            idx = v
        else:
            raise r.fail(f"dofs[{i}]", f"expected a DOF name or index, got {v!r}")
        if idx in out:
            raise r.fail(f"dofs[{i}]", f"DOF {DOF_NAMES[idx]!r} listed twice")
        out.append(idx)
    return tuple(sorted(out))


def _parse_trajectory(r: _Reader) -> SineTrajectory | HelixTrajectory | SetpointTrajectory:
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
                r._check_number(f"points[{i}][{j}]", v, positive=False, nonneg=j == 0, allow_inf=False)
                for j, v in enumerate(row)
            ]
        )
    arr = np.array(rows)
    if np.any(np.diff(arr[:, 0]) <= 0.0):
        raise r.fail("points", "set-point times must be strictly increasing")
    return SetpointTrajectory(t_s=_frozen(arr[:, 0]), points=_frozen(arr[:, 1:]), interpolation=interp)  # type: ignore[arg-type]


def mission_from_mapping(data: Mapping[str, Any], source: str = "<memory>") -> Mission:
    """Validate a parsed TOML/JSON mapping into a :class:`Mission` (MissionError names the field)."""
    if not isinstance(data, Mapping):
        raise MissionError("<top>", f"expected a table, got {type(data).__name__}", source)
    top = _Reader(data, "", source)
    top.check_keys(("mission", "initial", "trajectory", "disturbance", "model_error"))
    m = top.table("mission")
    m.check_keys(("name", "dofs", "duration_s", "control_rate_hz", "description"))
    name = m.string("name")
    if not name.strip():
        raise m.fail("name", "must not be empty")
    dofs = _parse_dofs(m)
    duration = m.number("duration_s", positive=True)
    rate = m.number("control_rate_hz", 20.0, positive=True)
    if rate > 1000.0:
        raise m.fail("control_rate_hz", f"must be <= 1000 (the plant's rate), got {rate}")
    description = m.string("description", default="") if m.has("description") else ""

    ini = top.table("initial")
    ini.check_keys(("eta", "nu", "controller_error"))
    eta0 = ini.vector("eta", 6)
    if abs(eta0[4]) >= math.pi / 2:
        raise ini.fail("eta[4]", "initial pitch must be within (-pi/2, pi/2) (ZYX Euler singularity)")
    initial = InitialState(
        eta=eta0,
        nu=ini.vector("nu", 6, [0.0] * 6),
        controller_error=ini.number("controller_error", 0.0),
    )
    if not -1.0 < initial.controller_error < 1.0:
        raise ini.fail("controller_error", f"must be in (-1, 1) (a fraction), got {initial.controller_error}")

    trajectory = _parse_trajectory(top.table("trajectory"))

    dist = _no_disturbance()
    if top.has("disturbance"):
        d = top.table("disturbance")
        d.check_keys(("enabled", "pose_amplitude", "period_s", "current_ned_m_s"))
        dist = DisturbanceSpec(
            enabled=d.boolean("enabled", False),
            pose_amplitude=d.vector("pose_amplitude", 6, [0.0] * 6, nonneg=True),
            period_s=d.vector("period_s", 6, [5.0] * 6, positive=True, scalar_ok=True),
            current_ned_m_s=d.vector("current_ned_m_s", 3, [0.0] * 3),
        )
    model_error = 0.0
    if top.has("model_error"):
        me = top.table("model_error")
        me.check_keys(("pct",))
        model_error = me.number("pct")
        lo, hi = MODEL_ERROR_PCT_RANGE
        if not lo <= model_error <= hi:
            raise me.fail("pct", f"must be in [{lo:g}, {hi:g}] percent, got {model_error}")
    return Mission(
        name=name,
        dofs=dofs,
        duration_s=duration,
        initial=initial,
        trajectory=trajectory,
        disturbance=dist,
        model_error_pct=model_error,
        control_rate_hz=rate,
        description=description,
        source=source,
    )


def builtin_mission_path(name: str) -> Path:
    """Path of a shipped mission file."""
    return Path(str(resources.files("groundstation") / "data" / "missions" / f"{name}.toml"))


def load_mission(name_or_path: str | Path) -> Mission:
    """A built-in mission by name, or a mission file (``.toml`` or ``.json``) by path."""
    text_name = str(name_or_path)
    if text_name in BUILTIN_MISSIONS:
        path = builtin_mission_path(text_name)
    else:
        path = Path(name_or_path)
        if not path.exists():
            raise MissionError(
                "<file>",
                f"no such file, and not a built-in mission ({', '.join(BUILTIN_MISSIONS)})",
                text_name,
            )
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise MissionError("<file>", f"cannot read: {err.strerror}", str(path)) from err
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            where = f"line {err.lineno} column {err.colno}: {err.msg}"
            raise MissionError("<json>", where, str(path)) from err
    else:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise MissionError("<toml>", str(err), str(path)) from err
    return mission_from_mapping(data, str(path))
