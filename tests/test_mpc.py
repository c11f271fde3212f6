"""The incremental MPC core: condensing, the analytic optimum, the terminal constraint, bounds."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from groundstation.config import load_controller_config
from groundstation.mpc import IncrementalMPC, augmented_model

SOLVER = load_controller_config().solver


def _plant(seed: int, n: int = 4) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    phi = 0.9 * np.eye(n) + 0.02 * rng.standard_normal((n, n))
    gamma = 0.1 * np.eye(n) + 0.01 * rng.standard_normal((n, n))
    return phi, gamma


def _lag_plant(seed: int, n: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """``_plant`` behind a first-order thrust lag, as the cascade's inner model carries it.

    States ``[u; f]`` (2n), outputs ``u`` (the first n): ``u+ = Phi u + Gamma (c f + (1 - c) v)``,
    ``f+ = a f + (1 - a) v`` with ``a = e^-1`` (time constant = one period), ``c = 1 - a``.
    """
    phi, gamma = _plant(seed, n)
    a = np.exp(-1.0)
    c = 1.0 - a
    big_phi = np.block([[phi, c * gamma], [np.zeros((n, n)), a * np.eye(n)]])
    big_gamma = np.vstack([(1.0 - c) * gamma, (1.0 - a) * np.eye(n)])
    return big_phi, big_gamma


# the two model shapes every core test runs on: y = x, and outputs = the first half of the states
MODELS = {"plain": (_plant, None), "lag": (_lag_plant, 4)}


def _model(kind: str, seed: int) -> tuple[np.ndarray, np.ndarray, int | None]:
    make, n_out = MODELS[kind]
    phi, gamma = make(seed)
    return phi, gamma, n_out


def _wang_matrices(
    phi: np.ndarray, gamma: np.ndarray, np_h: int, nc: int, n_outputs: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """F and Phi of Wang (2009) eq. 1.11, from explicit powers of the augmented A."""
    a, b, c = augmented_model(phi, gamma, n_outputs)
    n = c.shape[0]
    m = gamma.shape[1]
    f = np.vstack([c @ np.linalg.matrix_power(a, j) for j in range(1, np_h + 1)])
    th = np.zeros((np_h * n, nc * m))
    for j in range(1, np_h + 1):
        for k in range(nc):
            if j - 1 - k >= 0:
                th[(j - 1) * n : j * n, k * m : (k + 1) * m] = c @ np.linalg.matrix_power(a, j - 1 - k) @ b
    return f, th


def _mpc(phi: np.ndarray, gamma: np.ndarray, **kw: object) -> IncrementalMPC:
    args: dict[str, object] = dict(
        np_horizon=20, nc_horizon=5, r1=1.0, r2=0.1, v_min=-1e6, v_max=1e6, dv_max=1e6, terminal=False
    )
    args.update(kw)
    return IncrementalMPC(phi, gamma, solver=SOLVER, **args)  # type: ignore[arg-type]


def test_augmented_model_is_wangs_form() -> None:
    phi, gamma = _plant(0)
    a, b, c = augmented_model(phi, gamma)
    n = phi.shape[0]
    assert np.allclose(a[:n, :n], phi) and np.allclose(a[n:, :n], phi)
    assert np.allclose(a[n:, n:], np.eye(n)) and np.allclose(a[:n, n:], 0.0)
    assert np.allclose(b, np.vstack([gamma, gamma]))
    assert np.allclose(c, np.hstack([np.zeros((n, n)), np.eye(n)]))
    # with outputs = the first 4 of 8 states: A = [[Phi, 0], [C_m Phi, I]], B = [[Gamma], [C_m Gamma]]
    phi, gamma = _lag_plant(0)
    a, b, c = augmented_model(phi, gamma, 4)
    assert a.shape == (12, 12) and b.shape == (12, 4) and c.shape == (4, 12)
    assert np.allclose(a[:8, :8], phi) and np.allclose(a[8:, :8], phi[:4]) and np.allclose(a[:8, 8:], 0.0)
    assert np.allclose(a[8:, 8:], np.eye(4))
    assert np.allclose(b, np.vstack([gamma, gamma[:4]]))
    assert np.allclose(c, np.hstack([np.zeros((4, 8)), np.eye(4)]))


@pytest.mark.parametrize("kind", list(MODELS))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_condensed_prediction_matches_explicit_powers(seed: int, kind: str) -> None:
    phi, gamma, n_out = _model(kind, seed)
    mpc = _mpc(phi, gamma, n_outputs=n_out)
    f, th = _wang_matrices(phi, gamma, 20, 5, n_out)
    s, theta = mpc.prediction_matrices
    assert np.allclose(theta, th, atol=1e-12)
    n = mpc.n
    f_free = np.concatenate([np.hstack([s[j], np.eye(n)]) for j in range(20)])
    assert np.allclose(f_free, f, atol=1e-12)


@pytest.mark.parametrize("kind", list(MODELS))
@pytest.mark.parametrize("seed", [3, 4])
def test_unconstrained_mpc_equals_the_analytic_solution(seed: int, kind: str) -> None:
    rng = np.random.default_rng(seed)
    phi, gamma, n_out = _model(kind, seed)
    nx = phi.shape[0]
    r1, r2 = 2.0, 0.3
    # tight tolerances: the comparison is about the formulation, not OSQP's default accuracy
    tight = replace(SOLVER, eps_abs=1e-10, eps_rel=1e-10, max_iter=100_000, polishing=True)
    mpc = IncrementalMPC(
        phi, gamma, np_horizon=20, nc_horizon=5, r1=r1, r2=r2, v_min=-1e6, v_max=1e6, dv_max=1e6,
        terminal=False, solver=tight, n_outputs=n_out,
    )  # fmt: skip
    f, th = _wang_matrices(phi, gamma, 20, 5, n_out)
    for _ in range(3):
        dx, y = 0.1 * rng.standard_normal(nx), rng.standard_normal(4)
        ref = rng.standard_normal((20, 4))
        sol = mpc.solve(dx, y, np.zeros(4), ref)
        xa = np.concatenate([dx, y])
        # Wang eq. 1.13: dU = (Phi' R1 Phi + R2)^-1 Phi' R1 (R - F x)
        du = np.linalg.solve(r1 * th.T @ th + r2 * np.eye(20), r1 * th.T @ (ref.reshape(-1) - f @ xa))
        assert sol.status == "solved"
        assert np.allclose(sol.delta_v.reshape(-1), du, atol=1e-6 * max(1.0, np.abs(du).max()))
        assert sol.y_pred is not None
        assert np.allclose(sol.y_pred.reshape(-1), f @ xa + th @ du, atol=1e-6)


@pytest.mark.parametrize("kind", list(MODELS))
def test_set_model_updates_in_place_and_matches_a_fresh_setup(kind: str) -> None:
    rng = np.random.default_rng(7)
    phi, gamma, n_out = _model(kind, 5)
    phi2, gamma2, _ = _model(kind, 6)
    kw = dict(v_min=-2.0, v_max=2.0, dv_max=0.5, terminal=True, n_outputs=n_out)
    moved = _mpc(phi, gamma, **kw)
    dx, y, ref = 0.01 * rng.standard_normal(phi.shape[0]), 0.1 * rng.standard_normal(4), np.zeros((20, 4))
    moved.solve(dx, y, np.zeros(4), ref)
    moved.set_model(phi2, gamma2)
    a = moved.solve(dx, y, np.zeros(4), ref)
    b = _mpc(phi2, gamma2, **kw).solve(dx, y, np.zeros(4), ref)
    assert np.allclose(a.delta_v, b.delta_v, atol=1e-4)
    # a model whose entries become exactly zero keeps the pattern (pre-allocated entries)
    phi_d, gamma_d = phi2 * np.eye(*phi2.shape), gamma2 * np.eye(*gamma2.shape)  # off-diagonals -> 0
    moved.set_model(phi_d, gamma_d)
    c = moved.solve(dx, y, np.zeros(4), ref)
    d = _mpc(phi_d, gamma_d, **kw).solve(dx, y, np.zeros(4), ref)
    assert np.allclose(c.delta_v, d.delta_v, atol=1e-4)


@pytest.mark.parametrize("kind", list(MODELS))
@pytest.mark.parametrize("seed", [8, 9, 10])
def test_terminal_constraint_holds_when_reachable(seed: int, kind: str) -> None:
    rng = np.random.default_rng(seed)
    phi, gamma, n_out = _model(kind, seed)
    nx = phi.shape[0]
    kw = dict(v_min=-5.0, v_max=5.0, dv_max=2.0, nc_horizon=5, n_outputs=n_out)
    mpc = _mpc(phi, gamma, terminal=True, **kw)
    for _ in range(5):
        y = 0.2 * rng.standard_normal(4)
        dx0 = 0.01 * rng.standard_normal(nx)  # moving, and (lag) the thrust state still changing
        ref = np.tile(y + 0.05 * rng.standard_normal(4), (20, 1))
        sol = mpc.solve(dx0, y, np.zeros(4), ref)
        assert sol.status == "solved"
        # y_{k+Nc} from the plant itself, not from the solver's prediction
        dx, yy = np.array(dx0), np.array(y)
        for dv in sol.delta_v:
            dx = phi @ dx + gamma @ dv  # incremental plant: dx+ = Phi dx + Gamma dv
            yy = yy + dx[:4]  # outputs: the first 4 states
        assert np.allclose(yy, ref[4], atol=1e-4)
        assert sol.terminal_gap < 1e-4
    # without the constraint the same problem does not land on the reference
    free = _mpc(phi, gamma, terminal=False, **kw)
    sol = free.solve(dx0, y, np.zeros(4), ref)
    assert sol.y_pred is not None and np.max(np.abs(sol.y_pred[4] - ref[4])) > 1e-3


def test_unreachable_terminal_is_relaxed_and_bounds_still_hold() -> None:
    phi, gamma = _plant(11)
    mpc = _mpc(phi, gamma, v_min=-0.5, v_max=0.5, dv_max=0.1, terminal=True, nc_horizon=5)
    v_prev = np.array([0.45, -0.45, 0.0, 0.2])
    sol = mpc.solve(np.zeros(4), np.zeros(4), v_prev, np.full((20, 4), 10.0))
    assert sol.status.startswith("terminal_relaxed")
    assert np.all(np.abs(sol.delta_v) <= 0.1 + 1e-9)
    assert np.all(sol.v <= 0.5 + 1e-4) and np.all(sol.v >= -0.5 - 1e-4)
    assert sol.terminal_gap > 1.0
    # and the next, reachable, step is exact again
    sol = mpc.solve(np.zeros(4), np.zeros(4), np.zeros(4), np.full((20, 4), 1e-3))
    assert sol.status == "solved" and sol.terminal_gap < 1e-5


def test_input_and_increment_bounds_hold_from_outside_the_box() -> None:
    phi, gamma = _plant(12)
    mpc = _mpc(phi, gamma, v_min=-1.0, v_max=1.0, dv_max=0.2, terminal=False)
    # previous input above the bound (a measured velocity in the outer loop): come back at dv_max
    sol = mpc.solve(np.zeros(4), np.zeros(4), np.array([1.5, 0.0, 0.0, 0.0]), np.full((20, 4), 5.0))
    assert np.all(np.abs(sol.delta_v) <= 0.2 + 1e-9)
    assert sol.delta_v[0, 0] == pytest.approx(-0.2, abs=1e-4)
    assert np.all(sol.v[3:, 1:] <= 1.0 + 1e-4)


def test_extension_fast_path_equals_the_wrapper() -> None:
    rng = np.random.default_rng(13)
    phi, gamma = _plant(13)
    kw: dict[str, Any] = dict(v_min=-1.0, v_max=1.0, dv_max=0.3, terminal=True)
    fast = _mpc(phi, gamma, **kw)
    slow = IncrementalMPC(
        phi, gamma, np_horizon=20, nc_horizon=5, r1=1.0, r2=0.1, solver=SOLVER, use_extension=False, **kw
    )
    assert fast._ext is not None and slow._ext is None
    for _ in range(3):
        phi2 = phi + 0.01 * rng.standard_normal((4, 4))
        fast.set_model(phi2, gamma)
        slow.set_model(phi2, gamma)
        args = (0.01 * rng.standard_normal(4), 0.05 * rng.standard_normal(4), np.zeros(4), np.zeros((20, 4)))
        a, b = fast.solve(*args), slow.solve(*args)
        assert a.status == b.status
        assert np.allclose(a.delta_v, b.delta_v, atol=1e-6)


def test_bad_dimensions_are_refused() -> None:
    phi, gamma = _plant(0)
    with pytest.raises(ValueError, match="phi must be"):
        _mpc(phi[:3, :3], gamma)
    with pytest.raises(ValueError, match="n_outputs"):
        _mpc(phi, gamma, n_outputs=5)
    lag = _mpc(*_lag_plant(0), n_outputs=4)
    with pytest.raises(ValueError, match=r"need dx \(8,\)"):  # the kernels do not bounds-check
        lag.solve(np.zeros(4), np.zeros(4), np.zeros(4), np.zeros((20, 4)))
    with pytest.raises(ValueError, match="nc <= np"):
        _mpc(phi, gamma, nc_horizon=30)
    with pytest.raises(ValueError, match="v_min < v_max"):
        _mpc(phi, gamma, v_min=1.0, v_max=-1.0)


def test_reachability_check_is_exact_for_a_rotated_integrator() -> None:
    """Outer-loop shape: Phi = I, Gamma = R(yaw) dT (coupled). Reachable -> hard terminal holds."""
    yaw = 1.2
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    mpc = _mpc(np.eye(2), 0.05 * rot, v_min=-1.0, v_max=1.0, dv_max=0.2, terminal=True, nc_horizon=4)
    # reachable: the largest one-axis move is 0.05 * 0.2 * (4 + 3 + 2 + 1) = 0.1 in body axes
    body = np.array([0.08, -0.05])
    target = 0.05 * 0.2 * 10 * (rot @ (body / 0.1))
    sol = mpc.solve(np.zeros(2), np.zeros(2), np.zeros(2), np.tile(target, (20, 1)))
    assert sol.status == "solved" and sol.terminal_gap < 1e-4
    # out of reach along one body axis only (the diagonal entries alone would say otherwise)
    far = 0.05 * 0.2 * 10 * (rot @ np.array([1.05, 0.0]))
    sol = mpc.solve(np.zeros(2), np.zeros(2), np.zeros(2), np.tile(far, (20, 1)))
    assert sol.status.startswith("terminal_relaxed")
    assert mpc._decoupled[0] == 1.0


def test_small_model_changes_keep_the_factorised_qp() -> None:
    """``model_update_tol``: below it set_model is skipped; above it the QP follows the model."""
    rng = np.random.default_rng(11)
    phi, gamma = _plant(12)
    kw: dict[str, Any] = dict(v_min=-2.0, v_max=2.0, dv_max=0.5, terminal=True)
    dx, y, ref = 0.01 * rng.standard_normal(4), 0.1 * rng.standard_normal(4), np.zeros((20, 4))
    mpc = IncrementalMPC(phi, gamma, solver=replace(SOLVER, model_update_tol=1e-4), np_horizon=20,
                         nc_horizon=5, r1=1.0, r2=0.1, **kw)  # fmt: skip
    first = mpc.solve(dx, y, np.zeros(4), ref)
    buf = gamma.copy()
    buf *= 1.0 + 2e-5  # the caller refills its own buffer: compared with a copy, not aliased
    mpc.set_model(phi, buf)
    assert mpc.model_updates_skipped == 1
    np.testing.assert_allclose(mpc.solve(dx, y, np.zeros(4), ref).delta_v, first.delta_v, atol=1e-4)
    buf *= 1.5
    mpc.set_model(phi, buf)
    assert mpc.model_updates_skipped == 1
    fresh = _mpc(phi, buf, **kw).solve(dx, y, np.zeros(4), ref)
    moved = mpc.solve(dx, y, np.zeros(4), ref).delta_v
    np.testing.assert_allclose(moved, fresh.delta_v, atol=1e-3)  # solver tolerance, warm start differs
    assert np.max(np.abs(moved - first.delta_v)) > 10 * np.max(np.abs(moved - fresh.delta_v))
    buf[:] = gamma  # the same buffer object, refilled: a real change, so not skipped
    mpc.set_model(phi, buf)
    assert mpc.model_updates_skipped == 1


def test_v_offset_shifts_the_input_bounds_of_one_solve() -> None:
    """``solve(..., v_offset=o)`` is the same QP as an MPC built with bounds ``[v_min - o, v_max - o]``.

    The outer loop's reference feedforward plans a deviation from the reference's velocity and
    shifts the velocity bound by its first sample this way; the bounds are back after the call.
    """
    phi, gamma = _plant(3)
    offset = np.array([0.3, -0.2, 0.1, -0.4])
    kw: dict[str, Any] = dict(dv_max=0.2, terminal=True, nc_horizon=4)
    mpc = _mpc(phi, gamma, v_min=-1.0, v_max=1.0, **kw)
    shifted = _mpc(phi, gamma, v_min=-1.0 - offset, v_max=1.0 - offset, **kw)
    dx, y = np.array([0.05, -0.02, 0.0, 0.03]), np.zeros(4)
    v_prev = np.array([0.6, -0.7, 0.2, 0.5])  # near the shifted bounds, so they bind
    ref = np.tile([1.0, -1.0, 0.5, 2.0], (20, 1))
    a = mpc.solve(dx, y, v_prev, ref, v_offset=offset)
    b = shifted.solve(dx, y, v_prev, ref)
    np.testing.assert_allclose(a.v, b.v, atol=1e-9)
    assert np.all(a.v <= 1.0 - offset + 1e-4) and np.any(a.v > 1.0 - offset - 1e-3)  # the shifted bound binds
    np.testing.assert_array_equal(mpc.v_min, -np.ones(4))  # restored
    np.testing.assert_array_equal(mpc.v_max, np.ones(4))
    with pytest.raises(ValueError):
        mpc.solve(dx, y, v_prev, ref, v_offset=np.zeros(3))
