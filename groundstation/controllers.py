"""The controllers behind the step contract: FF-AMPC, the MPC baseline and the PID baseline.

- :class:`CascadeMPC` is the paper's cascade (Section III-B, eqs. 6-15): an outer
  incremental MPC pose -> body velocity on ``eta_{k+1} = eta_k + Gamma1 u_k`` and an inner
  one body velocity -> wrench on ``u_{k+1} = Phi2 u_k + Gamma2 tau_k``.
  ``FFAMPC`` recomputes ``Gamma1 = J(eta) dT`` from the measured pose every step
  (feedforward) and adapts ``Theta_hat = [Phi2_hat Gamma2_hat]`` (eqs. 12-13); the
  ``mpc`` baseline keeps ``Gamma1 = I dT`` and the biased initial inner model.
- :class:`PidController`: per-DOF PID with conditional-integration anti-windup; gains from
  :func:`tune_pid` (seeded batched random search minimising ITAE on the disturbance-free
  task, against the 1-DOF linear + quadratic damping model of the vehicle).

Model facts come from :mod:`protocol.vehicle` only; docs/controller.md says how each
matrix is formed and why.
"""

from __future__ import annotations

import argparse
import functools
import logging
import math
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numba
import numpy as np
import scipy.linalg
import scipy.optimize
from numpy.typing import ArrayLike, NDArray

from groundstation.adaptive import AdaptiveEstimator
from groundstation.config import ControllerConfig, ControllerConfigError, load_controller_config
from groundstation.control_types import Controller, ControlOutput, ReferenceWindow, VehicleState
from groundstation.errors import ControllerError
from groundstation.mpc import IncrementalMPC, MpcSolution
from protocol.vehicle import VehicleDescription, wrench_matrix

__all__ = [
    "ANGLE_DOFS",
    "CascadeMPC",
    "ControllerError",
    "PidController",
    "PidGains",
    "attainable_box",
    "default_pid_gains_path",
    "inner_model",
    "kinematic_matrix",
    "load_pid_gains",
    "make_controller",
    "mass_matrix",
    "tune_pid",
    "velocity_limits",
    "write_pid_gains",
]

FloatArray = NDArray[np.float64]
_log = logging.getLogger(__name__)

#: Indices of eta that are angles (roll, pitch, yaw): errors are wrapped to [-pi, pi).
ANGLE_DOFS = (3, 4, 5)
#: The DOF subsets of the paper's tasks, by name (DESIGN section 4 / issue 3).
CASES: dict[str, tuple[int, ...]] = {"1dof": (0,), "4dof": (2, 3, 4, 5), "6dof": (0, 1, 2, 3, 4, 5)}
#: qp_status codes in ControlOutput.internals (worst of the two loops).
QP_SOLVED, QP_TERMINAL_RELAXED, QP_INACCURATE, QP_FAILED = 0.0, 1.0, 2.0, 3.0
# Polygon inscribed in each thruster's 5 N disc for the box LP: 64 sides, so the box is
# conservative by at most 1 - cos(pi/64) = 0.12 %.
_DISC_SIDES = 64
# |cos(pitch)| floor in J(eta) (Euler ZYX is singular at +-90 deg pitch).
_COS_PITCH_MIN = 1e-3


def _wrap(angle: FloatArray | float) -> FloatArray:
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


# ---------------------------------------------------------------- vehicle model (pure)


def _skew(v: FloatArray) -> FloatArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def mass_matrix(vehicle: VehicleDescription) -> FloatArray:
    """``M = M_RB + M_A`` (6x6) in the body frame at the origin (Fossen 2011, eq. 3.44)."""
    m = vehicle.mass_kg
    s = _skew(np.asarray(vehicle.cg_m))
    m_rb = np.block([[m * np.eye(3), -m * s], [m * s, np.diag(vehicle.inertia_kg_m2) - m * s @ s]])
    return m_rb + np.diag(vehicle.added_mass)


def inner_model(
    vehicle: VehicleDescription,
    dt_s: float,
    dofs: Sequence[int],
    model_error_pct: float = 0.0,
) -> tuple[FloatArray, FloatArray]:
    """``(Phi2, Gamma2)``: exact ZOH of ``M u' = -D_lin u + tau`` on ``dofs``, optionally biased.

    The bias scales ``M`` (rigid body and added mass) by ``1 + e`` and ``D_lin`` by
    ``1 - e`` with ``e = model_error_pct / 100``, so both Phi2 and Gamma2 are off.
    """
    idx = np.asarray(dofs)
    e = model_error_pct / 100.0
    m = mass_matrix(vehicle)[np.ix_(idx, idx)] * (1.0 + e)
    d = np.diag(vehicle.linear_damping)[np.ix_(idx, idx)] * (1.0 - e)
    minv = np.linalg.inv(m)
    n = len(idx)
    big = np.zeros((2 * n, 2 * n))
    big[:n, :n] = -minv @ d
    big[:n, n:] = minv
    ex = scipy.linalg.expm(big * dt_s)
    return ex[:n, :n], ex[:n, n:]


@numba.njit(cache=True)
def _kinematic_kernel(phi: float, theta: float, psi: float, out: FloatArray) -> None:  # pragma: no cover
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    if abs(ct) < _COS_PITCH_MIN:
        ct = _COS_PITCH_MIN if ct >= 0.0 else -_COS_PITCH_MIN
    out[0, 0] = cp * ct
    out[0, 1] = -sp * cf + cp * st * sf
    out[0, 2] = sp * sf + cp * cf * st
    out[1, 0] = sp * ct
    out[1, 1] = cp * cf + sf * st * sp
    out[1, 2] = -cp * sf + st * sp * cf
    out[2, 0] = -st
    out[2, 1] = ct * sf
    out[2, 2] = ct * cf
    out[3, 3] = 1.0
    out[3, 4] = sf * st / ct
    out[3, 5] = cf * st / ct
    out[4, 4] = cf
    out[4, 5] = -sf
    out[5, 4] = sf / ct
    out[5, 5] = cf / ct


def kinematic_matrix(eta: ArrayLike) -> FloatArray:
    """Fossen's 6x6 ``J(eta)`` (ZYX Euler, eq. 2.40): ``eta_dot = J(eta) nu``; pitch kept off +-90 deg."""
    e = np.asarray(eta, dtype=np.float64)
    out = np.zeros((6, 6))
    _kinematic_kernel(float(e[3]), float(e[4]), float(e[5]), out)
    return out


@numba.njit(cache=True, inline="always")
def _wrap_to(r: float, y: float) -> float:  # pragma: no cover - compiled
    """The angle ``r`` taken within pi of ``y`` (a reference angle next to the measured one)."""
    return y + ((r - y + math.pi) % (2.0 * math.pi) - math.pi)


@numba.njit(cache=True)
def _prepare_kernel(
    eta: FloatArray,
    nu: FloatArray,
    ref_eta: FloatArray,
    prev_eta: FloatArray,
    prev_nu_s: FloatArray,
    idx: NDArray[np.int64],
    angle: NDArray[np.bool_],
    sy: FloatArray,
    sv: FloatArray,
    dt: float,
    feedforward: bool,
    first: bool,
    g1_conv: FloatArray,
    y_s: FloatArray,
    ref_s: FloatArray,
    dx_s: FloatArray,
    nu_s: FloatArray,
    dnu_s: FloatArray,
    gamma1_s: FloatArray,
) -> None:  # pragma: no cover - compiled
    """The step's glue in one call: scaled outputs, wrapped reference, pose increment, Gamma1."""
    two_pi = 2.0 * math.pi
    jac = np.zeros((6, 6))
    if feedforward:
        _kinematic_kernel(eta[3], eta[4], eta[5], jac)
    d = idx.shape[0]
    np_h = ref_s.shape[0]
    for a in range(d):
        i = idx[a]
        y = eta[i]
        y_s[a] = y / sy[a]
        for j in range(np_h):
            r = ref_eta[j + 1, i]
            if angle[a]:
                r = _wrap_to(r, y)
            ref_s[j, a] = r / sy[a]
        nu_s[a] = nu[i] / sv[a]
        dnu_s[a] = 0.0 if first else nu_s[a] - prev_nu_s[a]
        if feedforward:
            acc = 0.0
            for k in range(6):
                acc += jac[i, k] * nu[k]
            dx = acc * dt  # the pose increment the measured velocity gives now
            for b in range(d):
                gamma1_s[a, b] = jac[i, idx[b]] * g1_conv[a, b]  # Gamma1 = J(eta) dT, scaled
        elif first:
            dx = nu[i] * dt
        else:
            dx = eta[i] - prev_eta[i]
            if angle[a]:
                dx = (dx + math.pi) % two_pi - math.pi
        dx_s[a] = dx / sy[a]


@numba.njit(cache=True)
def _lu_factor_kernel(lu: FloatArray, perm: NDArray[np.int64]) -> bool:  # pragma: no cover - compiled
    """LU with partial pivoting of the small square ``lu`` in place (Doolittle; the row swaps in ``perm``,
    which starts as ``arange``); False when singular. Hand-written because numpy's ``solve`` in numba
    allocates per call and these d <= 6 systems are solved every control step."""
    d = lu.shape[0]
    for c in range(d):
        p = c
        best = abs(lu[c, c])
        for r in range(c + 1, d):
            if abs(lu[r, c]) > best:
                best = abs(lu[r, c])
                p = r
        if not best > 1e-300:
            return False
        if p != c:
            for k in range(d):
                tmp = lu[c, k]
                lu[c, k] = lu[p, k]
                lu[p, k] = tmp
            tmp_i = perm[c]
            perm[c] = perm[p]
            perm[p] = tmp_i
        for r in range(c + 1, d):
            f = lu[r, c] / lu[c, c]
            lu[r, c] = f
            for k in range(c + 1, d):
                lu[r, k] -= f * lu[c, k]
    return True


@numba.njit(cache=True)
def _lu_solve_kernel(
    lu: FloatArray, perm: NDArray[np.int64], b: FloatArray, x: FloatArray
) -> None:  # pragma: no cover - compiled
    """``x`` = the solution of ``A x = b`` from :func:`_lu_factor_kernel`'s ``lu`` and ``perm`` of ``A``."""
    d = lu.shape[0]
    for a in range(d):
        x[a] = b[perm[a]]
    for a in range(d):
        for k in range(a):
            x[a] -= lu[a, k] * x[k]
    for a in range(d - 1, -1, -1):
        for k in range(a + 1, d):
            x[a] -= lu[a, k] * x[k]
        x[a] /= lu[a, a]


@numba.njit(cache=True)
def _reference_velocity_kernel(
    eta: FloatArray,
    ref_eta: FloatArray,
    idx: NDArray[np.int64],
    angle: NDArray[np.bool_],
    sy: FloatArray,
    ref_s: FloatArray,
    g1: FloatArray,
    r0: FloatArray,
    v_out: FloatArray,
) -> int:  # pragma: no cover - compiled
    """``v_out[j] = Gamma1^-1 (r_{j+1} - r_j)`` and ``r0``; 0 done, 1 set-point, 2 singular, 3 too fast.

    LU with partial pivoting by hand (d <= 6): np.linalg.solve from Python was ~50 us of a ~70 us
    step overhead on the 6-DOF helix, and it raises on a singular matrix, which a kernel cannot catch.
    """
    np_h, d = ref_s.shape
    for a in range(d):
        i = idx[a]
        r = ref_eta[0, i]
        if angle[a]:
            r = _wrap_to(r, eta[i])  # as _prepare_kernel wraps
        r0[a] = r / sy[a]
    moving = False
    for j in range(np_h):
        for a in range(d):
            step = ref_s[j, a] - (r0[a] if j == 0 else ref_s[j - 1, a])
            v_out[j, a] = step
            if step != 0.0:
                moving = True
    if not moving:
        return 1
    lu = g1.copy()
    perm = np.arange(d)
    if not _lu_factor_kernel(lu, perm):
        return 2
    x = np.empty(d)
    biggest = 0.0
    for j in range(np_h):
        _lu_solve_kernel(lu, perm, v_out[j], x)
        for a in range(d):
            if not math.isfinite(x[a]):
                return 2
            v_out[j, a] = x[a]
            biggest = max(biggest, abs(x[a]))
    return 3 if biggest > 1.0 else 0


@numba.njit(cache=True)
def _increment_kernel(
    eta: FloatArray, prev_eta: FloatArray, idx: NDArray[np.int64], sy: FloatArray, dx_s: FloatArray
) -> None:  # pragma: no cover - compiled
    """``[outer] free_response = "increment"``: ``J(eta_k) J(eta_{k-1})^-1 (eta_k - eta_{k-1})``, scaled.

    Wang's state increment of the outer model with a moving ``Gamma1 = J dT``: with
    ``eta_k - eta_{k-1} = J_{k-1} u_{k-1} dT`` the increment the held input gives next is
    ``J_k u_{k-1} dT``. J is block-diagonal (rotation, angular map), each block solved here; with the
    angular map singular ``dx_s`` is left as it came (the velocity form's).
    """
    two_pi = 2.0 * math.pi
    j_now = np.zeros((6, 6))
    j_prev = np.zeros((6, 6))
    _kinematic_kernel(eta[3], eta[4], eta[5], j_now)
    _kinematic_kernel(prev_eta[3], prev_eta[4], prev_eta[5], j_prev)
    deta = np.empty(6)
    for i in range(6):
        v = eta[i] - prev_eta[i]
        if i >= 3:
            v = (v + math.pi) % two_pi - math.pi
        deta[i] = v
    body = np.zeros(6)
    for i in range(3):  # the rotation's inverse is its transpose
        acc = 0.0
        for k in range(3):
            acc += j_prev[k, i] * deta[k]
        body[i] = acc
    lu = np.ascontiguousarray(j_prev[3:, 3:])
    perm = np.arange(3)
    if not _lu_factor_kernel(lu, perm):
        return  # the angular map singular (pitch at +-90 deg): the velocity form's dx_s stays
    ang = np.empty(3)
    _lu_solve_kernel(lu, perm, np.ascontiguousarray(deta[3:]), ang)
    body[3:] = ang
    for a in range(idx.shape[0]):
        i = idx[a]
        acc = 0.0
        for k in range(6):
            acc += j_now[i, k] * body[k]
        dx_s[a] = acc / sy[a]


@numba.njit(cache=True)
def _trapezoid_kernel(
    eta: FloatArray, nu: FloatArray, prev_nu: FloatArray, idx: NDArray[np.int64], sy: FloatArray, dt: float,
    dx_s: FloatArray,
) -> None:  # pragma: no cover - compiled
    """``[outer] free_response = "trapezoid"``: ``J(eta_k) (nu_k + nu_{k-1}) / 2 dT`` on ``idx``, scaled.

    The trapezoid of the last period's velocities, rotated with the current ``J``: where J is constant
    the measured pose increment to second order (the MPC's free response), and with a moving J the
    increment the held velocities give in the current frame, without ``J(eta_{k-1})^-1``.
    """
    jac = np.zeros((6, 6))
    _kinematic_kernel(eta[3], eta[4], eta[5], jac)
    for a in range(idx.shape[0]):
        i = idx[a]
        acc = 0.0
        for k in range(6):
            acc += jac[i, k] * 0.5 * (nu[k] + prev_nu[k])
        dx_s[a] = acc * dt / sy[a]


@numba.njit(cache=True)
def _inner_feedforward_kernel(
    v_ref: FloatArray, phi: FloatArray, gamma: FloatArray, g_ss: FloatArray, y_ff: FloatArray
) -> int:  # pragma: no cover - compiled
    """``[inner] reference_feedforward``: the model's response ``y_ff`` (Np, d) to the wrench increments
    that keep it on the reference velocity's own increments; 0 done, 2 singular.

    ``dtau_l = G^-1 (dv_l - Phi_uu dv_{l-1})``, ``dv_l = v_ref,l - v_ref,l-1``, for moves l >= 2 (the first
    two are the QP's: they need the velocity increment before the window); ``G`` the model's
    steady-state input matrix of the velocity rows (``g_ss``). ``y_ff`` is the augmented model run from
    zero with those increments: the QP plans its moves on top of them (reference minus ``y_ff``).
    3: an increment beyond the whole scaled wrench bound (1) in one step, which no move could follow
    (a nearly singular G, or a reference no wrench can keep to): the caller plans without it.
    """
    np_h, d = y_ff.shape
    nx = phi.shape[0]
    lu = g_ss.copy()
    perm = np.arange(d)
    if not _lu_factor_kernel(lu, perm):
        return 2
    rows = v_ref.shape[0]
    dx = np.zeros(nx)
    nxt = np.zeros(nx)
    y = np.zeros(d)
    rhs = np.empty(d)
    x = np.empty(d)
    for mv in range(np_h):
        for a in range(d):
            x[a] = 0.0
        if mv >= 2:
            for a in range(d):
                i1 = min(mv, rows - 1)
                i0 = min(mv - 1, rows - 1)
                i00 = min(mv - 2, rows - 1)
                acc = v_ref[i1, a] - v_ref[i0, a]
                for b in range(d):
                    acc -= phi[a, b] * (v_ref[i0, b] - v_ref[i00, b])
                rhs[a] = acc
            _lu_solve_kernel(lu, perm, rhs, x)
            for a in range(d):
                if not abs(x[a]) <= 1.0:  # (NaN too)
                    return 3
        for i in range(nx):
            acc = 0.0
            for k in range(nx):
                acc += phi[i, k] * dx[k]
            for k in range(d):
                acc += gamma[i, k] * x[k]
            nxt[i] = acc
        for i in range(nx):
            dx[i] = nxt[i]
        for a in range(d):
            y[a] += dx[a]
            if not math.isfinite(y[a]):
                return 2
            y_ff[mv, a] = y[a]
    return 0


def _inner_sustained_gain(phi: FloatArray, gamma: FloatArray, d: int, thrust_lag: bool) -> FloatArray:
    """The inner model's velocity gain to a sustained wrench increment (the feedforward's ``G``).

    Without the lag state, ``Gamma_v``. With it (``x = [v; f]``, ``f' = a f + (1 - a) u``), an increment
    ``w`` held in steady state moves ``f`` by ``w`` as well, so the velocity's increment takes
    ``(Gamma_v + Phi_vf) w``: the wrench reaches the velocity through the lag (``Gamma_v`` is zero
    there when the wrench acts only through ``f``).
    """
    g = gamma[:d, :] + phi[:d, d:] if thrust_lag else gamma[:d, :]
    return np.ascontiguousarray(g)


@numba.njit(cache=True)
def _regressor_kernel(
    applied: FloatArray,
    thrust: FloatArray,
    prev_eff: FloatArray,
    prev_dnu: FloatArray,
    dnu: FloatArray,
    ra: FloatArray,
    rb: float,
    lag_mean: float,
    lag_decay: float,
    dtau_out: FloatArray,
    regressor: FloatArray,
    measured: FloatArray,
    mpc_decay: float,
    mpc_thrust: FloatArray,
    dx_inner: FloatArray,
    lag_in: FloatArray,
) -> None:  # pragma: no cover - compiled
    """The delivered wrench through the ESC lag (see ``CascadeMPC``), the law's regressor and the
    inner MPC's state increment ``[du; df]`` (``df``: its thrust-lag state's change), in place."""
    d = applied.shape[0]
    for i in range(d):
        diff = thrust[i] - applied[i]
        eff = applied[i] + diff * lag_mean  # mean wrench over the period
        thrust[i] = applied[i] + diff * lag_decay  # the lag state at the period's end
        dtau_out[i] = eff - prev_eff[i]
        prev_eff[i] = eff
        regressor[i] = prev_dnu[i] / ra[i]
        regressor[d + i] = dtau_out[i] / rb
        measured[i] = dnu[i] / ra[i]
        dx_inner[i] = dnu[i]
        if dx_inner.shape[0] > d:
            f_new = lag_in[i] + (mpc_thrust[i] - lag_in[i]) * mpc_decay
            dx_inner[d + i] = f_new - mpc_thrust[i]
            mpc_thrust[i] = f_new


@functools.lru_cache(maxsize=32)
def _box_cached(
    positions: tuple[tuple[float, ...], ...],
    planes: tuple[str, ...],
    force_max_n: float,
    dofs: tuple[int, ...],
) -> tuple[float, ...]:
    w = wrench_matrix(np.array(positions), planes)  # type: ignore[arg-type]
    n_thr = len(planes)
    phis = 2.0 * np.pi * np.arange(_DISC_SIDES) / _DISC_SIDES
    radius = force_max_n * math.cos(math.pi / _DISC_SIDES)
    # polygon rows for one thruster's (a_i, b_i): a cos(phi) + b sin(phi) <= r cos(pi/K)
    poly = np.zeros((n_thr * _DISC_SIDES, 2 * n_thr))
    for i in range(n_thr):
        poly[i * _DISC_SIDES : (i + 1) * _DISC_SIDES, 2 * i] = np.cos(phis)
        poly[i * _DISC_SIDES : (i + 1) * _DISC_SIDES, 2 * i + 1] = np.sin(phis)
    rhs = np.full(n_thr * _DISC_SIDES, radius)
    nc = 2 * n_thr
    # single-DOF maxima, every other wrench component zero
    e_max = np.zeros(6)
    for j in dofs:
        # variables [c (8), t]; max t s.t. W c = t e_j
        a_eq = np.hstack([w, -np.eye(6)[:, [j]]])
        res = scipy.optimize.linprog(
            np.r_[np.zeros(nc), -1.0],
            A_ub=np.hstack([poly, np.zeros((len(rhs), 1))]),
            b_ub=rhs,
            A_eq=a_eq,
            b_eq=np.zeros(6),
            bounds=[(None, None)] * (nc + 1),
            method="highs",
        )
        if res.status != 0:
            raise ControllerError(f"attainable-box LP failed for DOF {j}: {res.message}")
        e_max[j] = res.x[-1]
    # largest s with every corner of the box s * e_max (on dofs) attainable at once; by the
    # symmetry of the attainable set (c -> -c) half the corners suffice.
    d = len(dofs)
    corners = [
        np.array([1.0 if (k >> b) & 1 == 0 else -1.0 for b in range(d)]) for k in range(2 ** max(d - 1, 0))
    ]
    nk = len(corners)
    nvar = nk * nc + 1
    a_eq = np.zeros((6 * nk, nvar))
    a_ub = np.zeros((nk * len(rhs), nvar))
    for k, sign in enumerate(corners):
        a_eq[6 * k : 6 * k + 6, k * nc : (k + 1) * nc] = w
        target = np.zeros(6)
        target[list(dofs)] = sign * e_max[list(dofs)]
        a_eq[6 * k : 6 * k + 6, -1] = -target
        a_ub[k * len(rhs) : (k + 1) * len(rhs), k * nc : (k + 1) * nc] = poly
    res = scipy.optimize.linprog(
        np.r_[np.zeros(nvar - 1), -1.0],
        A_ub=a_ub,
        b_ub=np.tile(rhs, nk),
        A_eq=a_eq,
        b_eq=np.zeros(6 * nk),
        bounds=[(None, None)] * (nvar - 1) + [(0.0, 1.0)],
        method="highs",
    )
    if res.status != 0:
        raise ControllerError(f"attainable-box LP failed: {res.message}")
    return tuple(float(v) for v in res.x[-1] * e_max)


def attainable_box(vehicle: VehicleDescription, dofs: Sequence[int]) -> FloatArray:
    """Per-DOF wrench bounds (6,) of the largest scaled box inside the attainable set.

    The box is ``s * e_max`` on ``dofs`` (zero elsewhere): ``e_max[j]`` is the largest
    ``|tau_j|`` the thrusters reach with every other wrench component zero, ``s`` the
    largest factor for which all corners are reachable at once (one LP on each thruster's
    disc of radius ``force_max_n``, taken as an inscribed 64-gon), so every tau in the box
    is deliverable by the allocation with the uncontrolled DOF at zero.
    """
    key = tuple(sorted({int(j) for j in dofs}))
    if not key or key[0] < 0 or key[-1] > 5:
        raise ControllerError(f"dofs must be a non-empty subset of 0..5, got {list(dofs)}")
    pos = tuple(tuple(float(x) for x in p) for p in vehicle.positions_m)
    return np.array(_box_cached(pos, tuple(vehicle.tilt_planes), float(vehicle.force_max_n), key))


def velocity_limits(vehicle: VehicleDescription, tau_max: ArrayLike) -> FloatArray:
    """Per-DOF speed (6,) at which ``D_lin v + D_quad v^2`` equals ``tau_max`` (inf if undamped)."""
    tau = np.asarray(tau_max, dtype=np.float64)
    dl = np.asarray(vehicle.linear_damping)
    dq = np.asarray(vehicle.quadratic_damping)
    out = np.full(6, np.inf)
    for j in range(6):
        if dq[j] > 0.0:
            out[j] = (-dl[j] + math.sqrt(dl[j] ** 2 + 4.0 * dq[j] * tau[j])) / (2.0 * dq[j])
        elif dl[j] > 0.0:
            out[j] = tau[j] / dl[j]
    return out


# ---------------------------------------------------------------- the cascade


def _check_dofs(dofs: Sequence[int]) -> tuple[int, ...]:
    out = tuple(int(j) for j in dofs)
    if not out or len(set(out)) != len(out) or any(not 0 <= j <= 5 for j in out):
        raise ControllerError(f"dofs must be distinct indices in 0..5, got {list(dofs)}")
    return tuple(sorted(out))


def _check_state(state: VehicleState) -> tuple[FloatArray, FloatArray]:
    eta = np.asarray(state.eta, dtype=np.float64)
    nu = np.asarray(state.nu, dtype=np.float64)
    if eta.shape != (6,) or nu.shape != (6,):
        raise ControllerError(f"state.eta and state.nu must have shape (6,), got {eta.shape}, {nu.shape}")
    # NaN and inf propagate into the sum; Python's sum of 12 floats costs 0.5 us, numpy's 2 x 2 us
    if not math.isfinite(sum(eta.tolist()) + sum(nu.tolist())):
        raise ControllerError("state holds NaN or inf")
    return eta, nu


def _window_rows(window: ReferenceWindow, rows: int) -> tuple[FloatArray, FloatArray | None]:
    eta = np.asarray(window.eta, dtype=np.float64)
    if eta.ndim != 2 or eta.shape[1] != 6 or eta.shape[0] < 1:
        raise ControllerError(f"window.eta must have shape (N, 6), got {eta.shape}")
    if not math.isfinite(float(eta.sum())):
        raise ControllerError("window.eta holds NaN or inf")
    if eta.shape[0] < rows:
        eta = np.vstack([eta, np.repeat(eta[-1:], rows - eta.shape[0], axis=0)])
    dot = None if window.eta_dot is None else np.asarray(window.eta_dot, dtype=np.float64)
    return eta[:rows], dot


def _status_code(sol: MpcSolution) -> float:
    if sol.status == "solved":
        return QP_SOLVED
    if sol.status.startswith("terminal_relaxed:solved"):
        return QP_TERMINAL_RELAXED
    if "solved" in sol.status or "maximum iterations" in sol.status:
        return QP_INACCURATE
    return QP_FAILED


class CascadeMPC:
    """The paper's two cascaded incremental MPCs; FF-AMPC or the MPC baseline by its flags."""

    def __init__(
        self,
        vehicle: VehicleDescription,
        dofs: Sequence[int],
        config: ControllerConfig,
        *,
        feedforward: bool,
        adaptive: bool,
        model_error_pct: float | None = None,
    ) -> None:
        self.dofs: Sequence[int] = _check_dofs(dofs)
        self.feedforward = feedforward
        self.adaptive = adaptive
        self.config = config
        self.dt_s = config.control.dt_s
        self.horizon = config.outer.np
        self.model_error_pct = config.control.model_error_pct if model_error_pct is None else model_error_pct
        idx = np.array(self.dofs)
        self._idx = idx
        self._angle = np.isin(idx, ANGLE_DOFS)
        d = len(idx)
        oc, ic = config.outer, config.inner
        box6 = attainable_box(vehicle, self.dofs) * ic.tau_fraction
        self.tau_max = box6[idx]
        m_diag = np.diag(mass_matrix(vehicle))[idx]
        v_lim = velocity_limits(vehicle, box6)[idx]
        self.v_max = np.minimum(oc.velocity_fraction * v_lim, np.asarray(oc.velocity_cap)[idx])
        self.dv_max_outer = oc.accel_fraction * self.tau_max / m_diag * self.dt_s
        self.error_scale = np.asarray(oc.error_scale)[idx]
        # scaled coordinates: pose / error_scale, velocity / v_max, wrench / tau_max
        self._sy = self.error_scale
        self._sv = self.v_max
        self._st = self.tau_max
        phi2, gamma2 = inner_model(vehicle, self.dt_s, self.dofs, self.model_error_pct)
        self.phi2_0, self.gamma2_0 = phi2, gamma2
        phi_s, gamma_s = self._to_scaled(phi2, gamma2)
        self._phi_s0, self._gamma_s0 = phi_s, gamma_s
        # Thrust lag in the inner model ([inner] thrust_lag): the ESC's first-order lag
        # (vehicle.esc.time_constant_s, the plant's too) as a state f of the inner MPC's model,
        #   u+ = Phi2 u + Gamma2 (c f + (1 - c) tau),   f+ = a f + (1 - a) tau,
        # a = e^(-dT/T), c = (T/dT)(1 - a): over a period with held target tau the thrust goes
        # f -> tau + (f - tau) a and its mean is c f + (1 - c) tau, the wrench the adaptive law's
        # regressor uses, so [Phi2 Gamma2] keep their meaning. f is estimated from the wrench the
        # allocation delivered (observe_applied) through the same lag; only u is an output.
        # With T = dT only 37 % of a command acts within its own period: without the state the
        # 4-move terminal-equality loop on the undamped sway of the spiral cycled bound to bound
        # (docs/controller.md, "Limit cycle").
        self.thrust_lag_source = ic.thrust_lag
        self.thrust_lag = ic.thrust_lag != "off"
        t_esc = vehicle.esc.time_constant_s
        self._mpc_lag_decay = math.exp(-self.dt_s / t_esc) if self.thrust_lag else 0.0
        self._mpc_lag_mean = (t_esc / self.dt_s) * (1.0 - self._mpc_lag_decay) if self.thrust_lag else 0.0
        nx_in = 2 * d if self.thrust_lag else d
        self._phi_in = np.zeros((nx_in, nx_in))
        self._gamma_in = np.zeros((nx_in, d))
        if self.thrust_lag:
            self._phi_in[d:, d:] = self._mpc_lag_decay * np.eye(d)
            self._gamma_in[d:, :] = (1.0 - self._mpc_lag_decay) * np.eye(d)
        self._dx_in = np.zeros(nx_in)
        self._mpc_thrust_s = np.zeros(d)
        # the state increment of the last step and the command increment applied since (scaled):
        # the observer's one-step prediction of the velocity increment ([inner] increment_gain)
        self.increment_gain = np.asarray(ic.increment_gain, dtype=np.float64)[idx]
        self.velocity_gain = ic.velocity_gain
        self.position_gain = oc.position_gain
        self._observer = (
            bool(np.any(self.increment_gain < 1.0)) or ic.velocity_gain < 1.0 or oc.position_gain < 1.0
        )
        self._pos_rows = np.isin(idx, (0, 1, 2))
        self._y_hat_s = np.zeros(d)
        self._dx_out_prev_s = np.zeros(d)
        self._nu_hat_s = np.zeros(d)
        self._dx_hat_s = np.zeros(d)
        self._dx_in_prev = np.zeros(nx_in)
        self._dtau_cmd_s = np.zeros(d)
        phi_in, gamma_in = self._inner_mpc_model(phi_s, gamma_s)
        g1 = self._gamma1_scaled(np.eye(6)[np.ix_(idx, idx)] * self.dt_s)
        self.reference_feedforward = oc.reference_feedforward
        self._r0_s = np.zeros(d)
        # FF-AMPC's free response (docs/controller.md, "Free response and inner feedforward"); the MPC
        # baseline's Gamma1 is constant and its free response always the measured pose increment
        self.free_response = oc.free_response
        self.inner_feedforward = ic.reference_feedforward
        #: steps the inner feedforward was left out (its kernel found G singular or an increment too big)
        self.inner_feedforward_skipped = 0
        self._y_ff = np.zeros((ic.np, d))
        self.outer = IncrementalMPC(
            np.eye(d),
            g1,
            np_horizon=oc.np,
            nc_horizon=oc.nc,
            r1=oc.r1,
            r2=oc.r2,
            v_min=-1.0,
            v_max=1.0,
            dv_max=self.dv_max_outer / self._sv,
            terminal=oc.terminal,
            solver=config.solver,
        )
        self.inner = IncrementalMPC(
            phi_in,
            gamma_in,
            n_outputs=d,
            np_horizon=ic.np,
            nc_horizon=ic.nc,
            r1=ic.r1,
            r2=ic.r2,
            v_min=-1.0,
            v_max=1.0,
            dv_max=ic.delta_tau_fraction,
            terminal=ic.terminal,
            solver=config.solver,
        )
        self.outer.predict_outputs = False  # only the terminal gap is used: skip the rest
        self.inner.predict_outputs = False
        ac = config.adaptive
        # Regressor scaling of the adaptive law: velocity increments divided by the change one
        # full wrench increment gives (|Gamma_s,ii| x delta_tau_fraction), wrench increments by
        # delta_tau_fraction, so both halves of X are O(1) at full excitation (in plain scaled
        # units the velocity half is ~1e-2 and Phi would hardly adapt).
        self._rb = ic.delta_tau_fraction
        self._ra = np.abs(np.diag(gamma_s)) * self._rb
        # Structure: "diagonal" keeps Phi2_hat and Gamma2_hat diagonal (M and D_lin of this
        # vehicle are diagonal, so the cross terms are structurally zero; on the plant they
        # only pick up allocation residuals and actuator lag). A projection onto a subspace
        # holding the truth, so the Lyapunov decrease of eq. 12 is kept.
        fill = 0.0 if ac.structure == "diagonal" else np.inf
        lower = np.full((d, 2 * d), -fill)
        upper = np.full((d, 2 * d), fill)
        phi_r0, gamma_r0 = self._to_regression(phi_s, gamma_s)
        self._theta_r0 = np.hstack([phi_r0, gamma_r0])
        g0 = np.diag(gamma_r0)
        for i in range(d):
            lower[i, i], upper[i, i] = ac.phi_min, 1.0
            lo_g, hi_g = sorted((ac.gamma_min_ratio * g0[i], ac.gamma_max_ratio * g0[i]))
            lower[i, d + i], upper[i, d + i] = lo_g, hi_g
        self._theta_bounds = (lower, upper)
        # elementwise conversions of [Phi Gamma]: regression -> scaled -> physical units
        ra, sv, st = self._ra, self._sv, self._st
        self._conv_rs = np.hstack([ra[:, None] / ra[None, :], np.repeat(ra[:, None] / self._rb, d, axis=1)])
        self._conv_sp = np.hstack([sv[:, None] / sv[None, :], sv[:, None] / st[None, :]])
        self._conv_rp = self._conv_rs * self._conv_sp
        self._ix = np.ix_(idx, idx)
        self._g1_conv = self.dt_s * sv[None, :] / self._sy[:, None]
        self._eye_d = np.eye(d)
        self._gamma1_buf = np.zeros((d, d))
        self._idx = np.ascontiguousarray(idx, dtype=np.int64)
        self._has_angle = bool(np.any(self._angle))
        self.estimator = self._new_estimator()
        # ESC lag (vehicle description): over one control period of a held target ``a`` the
        # thrust goes f -> a + (f - a) e^(-dT/T_m), its mean is a + (f - a) c_mean. The adaptive
        # law's regressor uses that mean (what the vehicle is pushed with during the period),
        # so Gamma_hat identifies the rigid body's input matrix, not the lag-attenuated one.
        t_m = vehicle.esc.time_constant_s
        self._lag_decay = math.exp(-self.dt_s / t_m) if ac.lag_compensation else 0.0
        self._lag_mean = (t_m / self.dt_s) * (1.0 - self._lag_decay) if ac.lag_compensation else 0.0
        self._started = False
        self._prev_eta = np.zeros(6)
        self._prev_nu = np.zeros(6)
        self._prev_nu_s = np.zeros(d)
        self._prev_dnu_s = np.zeros(d)
        self._tau_s = np.zeros(d)
        self._prev_dtau_s = np.zeros(d)
        self._applied_s = np.zeros(d)  # wrench delivered for the last command (scaled)
        self._thrust_s = np.zeros(d)  # lag state: the wrench the thrusters give at the period start
        self._prev_eff_s = np.zeros(d)  # mean delivered wrench over the previous period
        self._regressor_buf = np.zeros(2 * d)
        self._measured_buf = np.zeros(d)
        # whether the servo slew held a thruster back in the last / the one-before-last period
        # (observe_applied); the law skips the updates whose data span such a period
        self._slew_last = False
        self._slew_prev = False
        #: updates skipped because a period they span was slew-limited (for the run log)
        self.adapt_skipped_slew = 0

    # -------------------------------------------------------------- helpers

    def _reference_velocity(
        self, eta: FloatArray, ref_eta: FloatArray, ref_s: FloatArray
    ) -> tuple[FloatArray, FloatArray] | None:
        """The reference's own velocity over the horizon (Np, d), scaled, and the ``Gamma1`` it used.

        ``v_ref,j = Gamma1^-1 (r_{j+1} - r_j)``, ``Gamma1`` the one the outer QP is condensed with
        (``J(eta) dT`` in FF-AMPC, ``I dT`` in the MPC baseline); ``r_0`` (the reference now, angles
        wrapped next to the measured pose as the window is) is kept in ``self._r0_s``. None for a
        set-point, a singular ``Gamma1`` or a reference faster than the velocity bound (then the
        plain form runs this step).
        """
        g1 = self.outer.gamma
        v_ref = np.empty_like(ref_s)
        status = _reference_velocity_kernel(
            eta, ref_eta, self._idx, self._angle, self._sy, ref_s, g1, self._r0_s, v_ref
        )  # fmt: skip
        # 1: a set-point, nothing to feed forward (the plain form, bit for bit); 2: singular Gamma1;
        # 3: faster than the velocity bound, not a reference this loop can follow
        return (v_ref, g1) if status == 0 else None

    def _new_estimator(self) -> AdaptiveEstimator:
        ac = self.config.adaptive
        return AdaptiveEstimator(
            self._theta_r0,
            lam=ac.lam,
            alpha=ac.alpha,
            dead_zone=ac.dead_zone,
            min_excitation=ac.min_excitation,
            lower=self._theta_bounds[0],
            upper=self._theta_bounds[1],
        )

    def _lag_source(self) -> FloatArray:
        """What drives the inner MPC's lag state: the last command or the wrench delivered for it."""
        return self._applied_s if self.thrust_lag_source == "delivered" else self._tau_s

    def _inner_mpc_model(self, phi_s: FloatArray, gamma_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The inner MPC's ``(Phi, Gamma)`` from the scaled ``Phi2, Gamma2``: with the lag state if on.

        Filled into the controller's buffers (``IncrementalMPC.set_model`` keeps copies).
        """
        d = len(self._idx)
        c = self._mpc_lag_mean
        self._phi_in[:d, :d] = phi_s
        self._gamma_in[:d, :] = gamma_s * (1.0 - c)
        if self.thrust_lag:
            self._phi_in[:d, d:] = gamma_s * c
        return self._phi_in, self._gamma_in

    def _to_scaled(self, phi: FloatArray, gamma: FloatArray) -> tuple[FloatArray, FloatArray]:
        sv, st = self._sv, self._st
        return phi * sv[None, :] / sv[:, None], gamma * st[None, :] / sv[:, None]

    def _from_scaled(self, phi_s: FloatArray, gamma_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        sv, st = self._sv, self._st
        return phi_s * sv[:, None] / sv[None, :], gamma_s * sv[:, None] / st[None, :]

    def _to_regression(self, phi_s: FloatArray, gamma_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        ra, rb = self._ra, self._rb
        return phi_s * ra[None, :] / ra[:, None], gamma_s * rb / ra[:, None]

    def _from_regression(self, theta_r: FloatArray) -> tuple[FloatArray, FloatArray]:
        d, ra, rb = len(self._idx), self._ra, self._rb
        return theta_r[:, :d] * ra[:, None] / ra[None, :], theta_r[:, d:] * ra[:, None] / rb

    def _gamma1_scaled(self, gamma1: FloatArray) -> FloatArray:
        return gamma1 * self._sv[None, :] / self._sy[:, None]

    @property
    def theta_hat(self) -> FloatArray:
        """The inner model estimate ``[Phi2_hat Gamma2_hat]`` in physical units, (d, 2d)."""
        return self.estimator.theta_hat * self._conv_rp

    def normalised_theta(self, phi: ArrayLike, gamma: ArrayLike) -> FloatArray:
        """A physical ``[Phi2 Gamma2]`` in the adaptive law's own coordinates, (d, 2d)."""
        phi_s, gamma_s = self._to_scaled(
            np.asarray(phi, dtype=np.float64), np.asarray(gamma, dtype=np.float64)
        )
        return np.hstack(self._to_regression(phi_s, gamma_s))

    def theta_tilde_norm(self, phi_true: ArrayLike, gamma_true: ArrayLike) -> float:
        """``||Theta - Theta_hat||_F`` in the law's coordinates: the norm eq. 12 never increases.

        The plain Frobenius norm of the physical ``[Phi2 Gamma2]`` mixes units (its entries
        span 1e-3 to 1) and is not monotone; this one is dimensionless and is what the
        Lyapunov argument of docs/controller.md bounds.
        """
        return float(np.linalg.norm(self.normalised_theta(phi_true, gamma_true) - self.estimator.theta_hat))

    def observe_applied(self, wrench: ArrayLike, slew_limited: bool = False) -> None:
        """Tell the controller the wrench the allocation delivered for its last command.

        ``wrench`` is (6,) ``[X Y Z K M N]`` (``Allocation.wrench``) or one value per DOF;
        ``slew_limited`` is ``Allocation.slew_limited`` (a servo could not reach its tilt this
        period): the adaptive law then skips the updates whose data span this period.
        Call it after every ``step`` (hil/runner.py and groundstation/loop.py do); without it
        the adaptive law takes the command as delivered.
        """
        w = np.asarray(wrench, dtype=np.float64).ravel()
        if w.shape == (6,):
            w = w[self._idx]
        elif w.shape != (len(self._idx),):
            raise ValueError(f"wrench must have 6 or {len(self._idx)} entries, got {w.shape}")
        if np.all(np.isfinite(w)):
            self._applied_s = w / self._st
        self._slew_last = bool(slew_limited)

    def reset(self, state: VehicleState) -> None:
        """Forget history and the adapted model; start from ``state``."""
        eta, nu = _check_state(state)
        d = len(self._idx)
        self._prev_eta = eta.copy()
        self._prev_nu = nu.copy()
        self._prev_nu_s = nu[self._idx] / self._sv
        self._prev_dnu_s = np.zeros(d)
        self._tau_s = np.zeros(d)
        self._prev_dtau_s = np.zeros(d)
        self._applied_s = np.zeros(d)
        self._thrust_s = np.zeros(d)
        self._prev_eff_s = np.zeros(d)
        self._slew_last = False
        self._slew_prev = False
        self._mpc_thrust_s = np.zeros(d)
        self._dx_in = np.zeros(self.inner.nx)
        self._dx_in_prev = np.zeros(self.inner.nx)
        self._dtau_cmd_s = np.zeros(d)
        self._nu_hat_s = nu[self._idx] / self._sv
        self._y_hat_s = eta[self._idx] / self._sy
        self._dx_out_prev_s = np.zeros(d)
        self._dx_hat_s = np.zeros(d)
        self.estimator = self._new_estimator()
        self.inner.set_model(*self._inner_mpc_model(self._phi_s0, self._gamma_s0))
        self._started = True

    def _observe_velocity(
        self,
        eta: FloatArray,
        nu: FloatArray,
        ref_eta: FloatArray,
        nu_s: FloatArray,
        y_s: FloatArray,
        ref_s: FloatArray,
        dx_s: FloatArray,
    ) -> None:
        """Observer on the inner augmented model ``[dnu; nu]`` (Wang 2009, sec. 2.6): in place.

        Predicts the velocity increment and the velocity from the last step's estimate and the
        command increment applied since, corrects both by ``(increment_gain, velocity_gain)`` x
        the innovation (measured minus predicted velocity). ``nu_s`` (the inner output and the
        outer held velocity) and ``dx_s`` (the outer pose increment) become the estimate's;
        the adaptive law keeps the measured increments (docs/controller.md, "Estimate noise").
        """
        d = len(self._idx)
        pred_dx = self._phi_in[:d] @ self._dx_in_prev + self._gamma_in[:d] @ self._dtau_cmd_s
        nu_pred = self._nu_hat_s + pred_dx
        innov = nu_s - nu_pred
        self._dx_hat_s = pred_dx + self.increment_gain * innov
        self._nu_hat_s = nu_pred + self.velocity_gain * innov
        if self.velocity_gain < 1.0:
            nu_hat = nu.copy()
            nu_hat[self._idx] = self._nu_hat_s * self._sv
            scratch = np.empty(d)
            _prepare_kernel(
                eta, nu_hat, ref_eta, self._prev_eta, self._prev_nu_s, self._idx, self._angle, self._sy,
                self._sv, self.dt_s, self.feedforward, False, self._g1_conv, y_s, ref_s, dx_s, nu_s,
                scratch, self._gamma1_buf,
            )  # fmt: skip
        if self.position_gain < 1.0:
            rows = self._pos_rows
            y_pred = self._y_hat_s + self._dx_out_prev_s
            y_hat = y_pred + self.position_gain * (y_s - y_pred)
            self._y_hat_s = np.where(rows, y_hat, y_s)
            y_s[rows] = y_hat[rows]
        self._dx_out_prev_s = dx_s.copy()

    # -------------------------------------------------------------- the step

    def step(self, state: VehicleState, window: ReferenceWindow) -> ControlOutput:
        """One control period: outer solve, adaptation, inner solve; the wrench to apply."""
        eta, nu = _check_state(state)
        if not self._started:
            self.reset(state)
            first = True
        else:
            first = False
        idx, d = self._idx, len(self._idx)
        ref_eta, _ = _window_rows(window, self.outer.np_horizon + 1)
        y_s, dx_s, nu_s, dnu_s = np.empty(d), np.empty(d), np.empty(d), np.empty(d)
        ref_s = np.empty((self.outer.np_horizon, d))
        gamma1_s = self._gamma1_buf
        _prepare_kernel(
            eta, nu, ref_eta, self._prev_eta, self._prev_nu_s, idx, self._angle, self._sy, self._sv,
            self.dt_s, self.feedforward, first, self._g1_conv, y_s, ref_s, dx_s, nu_s, dnu_s, gamma1_s,
        )  # fmt: skip
        nu_meas_s = nu_s.copy()  # the adaptive law's increments stay the measured ones
        if self.feedforward and not first and self.free_response == "increment":
            _increment_kernel(eta, self._prev_eta, idx, self._sy, dx_s)
        elif self.feedforward and not first and self.free_response == "trapezoid":
            _trapezoid_kernel(eta, nu, self._prev_nu, idx, self._sy, self.dt_s, dx_s)
        if self._observer and not first:
            self._observe_velocity(eta, nu, ref_eta, nu_s, y_s, ref_s, dx_s)
        elif self._observer:
            self._dx_out_prev_s = dx_s.copy()

        # ---- outer loop: pose -> body velocity
        if self.feedforward:
            self.outer.set_model(self._eye_d, gamma1_s)  # Gamma1 = J(eta) dT from the measured pose
        feedforward = self._reference_velocity(eta, ref_eta, ref_s) if self.reference_feedforward else None
        if feedforward is None:
            sol_o = self.outer.solve(dx_s, y_s, nu_s, ref_s)
            u_ref_seq_s = sol_o.v  # (Np, d) scaled body velocity
        else:
            # deviation coordinates (docs/controller.md, "Reference feedforward"): with
            # v_{k+j} = w_{k+j} + v_ref,j and Gamma1 v_ref,j = r_{j+1} - r_j the prediction is
            # y_{k+j} - r_j = (y_k - r_0) + sum_{l<j} Gamma1 w_{k+l}: the same QP on w, reference r_0
            v_ref_s, g1 = feedforward
            v0 = v_ref_s[0]
            sol_o = self.outer.solve(
                dx_s - g1 @ v0, y_s, nu_s - v0, np.broadcast_to(self._r0_s, ref_s.shape), v_offset=v0
            )
            u_ref_seq_s = sol_o.v + v_ref_s

        # ---- adaptation of the inner model (eqs. 12-13), incremental regressor
        adapt_gain = 0.0
        adapt_xx = 0.0
        x_tilde_norm = 0.0
        regressor, measured = self._regressor_buf, self._measured_buf
        if not first:  # the delivered wrench's increment through the ESC lag (see __init__)
            _regressor_kernel(
                self._applied_s, self._thrust_s, self._prev_eff_s, self._prev_dnu_s, dnu_s, self._ra,
                self._rb, self._lag_mean, self._lag_decay, self._prev_dtau_s, regressor, measured,
                self._mpc_lag_decay, self._mpc_thrust_s, self._dx_in, self._lag_source(),
            )  # fmt: skip
        if not first and self._observer:
            self._dx_in[:d] = self._dx_hat_s
        # An update whose data span a slew-limited period is skipped (as the dead zone skips):
        # there the servos swing at their limit and thrust reverses along moving axes, so the
        # allocator's wrench through the wrench-level ESC lag is not what pushed the vehicle
        # and (regressor, measured) is no sample of the inner model. Learning from those
        # periods (53 of 1200 on the helix) drove the 6-DOF helix into a ~1.3-2 Hz limit cycle
        # (docs/controller.md, "Limit cycle"). Skipping keeps ||Theta_tilde|| unchanged, so
        # eq. 12's decrease still holds.
        skip = self._slew_last or self._slew_prev
        if self.adaptive and not first and skip:
            self.adapt_skipped_slew += 1
        if self.adaptive and not first and not skip:
            st = self.estimator.update(regressor, measured)
            adapt_gain, adapt_xx = st.gain, st.normalised_norm_sq
            x_tilde_norm = math.sqrt(float(st.x_tilde @ st.x_tilde))
            if st.updated:
                th_s = self.estimator.theta_hat * self._conv_rs
                self.inner.set_model(*self._inner_mpc_model(th_s[:, :d], th_s[:, d:]))

        # ---- inner loop: body velocity -> wrench
        n_in = self.inner.np_horizon
        if u_ref_seq_s.shape[0] >= n_in:
            ref_in = u_ref_seq_s[:n_in]
        else:
            ref_in = np.vstack([u_ref_seq_s, np.repeat(u_ref_seq_s[-1:], n_in - u_ref_seq_s.shape[0], 0)])
        if self.inner_feedforward and feedforward is not None:
            # plan the wrench moves on top of those that keep the inner model on the reference's own
            # velocity increments (the outer loop's reference feedforward, one loop down)
            # (the model the inner QP is condensed with: set_model may have kept an older one)
            phi_q, gamma_q = self.inner.model
            g_ss = _inner_sustained_gain(phi_q, gamma_q, d, self.thrust_lag)
            if _inner_feedforward_kernel(feedforward[0], phi_q, gamma_q, g_ss, self._y_ff) == 0:
                ref_in = ref_in - self._y_ff
            else:
                self.inner_feedforward_skipped += 1
        sol_i = self.inner.solve(self._dx_in, nu_s, self._tau_s, ref_in)  # dx = [du; df] (lag) or du
        tau_s = np.minimum(np.maximum(self._tau_s + sol_i.delta_v[0], -1.0), 1.0)
        self._dtau_cmd_s = tau_s - self._tau_s
        self._dx_in_prev = self._dx_in.copy()

        self._prev_eta = eta.copy()
        self._prev_nu = nu.copy()
        self._prev_nu_s = nu_meas_s
        self._prev_dnu_s = dnu_s
        self._tau_s = tau_s
        self._applied_s = tau_s.copy()  # until observe_applied says otherwise
        self._slew_prev, self._slew_last = self._slew_last, False

        wrench = np.zeros(6)
        wrench[idx] = tau_s * self._st
        u_ref = np.zeros(6)
        u_ref[idx] = u_ref_seq_s[0] * self._sv
        internals: dict[str, float | FloatArray] = {
            "solve_time_us_outer": sol_o.solve_time_us,
            "solve_time_us_inner": sol_i.solve_time_us,
            "osqp_time_us_outer": sol_o.osqp_time_us,
            "osqp_time_us_inner": sol_i.osqp_time_us,
            "u_ref": u_ref,
            "theta_hat": self.estimator.theta_hat * self._conv_rp,
            "theta_hat_normalised": self.estimator.theta_hat.copy(),
            "qp_status": max(_status_code(sol_o), _status_code(sol_i)),
            "terminal_gap_outer": sol_o.terminal_gap,
            "terminal_gap_inner": sol_i.terminal_gap,
            "adapt_gain": adapt_gain,
            "adapt_regressor_norm_sq": adapt_xx,
            "adapt_x_tilde_norm": x_tilde_norm,
            # the update's data in the law's coordinates (X_k, x_{k+1}): lets a runner that knows
            # the plant split x_tilde into Theta-tilde X and the part no Theta explains
            "adapt_regressor": regressor.copy(),
            "adapt_measured": measured.copy(),
            "adapt_skipped_slew": float(skip and self.adaptive and not first),
            "tau_saturated": float(max(map(abs, tau_s.tolist())) >= 1.0 - 1e-9),
        }
        return ControlOutput(wrench=wrench, internals=internals)


# ---------------------------------------------------------------- PID


@dataclass(frozen=True)
class PidGains:
    """Per-DOF PID gains over all six DOF (SI: N/m, N/(m s), N s/m; N m/rad, ...)."""

    kp: tuple[float, ...]
    ki: tuple[float, ...]
    kd: tuple[float, ...]
    seed: int = 0
    itae: tuple[float, ...] = (math.nan,) * 6


def default_pid_gains_path() -> Path:
    """The shipped tuned gains (regenerate: see the file's header)."""
    return Path(str(resources.files("groundstation") / "data" / "pid_gains.toml"))


def load_pid_gains(path: str | Path | None = None) -> PidGains:
    """Read tuned gains from TOML (``[dof.x]`` tables with kp, ki, kd, itae; top-level seed)."""
    p = Path(path) if path else default_pid_gains_path()
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise ControllerConfigError("<pid gains>", str(err), str(p)) from err
    names = ("x", "y", "z", "roll", "pitch", "yaw")
    kp, ki, kd, itae = [], [], [], []
    table = data.get("dof", {})
    for name in names:
        row = table.get(name)
        if not isinstance(row, dict):
            raise ControllerConfigError(f"dof.{name}", "missing table", str(p))
        vals = []
        for key in ("kp", "ki", "kd"):
            v = row.get(key)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                raise ControllerConfigError(f"dof.{name}.{key}", f"expected a number >= 0, got {v!r}", str(p))
            vals.append(float(v))
        kp.append(vals[0])
        ki.append(vals[1])
        kd.append(vals[2])
        itae.append(float(row.get("itae", math.nan)))
    seed = data.get("seed", 0)
    return PidGains(tuple(kp), tuple(ki), tuple(kd), int(seed), tuple(itae))


class PidController:
    """Per-DOF PID on the pose error, wrench clamped to the attainable box, anti-windup."""

    def __init__(
        self,
        vehicle: VehicleDescription,
        dofs: Sequence[int],
        gains: PidGains,
        config: ControllerConfig,
    ) -> None:
        self.dofs: Sequence[int] = _check_dofs(dofs)
        self.dt_s = config.control.dt_s
        self.horizon = 1
        self._idx = np.array(self.dofs)
        self._angle = np.isin(self._idx, ANGLE_DOFS)
        self.tau_max = attainable_box(vehicle, self.dofs)[self._idx]
        self.kp = np.asarray(gains.kp)[self._idx]
        self.ki = np.asarray(gains.ki)[self._idx]
        self.kd = np.asarray(gains.kd)[self._idx]
        self.integral_limit = config.pid.integral_limit * self.tau_max
        self._integral = np.zeros(len(self._idx))

    def observe_applied(self, wrench: ArrayLike, slew_limited: bool = False) -> None:
        """PID learns nothing from the delivered wrench (the Controller contract's hook)."""

    def reset(self, state: VehicleState) -> None:
        """Clear the integrators."""
        _check_state(state)
        self._integral = np.zeros(len(self._idx))

    def step(self, state: VehicleState, window: ReferenceWindow) -> ControlOutput:
        """One period: ``tau = Kp e + Ki int(e) + Kd de/dt`` per DOF, clamped, conditional integration."""
        eta, nu = _check_state(state)
        ref, ref_dot = _window_rows(window, 2)
        idx = self._idx
        e = ref[0, idx] - eta[idx]
        e[self._angle] = _wrap(e[self._angle])
        if ref_dot is not None:
            r_dot = ref_dot[0, idx]
        else:
            r_dot = (ref[1, idx] - ref[0, idx]) / self.dt_s
            r_dot[self._angle] = _wrap(ref[1, idx][self._angle] - ref[0, idx][self._angle]) / self.dt_s
        eta_dot = (kinematic_matrix(eta) @ nu)[idx]
        e_dot = r_dot - eta_dot
        raw = self.kp * e + self.ki * self._integral + self.kd * e_dot
        tau = np.clip(raw, -self.tau_max, self.tau_max)
        # conditional integration: freeze where saturated and the error pushes further out
        winding = (np.abs(raw) > self.tau_max) & (np.sign(e) == np.sign(raw))
        self._integral = np.where(winding, self._integral, self._integral + e * self.dt_s)
        with np.errstate(divide="ignore", invalid="ignore"):
            lim = np.where(self.ki > 0, self.integral_limit / self.ki, np.inf)
        self._integral = np.clip(self._integral, -lim, lim)
        wrench = np.zeros(6)
        wrench[idx] = tau
        return ControlOutput(
            wrench=wrench,
            internals={
                "solve_time_us_outer": 0.0,
                "solve_time_us_inner": 0.0,
                "qp_status": QP_SOLVED,
                "tau_saturated": float(np.any(np.abs(raw) > self.tau_max)),
            },
        )


# ---------------------------------------------------------------- PID auto-tuning


def _tuning_case(dof: int) -> tuple[int, ...]:
    """The DOF set of the paper task a DOF is tuned for: x -> 1-DOF, z..yaw -> 4-DOF, y -> 6-DOF."""
    if dof == 0:
        return CASES["1dof"]
    if dof == 1:
        return CASES["6dof"]
    return CASES["4dof"]


def _pid_itae_batch(
    kp: FloatArray,
    ki: FloatArray,
    kd: FloatArray,
    *,
    mass: float,
    d_lin: float,
    d_quad: float,
    tau_max: float,
    ref: Callable[[float], tuple[float, float]],
    x0: float,
    dt_s: float,
    substeps: int,
    duration_s: float,
    integral_limit: float,
) -> FloatArray:
    """ITAE of K candidate gain sets at once on ``m x'' = tau - d_lin x' - d_quad |x'| x'``.

    The PID runs at ``dt_s`` exactly as :class:`PidController` (same clamp and conditional
    integration); the plant is integrated by semi-implicit Euler with ``substeps`` steps.
    """
    k = kp.shape[0]
    x = np.full(k, x0)
    v = np.zeros(k)
    integ = np.zeros(k)
    itae = np.zeros(k)
    h = dt_s / substeps
    lim = np.where(ki > 0, integral_limit * tau_max / np.maximum(ki, 1e-300), np.inf)
    n = round(duration_s / dt_s)
    for step in range(n):
        t = step * dt_s
        r, r_dot = ref(t)
        e = r - x
        raw = kp * e + ki * integ + kd * (r_dot - v)
        tau = np.clip(raw, -tau_max, tau_max)
        winding = (np.abs(raw) > tau_max) & (np.sign(e) == np.sign(raw))
        integ = np.clip(np.where(winding, integ, integ + e * dt_s), -lim, lim)
        itae += t * np.abs(e) * dt_s
        for _ in range(substeps):
            v = v + h * (tau - d_lin * v - d_quad * np.abs(v) * v) / mass
            x = x + h * v
    itae[~np.isfinite(itae)] = np.inf
    return itae


def tune_pid(
    vehicle: VehicleDescription,
    config: ControllerConfig,
    seed: int | None = None,
    dofs: Sequence[int] = range(6),
) -> PidGains:
    """Seeded automatic PID tuning per DOF, minimising ITAE on the disturbance-free task.

    Search space per DOF (dimensionless across DOF): closed-loop natural frequency
    ``omega``, damping ratio ``zeta`` and integral time ``Ti``, mapped to
    ``Kp = m omega^2``, ``Kd = max(0, 2 zeta omega m - d_lin)``, ``Ki = Kp / Ti`` with ``m``
    the DOF's ``M_ii``. Round 0 samples the ranges log-uniformly; each later round samples
    around the best so far with a log-normal spread that halves each round. Batched
    random search instead of Nelder-Mead because a whole round is one vectorised
    simulation. Task: x tracks the sine ``A sin(2 pi t / T)``; every other DOF recovers
    from the step ``pid_tuning.step`` (the paper's eta0). Same seed, same gains.
    """
    tc = config.pid_tuning
    seed = tc.seed if seed is None else seed
    rng = np.random.default_rng(seed)
    m_all = np.diag(mass_matrix(vehicle))
    kp_out, ki_out, kd_out, itae_out = [0.0] * 6, [0.0] * 6, [0.0] * 6, [math.nan] * 6
    lo = np.log(np.array([tc.omega_rad_s[0], tc.zeta[0], tc.ti_s[0]]))
    hi = np.log(np.array([tc.omega_rad_s[1], tc.zeta[1], tc.ti_s[1]]))
    dt = config.control.dt_s
    for dof in range(6):
        sub = rng.spawn(1)[0]  # one stream per DOF: tuning a subset gives the same gains
        if dof not in set(dofs):
            continue
        mass = float(m_all[dof])
        d_lin = float(vehicle.linear_damping[dof])
        d_quad = float(vehicle.quadratic_damping[dof])
        tau_max = float(attainable_box(vehicle, _tuning_case(dof))[dof])
        # x: the sine task from rest at 0; every other DOF: back to 0 from the step
        amp = tc.sine_amplitude_m if dof == 0 else 0.0
        w = 2.0 * math.pi / tc.sine_period_s
        x0 = 0.0 if dof == 0 else tc.step[dof]

        def ref(t: float, amp: float = amp, w: float = w) -> tuple[float, float]:
            return amp * math.sin(w * t), amp * w * math.cos(w * t)

        def gains(z: FloatArray, mass: float = mass, d_lin: float = d_lin) -> tuple[FloatArray, ...]:
            omega, zeta, ti = np.exp(z).T
            kp = mass * omega**2
            kd = np.maximum(0.0, 2.0 * zeta * omega * mass - d_lin)
            return kp, kp / ti, kd

        best_z = None
        best_cost = math.inf
        spread = 0.5 * (hi - lo)
        for rnd in range(tc.rounds):
            if rnd == 0:
                z = lo + (hi - lo) * sub.random((tc.samples, 3))
            else:
                z = np.clip(best_z + spread * sub.standard_normal((tc.samples, 3)), lo, hi)
                spread = spread * 0.5
            kp, ki, kd = gains(z)
            cost = _pid_itae_batch(
                kp,
                ki,
                kd,
                mass=mass,
                d_lin=d_lin,
                d_quad=d_quad,
                tau_max=tau_max,
                ref=ref,
                x0=x0,
                dt_s=dt,
                substeps=tc.substeps,
                duration_s=tc.duration_s,
                integral_limit=config.pid.integral_limit,
            )
            i = int(np.argmin(cost))
            if cost[i] < best_cost:
                best_cost, best_z = float(cost[i]), z[i].copy()
        assert best_z is not None
        kp, ki, kd = gains(best_z[None, :])
        kp_out[dof], ki_out[dof], kd_out[dof] = float(kp[0]), float(ki[0]), float(kd[0])
        itae_out[dof] = best_cost
        _log.info("PID %d: kp=%.4g ki=%.4g kd=%.4g ITAE=%.4g", dof, kp[0], ki[0], kd[0], best_cost)
    return PidGains(tuple(kp_out), tuple(ki_out), tuple(kd_out), int(seed), tuple(itae_out))


def write_pid_gains(gains: PidGains, path: str | Path, config_source: str) -> None:
    """Write tuned gains as TOML with the command that regenerates them."""
    names = ("x", "y", "z", "roll", "pitch", "yaw")
    lines = [
        "# PID gains from groundstation.controllers.tune_pid (seeded batched random search,",
        "# ITAE on the disturbance-free task against the 1-DOF linear + quadratic damping model).",
        "# Regenerate with:",
        "#   python -m groundstation.controllers "
        f"--seed {gains.seed} --out groundstation/data/pid_gains.toml",
        f"# Tuning configuration: {Path(config_source).name} [pid_tuning]",
        f"seed = {gains.seed}",
        "",
    ]
    for j, name in enumerate(names):
        lines += [
            f"[dof.{name}]",
            f"kp = {gains.kp[j]!r}",
            f"ki = {gains.ki[j]!r}",
            f"kd = {gains.kd[j]!r}",
            f"itae = {gains.itae[j]!r}",
            "",
        ]
    Path(path).write_text("\n".join(lines), encoding="utf-8")


# ---------------------------------------------------------------- factory


def make_controller(
    name: str,
    vehicle: VehicleDescription,
    dofs: Sequence[int] = CASES["4dof"],
    config: ControllerConfig | None = None,
    seed: int | None = None,
    *,
    model_error_pct: float | None = None,
    pid_gains: PidGains | None = None,
) -> Controller:
    """Build ``"ffampc"``, ``"mpc"`` or ``"pid"`` on ``dofs`` with the (default) config.

    ``model_error_pct`` overrides ``config.control.model_error_pct`` (the bias of the
    cascade's initial inner model). ``seed`` is accepted for a uniform factory signature
    and changes nothing: the MPCs are deterministic, and the PID uses the shipped gains,
    which were tuned with ``config.pid_tuning.seed`` (when the gains file records another
    seed, the tuning reruns here with the config's seed, a few seconds).
    """
    cfg = config if config is not None else load_controller_config()
    del seed
    if name == "ffampc":
        return CascadeMPC(
            vehicle, dofs, cfg, feedforward=True, adaptive=True, model_error_pct=model_error_pct
        )
    if name == "mpc":
        return CascadeMPC(
            vehicle, dofs, cfg, feedforward=False, adaptive=False, model_error_pct=model_error_pct
        )
    if name == "pid":
        gains = pid_gains
        if gains is None:
            gains = load_pid_gains(cfg.pid.gains_file or None)
            if gains.seed != cfg.pid_tuning.seed:
                _log.info(
                    "shipped PID gains were tuned with seed %d, config says %d: tuning now",
                    gains.seed,
                    cfg.pid_tuning.seed,
                )
                gains = tune_pid(vehicle, cfg, cfg.pid_tuning.seed)
        return PidController(vehicle, dofs, gains, cfg)
    raise ControllerError(f"unknown controller {name!r}: expected ffampc, mpc or pid")


def main(argv: Sequence[str] | None = None) -> int:
    """Regenerate the PID gains file: ``python -m groundstation.controllers --seed 0 --out F``."""
    from protocol.vehicle import load_vehicle

    parser = argparse.ArgumentParser(description="Tune the PID baseline and write its gains TOML")
    parser.add_argument("--seed", type=int, default=None, help="tuning seed (default: the config's)")
    parser.add_argument("--config", default=None, help="controller TOML (default: the shipped one)")
    parser.add_argument("--vehicle", default=None, help="vehicle TOML (default: the OAT-AUV)")
    parser.add_argument("--out", default=str(default_pid_gains_path()), help="gains TOML to write")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    cfg = load_controller_config(args.config)
    vehicle = load_vehicle(args.vehicle)
    gains = tune_pid(vehicle, cfg, args.seed)
    write_pid_gains(gains, args.out, cfg.source)
    _log.info("wrote %s", args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
