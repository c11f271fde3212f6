"""Missions: built-ins load, references are smooth and consistent, bad files are refused clearly."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from groundstation.missions import (
    BUILTIN_MISSIONS,
    MissionError,
    builtin_mission_path,
    load_mission,
    mission_from_mapping,
)


def _builtin_data(name: str) -> dict[str, Any]:
    return tomllib.loads(builtin_mission_path(name).read_text(encoding="utf-8"))


@pytest.mark.parametrize("name", BUILTIN_MISSIONS)
def test_builtin_loads_and_derivative_matches_finite_difference(name: str) -> None:
    m = load_mission(name)
    assert m.name == name
    assert m.duration_s > 0 and m.dofs == tuple(sorted(set(m.dofs)))
    h = 1e-5
    for t in np.linspace(0.3, m.duration_s - 0.3, 7):
        eta_p, _ = m.reference(t + h)
        eta_m, _ = m.reference(t - h)
        _, eta_dot = m.reference(t)
        np.testing.assert_allclose(eta_dot, (eta_p - eta_m) / (2 * h), atol=1e-6)


def test_paper_scenarios_hold_the_papers_values() -> None:
    d = load_mission("depth-orientation")
    ref0, _ = d.reference(0.0)
    eta0 = (d.initial.eta - ref0)[[2, 3, 4, 5]]
    np.testing.assert_allclose(eta0, [0.25, math.pi / 6, -math.pi / 6, -math.pi / 2])
    np.testing.assert_allclose(d.disturbance.pose_amplitude[2:], [0.05] * 4)
    assert d.dofs == (2, 3, 4, 5) and d.duration_s == 40.0
    # 10 % error in the controller's initial state
    np.testing.assert_allclose(d.controller_initial_eta()[2:] - ref0[2:], 1.1 * eta0)
    y = load_mission("yaw-step")
    assert y.reference(5.0)[0][5] == pytest.approx(math.pi / 4) and y.initial.eta[5] == 0.0
    assert load_mission("sine").dofs == (0,)


def test_helix_is_a_circle_with_tangent_heading_and_heave() -> None:
    m = load_mission("helix")
    traj = m.trajectory
    for t in (0.0, 7.0, 33.0):
        eta, eta_dot = m.reference(t)
        r = math.hypot(eta[0] - traj.center_m[0], eta[1] - traj.center_m[1])
        assert r == pytest.approx(traj.radius_m)
        heading = math.atan2(eta_dot[1], eta_dot[0])
        assert heading == pytest.approx(math.remainder(eta[5], 2 * math.pi), abs=1e-9)
        assert eta_dot[2] == pytest.approx(traj.heave_rate_m_s)


def test_spiral_radius_grows_and_heading_follows_velocity() -> None:
    m = load_mission("spiral")
    c = m.trajectory.center_m
    radii = [math.hypot(*(m.reference(t)[0][:2] - c[:2])) for t in (0.0, 20.0, 40.0)]
    assert radii[0] < radii[1] < radii[2]
    for t in (0.0, 13.0, 50.0):
        eta, eta_dot = m.reference(t)
        heading = math.atan2(eta_dot[1], eta_dot[0])
        assert heading == pytest.approx(math.remainder(eta[5], 2 * math.pi), abs=1e-9)
    assert m.initial.eta[5] == pytest.approx(m.reference(0.0)[0][5])


def test_window_samples_the_reference_on_the_control_grid() -> None:
    m = load_mission("sine")
    w = m.window(1.0, 10, 0.05)
    assert w.eta.shape == (11, 6) and w.eta_dot is not None and w.eta_dot.shape == (11, 6)
    np.testing.assert_allclose(w.t_s, 1.0 + 0.05 * np.arange(11))
    np.testing.assert_allclose(w.eta[4], m.reference(1.2)[0])


def test_setpoints_hold_and_linear_interpolation() -> None:
    data = _builtin_data("yaw-step")
    data["trajectory"] = {
        "kind": "setpoints",
        "interpolation": "linear",
        "points": [[0.0, 0, 0, 1, 0, 0, 0], [10.0, 0, 0, 2, 0, 0, 1.0]],
    }
    m = mission_from_mapping(data)
    eta, eta_dot = m.reference(5.0)
    assert eta[2] == pytest.approx(1.5) and eta_dot[5] == pytest.approx(0.1)
    assert m.reference(20.0)[0][2] == pytest.approx(2.0)
    data["trajectory"]["interpolation"] = "hold"
    h = mission_from_mapping(data)
    assert h.reference(9.9)[0][2] == 1.0 and h.reference(10.0)[0][2] == 2.0
    assert not np.any(h.reference(5.0)[1])


def test_toml_and_json_files_give_the_same_mission(tmp_path: Path) -> None:
    data = _builtin_data("depth-orientation")
    jpath = tmp_path / "m.json"
    jpath.write_text(json.dumps(data), encoding="utf-8")
    a = load_mission("depth-orientation")
    b = load_mission(jpath)
    assert a.dofs == b.dofs and a.duration_s == b.duration_s
    np.testing.assert_array_equal(a.initial.eta, b.initial.eta)
    np.testing.assert_array_equal(a.reference(3.0)[0], b.reference(3.0)[0])


def _mutate(path: tuple[str, ...], value: Any, base: str = "sine") -> dict[str, Any]:
    data = _builtin_data(base)
    node = data
    for k in path[:-1]:
        node = node[k]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return data


_DELETE = object()

BAD_CASES = [
    (("mission", "duration_s"), -1.0, "mission.duration_s", "must be > 0"),
    (("mission", "duration_s"), _DELETE, "mission.duration_s", "missing"),
    (("mission", "duration_s"), "long", "mission.duration_s", "expected a number"),
    (("mission", "dofs"), ["x", "surge"], "mission.dofs[1]", "unknown DOF 'surge'"),
    (("mission", "dofs"), ["x", "x"], "mission.dofs[1]", "listed twice"),
    (("mission", "dofs"), [7], "mission.dofs[0]", "0..5"),
    (("mission", "dofs"), [], "mission.dofs", "non-empty"),
    (("mission", "control_rate_hz"), 5000.0, "mission.control_rate_hz", "<= 1000"),
    (("mission", "speed"), 3, "mission.speed", "unknown field"),
    (("initial", "eta"), [0, 0, 1], "initial.eta", "expected 6 values, got 3"),
    (("initial", "eta"), [0, 0, 1, 0, 1.6, 0], "initial.eta[4]", "Euler singularity"),
    (("initial", "controller_error"), 2.0, "initial.controller_error", "(-1, 1)"),
    (("trajectory", "kind"), "circle", "trajectory.kind", "must be one of"),
    (("trajectory", "amplitude"), [0.3, 0, 0, 0, 0, "a"], "trajectory.amplitude[5]", "expected a number"),
    (("trajectory", "period_s"), [0.0, 1, 1, 1, 1, 1], "trajectory.period_s[0]", "must be > 0"),
    (("trajectory", "amplitude"), [math.nan, 0, 0, 0, 0, 0], "trajectory.amplitude[0]", "finite"),
    (("disturbance", "pose_amplitude"), [-0.1, 0, 0, 0, 0, 0], "disturbance.pose_amplitude[0]", ">= 0"),
    (("disturbance", "enabled"), "yes", "disturbance.enabled", "true or false"),
    (("model_error", "pct"), 1000.0, "model_error.pct", "[-90, 500]"),
    (("model_error",), [1], "model_error", "expected a table"),
    (("trajectories",), {}, "trajectories", "unknown field"),
]


@pytest.mark.parametrize(("path", "value", "field", "reason"), BAD_CASES, ids=[c[2] for c in BAD_CASES])
def test_bad_mission_names_field_and_reason(
    path: tuple[str, ...], value: Any, field: str, reason: str
) -> None:
    with pytest.raises(MissionError) as info:
        mission_from_mapping(_mutate(path, value), "bad.toml")
    assert info.value.field == field
    assert reason in info.value.reason
    assert str(info.value).startswith(f"bad.toml: {field}: ")


def test_bad_setpoints_and_helix_are_refused() -> None:
    data = _builtin_data("yaw-step")
    data["trajectory"]["points"] = [[0.0, 0, 0, 1, 0, 0, 0], [0.0, 0, 0, 1, 0, 0, 1]]
    with pytest.raises(MissionError, match=r"trajectory\.points: set-point times must be strictly incr"):
        mission_from_mapping(data)
    data["trajectory"]["points"] = [[0.0, 0, 0, 1, 0, 0]]
    with pytest.raises(MissionError, match=r"trajectory\.points\[0\]: expected 7 numbers"):
        mission_from_mapping(data)
    helix = _builtin_data("helix")
    helix["trajectory"]["radius_m"] = 0.0
    with pytest.raises(MissionError, match=r"trajectory\.radius_m: must be > 0"):
        mission_from_mapping(helix)
    helix["trajectory"]["radius_m"] = 1.0
    del helix["trajectory"]["period_s"]
    with pytest.raises(MissionError, match=r"trajectory\.period_s: missing"):
        mission_from_mapping(helix)


def test_bad_files_are_refused_with_location(tmp_path: Path) -> None:
    with pytest.raises(MissionError, match="not a built-in mission"):
        load_mission(tmp_path / "nope.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[mission\nname = 1\n", encoding="utf-8")
    with pytest.raises(MissionError, match=r"broken\.toml: <toml>"):
        load_mission(broken)
    bj = tmp_path / "broken.json"
    bj.write_text('{"mission": {"name": "x",}}', encoding="utf-8")
    with pytest.raises(MissionError, match=r"<json>: line 1 column"):
        load_mission(bj)
    notable = tmp_path / "list.json"
    notable.write_text("[1, 2]", encoding="utf-8")
    with pytest.raises(MissionError, match="expected a table"):
        load_mission(notable)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(bytes(range(128, 256)))
    with pytest.raises(MissionError, match=r"binary\.toml: <file>: not UTF-8 text \(byte 0\)"):
        load_mission(binary)


@pytest.mark.parametrize("name", BUILTIN_MISSIONS)
def test_vectorised_reference_equals_pointwise(name: str) -> None:
    m = load_mission(name)
    t = np.linspace(0.0, m.duration_s, 13)
    eta, eta_dot = m.reference(t)
    assert eta.shape == (13, 6) and eta_dot.shape == (13, 6)
    for i, ti in enumerate(t):
        e1, d1 = m.reference(float(ti))
        np.testing.assert_allclose(eta[i], e1, atol=1e-12)
        np.testing.assert_allclose(eta_dot[i], d1, atol=1e-12)
