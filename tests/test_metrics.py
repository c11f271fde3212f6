"""Metrics on signals whose answers are known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from groundstation.metrics import (
    oscillation,
    percentiles_us,
    rmse,
    settling_time,
    steady_state_error,
    steady_state_max,
    tracking_error,
    ultimate_bound,
    wrap_angle,
)


def test_rmse_of_a_sine_is_amplitude_over_root_two() -> None:
    t = np.linspace(0.0, 10.0, 10001)[:-1]
    amp = 0.37
    e = amp * np.sin(2 * np.pi * t / 2.0)
    assert rmse(e) == pytest.approx(amp / math.sqrt(2), rel=1e-6)
    two = rmse(np.stack([e, 2 * e], axis=1))
    assert two[1] == pytest.approx(2 * two[0])


@given(st.floats(-50.0, 50.0))
def test_wrap_angle_lands_in_half_open_interval(a: float) -> None:
    w = float(wrap_angle(a))
    assert -math.pi < w <= math.pi + 1e-12
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)


def test_tracking_error_wraps_angles_only() -> None:
    eta = np.array([[3.0, 0, 0, 3.1, 0, -3.1]])
    ref = np.array([[-3.0, 0, 0, -3.1, 0, 3.1]])
    e = tracking_error(eta, ref, (0, 3, 5))
    assert e[0, 0] == pytest.approx(6.0)  # a position is not an angle
    assert e[0, 1] == pytest.approx(6.2 - 2 * math.pi)
    assert e[0, 2] == pytest.approx(-6.2 + 2 * math.pi)


def test_settling_time_of_first_order_step_matches_analytic() -> None:
    tau = 2.0
    t = np.linspace(0.0, 30.0, 30001)
    e = np.exp(-t / tau)  # unit initial error
    s = settling_time(t, e, scale=1.0, band=0.05)
    assert not s.flagged and s.band == 0.05
    assert s.time_s == pytest.approx(-tau * math.log(0.05), abs=2e-3)
    s2 = settling_time(t, e, scale=1.0, band=0.02)
    assert s2.time_s == pytest.approx(-tau * math.log(0.02), abs=2e-3)


def test_settling_falls_back_to_ten_percent_and_flags() -> None:
    t = np.linspace(0.0, 20.0, 2001)
    e = 0.07 * np.ones_like(t)  # stays at 7 % of scale 1: never in 5 %, in 10 % from t=0
    e[:100] = 1.0
    s = settling_time(t, e, scale=1.0)
    assert s.flagged and s.band == 0.10
    assert s.time_s == pytest.approx(t[100])
    never = settling_time(t, np.ones_like(t), scale=1.0)
    assert never.flagged and not never.settled and math.isnan(never.time_s)


def test_settling_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="scale"):
        settling_time([0.0, 1.0], [1.0, 0.0], scale=0.0)
    with pytest.raises(ValueError, match="equal-length"):
        settling_time([0.0, 1.0], [1.0], scale=1.0)


def test_oscillation_is_peak_to_peak_after_settling() -> None:
    t = np.linspace(0.0, 10.0, 10001)
    e = np.where(t < 5.0, 10.0 * np.cos(t), 0.02 * np.sin(2 * np.pi * t))
    assert oscillation(t, e, after_s=5.0) == pytest.approx(0.04, rel=1e-3)
    assert oscillation(t, e) > 19.0


def test_steady_state_error_uses_the_tail_only() -> None:
    t = np.linspace(0.0, 10.0, 1001)
    e = np.where(t >= 8.0, -0.01, 5.0)
    assert steady_state_error(t, e, 0.2) == pytest.approx(0.01)
    e2 = np.where(t >= 8.0, 0.01 * np.sin(7 * t), 5.0)
    assert steady_state_max(t, e2, 0.2) == pytest.approx(0.01, rel=1e-3)
    with pytest.raises(ValueError):
        steady_state_error(t, e, 0.0)


def test_ultimate_bound_tells_decay_from_growth() -> None:
    t = np.linspace(0.0, 40.0, 801)
    decaying = 1.0 + 3.0 * np.exp(-t / 3.0) + 0.1 * np.sin(t)
    b = ultimate_bound(t, decaying)
    assert b.bounded and b.max == pytest.approx(4.0, abs=1e-9) and b.final_bound < 1.2
    growing = 0.1 * t
    assert not ultimate_bound(t, growing).bounded
    level = 2.0 + 0.02 * np.random.default_rng(0).uniform(size=t.size)  # flat, noisy: bounded
    assert ultimate_bound(t, level).bounded


def test_percentiles_ignore_nan() -> None:
    p = percentiles_us([1.0, 2.0, 3.0, math.nan])
    assert p["median"] == 2.0 and p["max"] == 3.0
    assert math.isnan(percentiles_us([math.nan])["p99"])


def test_command_ripple_sees_a_limit_cycle_and_not_a_smooth_command() -> None:
    from groundstation.metrics import command_ripple

    t = np.arange(0.0, 30.0, 0.05)
    smooth = 1.5 + 0.5 * np.sin(2 * np.pi * t / 60.0)  # a helix-like slow command
    chatter = smooth + 0.8 * np.sign(np.sin(2 * np.pi * 1.3 * t))  # bound-to-bound at 1.3 Hz
    r = command_ripple(t, np.stack([smooth, chatter], axis=1), after_s=5.0)
    assert r[0] < 0.01, r
    assert 1.4 < r[1] < 2.2, r  # about the 1.6 peak-to-peak of the square wave, less its 1 s mean
    assert command_ripple(t[:1], smooth[:1]).shape == (1,)


def test_target_motion_slack_separates_a_moving_target_from_a_drifting_estimate() -> None:
    from groundstation.metrics import target_motion_slack

    t = np.linspace(0.0, 40.0, 801)
    # the target moves away monotonically in the last half; the estimate is held
    target = np.stack([np.where(t > 20.0, 0.1 * (t - 20.0) / 20.0, 0.0), np.zeros_like(t)], axis=1)
    held = np.array([-0.5, 0.0])
    dist_held = np.linalg.norm(target - held, axis=1)
    slack = target_motion_slack(t, target)
    assert slack == pytest.approx(0.05, abs=1e-3)  # the target moved 0.05 between the two windows
    assert not ultimate_bound(t, dist_held).bounded  # plain criterion: looks like growth
    assert ultimate_bound(t, dist_held, slack=slack).bounded  # explained by the target's motion
    # the estimate drifting away from a fixed target is not excused
    fixed = np.zeros((len(t), 2))
    drifting = np.linalg.norm(fixed - np.stack([0.5 + 0.01 * t, 0.0 * t], axis=1), axis=1)
    assert target_motion_slack(t, fixed) == 0.0
    assert not ultimate_bound(t, drifting, slack=target_motion_slack(t, fixed)).bounded
