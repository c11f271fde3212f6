"""The paper report's disturbance sweep: the missions it builds and the ranking it reports."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from groundstation.controllers import attainable_box
from groundstation.missions import load_mission
from hil.dynamics import plant_model
from hil.paper import (
    PaperRuns,
    _calibrated_check,
    _calibrated_section,
    _calibrated_summary,
    _sweep_summary,
    _table3_split,
    bisect_crossing,
    rmse_split,
    sweep_mission,
)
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
    # a jump across the target: of the points evaluated, the one nearest the target in value
    x, trace = bisect_crossing(lambda v: 1.0 if v < 0.7 else 9.0, 0.0, 1.0, 4.8, 1e-3)
    assert x is not None and 0.699 <= x < 0.7
    x, _ = bisect_crossing(lambda v: 4.0 if v < 0.7 else 5.0, 0.0, 1.0, 4.8, 1e-3)
    assert x is not None and 0.7 <= x <= 0.701
    # not monotone: a point evaluated early can be nearer than the last bracket's ends
    bumpy = {0.0: 1.0, 1.0: 9.0, 0.5: 4.79, 0.625: 1.0}  # 9.0 elsewhere: the last bracket [0.625, 0.6875]
    x, trace = bisect_crossing(lambda v: bumpy.get(v, 9.0), 0.0, 1.0, 4.8, 0.1)
    assert [p[0] for p in trace] == [0.0, 1.0, 0.5, 0.75, 0.625, 0.6875]
    assert x == 0.5  # outside the last bracket, but its value 4.79 is the nearest the target
    # no straddle: never reaches it, or already above it at lo
    none, trace = bisect_crossing(lambda v: v, 0.0, 1.0, 4.8, 1e-3)
    assert none is None and len(trace) == 2
    none, trace = bisect_crossing(lambda v: 5.0 + v, 0.0, 1.0, 4.8, 1e-3)
    assert none is None and len(trace) == 2
    # an end or a midpoint exactly on the target is returned at once
    assert bisect_crossing(lambda v: 4.8 + v, 0.0, 1.0, 4.8, 1e-3) == (0.0, [(0.0, 4.8)])
    assert bisect_crossing(lambda v: 3.8 + v, 0.0, 1.0, 4.8, 1e-3)[0] == 1.0
    assert bisect_crossing(lambda v: 4.3 + v, 0.0, 1.0, 4.8, 1e-3)[0] == 0.5
    # NaN: no answer (the trace keeps it); a bad bracket or tolerance: an error, not an endless loop
    assert bisect_crossing(lambda v: math.nan if 0.0 < v < 1.0 else 9.0 * v, 0.0, 1.0, 4.8, 1e-3)[0] is None
    for lo, hi, tol in ((1.0, 0.0, 1e-3), (0.0, 1.0, 0.0), (0.0, math.inf, 1e-3)):
        with pytest.raises(ValueError, match="bisect_crossing"):
            bisect_crossing(lambda v: v, lo, hi, 0.5, tol)
    # a tolerance below the floats' spacing ends when the bracket is two adjacent floats
    x, trace = bisect_crossing(lambda v: v, 0.0, 1.0, 0.3, 1e-300)
    assert x == pytest.approx(0.3, abs=1e-15) and len(trace) < 70


def _free_runs(free: dict[str, float]) -> PaperRuns:
    runs = PaperRuns(seed=0, duration_override_s=None)
    for c, v in free.items():  # what _calibrated_summary reads of a run: its metrics
        runs.runs[("sine-free", c)] = SimpleNamespace(metrics={"rmse": {"x": v}})  # type: ignore[assignment]
    return runs


def test_calibrated_summary_ranks_and_reduces_by_the_means() -> None:
    runs = _free_runs({"ffampc": 1.0, "mpc": 0.5, "pid": 2.0})
    runs.calibrated = [
        {"period_s": 2.0, "force_fraction": 0.9, "force_n": 9.0, "seeds": [0, 1, 2],
         "rmse": {"ffampc": [1.0, 1.0, 4.0], "mpc": [3.0, 3.0, 3.0], "pid": [8.0, 0.5, 8.0]}},
        {"period_s": 1.0, "force_fraction": None, "target_x": 4.8, "trace": [[0.1, 0.9], [2.0, 3.0]]},
    ]  # fmt: skip
    row, empty = _calibrated_summary(runs)
    assert row["mean"] == {"ffampc": 2.0, "mpc": 3.0, "pid": 5.5}  # means, not the medians (1, 3, 8)
    assert row["lowest"] == "ffampc" and row["ffampc_best_seeds"] == 1  # seed 1 is PID's, seed 2 the MPC's
    assert row["mean_reduction_pct"]["vs_mpc"] == pytest.approx(100.0 / 3.0)
    assert row["mean_reduction_pct"]["vs_pid"] == pytest.approx(100.0 * 3.5 / 5.5)
    assert row["increase_x_vs_free"] == {"ffampc": 2.0, "mpc": 6.0, "pid": 2.75}
    assert "mean" not in empty and empty["force_fraction"] is None


def test_calibrated_check_fails_on_a_period_without_a_force_and_the_section_says_so() -> None:
    """A period where no force gave x4.8 is not a pass "at every period", and the report names it."""
    runs = _free_runs({"ffampc": 1.0, "mpc": 1.0, "pid": 1.0})
    runs.calibrated = [
        {"period_s": 2.0, "force_fraction": 0.9, "force_n": 9.0, "pose_equivalent_m": 0.03, "seeds": [0, 1],
         "mpc_x_calibration": 4.7, "rmse": {"ffampc": [1.0, 1.0], "mpc": [2.0, 2.0], "pid": [3.0, 3.0]}},
        {"period_s": 1.0, "force_fraction": None, "target_x": 4.8, "trace": [[0.1, 0.93], [2.0, 3.1]]},
    ]  # fmt: skip
    cal = _calibrated_summary(runs)
    check = _calibrated_check(cal)
    assert check is not None and check["pass"] is False
    assert "1 s: not compared" in check["measured"] and "x0.93 at 0.1" in check["measured"]
    assert "x3.1 at 2 x the bound" in check["measured"]
    assert _calibrated_check(cal[:1])["pass"] is True  # type: ignore[index]
    assert _calibrated_check([]) is None
    text = "\n".join(_calibrated_section({"calibrated_disturbance": cal}, ("ffampc", "mpc", "pid")))
    assert "| 2 | 9 (0.9) | 0.03 | x4.7 | x2 | 1 | 2 | 3 | FF-AMPC | 2 of 2 | 50 % / 66.7 % |" in text
    assert "| 1 | not found: the MPC's ratio x0.93 at 0.1 x the bound, x3.1 at 2 x the bound" in text
    assert "lowest mean RMSE at 1 of 2 periods (2 s); at 1 s no force was found" in text


def test_rmse_split_divides_the_error_at_the_time_and_keeps_the_total() -> None:
    t = np.arange(0.0, 10.0, 0.05)
    e = np.where(t < 5.0, 2.0, 0.5)
    got = rmse_split(t, e, 5.0)
    assert got["start"] == pytest.approx(2.0)
    assert got["after_start"] == pytest.approx(0.5)
    # equal windows: share = 4 / (4 + 0.25); the two RMSEs recombine into the whole run's
    assert got["start_share_of_squared_error"] == pytest.approx(4.0 / 4.25)
    whole = math.sqrt(0.5 * got["start"] ** 2 + 0.5 * got["after_start"] ** 2)
    assert whole == pytest.approx(float(np.sqrt(np.mean(e**2))))
    late = rmse_split(t, e, 20.0)  # nothing after the split
    assert late["start"] == pytest.approx(float(np.sqrt(np.mean(e**2))))
    assert math.isnan(late["after_start"]) and late["start_share_of_squared_error"] == pytest.approx(1.0)
    assert math.isnan(rmse_split(t, np.zeros_like(t), 5.0)["start_share_of_squared_error"])
    with pytest.raises(ValueError, match="shape"):
        rmse_split(t, e[:-1], 5.0)


def test_table3_split_names_the_lowest_after_the_start() -> None:
    def split(start: float, after: float) -> dict[str, float]:
        return {"split_s": 5.0, "start": start, "after_start": after, "start_share_of_squared_error": 0.9}

    s = {
        "table3": {
            "ffampc": {"split": {"free": split(8e-3, 3e-4), "disturbed": split(7e-3, 9e-4)}},
            "mpc": {"split": {"free": split(8e-3, 1e-4), "disturbed": split(7e-3, 6e-4)}},
            "pid": {"split": {"free": split(7e-3, 8e-4), "disturbed": split(7e-3, 3e-3)}},
        }
    }
    text = "\n".join(_table3_split(s, ("ffampc", "mpc", "pid")))
    assert "split at 5 s" in text and "| MPC | 0.008 | 0.0001 | 0.007 | 0.0006 | 90 % |" in text
    assert "the lowest RMSE is MPC's; FF-AMPC's is 50 % above it." in text
    s["table3"]["ffampc"]["split"]["disturbed"] = split(7e-3, 5e-4)
    assert "the lowest RMSE is FF-AMPC's." in "\n".join(_table3_split(s, ("ffampc", "mpc", "pid")))
    assert _table3_split({"table3": {"mpc": {}}}, ("mpc",)) == []  # older results: no split, no section
    # from results.json (NaN written as null) and a zero best: no crash, no ratio
    s["table3"]["mpc"]["split"]["disturbed"] = {**split(7e-3, 0.0), "start_share_of_squared_error": None}
    s["table3"]["ffampc"]["split"]["disturbed"] = split(7e-3, 9e-4)
    text = "\n".join(_table3_split(s, ("ffampc", "mpc", "pid")))
    assert "| 0.007 | 0 | NaN |" in text and "the lowest RMSE is MPC's." in text
