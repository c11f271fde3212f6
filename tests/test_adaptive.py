"""The adaptive law (eqs. 12-13): Theta-tilde shrinks, the (2 - alpha)/lambda condition always holds."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from groundstation.adaptive import AdaptiveEstimator


def _linear_plant(seed: int, n: int = 4) -> np.ndarray:
    """A known incremental velocity model [Phi Gamma] (n x 2n), stable."""
    rng = np.random.default_rng(seed)
    phi = 0.9 * np.eye(n) + 0.03 * rng.standard_normal((n, n))
    gamma = np.diag(rng.uniform(0.05, 0.2, n)) + 0.01 * rng.standard_normal((n, n))
    return np.hstack([phi, gamma])


def _run(theta: np.ndarray, est: AdaptiveEstimator, steps: int, seed: int, input_scale: float) -> dict:
    """Drive x+ = Phi x + Gamma u with random inputs; record ||Theta_tilde|| and the condition."""
    rng = np.random.default_rng(seed)
    n = theta.shape[0]
    x = np.zeros(n)
    norms = [np.linalg.norm(theta - est.theta_hat)]
    used = []
    for _ in range(steps):
        u = input_scale * rng.standard_normal(n)
        reg = np.concatenate([x, u])
        x_next = theta @ reg
        step = est.update(reg, x_next)
        used.append(step.normalised_norm_sq)
        norms.append(np.linalg.norm(theta - est.theta_hat))
        x = x_next
    return {"norms": np.array(norms), "used": np.array(used)}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_theta_tilde_shrinks_on_a_known_linear_plant(seed: int) -> None:
    theta = _linear_plant(seed)
    theta0 = theta * np.r_[np.full(4, 0.8), np.full(4, 1.5)]  # biased start: Phi -20 %, Gamma +50 %
    est = AdaptiveEstimator(theta0, lam=0.5, alpha=0.5)
    out = _run(theta, est, 400, seed, input_scale=1.0)
    norms = out["norms"]
    assert np.all(np.diff(norms) <= 1e-12)  # never grows (Lyapunov)
    assert norms[-1] < 0.05 * norms[0]  # and converges under persistent excitation


@pytest.mark.parametrize("scale", [0.1, 3.0, 30.0])
def test_condition_is_never_broken_whatever_the_regressor_size(scale: float) -> None:
    theta = _linear_plant(4)
    lam, alpha = 20.0, 0.5
    est = AdaptiveEstimator(np.zeros_like(theta), lam=lam, alpha=alpha)
    out = _run(theta, est, 300, 5, input_scale=scale)
    assert np.all(out["used"] <= (2.0 - alpha) / lam * (1 + 1e-12))
    assert np.all(np.diff(out["norms"]) <= 1e-9)
    assert out["norms"][-1] < 0.5 * out["norms"][0]


def test_without_normalisation_the_same_gain_diverges() -> None:
    """The condition matters: the raw update with X'X > 2/lambda makes Theta-tilde grow."""
    theta = _linear_plant(6)
    lam = 2.0
    rng = np.random.default_rng(6)
    raw = np.zeros_like(theta)
    est = AdaptiveEstimator(np.zeros_like(theta), lam=lam, alpha=0.5)
    for _ in range(20):
        reg = 3.0 * rng.standard_normal(8)
        y = theta @ reg
        raw += lam * np.outer(y - raw @ reg, reg)  # eq. 12 without the condition
        est.update(reg, y)
    assert np.linalg.norm(theta - raw) > 1e3 * np.linalg.norm(theta)
    assert np.linalg.norm(theta - est.theta_hat) < np.linalg.norm(theta)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    lam=st.floats(0.01, 50.0),
    alpha=st.floats(0.0, 2.0),
    scale=st.floats(1e-3, 1e3),
)
def test_lyapunov_decrease_for_any_gain_and_regressor(
    seed: int, lam: float, alpha: float, scale: float
) -> None:
    rng = np.random.default_rng(seed)
    theta = rng.standard_normal((3, 5))
    est = AdaptiveEstimator(rng.standard_normal((3, 5)), lam=lam, alpha=alpha)
    before = np.linalg.norm(theta - est.theta_hat) ** 2
    for _ in range(5):
        reg = scale * rng.standard_normal(5)
        x_tilde = (theta - est.theta_hat) @ reg
        step = est.update(reg, theta @ reg)
        after = np.linalg.norm(theta - est.theta_hat) ** 2
        assert step.normalised_norm_sq <= (2.0 - alpha) / lam * (1 + 1e-9)
        # ||Theta~+||^2 <= ||Theta~||^2 - alpha lambda_eff ||x~||^2 (module docstring)
        bound = before - alpha * step.gain * float(x_tilde @ x_tilde)
        assert after <= bound + 1e-9 * max(1.0, before)
        before = after


def test_dead_zone_and_projection() -> None:
    theta = _linear_plant(7)
    est = AdaptiveEstimator(theta.copy(), lam=1.0, alpha=1.0, dead_zone=1e-3)
    reg = np.full(8, 0.01)
    step = est.update(reg, theta @ reg + 1e-4)  # error inside the dead zone
    assert not step.updated and np.array_equal(est.theta_hat, theta)
    step = est.update(reg, theta @ reg + 1.0)
    assert step.updated and not np.array_equal(est.theta_hat, theta)
    lower = theta - 0.01
    upper = theta + 0.01
    box = AdaptiveEstimator(theta.copy(), lam=1.0, alpha=0.5, lower=lower, upper=upper)
    for _ in range(10):
        box.update(np.ones(8), theta @ np.ones(8) + 100.0)
    assert np.all(box.theta_hat <= upper + 1e-15) and np.all(box.theta_hat >= lower - 1e-15)


def test_bad_parameters_are_refused() -> None:
    with pytest.raises(ValueError, match="lambda"):
        AdaptiveEstimator(np.zeros((2, 4)), lam=0.0, alpha=1.0)
    with pytest.raises(ValueError, match="alpha"):
        AdaptiveEstimator(np.zeros((2, 4)), lam=1.0, alpha=2.5)
    with pytest.raises(ValueError, match="matrix"):
        AdaptiveEstimator(np.zeros(4), lam=1.0, alpha=1.0)


def test_no_update_below_the_excitation_threshold() -> None:
    theta0 = np.array([[0.9, 0.1]])
    est = AdaptiveEstimator(theta0, lam=0.5, alpha=0.5, min_excitation=0.25)
    small = np.array([0.3, 0.3])  # X'X = 0.18 < 0.25
    step = est.update(small, np.array([5.0]))
    assert not step.updated and step.gain == 0.0
    np.testing.assert_array_equal(est.theta_hat, theta0)
    step = est.update(np.array([0.4, 0.4]), np.array([5.0]))  # X'X = 0.32
    assert step.updated and not np.array_equal(est.theta_hat, theta0)
    with pytest.raises(ValueError):
        AdaptiveEstimator(theta0, lam=0.5, alpha=0.5, min_excitation=-1.0)
