"""The paper report's disturbance sweep: the missions it builds and the ranking it reports."""

from __future__ import annotations

import numpy as np
import pytest

from groundstation.controllers import attainable_box
from groundstation.missions import load_mission
from hil.dynamics import plant_model
from hil.paper import PaperRuns, _calibrated_summary, _sweep_summary, bisect_crossing, sweep_mission
from hil.runner import wave_amplitude_from_pose
from protocol.vehicle import VehicleDescription


@pytest.mark.parametrize(("period_s", "fraction"), [(4.0, 0.4), (2.0, 0.8), (1.0, 1.2)])
def test_sweep_mission_applies_the_stated_force(
    vehicle: VehicleDescription, period_s: float, fraction: float
) -> None:
    sine = load_mission("sine")
    m = sweep_mission(sine, vehicle, period_s, fraction)
    model = plant_model(vehicle, neutral_buoyancy=True)
    force = wave_amplitude_from_pose(model, m.disturbance.pose_amplitude, m.disturbance.period_s)
    bound = float(attainable_box(vehicle, (0,))[0])
    assert force[0] == pytest.approx(fraction * bound, rel=1e-12)
    assert np.all(force[1:] == 0.0)
    assert np.all(m.disturbance.period_s == period_s)
    assert m.trajectory == sine.trajectory and m.dofs == sine.dofs  # nothing else changes


def test_sweep_summary_ranks_by_mean_and_counts_seed_wins() -> None:
    runs = PaperRuns(seed=0, duration_override_s=None)
    runs.sweep = [
        {
            "period_s": 4.0,
            "force_fraction": 0.4,
            "force_n": 4.0,
            "pose_equivalent_m": 0.05,
            "seeds": [0, 1, 2],
            "rmse": {"ffampc": [1.0, 3.0, 1.0], "mpc": [2.0, 2.0, 2.0], "pid": [1.5, 1.5, 1.5]},
            "saturated_fraction": {"ffampc": 0.0, "mpc": 0.0, "pid": 0.0},
        }
    ]
    (row,) = _sweep_summary(runs)
    assert row["lowest"] == "pid"  # means 1.667, 2.0, 1.5
    assert row["ffampc_best_seeds"] == 2  # seeds 0 and 2
    assert row["mean"]["ffampc"] == pytest.approx(5.0 / 3.0)


def test_bisect_crossing_finds_the_crossing_to_the_tolerance_and_says_when_there_is_none() -> None:
    x, trace = bisect_crossing(lambda v: v * v, 0.0, 3.0, 2.0, 1e-4)
    assert x == pytest.approx(2.0**0.5, abs=1e-4)
    assert len(trace) == 2 + 15  # both ends, then halvings of 3.0 down to 1e-4
    # a jump across the target: the end of the last bracket nearer the target in value
    x, _ = bisect_crossing(lambda v: 1.0 if v < 0.7 else 9.0, 0.0, 1.0, 4.8, 1e-3)
    assert x is not None and 0.699 <= x < 0.7
    x, _ = bisect_crossing(lambda v: 4.0 if v < 0.7 else 5.0, 0.0, 1.0, 4.8, 1e-3)
    assert x is not None and 0.7 <= x <= 0.701
    none, trace = bisect_crossing(lambda v: v, 0.0, 1.0, 4.8, 1e-3)  # never reaches it
    assert none is None and len(trace) == 2


def test_calibrated_summary_ranks_and_reduces_by_the_means() -> None:
    runs = PaperRuns(seed=0, duration_override_s=None)
    runs.calibrated = [
        {"period_s": 2.0, "force_fraction": 0.9, "force_n": 9.0, "seeds": [0, 1],
         "rmse": {"ffampc": [1.0, 3.0], "mpc": [2.0, 4.0], "pid": [8.0, 1.0]}},
        {"period_s": 1.0, "force_fraction": None, "trace": [[0.1, 0.9], [2.0, 3.0]]},  # no crossing
    ]  # fmt: skip
    row, empty = _calibrated_summary(runs)
    assert row["mean"] == {"ffampc": 2.0, "mpc": 3.0, "pid": 4.5}
    assert row["lowest"] == "ffampc" and row["ffampc_best_seeds"] == 1  # seed 1 is PID's
    assert row["mean_reduction_pct"]["vs_mpc"] == pytest.approx(100.0 / 3.0)
    assert row["mean_reduction_pct"]["vs_pid"] == pytest.approx(100.0 * 2.5 / 4.5)
    assert "mean" not in empty and empty["force_fraction"] is None
