"""FF-AMPC, the MPC and PID baselines, their model facts, configuration and tuning."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from groundstation.allocation import ThrustAllocator
from groundstation.config import (
    AllocationConfig,
    ControllerConfig,
    ControllerConfigError,
    default_config_path,
    load_controller_config,
    parse_controller_config,
)
from groundstation.control_types import ReferenceWindow, VehicleState
from groundstation.controllers import (
    CASES,
    CascadeMPC,
    ControllerError,
    PidController,
    attainable_box,
    inner_model,
    kinematic_matrix,
    load_pid_gains,
    make_controller,
    mass_matrix,
    tune_pid,
    velocity_limits,
)
from protocol.vehicle import VehicleDescription


@pytest.fixture(scope="module")
def config() -> ControllerConfig:
    return load_controller_config()


def _raw_config() -> dict:
    return tomllib.loads(default_config_path().read_text(encoding="utf-8"))


def _window(t_s: float, eta_ref: np.ndarray, horizon: int, dt_s: float) -> ReferenceWindow:
    ts = np.asarray(t_s + dt_s * np.arange(horizon + 1), dtype=np.float64)
    return ReferenceWindow(ts, np.tile(eta_ref, (horizon + 1, 1)).astype(np.float64))


# ------------------------------------------------------------------ configuration


def test_default_config_loads_with_documented_values(config: ControllerConfig) -> None:
    assert config.control.rate_hz == 20.0
    assert config.outer.nc <= config.outer.np and config.inner.nc <= config.inner.np
    assert 0.0 <= config.adaptive.alpha <= 2.0 and config.adaptive.lam > 0.0
    assert config.solver.eps_abs < 1e-3 and config.solver.warm_starting
    # both loops plan on the reference's own velocity (docs/controller.md "Reference feedforward",
    # "Free response and inner feedforward"), FF-AMPC's free response from the measured velocity
    assert config.outer.reference_feedforward and config.inner.reference_feedforward
    assert config.outer.free_response == "velocity"


def test_an_inner_feedforward_without_the_outer_one_is_refused_with_its_key() -> None:
    data = _raw_config()
    data["outer"]["reference_feedforward"] = False
    with pytest.raises(ControllerConfigError, match="needs \\[outer\\] reference_feedforward") as err:
        parse_controller_config(data, "test.toml")
    assert err.value.key == "inner.reference_feedforward"
    data["inner"]["reference_feedforward"] = False  # both off: Wang's plain form, accepted
    assert not parse_controller_config(data).inner.reference_feedforward


@pytest.mark.parametrize("d", [1, 2, 3, 4, 6])
def test_the_small_lu_kernels_solve_as_numpy_does_pivoting_included(d: int) -> None:
    from groundstation.controllers import _lu_factor_kernel, _lu_solve_kernel

    rng = np.random.default_rng(d)
    pivoted = 0
    for _ in range(200):
        a = rng.standard_normal((d, d))
        if d > 1 and rng.random() < 0.5:
            a[0, 0] = 1e-9 * a[0, 0]  # a tiny first pivot: the rows must be swapped
        b = rng.standard_normal(d)
        lu, perm = a.copy(), np.arange(d)
        assert _lu_factor_kernel(lu, perm)
        pivoted += int(not np.array_equal(perm, np.arange(d)))
        x = np.empty(d)
        _lu_solve_kernel(lu, perm, b, x)
        assert np.allclose(a @ x, b, atol=1e-8 * max(1.0, float(np.abs(b).max()))), (a, b, x)
    assert d == 1 or pivoted > 50
    singular = np.zeros((d, d))
    assert not _lu_factor_kernel(singular.copy(), np.arange(d))


@pytest.mark.parametrize(
    ("table", "key", "value", "reason"),
    [
        ("outer", "nc", 50, "must be <= np"),
        ("inner", "np", 0, "must be in"),
        ("adaptive", "alpha", 2.5, "must be <= 2.0"),
        ("adaptive", "lambda", 0.0, "must be > 0.0"),
        ("outer", "r1", "big", "expected a number"),
        ("solver", "eps_abs", 0.1, "must be <= 0.01"),
        ("pid_tuning", "omega_rad_s", [5.0, 1.0], "low < high"),
        ("outer", "error_scale", [0.1, 0.1], "expected 6 values"),
        ("control", "rate_hz", math.inf, "must be finite"),
        ("solver", "polishing", 1, "expected true or false"),
    ],
)
def test_bad_values_are_refused_with_key_and_reason(table: str, key: str, value: object, reason: str) -> None:
    data = _raw_config()
    data[table][key] = value
    with pytest.raises(ControllerConfigError, match=reason) as err:
        parse_controller_config(data, "test.toml")
    assert err.value.key == f"{table}.{key}"
    assert isinstance(err.value, ValueError)


def test_missing_key_is_named() -> None:
    data = _raw_config()
    del data["inner"]["r2"]
    with pytest.raises(ControllerConfigError, match=r"inner\.r2: missing"):
        parse_controller_config(data)


# ------------------------------------------------------------------ model facts


def test_mass_matrix_is_rigid_body_plus_added_mass(vehicle: VehicleDescription) -> None:
    m = mass_matrix(vehicle)
    assert np.allclose(m, m.T)
    assert m[0, 0] == pytest.approx(vehicle.mass_kg + vehicle.added_mass[0])
    assert m[5, 5] == pytest.approx(vehicle.inertia_kg_m2[2] + vehicle.added_mass[5])


def test_kinematic_matrix_matches_rotation_finite_differences() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        eta = np.r_[rng.standard_normal(3), rng.uniform(-1.2, 1.2, 3)]
        nu = rng.standard_normal(6)
        j = kinematic_matrix(eta)
        rot = Rotation.from_euler("ZYX", eta[[5, 4, 3]])
        assert np.allclose(j[:3, :3], rot.as_matrix(), atol=1e-12)
        h = 1e-7
        nxt = rot * Rotation.from_rotvec(nu[3:] * h)  # body rates act on the right
        ypr = nxt.as_euler("ZYX")
        rates = (ypr[::-1] - eta[3:]) / h
        assert np.allclose(j[3:, 3:] @ nu[3:], rates, atol=1e-5)
    assert np.allclose(kinematic_matrix(np.zeros(6)), np.eye(6))


def test_inner_model_is_the_zoh_of_m_and_linear_damping(vehicle: VehicleDescription) -> None:
    dt = 0.05
    phi, gamma = inner_model(vehicle, dt, range(6))
    m = np.diag(mass_matrix(vehicle))
    d = np.asarray(vehicle.linear_damping)
    for j in range(6):
        a = d[j] / m[j]
        assert phi[j, j] == pytest.approx(math.exp(-a * dt))
        expected = (1 - math.exp(-a * dt)) / d[j] if d[j] > 0 else dt / m[j]
        assert gamma[j, j] == pytest.approx(expected)
    phi_b, gamma_b = inner_model(vehicle, dt, range(6), model_error_pct=20.0)
    assert np.all(np.diag(gamma_b) < np.diag(gamma))  # heavier model: less acceleration per N
    assert np.all(np.diag(phi_b) >= np.diag(phi) - 1e-15)  # less damping: Phi closer to 1


@pytest.mark.parametrize("case", ["1dof", "4dof", "6dof"])
def test_attainable_box_corners_are_delivered_by_the_allocation(
    vehicle: VehicleDescription, case: str
) -> None:
    dofs = CASES[case]
    box = attainable_box(vehicle, dofs)
    assert np.all(box[list(dofs)] > 0.0)
    assert np.all(np.delete(box, list(dofs)) == 0.0)
    alloc = ThrustAllocator(vehicle, range(6))
    for k in range(2 ** len(dofs)):
        sign = np.array([1.0 if (k >> b) & 1 else -1.0 for b in range(len(dofs))])
        tau = np.zeros(6)
        tau[list(dofs)] = sign * box[list(dofs)] * 0.999
        out = alloc.allocate(tau)
        assert np.allclose(out.wrench, tau, atol=1e-6), (case, sign)
    # and the box is tight: 3 % larger and some corner is out of reach
    missed = 0
    for k in range(2 ** len(dofs)):
        sign = np.array([1.0 if (k >> b) & 1 else -1.0 for b in range(len(dofs))])
        tau = np.zeros(6)
        tau[list(dofs)] = sign * box[list(dofs)] * 1.03
        missed += not np.allclose(alloc.allocate(tau).wrench, tau, atol=1e-6)
    assert missed > 0


def test_single_dof_surge_box_is_two_thrusters_at_full_force(vehicle: VehicleDescription) -> None:
    # surge comes only from thrusters 1-2 (DESIGN section 3): 2 x 5 N, less the polygon's 0.12 %
    assert attainable_box(vehicle, (0,))[0] == pytest.approx(2 * vehicle.force_max_n, rel=2e-3)


def test_velocity_limits_balance_damping_and_the_bound(vehicle: VehicleDescription) -> None:
    box = attainable_box(vehicle, CASES["6dof"])
    v = velocity_limits(vehicle, box)
    dl, dq = np.asarray(vehicle.linear_damping), np.asarray(vehicle.quadratic_damping)
    assert np.allclose(dl * v + dq * v * v, box)


# ------------------------------------------------------------------ the step contract


@pytest.mark.parametrize("name", ["ffampc", "mpc", "pid"])
@pytest.mark.parametrize("case", ["1dof", "4dof", "6dof"])
def test_step_contract(vehicle: VehicleDescription, config: ControllerConfig, name: str, case: str) -> None:
    dofs = CASES[case]
    ctrl = make_controller(name, vehicle, dofs, config, seed=0)
    assert ctrl.dt_s == pytest.approx(0.05) and tuple(ctrl.dofs) == dofs
    state = VehicleState(0.0, np.array([0.1, -0.1, 1.1, 0.2, -0.1, 0.3]), np.zeros(6))
    ctrl.reset(state)
    out = ctrl.step(state, _window(0.0, np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]), ctrl.horizon, ctrl.dt_s))
    assert out.wrench.shape == (6,)
    others = [j for j in range(6) if j not in dofs]
    assert np.all(out.wrench[others] == 0.0)
    box = attainable_box(vehicle, dofs)
    assert np.all(np.abs(out.wrench) <= box + 1e-9)
    assert np.any(out.wrench != 0.0)
    for key in ("solve_time_us_outer", "solve_time_us_inner", "qp_status"):
        assert key in out.internals
    if name != "pid":
        assert np.shape(out.internals["theta_hat"]) == (len(dofs), 2 * len(dofs))
        assert np.shape(out.internals["u_ref"]) == (6,)
        assert out.internals["qp_status"] in (0.0, 1.0)


def test_bad_inputs_are_refused(vehicle: VehicleDescription, config: ControllerConfig) -> None:
    with pytest.raises(ControllerError, match="unknown controller"):
        make_controller("lqr", vehicle, (2,), config)
    with pytest.raises(ControllerError, match="dofs"):
        make_controller("mpc", vehicle, (2, 7), config)
    ctrl = make_controller("ffampc", vehicle, (2,), config)
    bad = VehicleState(0.0, np.array([0, 0, math.nan, 0, 0, 0.0]), np.zeros(6))
    with pytest.raises(ControllerError, match="NaN"):
        ctrl.step(bad, _window(0.0, np.zeros(6), ctrl.horizon, ctrl.dt_s))


# ------------------------------------------------------------------ closed loop on a known linear plant


def _linear_closed_loop(
    ctrl: CascadeMPC, phi: np.ndarray, gamma: np.ndarray, eta0: np.ndarray, eta_ref: np.ndarray, steps: int
) -> tuple[np.ndarray, list[float]]:
    """nu+ = Phi nu + Gamma tau on the controller's DOF, eta+ = eta + dT J(eta) nu (numpy, in the test)."""
    idx = list(ctrl.dofs)
    eta, nu = eta0.astype(float).copy(), np.zeros(6)
    ctrl.reset(VehicleState(0.0, eta.copy(), nu.copy()))
    tilde = []
    truth = ctrl.normalised_theta(phi, gamma)
    for k in range(steps):
        out = ctrl.step(VehicleState(k * ctrl.dt_s, eta.copy(), nu.copy()),
                        _window(k * ctrl.dt_s, eta_ref, ctrl.horizon, ctrl.dt_s))  # fmt: skip
        tilde.append(float(np.linalg.norm(truth - out.internals["theta_hat_normalised"])))
        assert tilde[-1] == pytest.approx(ctrl.theta_tilde_norm(phi, gamma))
        eta = eta + ctrl.dt_s * (kinematic_matrix(eta) @ nu)
        nu_sub = phi @ nu[idx] + gamma @ out.wrench[idx]
        nu[idx] = nu_sub
    return eta, tilde


@pytest.mark.parametrize("name", ["ffampc", "mpc"])
def test_cascade_tracks_depth_orientation_on_a_linear_plant(
    vehicle: VehicleDescription, config: ControllerConfig, name: str
) -> None:
    dofs = CASES["4dof"]
    # this linear plant applies the wrench at once: no ESC lag to compensate
    adaptive = dataclasses.replace(config.adaptive, lag_compensation=False)
    config = dataclasses.replace(config, adaptive=adaptive)
    ctrl = make_controller(name, vehicle, dofs, config, model_error_pct=20.0)
    assert isinstance(ctrl, CascadeMPC)
    phi, gamma = inner_model(vehicle, ctrl.dt_s, dofs)  # the true model: unbiased
    eta_ref = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    eta0 = np.array([0.0, 0.0, 1.25, math.pi / 6, -math.pi / 6, -math.pi / 2])  # paper's eta0
    eta, tilde = _linear_closed_loop(ctrl, phi, gamma, eta0, eta_ref, 300)
    err = np.abs(eta - eta_ref)[list(dofs)]
    assert err[0] < 0.02 * 0.25 and np.all(err[1:] < 0.05 * np.array([math.pi / 6, math.pi / 6, math.pi / 2]))
    if name == "ffampc":
        assert np.all(np.diff(tilde) <= 1e-12)  # eq. 12 with eq. 13 enforced: never grows
        assert tilde[-1] < 0.7 * tilde[0]  # the biased model is being learnt
    else:
        assert tilde[-1] == pytest.approx(tilde[0])  # fixed model


def test_ffampc_feedforward_uses_j_of_eta(vehicle: VehicleDescription, config: ControllerConfig) -> None:
    """At 90 deg yaw a body-x velocity moves the vehicle along north-east y: only FF knows."""
    ff = make_controller("ffampc", vehicle, (0, 1, 5), config)
    fixed = make_controller("mpc", vehicle, (0, 1, 5), config)
    state = VehicleState(0.0, np.array([0.0, 0.0, 0.0, 0.0, 0.0, math.pi / 2]), np.zeros(6))
    target = np.array([0.0, 0.3, 0.0, 0.0, 0.0, math.pi / 2])  # go east = body +x at this heading
    u_ff = np.asarray(ff.step(state, _window(0.0, target, ff.horizon, ff.dt_s)).internals["u_ref"])
    u_mpc = np.asarray(fixed.step(state, _window(0.0, target, fixed.horizon, fixed.dt_s)).internals["u_ref"])
    assert u_ff[0] > 0.0 and abs(u_ff[1]) < 0.1 * u_ff[0]
    assert u_mpc[1] > 0.0 and abs(u_mpc[0]) < 0.1 * u_mpc[1]


def _with_reference_feedforward(config: ControllerConfig, on: bool) -> ControllerConfig:
    return dataclasses.replace(config, outer=dataclasses.replace(config.outer, reference_feedforward=on))


@pytest.mark.parametrize("name", ["ffampc", "mpc"])
def test_reference_feedforward_removes_the_move_blocking_lag_on_a_sine(
    vehicle: VehicleDescription, config: ControllerConfig, name: str
) -> None:
    """Surge tracks 0.3 sin(2 pi t / 20) m on the exact linear model (no lag, no bias, no plant).

    In Wang's form the velocity is held after the Nc moves, so over the 1 s horizon the plan cannot
    bend with the reference; planned as a deviation from the reference's own velocity it can.
    Measured, late RMSE (10-20 s) plain -> feedforward: FF-AMPC 1.38 -> 1.13 mm, MPC 1.58 -> 0.34 mm
    (what is left in FF-AMPC is mostly the cascade's one-period offset between the outer plan and
    the inner loop's reference, docs/controller.md "Reference feedforward").
    """
    adaptive = dataclasses.replace(config.adaptive, lag_compensation=False)
    late_rmse = {}
    for on in (False, True):
        cfg = dataclasses.replace(_with_reference_feedforward(config, on), adaptive=adaptive)
        ctrl = make_controller(name, vehicle, (0,), cfg)
        assert isinstance(ctrl, CascadeMPC)
        phi, gamma = inner_model(vehicle, ctrl.dt_s, (0,))
        late_rmse[on] = _surge_sine_late_rmse(ctrl, phi, gamma, trapezoid=False)
    assert late_rmse[True] < 0.9 * late_rmse[False], late_rmse


def _surge_sine(
    ctrl: CascadeMPC, phi: np.ndarray, gamma: np.ndarray, trapezoid: bool, steps: int = 400
) -> tuple[list[float], list[float]]:
    """Surge tracking 0.3 sin(2 pi t / 20) m on the linear model (phi, gamma) from rest: the tracking
    errors (m) and surge wrenches (N) of each step; the position by the period's first velocity or,
    ``trapezoid``, the mean of its two (like the real plant's continuous kinematics)."""
    eta, nu = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]), np.zeros(6)
    ctrl.reset(VehicleState(0.0, eta.copy(), nu.copy()))
    errors, wrenches = [], []
    for k in range(steps):
        t = k * ctrl.dt_s
        ts = np.asarray(t + ctrl.dt_s * np.arange(ctrl.horizon + 1), dtype=np.float64)
        ref = np.zeros((ts.size, 6))
        ref[:, 0], ref[:, 2] = 0.3 * np.sin(2.0 * math.pi * ts / 20.0), 1.0
        out = ctrl.step(VehicleState(t, eta.copy(), nu.copy()), ReferenceWindow(ts, ref))
        errors.append(eta[0] - ref[0, 0])
        wrenches.append(float(out.wrench[0]))
        nu_next = float(phi[0, 0] * nu[0] + gamma[0, 0] * out.wrench[0])
        eta[0] += ctrl.dt_s * (0.5 * (nu[0] + nu_next) if trapezoid else nu[0])
        nu[0] = nu_next
    return errors, wrenches


def _surge_sine_late_rmse(ctrl: CascadeMPC, phi: np.ndarray, gamma: np.ndarray, trapezoid: bool) -> float:
    """Late RMSE (10-20 s, m) of :func:`_surge_sine`."""
    errors, _ = _surge_sine(ctrl, phi, gamma, trapezoid)
    return float(np.sqrt(np.mean(np.square(errors[200:]))))


@pytest.mark.parametrize("name", ["ffampc", "mpc"])
def test_inner_reference_feedforward_removes_the_inner_move_blocking_lag(
    vehicle: VehicleDescription, config: ControllerConfig, name: str
) -> None:
    """[inner] reference_feedforward: the inner loop's 4 wrench moves, then held, cannot follow a
    velocity reference that keeps changing; on top of the moves that follow the reference velocity's
    increments under the inner model they can. Exact linear surge model, the plant's position as the
    mean of the period's two velocities ("trapezoid", like the real plant's continuous kinematics).
    Measured, late RMSE (10-20 s) off -> on, mm: FF-AMPC 0.715 -> 0.405 (what is left is its outer
    free response's timing, docs/controller.md), MPC 0.329 -> 0.018.
    """
    adaptive = dataclasses.replace(config.adaptive, lag_compensation=False)
    late = {}
    for on in (False, True):
        cfg = dataclasses.replace(
            config, adaptive=adaptive, inner=dataclasses.replace(config.inner, reference_feedforward=on)
        )
        ctrl = make_controller(name, vehicle, (0,), cfg)
        assert isinstance(ctrl, CascadeMPC)
        phi, gamma = inner_model(vehicle, ctrl.dt_s, (0,))
        late[on] = _surge_sine_late_rmse(ctrl, phi, gamma, trapezoid=True)
    assert late[True] < 0.7 * late[False], late


def test_inner_feedforward_with_the_thrust_lag_follows_a_velocity_ramp_through_the_lag() -> None:
    """[inner] thrust_lag with the inner feedforward: the wrench reaches the velocity only through the
    lag state f (f' = a f + (1 - a) u, v' = p v + q f), so the model's gain to a sustained increment is
    Gamma_v + Phi_vf = q, not Gamma_v = 0. The increments it computes keep the model on a velocity
    ramp's own increments once the first two moves (the QP's) have passed; with Gamma_v alone the
    gain is singular and the feedforward is given up (status 2)."""
    from groundstation.controllers import _inner_feedforward_kernel, _inner_sustained_gain

    a, p, q = 0.6, 0.9, 0.05  # lag pole, velocity pole, lag -> velocity (2 DOF, the same on both)
    d = 2
    phi = np.zeros((2 * d, 2 * d))
    gamma = np.zeros((2 * d, d))
    for i in range(d):
        phi[i, i], phi[i, d + i], phi[d + i, d + i] = p, q, a
        gamma[d + i, i] = 1.0 - a
    n = 120  # long enough for the transient of the two moves left to the QP (poles 0.9, 0.6) to die
    slope = np.array([0.01, -0.004])  # scaled velocity per step
    v_ref = np.arange(n)[:, None] * slope[None, :]
    y_ff = np.zeros((n, d))
    g_ss = _inner_sustained_gain(phi, gamma, d, thrust_lag=True)  # what CascadeMPC.step gives the kernel
    np.testing.assert_array_equal(g_ss, q * np.eye(d))
    np.testing.assert_array_equal(_inner_sustained_gain(phi, gamma, d, thrust_lag=False), np.zeros((d, d)))
    assert _inner_feedforward_kernel(v_ref, phi, gamma, g_ss, y_ff) == 0
    # the model's velocity increments settle on the ramp's
    np.testing.assert_allclose(np.diff(y_ff, axis=0)[-5:], np.tile(slope, (5, 1)), rtol=1e-3)
    # a gain off by the lag's term (Gamma_v + Phi_vf scaled) follows another slope
    y_off = np.zeros((n, d))
    assert _inner_feedforward_kernel(v_ref, phi, gamma, np.ascontiguousarray(1.2 * g_ss), y_off) == 0
    assert abs(np.diff(y_off, axis=0)[-1, 0] - slope[0]) > 0.1 * slope[0]
    y_bad = np.zeros((n, d))
    g_no_lag = _inner_sustained_gain(phi, gamma, d, thrust_lag=False)
    assert _inner_feedforward_kernel(v_ref, phi, gamma, g_no_lag, y_bad) == 2


def test_inner_sustained_gain_on_a_coupled_lag_model_and_what_the_cascade_hands_the_kernel(
    vehicle: VehicleDescription, config: ControllerConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    """G = Gamma_v + Phi_vf on a coupled model (both terms nonzero, not diagonal), Gamma_v without the
    lag; and CascadeMPC.step with [inner] thrust_lag (oat-gcs's estimated-state tuning) gives the
    feedforward kernel exactly that of the model its inner QP is condensed with."""
    import groundstation.controllers as gc

    rng = np.random.default_rng(11)
    d = 3
    phi, gamma = rng.normal(size=(2 * d, 2 * d)), rng.normal(size=(2 * d, d))
    np.testing.assert_array_equal(gc._inner_sustained_gain(phi, gamma, d, True), gamma[:d] + phi[:d, d:])
    np.testing.assert_array_equal(gc._inner_sustained_gain(phi, gamma, d, False), gamma[:d])

    seen: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    real = gc._inner_feedforward_kernel

    def spy(v_ref: np.ndarray, phi_q: np.ndarray, gamma_q: np.ndarray, g_ss: np.ndarray, y_ff: np.ndarray
            ) -> int:  # fmt: skip
        seen.append((phi_q.copy(), gamma_q.copy(), g_ss.copy()))
        return int(real(v_ref, phi_q, gamma_q, g_ss, y_ff))

    monkeypatch.setattr(gc, "_inner_feedforward_kernel", spy)
    cfg = dataclasses.replace(config, inner=dataclasses.replace(config.inner, thrust_lag="command"))
    ctrl = make_controller("ffampc", vehicle, (0, 2), cfg, model_error_pct=20.0)
    assert isinstance(ctrl, CascadeMPC) and ctrl.thrust_lag
    phi_t, gamma_t = inner_model(vehicle, ctrl.dt_s, (0,))
    _surge_sine(ctrl, phi_t, gamma_t, trapezoid=True, steps=10)
    assert seen
    for phi_q, gamma_q, g_ss in seen:
        assert phi_q.shape == (4, 4)  # [v; f] of the two DOF: the lag state is in the model
        np.testing.assert_array_equal(g_ss, gamma_q[:2] + phi_q[:2, 2:])
        # both terms matter on the shipped lag model: the wrench acts on v at once and through f
        assert np.any(gamma_q[:2] != 0.0) and np.any(phi_q[:2, 2:] != 0.0)


@pytest.mark.parametrize("form", ["increment", "trapezoid"])
def test_increment_free_response_is_the_mpc_where_j_is_constant(
    vehicle: VehicleDescription, config: ControllerConfig, form: str
) -> None:
    """[outer] free_response = "increment" or "trapezoid": at zero attitude (J = I) FF-AMPC without
    adaptation is the MPC baseline (same biased model, same measured pose increment: this plant
    integrates the pose by the trapezoid, so the two forms are the same number) to solver precision."""
    cfg = dataclasses.replace(config, outer=dataclasses.replace(config.outer, free_response=form))
    wrenches = []
    for name in ("ffampc", "mpc"):
        ctrl = make_controller(name, vehicle, (0,), cfg, model_error_pct=20.0)
        assert isinstance(ctrl, CascadeMPC)
        ctrl.adaptive = False
        phi, gamma = inner_model(vehicle, ctrl.dt_s, (0,))
        wrenches.append(_surge_sine(ctrl, phi, gamma, trapezoid=True, steps=60)[1])
    np.testing.assert_allclose(wrenches[0], wrenches[1], atol=1e-6)


def test_increment_free_response_carries_the_pose_increment_into_the_current_frame(
    vehicle: VehicleDescription, config: ControllerConfig
) -> None:
    """J(eta_k) J(eta_{k-1})^-1 (eta_k - eta_{k-1}) on the controlled rows, yaw wrapped across pi."""
    from groundstation.controllers import _increment_kernel

    rng = np.random.default_rng(3)
    idx = np.array([0, 1, 2, 3, 4, 5], dtype=np.int64)
    sy = np.array([0.1, 0.2, 0.1, 0.3, 0.1, 0.5])
    for _ in range(20):
        prev = np.r_[rng.normal(size=3), rng.uniform(-1.0, 1.0, 2), rng.uniform(-math.pi, math.pi)]
        eta = prev + 0.05 * rng.normal(size=6)
        out = np.empty(6)
        _increment_kernel(eta, prev, idx, sy, out)
        deta = eta - prev
        expect = kinematic_matrix(eta) @ np.linalg.solve(kinematic_matrix(prev), deta)
        np.testing.assert_allclose(out * sy, expect, atol=1e-12)
    prev = np.array([0.0, 0.0, 1.0, 0.0, 0.0, math.pi - 0.01])
    eta = np.array([0.0, 0.0, 1.0, 0.0, 0.0, -math.pi + 0.01])  # 0.02 rad across the wrap
    out = np.empty(6)
    _increment_kernel(eta, prev, idx, sy, out)
    assert out[5] * sy[5] == pytest.approx(0.02, abs=1e-12)


def test_trapezoid_free_response_rotates_the_mean_velocity_with_the_current_j() -> None:
    """[outer] free_response = "trapezoid": J(eta_k) (nu_k + nu_{k-1}) / 2 dT on the controlled rows."""
    from groundstation.controllers import _trapezoid_kernel

    rng = np.random.default_rng(4)
    idx = np.array([0, 2, 3, 5], dtype=np.int64)
    sy = np.array([0.1, 0.2, 0.3, 0.5])
    for _ in range(20):
        eta = np.r_[rng.normal(size=3), rng.uniform(-1.0, 1.0, 2), rng.uniform(-math.pi, math.pi)]
        nu, prev_nu = rng.normal(size=6), rng.normal(size=6)
        out = np.empty(4)
        _trapezoid_kernel(eta, nu, prev_nu, idx, sy, 0.05, out)
        expect = (kinematic_matrix(eta) @ (0.5 * (nu + prev_nu)) * 0.05)[idx]
        np.testing.assert_allclose(out * sy, expect, atol=1e-12)


def test_reference_feedforward_leaves_a_set_point_bit_for_bit(
    vehicle: VehicleDescription, config: ControllerConfig
) -> None:
    """A constant reference has no velocity to feed forward: the same wrenches to the last bit."""
    dofs = CASES["4dof"]
    outs = []
    for on in (False, True):
        ctrl = make_controller(
            "ffampc", vehicle, dofs, _with_reference_feedforward(config, on), model_error_pct=20.0
        )
        eta = np.array([0.0, 0.0, 1.25, 0.3, -0.2, 1.0])
        ctrl.reset(VehicleState(0.0, eta, np.zeros(6)))
        target = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
        nu = np.array([0.0, 0.0, 0.05, 0.02, -0.01, 0.03])
        outs.append(
            [
                ctrl.step(
                    VehicleState(k * ctrl.dt_s, eta, nu),
                    _window(k * ctrl.dt_s, target, ctrl.horizon, ctrl.dt_s),
                ).wrench
                for k in range(5)
            ]
        )
    np.testing.assert_array_equal(np.array(outs[0]), np.array(outs[1]))


def test_increment_observer_gains_are_validated_and_broadcast() -> None:
    raw = _raw_config()
    raw["inner"]["increment_gain"] = 0.5
    assert parse_controller_config(raw).inner.increment_gain == (0.5,) * 6
    raw["inner"]["increment_gain"] = [0.5, 0.5, 1.0, 1.0, 1.0, 1.2]
    with pytest.raises(ControllerConfigError, match="increment_gain"):
        parse_controller_config(raw)
    raw["inner"]["increment_gain"] = [0.5, 0.0, 1.0, 1.0, 1.0, 1.0]
    with pytest.raises(ControllerConfigError, match="increment_gain"):
        parse_controller_config(raw)
    del raw["inner"]["increment_gain"]
    assert parse_controller_config(raw).inner.increment_gain == (1.0,) * 6  # absent: no observer


def test_controller_file_from_the_environment_replaces_the_shipped_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    text = default_config_path().read_text(encoding="utf-8").replace("r2 = 0.2 ", "r2 = 0.7 ")
    path = tmp_path / "variant.toml"
    path.write_text(text, encoding="utf-8")
    monkeypatch.setenv("OAT_CONTROLLER_CONFIG", str(path))
    assert default_config_path() == path and load_controller_config().inner.r2 == 0.7
    monkeypatch.delenv("OAT_CONTROLLER_CONFIG")
    assert load_controller_config().inner.r2 != 0.7


def test_increment_observer_cuts_the_noise_of_the_inner_state_increment(
    vehicle: VehicleDescription, config: ControllerConfig
) -> None:
    """Held still with white velocity noise: the inner MPC predicts from a less noisy increment.

    The observer's first-order filter of the innovation passes a share ``k / (2 - k)`` of the
    raw difference's variance (1/3 at k = 0.5); the raw difference of two noisy samples has
    twice the sample variance. Measured on the controller's own state increment.
    """
    dofs = CASES["6dof"]
    spread = {}
    for gain in (1.0, 0.5):
        inner = dataclasses.replace(config.inner, increment_gain=(gain,) * 6)
        ctrl = make_controller("ffampc", vehicle, dofs, dataclasses.replace(config, inner=inner))
        assert isinstance(ctrl, CascadeMPC)
        rng = np.random.default_rng(4)
        eta = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
        ctrl.reset(VehicleState(0.0, eta, np.zeros(6)))
        seen = []
        for k in range(200):
            nu = np.concatenate([rng.normal(scale=0.013, size=2), np.zeros(4)])
            ctrl.step(
                VehicleState(k * ctrl.dt_s, eta, nu), _window(k * ctrl.dt_s, eta, ctrl.horizon, ctrl.dt_s)
            )
            seen.append(ctrl._dx_in[:2].copy())
        spread[gain] = float(np.std(np.array(seen[20:])))
    assert spread[0.5] < 0.75 * spread[1.0], spread


# ------------------------------------------------------------------ PID


def _small_tuning(config: ControllerConfig) -> ControllerConfig:
    tc = dataclasses.replace(config.pid_tuning, samples=24, rounds=3, duration_s=12.0, substeps=5)
    return dataclasses.replace(config, pid_tuning=tc)


def test_pid_tuning_is_reproducible_from_a_seed(
    vehicle: VehicleDescription, config: ControllerConfig
) -> None:
    cfg = _small_tuning(config)
    a = tune_pid(vehicle, cfg, seed=3, dofs=(2, 5))
    b = tune_pid(vehicle, cfg, seed=3, dofs=(2, 5))
    c = tune_pid(vehicle, cfg, seed=4, dofs=(2, 5))
    assert a == b
    assert (a.kp[2], a.kd[2]) != (c.kp[2], c.kd[2])
    assert a.kp[2] > 0.0 and a.kp[5] > 0.0 and a.kp[0] == 0.0  # only the asked DOF


def test_shipped_gains_are_what_the_documented_tuning_gives(
    vehicle: VehicleDescription, config: ControllerConfig
) -> None:
    shipped = load_pid_gains()
    assert shipped.seed == config.pid_tuning.seed
    tuned = tune_pid(vehicle, config, seed=shipped.seed, dofs=(3,))  # one DOF: its own stream
    assert tuned.kp[3] == pytest.approx(shipped.kp[3], rel=1e-12)
    assert tuned.ki[3] == pytest.approx(shipped.ki[3], rel=1e-12)
    assert tuned.kd[3] == pytest.approx(shipped.kd[3], rel=1e-12)


def test_pid_anti_windup_freezes_the_integrator(
    vehicle: VehicleDescription, config: ControllerConfig
) -> None:
    pid = make_controller("pid", vehicle, (2,), config)
    assert isinstance(pid, PidController)
    far = VehicleState(0.0, np.array([0, 0, 5.0, 0, 0, 0.0]), np.zeros(6))
    pid.reset(far)
    for k in range(100):  # 5 s at the bound
        out = pid.step(far, _window(k * 0.05, np.array([0, 0, 1.0, 0, 0, 0.0]), 1, 0.05))
    assert out.wrench[2] == pytest.approx(-pid.tau_max[0])
    assert abs(pid._integral[0]) < 1e-12  # never integrated while pushing further into saturation
    near = VehicleState(0.0, np.array([0, 0, 1.001, 0, 0, 0.0]), np.zeros(6))
    out = pid.step(near, _window(5.0, np.array([0, 0, 1.0, 0, 0, 0.0]), 1, 0.05))
    assert abs(out.wrench[2]) < pid.tau_max[0]  # out of saturation at once: no wound-up integral


def test_bad_gains_file_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "g.toml"
    p.write_text("seed = 0\n[dof.x]\nkp = -1.0\nki = 0\nkd = 0\n", encoding="utf-8")
    with pytest.raises(ControllerConfigError, match=r"dof\.x\.kp"):
        load_pid_gains(p)


# ------------------------------------------------------------------ on the real plant


@pytest.mark.slow  # ~0.6 s with numba's cache, ~6.5 s when the plant kernel compiles first
def test_ffampc_closed_loop_depth_orientation_on_the_plant(
    vehicle: VehicleDescription, config: ControllerConfig
) -> None:
    """FF-AMPC + allocation + PWM maps + the hil plant, 15 s, no disturbance, 20 % model error."""
    from hil.plant import Plant, PlantConfig, PlantState

    dofs = CASES["4dof"]
    eta_ref = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    eta0 = np.array([0.0, 0.0, 1.25, math.pi / 6, -math.pi / 6, -math.pi / 2])
    plant = Plant(vehicle, PlantConfig(dt_s=0.001), initial=PlantState.from_eta(eta0))
    ctrl = make_controller("ffampc", vehicle, dofs, config, model_error_pct=20.0)
    alloc = ThrustAllocator(vehicle, dofs)
    ctrl.reset(VehicleState(0.0, eta0, np.zeros(6)))
    state = plant.state
    for k in range(300):
        t = k * ctrl.dt_s
        out = ctrl.step(
            VehicleState(t, state.eta, np.array(state.nu)), _window(t, eta_ref, ctrl.horizon, ctrl.dt_s)
        )
        a = alloc.allocate(out.wrench, ctrl.dt_s)
        esc = [vehicle.esc.pwm_from_thrust(float(f)) for f in a.force_n]
        servo = [vehicle.servo.pwm_from_angle(i, float(x)) for i, x in enumerate(a.angle_rad)]
        state = plant.step(esc, servo, 50)
    err = np.abs(state.eta - eta_ref)
    err[3:] = np.abs((state.eta[3:] - eta_ref[3:] + np.pi) % (2 * np.pi) - np.pi)
    assert err[2] < 0.02 * 0.25  # depth within 2 % of the initial error
    assert np.all(err[3:] < 0.05 * np.array([math.pi / 6, math.pi / 6, math.pi / 2]))  # orientation 5 %


@pytest.mark.parametrize("name", ["ffampc", "mpc", "pid"])
def test_yaw_error_takes_the_short_way_across_pi(
    vehicle: VehicleDescription, config: ControllerConfig, name: str
) -> None:
    ctrl = make_controller(name, vehicle, CASES["4dof"], config)
    state = VehicleState(0.0, np.array([0.0, 0.0, 1.0, 0.0, 0.0, -math.pi + 0.05]), np.zeros(6))
    ctrl.reset(state)
    target = np.array([0.0, 0.0, 1.0, 0.0, 0.0, math.pi - 0.05])  # 0.1 rad away, across +-pi
    out = ctrl.step(state, _window(0.0, target, ctrl.horizon, ctrl.dt_s))
    assert out.wrench[5] < 0.0  # turn to negative yaw (the short way), not +6.18 rad
    if name != "pid":
        assert -1.0 < np.asarray(out.internals["u_ref"])[5] < 0.0


def _lagged_closed_loop(
    ctrl: CascadeMPC, vehicle: VehicleDescription, efficiency: np.ndarray, observe: bool, steps: int
) -> np.ndarray:
    """A linear plant behind an ESC lag that delivers ``efficiency`` x the command; diag Gamma_hat / Gamma."""
    dofs = list(ctrl.dofs)
    n_sub = 50
    dt_sub = ctrl.dt_s / n_sub
    phi_sub, gamma_sub = inner_model(vehicle, dt_sub, dofs)  # exact ZOH over one substep
    decay = math.exp(-dt_sub / vehicle.esc.time_constant_s)
    eta = np.array([0.0, 0.0, 1.25, math.pi / 6, -math.pi / 6, -math.pi / 2])
    eta_ref = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    nu, thrust = np.zeros(6), np.zeros(len(dofs))
    ctrl.reset(VehicleState(0.0, eta.copy(), nu.copy()))
    for k in range(steps):
        out = ctrl.step(VehicleState(k * ctrl.dt_s, eta.copy(), nu.copy()),
                        _window(k * ctrl.dt_s, eta_ref, ctrl.horizon, ctrl.dt_s))  # fmt: skip
        delivered = efficiency * out.wrench[dofs]
        if observe:
            full = np.zeros(6)
            full[dofs] = delivered
            ctrl.observe_applied(full)
        for _ in range(n_sub):
            thrust = delivered + (thrust - delivered) * decay
            eta = eta + dt_sub * (kinematic_matrix(eta) @ nu)
            nu[dofs] = phi_sub @ nu[dofs] + gamma_sub @ thrust
    _, gamma = inner_model(vehicle, ctrl.dt_s, dofs)
    d = len(dofs)
    return np.diag(ctrl.theta_hat[:, d:]) / np.diag(gamma)


def test_adaptation_learns_the_delivered_wrench_through_the_esc_lag(
    vehicle: VehicleDescription, config: ControllerConfig
) -> None:
    """With observe_applied and the lag model Gamma_hat nears the plant's; without, it learns artefacts."""
    efficiency = np.array([1.0, 0.6, 1.0, 1.0])  # roll delivers 60 % of the command (an allocation shortfall)
    ratios = {}
    for fixed in (True, False):
        adaptive = dataclasses.replace(config.adaptive, lag_compensation=fixed)
        cfg = dataclasses.replace(config, adaptive=adaptive)
        ctrl = make_controller("ffampc", vehicle, CASES["4dof"], cfg, model_error_pct=20.0)
        assert isinstance(ctrl, CascadeMPC)
        ratios[fixed] = _lagged_closed_loop(ctrl, vehicle, efficiency, observe=fixed, steps=300)
    err_fixed = np.abs(ratios[True] - 1.0)
    err_old = np.abs(ratios[False] - 1.0)
    initial = 1.0 / 1.2 - 1.0  # the biased model: M x 1.2
    assert np.all(err_fixed < 0.1), ratios[True]  # within 10 % of the plant's input matrix
    assert np.all(err_fixed < abs(initial))  # and nearer than the biased start
    assert np.max(err_old) > 2 * np.max(err_fixed), ratios[False]  # the command-based law fitted artefacts
    ctrl = make_controller("ffampc", vehicle, CASES["4dof"], config)
    with pytest.raises(ValueError):
        ctrl.observe_applied(np.zeros(3))


@pytest.mark.parametrize("case", ["4dof", "6dof"])
def test_inner_model_with_thrust_lag_is_the_zoh_of_the_lagged_plant(
    vehicle: VehicleDescription, config: ControllerConfig, case: str
) -> None:
    """``[inner] thrust_lag``: the inner MPC's (Phi, Gamma) on [u; f] against the exact ZOH of
    ``M u' = -D_lin u + f``, ``T f' = tau - f`` (T = the description's ESC time constant)."""
    import scipy.linalg

    inner = dataclasses.replace(config.inner, thrust_lag="command")
    ctrl = make_controller("ffampc", vehicle, CASES[case], dataclasses.replace(config, inner=inner))
    assert isinstance(ctrl, CascadeMPC) and ctrl.inner.nx == 2 * ctrl.inner.n
    idx = np.array(CASES[case])
    d, dt, t_esc = len(idx), ctrl.dt_s, vehicle.esc.time_constant_s
    minv = np.linalg.inv(mass_matrix(vehicle)[np.ix_(idx, idx)])
    d_lin = np.diag(vehicle.linear_damping)[np.ix_(idx, idx)]
    big = np.zeros((3 * d, 3 * d))
    big[:d, :d], big[:d, d : 2 * d] = -minv @ d_lin, minv
    big[d : 2 * d, d : 2 * d], big[d : 2 * d, 2 * d :] = -np.eye(d) / t_esc, np.eye(d) / t_esc
    ex = scipy.linalg.expm(big * dt)
    scale = np.concatenate([ctrl._sv, ctrl._st])  # the controller's scaled units: u / v_max, f / tau_max
    phi_exact = ex[: 2 * d, : 2 * d] * scale[None, :] / scale[:, None]
    gamma_exact = ex[: 2 * d, 2 * d :] * ctrl._st[None, :] / scale[:, None]
    phi, gamma = ctrl.inner._phi, ctrl.inner._gamma
    undamped = np.concatenate([vehicle.linear_damping[idx] == 0.0, np.ones(d, dtype=bool)])
    # exact where D_lin = 0 (the mean thrust over the period is what integrates) and for f itself
    np.testing.assert_allclose(phi[undamped], phi_exact[undamped], atol=1e-12)
    np.testing.assert_allclose(gamma[undamped], gamma_exact[undamped], atol=1e-12)
    # damped DOF: Gamma2 x (mean thrust) instead of the exact convolution, O(dT D/M) off
    np.testing.assert_allclose(phi, phi_exact, atol=2e-3)
    np.testing.assert_allclose(gamma, gamma_exact, atol=2e-3)
    # and without the option the inner model has no lag state
    off = dataclasses.replace(config.inner, thrust_lag="off")
    plain = make_controller("ffampc", vehicle, CASES[case], dataclasses.replace(config, inner=off))
    assert isinstance(plain, CascadeMPC) and plain.inner.nx == plain.inner.n == d


def test_the_estimated_state_tuning_overrides_only_its_keys() -> None:
    raw = _raw_config()
    raw.pop("estimated_state", None)
    plain = parse_controller_config(raw, "test.toml")
    assert not plain.has_estimated_state and plain.for_estimated_state() is plain  # no table: the same
    raw["estimated_state"] = {"inner": {"r2": 0.7, "thrust_lag": "command"}, "outer": {"np": 10}}
    cfg = parse_controller_config(raw, "test.toml")
    est = cfg.for_estimated_state()
    assert cfg.has_estimated_state and not est.has_estimated_state
    assert dataclasses.replace(cfg, estimated_overrides=()) == plain  # the plain tuning is untouched
    assert (est.inner.r2, est.inner.thrust_lag, est.outer.np) == (0.7, "command", 10)
    assert dataclasses.replace(est.inner, r2=cfg.inner.r2, thrust_lag=cfg.inner.thrust_lag) == cfg.inner
    assert dataclasses.replace(est.outer, np=cfg.outer.np) == cfg.outer
    for table in ("control", "adaptive", "solver", "pid", "pid_tuning"):
        assert getattr(est, table) == getattr(cfg, table), table
    assert cfg.for_tuning("true-state") is cfg and cfg.for_tuning("estimated-state") == est
    with pytest.raises(ControllerConfigError, match="must be one of"):
        cfg.for_tuning("estimated")
    # applied to the object's own loops: a replace of another key carries over
    changed = dataclasses.replace(cfg, inner=dataclasses.replace(cfg.inner, np=12, nc=3))
    assert (changed.for_estimated_state().inner.np, changed.for_estimated_state().inner.r2) == (12, 0.7)


def test_the_allocation_table_is_optional_and_overridable_for_the_estimated_state() -> None:
    raw = _raw_config()
    raw.pop("allocation", None)
    raw.pop("estimated_state", None)
    plain = parse_controller_config(raw, "test.toml")
    assert plain.allocation == AllocationConfig() and plain.allocation.turn_weight == 0.0  # minimum effort
    raw["allocation"] = {"turn_weight": 2.0}
    assert parse_controller_config(raw, "test.toml").allocation.turn_weight == 2.0
    raw.pop("allocation")
    raw["estimated_state"] = {"allocation": {"turn_weight": 1.5}}  # (no [allocation] table to override)
    cfg = parse_controller_config(raw, "test.toml")
    assert cfg.allocation.turn_weight == 0.0 and cfg.for_estimated_state().allocation.turn_weight == 1.5
    assert cfg.for_estimated_state().inner == cfg.inner


def test_the_shipped_file_weighs_servo_turns_for_the_true_state_only() -> None:
    cfg = load_controller_config()
    assert cfg.allocation.turn_weight == 10.0  # the true state's (the spiral's cycle gone)
    # the wire's: measured at 1 (docs/groundstation.md), not shipped for the GCS's answer time
    assert cfg.for_estimated_state().allocation.turn_weight == 0.0
    # the sides likewise (sway-pitch's cycle gone offline; not measured over the wire)
    assert cfg.allocation.side_lock is True and cfg.for_estimated_state().allocation.side_lock is False
    # ... and for the missions that control all six DOF only (the 4-DOF yaw step's MPC cycled with it)
    assert cfg.allocation.side_lock_for(range(6)) and not cfg.allocation.side_lock_for((2, 3, 4, 5))
    assert not cfg.for_estimated_state().allocation.side_lock_for(range(6))


@pytest.mark.parametrize("value", ["yes", 1, 0.0])
def test_a_side_lock_that_is_not_a_boolean_is_refused_with_its_key(value: object) -> None:
    raw = _raw_config()
    raw["allocation"] = {"turn_weight": 10.0, "side_lock": value}
    with pytest.raises(ControllerConfigError) as err:
        parse_controller_config(raw, "test.toml")
    assert err.value.key == "allocation.side_lock", err.value


@pytest.mark.parametrize(
    ("where", "value", "key", "reason"),
    [
        ("plain", -1.0, "allocation.turn_weight", ">= 0"),
        ("plain", "heavy", "allocation.turn_weight", "number"),
        ("estimated", -0.5, "estimated_state.allocation.turn_weight", ">= 0"),
    ],
)
def test_a_bad_turn_weight_is_refused_with_its_key(where: str, value: object, key: str, reason: str) -> None:
    raw = _raw_config()
    if where == "plain":
        raw["allocation"] = {"turn_weight": value}
    else:
        raw["estimated_state"] = {"allocation": {"turn_weight": value}}
    with pytest.raises(ControllerConfigError, match=reason) as err:
        parse_controller_config(raw, "test.toml")
    assert err.value.key == key, err.value


@pytest.mark.parametrize(
    ("override", "key", "reason"),
    [
        ({"inner": {"r2": -1.0}}, "estimated_state.inner.r2", "must be > 0"),
        ({"allocation": {"turn": 1.0}}, "estimated_state.allocation.turn", "unknown field"),
        ({"inner": {"rr2": 1.0}}, "estimated_state.inner.rr2", "unknown field"),
        ({"adaptive": {"lambda": 1.0}}, "estimated_state.adaptive", "unknown field"),
        ({"inner": {"thrust_lag": "sometimes"}}, "estimated_state.inner.thrust_lag", "must be one of"),
        # a check the merge fails (the base nc 4 above the override's np 3): the base key, and why
        ({"inner": {"np": 3}}, "inner.nc", r"<= np \(3\).*with the \[estimated_state.inner\] overrides"),
    ],
)
def test_a_bad_estimated_state_override_is_refused_with_its_key(
    override: dict[str, dict[str, object]], key: str, reason: str
) -> None:
    raw = _raw_config()
    raw["estimated_state"] = override
    with pytest.raises(ControllerConfigError, match=reason) as err:
        parse_controller_config(raw, "test.toml")
    assert err.value.key == key, err.value


@pytest.mark.parametrize(("table", "key"), [("", "estimated-state"), ("inner", "rr2"), ("outer", "r3")])
def test_an_unknown_table_or_loop_key_is_refused(table: str, key: str) -> None:
    # a misspelt [estimated-state] table or loop key would otherwise be ignored without a word
    raw = _raw_config()
    (raw[table] if table else raw)[key] = {"inner": {"r2": 1.0}} if not table else 1.0
    with pytest.raises(ControllerConfigError, match="unknown field") as err:
        parse_controller_config(raw, "test.toml")
    assert err.value.key == (f"{table}.{key}" if table else key)


def test_the_shipped_estimated_state_tuning_is_the_measured_one(config: ControllerConfig) -> None:
    # docs/controller.md "Tuning for the estimated state": what oat-gcs runs over the wire
    est = config.for_estimated_state()
    assert (config.inner.r2, config.inner.thrust_lag) == (0.2, "off")
    assert (est.inner.r2, est.inner.thrust_lag) == (0.5, "command") and est.outer == config.outer
