"""Thrust allocation: exactness, limits, least squares, paper cases, continuity, slew."""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable
from typing import Any, cast

import numpy as np
import pytest
import scipy.linalg
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

from groundstation.allocation import (
    HOLD_PERIODS,
    Allocation,
    ThrustAllocator,
    allocate_once,
    default_weights,
    paper_four_dof_allocator,
    paper_one_dof_allocator,
)
from groundstation.errors import AllocationError, GroundstationError
from protocol.vehicle import VehicleDescription, load_vehicle, wrench_matrix

VEHICLE = load_vehicle()
F_MAX = VEHICLE.force_max_n
TH_MAX = VEHICLE.angle_max_rad
D_M = 2.0 * abs(VEHICLE.thrusters[0].position_m[1])  # width between thrusters 1, 2 (paper's d)
L_M = 2.0 * abs(VEHICLE.thrusters[2].position_m[0])  # length between thrusters 3, 4 (paper's l)

forces = st.lists(st.floats(-F_MAX, F_MAX), min_size=4, max_size=4).map(np.array)
angles = st.lists(st.floats(-TH_MAX, TH_MAX), min_size=4, max_size=4).map(np.array)
FAST = settings(max_examples=100, deadline=None)


def check_limits(alloc: Allocation, vehicle: VehicleDescription = VEHICLE) -> None:
    assert alloc.force_n.shape == (4,) and alloc.angle_rad.shape == (4,)
    assert np.all(np.abs(alloc.force_n) <= vehicle.force_max_n + 1e-12)
    assert np.all(np.abs(alloc.angle_rad) <= vehicle.angle_max_rad + 1e-12)
    np.testing.assert_allclose(alloc.wrench, vehicle.wrench(alloc.force_n, alloc.angle_rad), atol=1e-12)


def weighted_residual(tau: np.ndarray, force_n: np.ndarray, angle_rad: np.ndarray) -> float:
    return float(np.linalg.norm((tau - VEHICLE.wrench(force_n, angle_rad)) * default_weights(VEHICLE)))


@FAST
@given(forces, angles)
def test_attainable_wrench_is_reproduced_within_limits(force_n: np.ndarray, angle_rad: np.ndarray) -> None:
    tau = VEHICLE.wrench(force_n, angle_rad)
    alloc = allocate_once(VEHICLE, tau)
    check_limits(alloc)
    np.testing.assert_allclose(alloc.wrench, tau, atol=1e-6)
    np.testing.assert_allclose(alloc.residual, tau - alloc.wrench, atol=1e-15)
    assert not alloc.saturated
    # minimum effort: never more than the representation that generated tau
    assert np.sum(alloc.force_n**2) <= np.sum(force_n**2) + 1e-6


@FAST
@given(
    st.lists(st.floats(-60.0, 60.0), min_size=6, max_size=6).map(np.array),
    st.lists(st.tuples(forces, angles), min_size=1, max_size=20),
)
def test_unattainable_wrench_best_residual_within_limits(tau: np.ndarray, candidates: list) -> None:
    tau = tau * np.array([1, 1, 1, 0.3, 0.3, 0.3])
    alloc = allocate_once(VEHICLE, tau)
    check_limits(alloc)
    np.testing.assert_allclose(alloc.residual, tau - alloc.wrench, atol=1e-12)
    ours = weighted_residual(tau, alloc.force_n, alloc.angle_rad)
    for f, th in candidates:
        # relative 1e-8: the minimum-effort tie break may give up 1e-9 of the least-squares residual
        assert ours <= weighted_residual(tau, f, th) * (1 + 1e-8) + 1e-9
    if ours > 1e-5:
        assert alloc.saturated


def _scipy_reference(tau: np.ndarray, least_squares: bool) -> float:
    """Best effort (attainable) or weighted residual (unattainable) found by SLSQP from 8 starts."""
    w = wrench_matrix(VEHICLE.positions_m, VEHICLE.tilt_planes)
    q = default_weights(VEHICLE)
    cons = [
        {"type": "ineq", "fun": lambda c, i=i: F_MAX**2 - c[2 * i] ** 2 - c[2 * i + 1] ** 2} for i in range(4)
    ]
    if least_squares:

        def obj(c: np.ndarray) -> float:
            return float(np.sum(((w @ c - tau) * q) ** 2))
    else:
        cons.append({"type": "eq", "fun": lambda c: w @ c - tau})

        def obj(c: np.ndarray) -> float:
            return float(c @ c)

    rng = np.random.default_rng(0)
    best = math.inf
    for _ in range(8):
        res = minimize(
            obj,
            rng.uniform(-2, 2, 8),
            method="SLSQP",
            constraints=cons,
            options={"ftol": 1e-12, "maxiter": 500},
        )
        ok = all(
            fun(res.x) >= -1e-7 if con["type"] == "ineq" else np.all(np.abs(fun(res.x)) < 1e-7)
            for con in cons
            for fun in [cast(Callable[[np.ndarray], Any], con["fun"])]
        )
        if ok:
            best = min(best, float(res.fun))
    return best


@pytest.mark.parametrize("seed", range(6))
def test_minimum_effort_matches_scipy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    tau = VEHICLE.wrench(rng.uniform(-4, 4, 4), rng.uniform(-1.5, 1.5, 4))
    alloc = allocate_once(VEHICLE, tau)
    ours = float(np.sum(alloc.force_n**2))
    ref = _scipy_reference(tau, least_squares=False)
    assert ours <= ref + 1e-6
    assert ours >= ref - 1e-3  # SLSQP finds the same optimum: ours is not an impossible value


@pytest.mark.parametrize("seed", range(6))
def test_least_squares_matches_scipy(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    tau = rng.uniform(-30, 30, 6) * np.array([1, 1, 1, 0.3, 0.3, 0.3])
    alloc = allocate_once(VEHICLE, tau)
    ours = weighted_residual(tau, alloc.force_n, alloc.angle_rad) ** 2
    ref = _scipy_reference(tau, least_squares=True)
    assert ours <= ref * (1 + 1e-8) + 1e-9
    assert alloc.saturated


def test_matches_cvxpy_socp_if_available() -> None:
    cp = pytest.importorskip("cvxpy")
    w = wrench_matrix(VEHICLE.positions_m, VEHICLE.tilt_planes)
    rng = np.random.default_rng(7)
    for _ in range(5):
        tau = VEHICLE.wrench(rng.uniform(-5, 5, 4), rng.uniform(-1.5, 1.5, 4))
        c = cp.Variable(8)
        prob = cp.Problem(
            cp.Minimize(cp.sum_squares(c)),
            [w @ c == tau] + [cp.norm(c[2 * i : 2 * i + 2]) <= F_MAX for i in range(4)],
        )
        prob.solve()
        alloc = allocate_once(VEHICLE, tau)
        assert float(np.sum(alloc.force_n**2)) == pytest.approx(prob.value, abs=1e-4)


# ------------------------------------------------------------------ paper's reduced cases


@FAST
@given(st.floats(-2 * F_MAX, 2 * F_MAX))
def test_paper_eq4_one_dof_roll(value: float) -> None:
    """Eq. 4 read consistently: tau_K = d/2 (f2 - f1), f1 = -f2, th1 = th2 = 0, f3 = f4 = 0."""
    k_nm = value * D_M / 2.0
    alloc = paper_one_dof_allocator(VEHICLE, 3).allocate([k_nm])
    f, th = alloc.force_n, alloc.angle_rad
    assert not alloc.saturated
    np.testing.assert_allclose(f[2:], 0.0, atol=1e-9)
    np.testing.assert_allclose(th[:2], 0.0, atol=1e-9)
    assert f[0] == pytest.approx(-f[1], abs=1e-9)
    assert D_M / 2 * (f[1] - f[0]) == pytest.approx(k_nm, abs=1e-9)
    np.testing.assert_allclose(alloc.wrench, [0, 0, 0, k_nm, 0, 0], atol=1e-9)


@FAST
@given(st.integers(0, 5), st.floats(-1.0, 1.0))
def test_one_dof_any_dof_only_that_component(dof: int, frac: float) -> None:
    scale = np.array([2 * F_MAX, 2 * F_MAX, 4 * F_MAX, D_M * F_MAX, L_M * F_MAX, D_M * F_MAX])
    value = frac * scale[dof] * 0.999
    alloc = paper_one_dof_allocator(VEHICLE, dof).allocate([value])
    check_limits(alloc)
    expected = np.zeros(6)
    expected[dof] = value
    np.testing.assert_allclose(alloc.wrench, expected, atol=1e-6)
    if dof == 0:  # surge (the runner's sine task): X = f1 sin th1 + f2 sin th2, equal shares, 3 and 4 idle
        f, th = alloc.force_n, alloc.angle_rad
        np.testing.assert_allclose(f * np.sin(th), [value / 2, value / 2, 0, 0], atol=1e-9)
        np.testing.assert_allclose(f[2:], 0.0, atol=1e-9)


@FAST
@given(
    st.floats(-F_MAX, F_MAX), st.floats(-F_MAX, F_MAX), st.floats(-F_MAX, F_MAX), st.floats(-TH_MAX, TH_MAX)
)
def test_paper_eq5_four_dof(f1: float, f2: float, f3: float, theta: float) -> None:
    """Eq. 5 read consistently; the allocator's forces and angles satisfy it."""
    f4 = -f3
    z = f1 + f2
    k = D_M / 2 * (f2 - f1)
    m = L_M / 2 * (f4 - f3) * math.cos(theta)
    n = L_M / 2 * (f3 - f4) * math.sin(theta)
    alloc = paper_four_dof_allocator(VEHICLE).allocate([z, k, m, n])
    check_limits(alloc)
    f, th = alloc.force_n, alloc.angle_rad
    np.testing.assert_allclose(th[:2], 0.0, atol=1e-12)
    assert th[2] == th[3]
    assert f[2] == pytest.approx(-f[3], abs=1e-12)
    np.testing.assert_allclose(
        [
            f[0] + f[1],
            D_M / 2 * (f[1] - f[0]),
            L_M / 2 * (f[3] - f[2]) * math.cos(th[2]),
            L_M / 2 * (f[2] - f[3]) * math.sin(th[2]),
        ],
        [z, k, m, n],
        atol=1e-6,
    )
    np.testing.assert_allclose(alloc.wrench, [0, 0, z, k, m, n], atol=1e-6)
    assert not alloc.saturated


# ------------------------------------------------------------------ continuity and slew


def test_force_sign_change_does_not_flip_servo() -> None:
    alloc = ThrustAllocator(VEHICLE)
    first = alloc.allocate([4.0, 0, 0, 0, 0, 0])
    second = alloc.allocate([-4.0, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(second.angle_rad[:2], first.angle_rad[:2], atol=1e-12)
    np.testing.assert_allclose(second.force_n[:2], -first.force_n[:2], atol=1e-9)
    # and the same with a small vertical component changing sign (hysteresis at the limit)
    third = alloc.allocate([-4.0, 0, 0.01, 0, 0, 0])
    fourth = alloc.allocate([-4.0, 0, -0.01, 0, 0, 0])
    assert np.all(
        np.abs(np.diff(np.c_[second.angle_rad, third.angle_rad, fourth.angle_rad], axis=1)) < math.radians(5)
    )


def test_slew_limit_holds_and_residual_reported() -> None:
    alloc = ThrustAllocator(VEHICLE)
    dt_s = 0.05
    step = VEHICLE.servo.slew_rate_rad_s * dt_s
    out = alloc.allocate([4.0, 0, 0, 0, 0, 0], dt_s)
    check_limits(out)
    assert np.all(np.abs(out.angle_rad) <= step + 1e-12)
    assert out.saturated
    np.testing.assert_allclose(out.residual, np.array([4.0, 0, 0, 0, 0, 0]) - out.wrench, atol=1e-12)
    # better than holding every angle and projecting (the other thrusters compensate)
    tau = np.array([4.0, 0, 0, 0, 0, 0])
    naive = allocate_once(VEHICLE, tau)
    naive_f = np.clip(naive.force_n * np.cos(naive.angle_rad - out.angle_rad), -F_MAX, F_MAX)
    assert (
        weighted_residual(tau, out.force_n, out.angle_rad)
        <= weighted_residual(tau, naive_f, out.angle_rad) + 1e-9
    )
    # after enough steps the request is met exactly
    for _ in range(math.ceil(TH_MAX / step) + 1):
        out = alloc.allocate(tau, dt_s)
    np.testing.assert_allclose(out.wrench, tau, atol=1e-6)
    assert not out.saturated


@settings(max_examples=12, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_random_walk_respects_slew_and_never_flips(seed: int) -> None:
    rng = np.random.default_rng(seed)
    alloc = ThrustAllocator(VEHICLE)
    dt_s = 0.05
    step = VEHICLE.servo.slew_rate_rad_s * dt_s
    tau = np.zeros(6)
    prev = alloc.angle_rad
    for _ in range(30):
        tau = 0.9 * tau + rng.normal(size=6) * np.array([1, 1, 1, 0.3, 0.3, 0.3])
        out = alloc.allocate(tau, dt_s)
        check_limits(out)
        assert np.all(np.abs(out.angle_rad - prev) <= step + 1e-12)
        np.testing.assert_allclose(out.residual, tau - out.wrench, atol=1e-12)
        prev = out.angle_rad


def test_reset_and_bad_input() -> None:
    alloc = ThrustAllocator(VEHICLE)
    alloc.reset([0.5, -0.5, 0.1, 0.0])
    np.testing.assert_allclose(alloc.angle_rad, [0.5, -0.5, 0.1, 0.0])
    with pytest.raises(AllocationError):
        alloc.allocate([np.nan, 0, 0, 0, 0, 0])
    with pytest.raises(AllocationError):
        alloc.allocate([1.0, 2.0])
    with pytest.raises(AllocationError):
        alloc.allocate(np.zeros(6), dt_s=-1.0)
    with pytest.raises(ValueError):
        ThrustAllocator(VEHICLE, dofs=(0, 0))
    with pytest.raises(GroundstationError):
        ThrustAllocator(VEHICLE, weights=[1, 1, 1, 1, 1, 0])
    with pytest.raises(AllocationError):
        alloc.reset([0.0, 0.0])


def test_free_dofs_are_not_held() -> None:
    """With hold_others=False only the asked components are met; the rest is used freely."""
    held = ThrustAllocator(VEHICLE, dofs=(0,)).allocate([3.0])
    free = ThrustAllocator(VEHICLE, dofs=(0,), hold_others=False).allocate([3.0])
    assert free.wrench[0] == pytest.approx(3.0, abs=1e-9)
    assert np.sum(free.force_n**2) <= np.sum(held.force_n**2) + 1e-12
    np.testing.assert_allclose(free.residual, 0.0, atol=1e-9)


@pytest.mark.parametrize("scale", [0.0, 1e-300, 1e6, 1e300])
def test_extreme_requests_stay_finite_and_within_limits(scale: float) -> None:
    alloc = ThrustAllocator(VEHICLE)
    alloc.reset([0.3, -0.2, 0.1, 0.0])
    out = alloc.allocate(np.array([1.0, 0.3, -0.2, 0.1, 0.05, -0.02]) * scale)
    assert np.all(np.isfinite(out.force_n)) and np.all(np.isfinite(out.angle_rad))
    check_limits(out)
    if scale < 1e-200:  # nothing asked: no thrust, the servos stay where they are
        np.testing.assert_allclose(out.force_n, 0.0, atol=1e-12)
        np.testing.assert_allclose(out.angle_rad, [0.3, -0.2, 0.1, 0.0])
    if scale >= 1e6:  # far out of reach: every thruster gives what it has
        assert out.saturated
        np.testing.assert_allclose(np.abs(out.force_n), F_MAX, rtol=1e-4)


def test_smaller_tilt_limit_is_respected() -> None:
    """A description with |th| <= 1 rad: the disc is no longer reachable, the limits still hold."""
    narrow = dataclasses.replace(VEHICLE, angle_max_rad=1.0)
    alloc = ThrustAllocator(narrow)
    rng = np.random.default_rng(11)
    for _ in range(20):
        tau = rng.normal(size=6) * np.array([3, 3, 3, 0.5, 0.5, 0.5])
        out = alloc.allocate(tau, 0.05)
        check_limits(out, narrow)
        np.testing.assert_allclose(out.residual, tau - out.wrench, atol=1e-12)


# ------------------------------------------------------------------ what `saturated` means


def test_saturated_means_not_delivered_within_the_stated_tolerance() -> None:
    tol = 1e-3
    x_max = 2.0 * F_MAX  # surge: thrusters 1 and 2 at 90 deg, full force
    for excess, expected in ((0.5 * tol, False), (2.0 * tol, True)):
        alloc = ThrustAllocator(VEHICLE, saturation_tol_n=tol)
        out = alloc.allocate([x_max + excess, 0, 0, 0, 0, 0])
        res = weighted_residual(np.array([x_max + excess, 0, 0, 0, 0, 0]), out.force_n, out.angle_rad)
        assert res == pytest.approx(excess, rel=1e-3)  # the residual is reported either way
        assert out.saturated is expected
    rng = np.random.default_rng(7)
    alloc = ThrustAllocator(VEHICLE, saturation_tol_n=tol)
    for _ in range(40):
        tau = rng.normal(size=6) * np.array([3, 3, 6, 1, 1, 2])
        out = alloc.allocate(tau, 0.05)
        assert out.saturated == (weighted_residual(tau, out.force_n, out.angle_rad) > tol)
    with pytest.raises(AllocationError):
        ThrustAllocator(VEHICLE, saturation_tol_n=0.0)


@pytest.mark.parametrize("margin_deg", [None, 2.0])  # None: the default slew_hold_rad
def test_vertical_sign_changes_at_the_tilt_limit_do_not_sweep_the_servos(margin_deg: float | None) -> None:
    """Surge with a small heave that changes sign every step: deliverable exactly (3, 4 give Z).

    With only the 2 deg flip margin (the old behaviour) the in-plane vectors of 1 and 2 (about 4 deg past the
    limit each time) made the servos start 180 deg flips they never finished: slew-limited,
    not delivered, on every step. The default margin holds them at the limit.
    """
    alloc = (
        ThrustAllocator(VEHICLE)
        if margin_deg is None
        else ThrustAllocator(VEHICLE, slew_hold_rad=math.radians(margin_deg))
    )
    dt_s = 0.05
    for _ in range(10):  # the servos of 1 and 2 reach 90 deg
        alloc.allocate([-4.0, 0, 0, 0, 0, 0], dt_s)
    outs = [alloc.allocate([-4.0, 0, 0.5 * (-1) ** k, 0, 0, 0], dt_s) for k in range(20)]
    held = all(np.all(np.abs(np.abs(o.angle_rad[:2]) - TH_MAX) < math.radians(5)) for o in outs)
    delivered = not any(o.saturated for o in outs) and not any(o.slew_limited for o in outs)
    if margin_deg is None:
        assert held and delivered
        for k, o in enumerate(outs):
            np.testing.assert_allclose(o.wrench, [-4.0, 0, 0.5 * (-1) ** k, 0, 0, 0], atol=1e-6)
    else:
        assert not held and not delivered  # the behaviour the default fixes


# ------------------------------------------------------------------ the exact fast path


@settings(max_examples=150, deadline=None)
@given(forces, angles, st.floats(0.0, 1.0), st.sampled_from([None, (2, 3, 4, 5), (0, 5), (3,)]))
def test_pseudo_inverse_point_inside_the_discs_is_the_cone_solvers_optimum(
    force_n: np.ndarray, angle_rad: np.ndarray, scale: float, dofs: tuple[int, ...] | None
) -> None:
    """The fast path's claim: pinv(B) t, when inside every disc, is program 1's optimum (clarabel's)."""
    from groundstation.allocation import _ConeSolver, _fast_path

    alloc = ThrustAllocator(VEHICLE, dofs if dofs is not None else range(6))
    tau = alloc._requested(VEHICLE.wrench(force_n * scale, angle_rad))
    p = alloc._base
    t = tau[alloc._row_idx] * alloc._q_rows
    got = _fast_path(p, t, 1.0 + float(np.abs(t).max()))
    exact = _ConeSolver(p).min_effort_exact(t)
    if got is None:  # a disc is active: the fast path must not claim it
        y = p.pinv @ t
        assert (np.sum(y.reshape(-1, 2) ** 2, axis=1) > p.rho**2).any()
        return
    fast, attainable = got
    assert attainable and exact is not None  # an attainable wrench on the full-rank B: program 1
    np.testing.assert_allclose(fast, exact, atol=1e-6)
    np.testing.assert_allclose(p.b @ fast, t, atol=1e-9)


@settings(max_examples=150, deadline=None)
@given(
    angles, st.lists(st.booleans(), min_size=4, max_size=4), st.floats(-1.0, 1.0), st.integers(0, 2**31 - 1),
    st.sampled_from([None, (2, 3, 4, 5), (0, 5)]),
)  # fmt: skip
# two held tilts 1e-12 rad apart: numpy's default pinv cut (1e-15) inverted their 1e-12 singular value
# and gave 0.13 N of opposing forces for a 1e-12 N request (the allocation's rcond 1e-10 since)
@example(np.array([0.0, 0.0, 0.0, 1e-12]), [False, False, True, True], 1e-12, 0, None)
def test_pseudo_inverse_point_inside_the_discs_is_the_least_squares_optimum_with_held_tilts(
    angle_rad: np.ndarray, held: list[bool], scale: float, seed: int, dofs: tuple[int, ...] | None
) -> None:
    """With some tilts held (a rank-deficient B, t out of its range), ``pinv(B) t`` inside the discs
    is what the cone programs 2 and 3 give: the least residual, and the least effort at it."""
    from groundstation.allocation import (
        ThrusterGroup,
        _build_problem,
        _ConeSolver,
        _fast_path,
        _project_discs,
    )  # fmt: skip

    alloc = ThrustAllocator(VEHICLE, dofs if dofs is not None else range(6))
    groups = [ThrusterGroup(((i, 1.0),), float(angle_rad[i]) if held[i] else None) for i in range(4)]
    p = _build_problem(alloc._w, alloc.rows, alloc._q_rows, groups, VEHICLE.force_max_n)
    t = np.random.default_rng(seed).normal(size=p.b.shape[0]) * scale
    got = _fast_path(p, t, 1.0 + float(np.abs(t).max()))
    if got is None:
        y = p.pinv @ t
        assert (np.sum(y.reshape(-1, 2) ** 2, axis=1) > p.rho**2).any()
        return
    fast, attainable = got
    # pinv(B) t is the minimum-norm least-squares point: the normal equations hold and it has no
    # component in B's null space (then, inside the discs, no disc constraint is active)
    scale_t = 1.0 + float(np.linalg.norm(t))
    np.testing.assert_allclose(p.b.T @ (p.b @ fast - t), 0.0, atol=1e-9 * scale_t)
    null = scipy.linalg.null_space(p.b)
    if null.size:
        np.testing.assert_allclose(null.T @ fast, 0.0, atol=1e-9 * (1.0 + float(np.linalg.norm(fast))))
    # B's condition over its nonzero singular values (a held tilt's exact zeros left out)
    sv = np.linalg.svd(p.b, compute_uv=False)
    sv = sv[sv > 1e-10 * sv[0]]  # the allocation's own pinv cut (allocation._build_problem)
    if sv[0] / sv[-1] > 1e6:
        return  # nearly parallel held thrusters: the cone solver's 1e-10 tolerances no longer fix y
    cones = _ConeSolver(p)
    y_ls = _project_discs(p, cones.least_squares(t))
    res = float(np.linalg.norm(p.b @ y_ls - t))
    # program 2's verdict, where the cone solver can give one: its residual carries ~1e-8 absolute of its
    # own (3e-8 seen on a 5e-10 request), so a residual just above the threshold is no verdict
    threshold = 1e-8 * (1.0 + float(np.abs(t).max())) + 1e-12
    if not threshold < res <= threshold + 1e-7:
        assert attainable == (res <= threshold)
    assert float(np.linalg.norm(p.b @ fast - t)) <= res + 1e-7  # the least residual over the discs
    y_eff = _project_discs(p, cones.min_effort(t, res * (1.0 + 5e-10) + 1e-12))
    # and the least effort at it: program 3's bound carries a slack (5e-10 res + 1e-12), which lets its
    # optimum move off the least-squares set, trading effort for residual: by up to
    # ~sqrt(2 res slack) / sigma_min along B's weakest direction (~3e-5 |t| when B is well conditioned;
    # held tilts 0.06 rad apart, sigma_min 0.04: 3e-4, hypothesis found it)
    slack = res * 5e-10 + 1e-12
    tol = max(1e-4 * (1.0 + float(np.linalg.norm(t))), 2.0 * math.sqrt(2.0 * res * slack) / float(sv[-1]))
    assume(tol < 0.1 * float(p.rho.min()))  # beyond that the cone solver cannot pin the point at all
    np.testing.assert_allclose(fast, y_eff, atol=tol)


def _allocator(case: str, fast_path: bool) -> ThrustAllocator:
    if case == "paper4":
        a = paper_four_dof_allocator(VEHICLE)
        a.fast_path = fast_path
        return a
    if case == "6dof-turn":
        return ThrustAllocator(VEHICLE, fast_path=fast_path, turn_weight=3.0)
    if case == "paper4-turn":  # fixed tilts, a rank-deficient base: the SVD branch of the weighted path
        p4 = paper_four_dof_allocator(VEHICLE)
        return ThrustAllocator(VEHICLE, p4.dofs, groups=p4.groups, fast_path=fast_path, turn_weight=3.0)
    dofs = {"6dof": range(6), "4dof": (2, 3, 4, 5), "1dof": (3,)}[case]
    return ThrustAllocator(VEHICLE, dofs, fast_path=fast_path)


@settings(max_examples=150, deadline=None)
@given(
    forces, angles, angles, st.floats(0.0, 1.0),
    st.sampled_from(["6dof", "4dof", "paper4", "1dof", "6dof-turn", "paper4-turn"]),
    st.sampled_from([None, 0.05]),
)  # fmt: skip
def test_fast_path_allocator_equals_the_cone_solver_allocator(
    force_n: np.ndarray, angle_rad: np.ndarray, prev_rad: np.ndarray, scale: float, case: str,
    dt_s: float | None,
) -> None:  # fmt: skip
    """Whole allocations (continuity from random previous tilts, slew holds, groups) with and
    without the fast path, on random attainable wrenches: the same answer to 1e-6 where the
    request is solved exactly (program 1); where a tilt is held (slew-limited, at the tilt limit, or
    the paper's fixed-tilt groups) the same wrench to the cone solver's least-squares accuracy
    (1e-4 (1 + |tau|)).

    Each pair starts fresh from the same previous tilts, so both cone solvers see the same data
    history (the least-squares programs' last digits depend on it: ~1e-5 N apart otherwise).
    """
    fast, ref = _allocator(case, True), _allocator(case, False)
    tau = VEHICLE.wrench(force_n * scale, angle_rad)
    for a in (fast, ref):
        a.reset(prev_rad)
    x, y = fast.allocate(tau, dt_s), ref.allocate(tau, dt_s)
    # a servo held by its slew limit (or a group's fixed tilt) makes the solve a least-squares one
    # (programs 2 and 3), where the cone solver's effort program carries a bound slack that moves
    # its answer by ~1e-5 N
    # (test_pseudo_inverse_point_inside_the_discs_is_the_least_squares_optimum_with_held_tilts)
    # (~sqrt(2 * 5e-10) of the request: 1e-4 scaled by it)
    ls_tol = 1e-4 * (1.0 + float(np.linalg.norm(tau)))
    # a thruster held at the tilt limit (a direction just beyond it) is such a fixed tilt too
    held = bool(np.any((np.abs(np.abs(y.angle_rad) - TH_MAX) < 1e-12) & (np.abs(y.force_n) > 1e-6)))
    if y.slew_limited or held or case.startswith("paper4"):
        # least squares: the delivered wrench is unique (t projected on B's range), the point is not
        # pinned as finely: program 3's slack moves it along B's weakest direction by ~slack / sigma_min
        # (8e-4 N on 0.1 N forces with two held tilts, hypothesis found it), and which tilts end up held
        # can differ (a 1e-9 solver difference decides `_same_line`), so the delivery is compared; each
        # single solve's equality is the two tests above
        np.testing.assert_allclose(x.wrench, y.wrench, atol=ls_tol)
    else:
        # each thruster's in-plane vector f (sin th, cos th): a horizontal one is (+90 deg, f) or
        # (-90 deg, -f), the same push (a 1e-9 difference in its vertical part picks one), and a thruster
        # with no force keeps its previous tilt (at the 1e-9 N zero threshold either is right)
        def vectors(o: Allocation) -> np.ndarray:
            return np.c_[o.force_n * np.sin(o.angle_rad), o.force_n * np.cos(o.angle_rad)]

        np.testing.assert_allclose(vectors(x), vectors(y), atol=1e-6)
        np.testing.assert_allclose(x.wrench, y.wrench, atol=1e-6)
    q = default_weights(VEHICLE)
    assert np.linalg.norm(x.residual * q) <= np.linalg.norm(y.residual * q) + 1e-7  # never a worse delivery
    assert x.saturated == y.saturated and x.slew_limited == y.slew_limited
    check_limits(x)


def test_fast_path_carries_a_smooth_mission_request(monkeypatch: pytest.MonkeyPatch) -> None:
    """A depth-orientation-like request sequence at 20 Hz with the slew limit: almost every step
    is solved by the pseudo-inverse, and the whole sequence equals the cone solver's (1e-6; 1e-4
    on slew-limited steps, the cone solver's least-squares accuracy)."""
    import groundstation.allocation as allocation

    hits = {"fast": 0, "calls": 0}
    original = allocation._fast_path

    def counting(*args: object) -> tuple[np.ndarray, bool] | None:
        y = original(*args)  # type: ignore[arg-type]
        hits["calls"] += 1
        hits["fast"] += int(y is not None)
        return y

    monkeypatch.setattr(allocation, "_fast_path", counting)
    fast, ref = _allocator("4dof", True), _allocator("4dof", False)
    for k in range(200):
        t = 0.05 * k
        tau = np.array([0.0, 0.0, 1.5 + 0.5 * math.sin(t), 0.2 * math.sin(0.7 * t), 0.1 * math.cos(0.5 * t),
                        0.3 * math.sin(0.3 * t)])  # fmt: skip
        x, y = fast.allocate(tau, 0.05), ref.allocate(tau, 0.05)
        tol = 1e-4 if y.slew_limited else 1e-6  # the cone solver's least-squares slack (tests above)
        np.testing.assert_allclose(x.force_n, y.force_n, atol=tol)
        np.testing.assert_allclose(x.angle_rad, y.angle_rad, atol=tol)
        assert x.saturated == y.saturated
    assert hits["fast"] >= 0.9 * 200, hits


def _step_requests() -> list[tuple[np.ndarray, np.ndarray]]:
    """60 seeded random (previous, new) constant requests; only attainable new ones (their undelivered
    share is then the allocation's fault)."""
    rng = np.random.default_rng(0)
    scale = np.array([3.0, 3.0, 3.0, 0.5, 0.5, 0.5])
    pairs = [(rng.normal(size=6) * scale, rng.normal(size=6) * scale) for _ in range(60)]
    return [(pre, tau) for pre, tau in pairs if not allocate_once(VEHICLE, tau).saturated]


def _after_a_step(alloc: ThrustAllocator, pre: np.ndarray, tau: np.ndarray, dt_s: float = 0.05) -> Allocation:
    """``pre`` for 10 periods, then ``tau`` for 60 (3 s): the last allocation; the slew respected on
    every step (continuous: no jumps)."""
    step = VEHICLE.servo.slew_rate_rad_s * dt_s
    for _ in range(10):
        alloc.allocate(pre, dt_s)
    prev = alloc.angle_rad
    for _ in range(60):
        out = alloc.allocate(tau, dt_s)
        check_limits(out)
        assert np.all(np.abs(out.angle_rad - prev) <= step + 1e-12)
        prev = out.angle_rad
    return out


def test_a_hold_at_the_tilt_limit_expires_instead_of_deadlocking() -> None:
    """Servos parked at +-90 deg by one request, then a constant attainable request whose directions
    lie beyond the limit: the hold (no 180 deg flip for a passing crossing) must not last forever.

    On random pairs (seeded) the hold that never expired left 144 of 300 such requests undelivered
    after 3 s; with the expiry every one is delivered, the slew respected on every step.
    """
    checked = stuck_without = 0
    for pre, tau in _step_requests():
        for periods, outcome in ((HOLD_PERIODS, "expiring"), (10**9, "never")):
            out = _after_a_step(ThrustAllocator(VEHICLE, hold_periods=periods), pre, tau)
            if outcome == "expiring":
                checked += 1
                assert not out.saturated, (pre, tau, out.residual)
                np.testing.assert_allclose(out.wrench, tau, atol=1e-6)
            else:
                stuck_without += int(out.saturated)
    assert checked > 20
    assert stuck_without > 0.2 * checked  # the deadlock this fixes, on the same requests


# ------------------------------------------------------------------ turn weight


def _vectors(o: Allocation) -> np.ndarray:
    """Each thruster's in-plane vector f (sin th, cos th) (the push, whatever the representation)."""
    return np.c_[o.force_n * np.sin(o.angle_rad), o.force_n * np.cos(o.angle_rad)]


def _turn_effort(c: np.ndarray, prev_rad: np.ndarray, turn_weight: float) -> float:
    """|c|^2 + w |c across each servo's line at prev_rad|^2 (the turn-weighted effort)."""
    c = c.reshape(-1, 2)
    across = c[:, 0] * np.cos(prev_rad) - c[:, 1] * np.sin(prev_rad)
    return float(np.sum(c * c) + turn_weight * np.sum(across**2))


@pytest.mark.parametrize("seed", range(8))
def test_turn_weight_minimises_the_turn_weighted_effort(seed: int) -> None:
    """The allocation with a turn weight is the optimum of |c|^2 + w |c_across|^2 (SLSQP from 8 starts),
    the request delivered exactly, on both paths (pseudo-inverse and cone solver, discs active or not)."""
    rng = np.random.default_rng(300 + seed)
    w_turn = 3.0
    prev = rng.uniform(-1.5, 1.5, 4)
    tau = VEHICLE.wrench(rng.uniform(-4.5, 4.5, 4), rng.uniform(-1.5, 1.5, 4))
    w = wrench_matrix(VEHICLE.positions_m, VEHICLE.tilt_planes)
    cons = [{"type": "eq", "fun": lambda c: w @ c - tau}] + [
        {"type": "ineq", "fun": lambda c, i=i: F_MAX**2 - c[2 * i] ** 2 - c[2 * i + 1] ** 2} for i in range(4)
    ]
    starts = np.random.default_rng(0).uniform(-2, 2, (8, 8))
    fits = [minimize(_turn_effort, x0, args=(prev, w_turn), method="SLSQP", constraints=cons,
                     options={"ftol": 1e-12, "maxiter": 500}) for x0 in starts]  # fmt: skip
    ref = min(f.fun for f in fits if np.abs(w @ f.x - tau).max() < 1e-7)
    for fast in (True, False):
        alloc = ThrustAllocator(VEHICLE, turn_weight=w_turn, fast_path=fast)
        alloc.reset(prev)
        out = alloc.allocate(tau)
        check_limits(out)
        assert not out.saturated
        np.testing.assert_allclose(out.wrench, tau, atol=1e-6)
        ours = _turn_effort(_vectors(out), prev, w_turn)
        assert ref - 1e-3 <= ours <= ref + 1e-6
    plain = allocate_once(VEHICLE, tau, prev)
    # the plain minimum effort is no better on the weighted cost (and, unless it already points along
    # every servo's line, worse), while its own effort is the least
    assert _turn_effort(_vectors(plain), prev, w_turn) >= ours - 1e-9
    assert np.sum(plain.force_n**2) <= np.sum(out.force_n**2) + 1e-9


def test_zero_turn_weight_is_the_plain_minimum_effort() -> None:
    rng = np.random.default_rng(7)
    a, b = ThrustAllocator(VEHICLE), ThrustAllocator(VEHICLE, turn_weight=0.0)
    for _ in range(50):
        tau = rng.normal(size=6) * np.array([3.0, 3.0, 3.0, 0.5, 0.5, 0.5])
        x, y = a.allocate(tau, 0.05), b.allocate(tau, 0.05)
        np.testing.assert_array_equal(x.force_n, y.force_n)
        np.testing.assert_array_equal(x.angle_rad, y.angle_rad)


def test_a_constant_request_settles_on_a_delivering_allocation_near_the_minimum_effort() -> None:
    """The turn weight slows the servos, not the answer: asked the same wrench period after period, the
    weighted allocation delivers it and, from most starting tilts, settles on the plain minimum-effort
    allocation (away from the tilt limits its only fixed point: a vector with nothing across its
    servo's line is the plain optimum's). A servo that arrives at +-90 deg can stay there, held, with
    the others making up (the weight keeps it from going round): measured over 60 requests, w = 1:
    56 of 60 settle on the plain optimum, the others within 0.6 % of its effort; w = 3: 48 of 60,
    within 15 %."""
    rng = np.random.default_rng(11)
    same = checked = 0
    for _ in range(60):
        tau = VEHICLE.wrench(rng.uniform(-3, 3, 4), rng.uniform(-1.2, 1.2, 4))
        plain = allocate_once(VEHICLE, tau)
        start = rng.uniform(-1.0, 1.0, 4)
        if plain.saturated:
            continue
        alloc = ThrustAllocator(VEHICLE, turn_weight=1.0)
        alloc.reset(start)
        for _ in range(400):
            out = alloc.allocate(tau, 0.05)
        assert not out.saturated
        np.testing.assert_allclose(out.wrench, tau, atol=1e-6)
        assert np.sum(out.force_n**2) <= 1.02 * np.sum(plain.force_n**2)
        same += int(np.allclose(_vectors(out), _vectors(plain), atol=1e-4))
        checked += 1
    assert checked == 60 and same >= 50


def test_turn_weight_delivers_a_noisy_request_more_often() -> None:
    """A small wrench with large noise on it (the estimated state's: low forces whose direction the
    noise swings, servos slewing at their limit): with the turn weight the request is delivered
    more often and the mean residual is lower, with no more servo travel. Measured here (seed 5,
    400 periods): delivered 35 / 53 / 73 of 400 at w = 0 / 1 / 3, mean residual 0.179 / 0.155 /
    0.140, travel 513 / 496 / 484 rad."""
    rng = np.random.default_rng(5)
    base = np.array([0.3, 0.0, 0.6, 0.0, 0.0, 0.05])
    noise = rng.normal(size=(400, 6)) * np.array([0.3, 0.3, 0.3, 0.05, 0.05, 0.05])
    travel: dict[float, float] = {}
    delivered: dict[float, int] = {}
    residual: dict[float, float] = {}
    for w_turn in (0.0, 1.0):
        alloc = ThrustAllocator(VEHICLE, turn_weight=w_turn)
        prev = alloc.angle_rad
        travel[w_turn] = residual[w_turn] = 0.0
        delivered[w_turn] = 0
        for n in noise:
            out = alloc.allocate(base + n, 0.05)
            travel[w_turn] += float(np.abs(out.angle_rad - prev).sum())
            delivered[w_turn] += int(not out.saturated)
            residual[w_turn] += float(np.linalg.norm(out.residual)) / len(noise)
            prev = out.angle_rad
    assert delivered[1.0] >= 1.3 * delivered[0.0], delivered
    assert residual[1.0] <= 0.95 * residual[0.0], residual
    assert travel[1.0] <= travel[0.0], travel


@pytest.mark.parametrize("bad", [-1.0, math.nan, math.inf, 1e4])
def test_bad_turn_weight_is_refused(bad: float) -> None:
    with pytest.raises(AllocationError, match="turn_weight"):
        ThrustAllocator(VEHICLE, turn_weight=bad)


@pytest.mark.parametrize("turn_weight", [0.0, 10.0])
def test_side_lock_keeps_a_shared_push_through_a_moment_sign_change(turn_weight: float) -> None:
    """Sway-pitch's request without its controller: a constant sway push and a pitch moment whose sign
    turns every 7.5 s. Without sides thrusters 3, 4 push Y from opposite sides of the +-90 deg limit
    (the minimum-effort split), where one sign of pitch moment exists without a 180 deg swing: each
    sign change goes undelivered for ~1 s (measured 19 % of the steps after 2 s, residual up to
    0.86 N). With ``side_lock`` the pair goes over to one side and every request is delivered."""
    dt_s = 0.05
    step = VEHICLE.servo.slew_rate_rad_s * dt_s
    undelivered = {}
    for on in (False, True):
        alloc = ThrustAllocator(VEHICLE, turn_weight=turn_weight, side_lock=on)
        prev = alloc.angle_rad
        late = []
        for k in range(600):
            tau = [0.0, 0.7, 0.0, 0.0, 0.5 * math.cos(2.0 * math.pi * k * dt_s / 15.0), 0.0]
            out = alloc.allocate(tau, dt_s)
            check_limits(out)
            assert np.all(np.abs(out.angle_rad - prev) <= step + 1e-12)
            prev = out.angle_rad
            if k >= 40:
                late.append(out.saturated)
        undelivered[on] = float(np.mean(late))
    assert undelivered[False] > 0.1 and undelivered[True] == 0.0, undelivered


def test_side_lock_does_not_deadlock_a_constant_request() -> None:
    """The hold expiry's scenario (above) with ``side_lock`` and the shipped turn weight 10: every
    attainable constant request is delivered within 3 s, the slew respected on every step."""
    checked = 0
    for pre, tau in _step_requests():
        out = _after_a_step(ThrustAllocator(VEHICLE, turn_weight=10.0, side_lock=True), pre, tau)
        checked += 1
        assert not out.saturated, (pre, tau, out.residual)
        np.testing.assert_allclose(out.wrench, tau, atol=1e-6)
    assert checked >= 40


_SIDE_STATE = ("_angle", "_held", "_releasing", "_side", "_pinned", "_flipped", "_last_saturated")


@pytest.mark.parametrize("seed", [25, 27])
def test_side_lock_fast_path_equals_the_cone_solver_step_by_step(seed: int) -> None:
    """With sides the fast and the reference allocator, each step from the same state, deliver the same
    allocation (to 1e-3 N and rad) wherever both deliver. Seeds 25 and 27 are the ones a review found
    (2026-12-25): on an active side row the fast path's vertical part was exactly 0, the cone solver's
    ~1e-11, so one wanted the tilt limit and held the servo one slew step short of it, the other not
    (0.04-0.13 N and 0.13 rad apart)."""
    rng = np.random.default_rng(seed)
    fast = ThrustAllocator(VEHICLE, fast_path=True, turn_weight=10.0, side_lock=True)
    ref = ThrustAllocator(VEHICLE, fast_path=False, turn_weight=10.0, side_lock=True)
    compared = 0
    tau = np.zeros(6)
    for k in range(300):
        if k % 20 == 0:
            tau = rng.uniform(-2.0, 2.0, 6) * np.array([1.0, 1.0, 1.0, 0.3, 0.3, 0.3])
        for name in _SIDE_STATE:
            setattr(ref, name, copy.deepcopy(getattr(fast, name)))
        x, y = fast.allocate(tau, 0.05), ref.allocate(tau, 0.05)
        if x.saturated or y.saturated:
            continue  # least squares: the point is not pinned as finely (see the test above)
        compared += 1
        np.testing.assert_allclose(x.force_n, y.force_n, atol=1e-3, err_msg=f"step {k}")
        np.testing.assert_allclose(x.angle_rad, y.angle_rad, atol=1e-3, err_msg=f"step {k}")
    assert compared > 150
