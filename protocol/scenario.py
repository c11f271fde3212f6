"""The mission file as a contract: what both the ground station and the plant read from it.

A mission file (TOML or JSON) says what the vehicle should do and what the world
does to it. Two processes read it: the ground station (the reference trajectory, the
controlled DOF, the control rate: :mod:`groundstation.missions`) and the plant
(where the vehicle starts, the disturbance: ``oat-hil plant --mission``). The parts
both need, and the location of the shipped missions, live here once so the plant
does not import the ground station (DESIGN section 2).

Shipped missions: ``protocol/data/missions/NAME.toml``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from protocol.datafile import ErrorFactory, TableReader, frozen_array, read_table_file
from protocol.errors import ScenarioError

__all__ = [
    "BUILTIN_MISSIONS",
    "DOF_NAMES",
    "MISSION_SECTIONS",
    "MODEL_ERROR_PCT_RANGE",
    "DisturbanceSpec",
    "InitialState",
    "Scenario",
    "builtin_mission_path",
    "load_scenario",
    "mission_file_data",
    "parse_dofs",
    "scenario_from_mapping",
]

FloatArray = NDArray[np.float64]

#: The six degrees of freedom, in the order of eta = [x, y, z, phi, theta, psi] (Fossen 2011, SNAME).
DOF_NAMES: tuple[str, ...] = ("x", "y", "z", "roll", "pitch", "yaw")

#: The shipped mission names (files ``protocol/data/missions/NAME.toml``).
BUILTIN_MISSIONS: tuple[str, ...] = (
    "sine",
    "depth-orientation",
    "yaw-step",
    "surge-roll",
    "sway-pitch",
    "helix",
    "spiral",
)

#: Top-level tables of a mission file.
MISSION_SECTIONS: tuple[str, ...] = ("mission", "initial", "trajectory", "disturbance", "model_error")

#: Accepted bias of the controller's initial model, percent (a sanity range, ours: -100 %
#: would be a zero, singular model). Shared by mission files and ``oat-hil run --model-error``.
MODEL_ERROR_PCT_RANGE: tuple[float, float] = (-90.0, 500.0)

#: Highest control rate a mission may ask for: the plant's own rate (PlantConfig dt_s = 1 ms).
MAX_CONTROL_RATE_HZ = 1000.0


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
    ``eta_e``); the plant side turns it into a wave force/moment amplitude from the
    vehicle's inertia and damping. ``current_ned_m_s`` (3,) is a constant current.
    """

    enabled: bool
    pose_amplitude: FloatArray
    period_s: FloatArray
    current_ned_m_s: FloatArray


def no_disturbance() -> DisturbanceSpec:
    """The disturbance of a mission file without a ``[disturbance]`` table."""
    return DisturbanceSpec(False, frozen_array([0.0] * 6), frozen_array([5.0] * 6), frozen_array([0.0] * 3))


@dataclass(frozen=True)
class Scenario:
    """A mission file without its trajectory: name, DOF, duration, start, world."""

    name: str
    dofs: tuple[int, ...]
    duration_s: float
    initial: InitialState
    disturbance: DisturbanceSpec = field(default_factory=no_disturbance)
    model_error_pct: float = 0.0
    control_rate_hz: float = 20.0
    description: str = ""
    source: str = "<memory>"


def parse_dofs(r: TableReader) -> tuple[int, ...]:
    """The ``dofs`` list: names or indices, each once; returned sorted as indices."""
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


def scenario_from_mapping(
    data: Any, source: str = "<memory>", make_error: ErrorFactory = ScenarioError
) -> tuple[Scenario, TableReader]:
    """Validate a parsed mission mapping's shared parts; also returns the top-level reader.

    The trajectory table is the ground station's and is left to it (through the
    reader); every other table is checked here, with ``make_error`` naming the field.
    """
    if not isinstance(data, Mapping):
        raise make_error("<top>", f"expected a table, got {type(data).__name__}", source)
    top = TableReader(data, "", source, make_error)
    top.check_keys(MISSION_SECTIONS)
    m = top.table("mission")
    m.check_keys(("name", "dofs", "duration_s", "control_rate_hz", "description"))
    name = m.string("name")
    if not name.strip():
        raise m.fail("name", "must not be empty")
    dofs = parse_dofs(m)
    duration = m.number("duration_s", positive=True)
    rate = m.number("control_rate_hz", 20.0, positive=True)
    if rate > MAX_CONTROL_RATE_HZ:
        raise m.fail("control_rate_hz", f"must be <= {MAX_CONTROL_RATE_HZ:g} (the plant's rate), got {rate}")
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

    dist = no_disturbance()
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
    scenario = Scenario(
        name=name,
        dofs=dofs,
        duration_s=duration,
        initial=initial,
        disturbance=dist,
        model_error_pct=model_error,
        control_rate_hz=rate,
        description=description,
        source=source,
    )
    return scenario, top


def builtin_mission_path(name: str) -> Path:
    """Path of a shipped mission file."""
    return Path(str(resources.files("protocol") / "data" / "missions" / f"{name}.toml"))


def mission_file_data(
    name_or_path: str | Path, make_error: ErrorFactory = ScenarioError
) -> tuple[dict[str, Any], str]:
    """(parsed mapping, source path) of a built-in mission by name or a ``.toml``/``.json`` file."""
    text_name = str(name_or_path)
    if text_name in BUILTIN_MISSIONS:
        path = builtin_mission_path(text_name)
    else:
        path = Path(name_or_path)
        if not path.exists():
            raise make_error(
                "<file>",
                f"no such file, and not a built-in mission ({', '.join(BUILTIN_MISSIONS)})",
                text_name,
            )
    return read_table_file(path, make_error), str(path)


def load_scenario(name_or_path: str | Path) -> Scenario:
    """The shared parts of a mission (the plant's view): :class:`ScenarioError` names a bad field."""
    data, source = mission_file_data(name_or_path)
    return scenario_from_mapping(data, source)[0]
