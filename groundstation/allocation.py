"""Thrust allocation: a body wrench in, per-thruster (force N, tilt rad) out.

Each OAT-AUV thruster reaches, with a signed force ``|f| <= f_max`` and a tilt
``|th| <= 90 deg``, exactly the disc of radius ``f_max`` of in-plane force vectors
``c_i = (a_i, b_i) = (f_i sin th_i, f_i cos th_i)``; the wrench is linear in them,
``tau = W c`` (``protocol.vehicle.wrench_matrix``). The allocation is therefore

    min ||c||^2  s.t.  W c = tau,  ||c_i|| <= f_max            (minimum effort)

and, when ``tau`` is not attainable, the ``c`` in the discs minimising the weighted
residual ``||Q (W c - tau)||`` (then the smallest effort among those), flagged
``saturated``.

Solver (why not a generic one): 8 unknowns, at most 6 equations, 4 discs. Fast
path: the exact dual ``max lambda't - sum_k Huber((B' lambda)_k)`` (each ``c_k`` the
projection of ``(B' lambda)_k`` on its disc) by regularised semismooth Newton,
warm-started from the previous call: 2-4 6x6 solves, residual ~1e-12, for every
request strictly inside the attainable set. Requests outside it (or exactly on its
boundary, where the dual optimum is at infinity) go to Clarabel as two small
second-order cone programs updated in place: least residual, then least effort at
that residual. A polygon approximation of the discs for OSQP would misreport
requests near the rim; a penalised dual converges like ``sqrt(eps)`` on the
boundary (tried). ``tests/test_allocation.py`` checks the results against scipy
SLSQP, cvxpy and random feasible candidates.

Force/angle back: ``c_i`` has one representation with ``|th| < 90 deg`` unless it is
horizontal (then ``+-90 deg``): the one nearest the previous angle is taken, and a
direction just beyond the +-90 deg limit on the side the servo already is (within
``flip_margin_rad``) is held at the limit rather than flipped through 180 deg. With
``dt_s`` the servo slew ``vehicle.servo.slew_rate_rad_s`` is respected: a thruster
that cannot reach its angle this step is held at the reachable angle (its force
free along that direction) and the allocation is solved again so the other
thrusters make up what they can; the rest is reported as the residual.

Reduced cases (paper eqs. 4, 5): ``dofs`` picks the requested wrench components;
the others are *held at zero* (a surge-only controller must not yaw the vehicle
as a side effect), or left free with ``hold_others=False``. ``groups`` ties
thrusters together (same in-plane vector up to a sign, optionally at a fixed
tilt): :func:`paper_four_dof_allocator` builds the paper's depth-orientation case
from it; the paper's 1-DOF case is the plain allocator with one DOF. See
``docs/attainable-regions.md`` for the consistent reading of the two equations.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from groundstation.errors import AllocationError
from protocol.vehicle import VehicleDescription, wrench_matrix

__all__ = [
    "Allocation",
    "ThrustAllocator",
    "ThrusterGroup",
    "allocate_once",
    "default_weights",
    "paper_four_dof_allocator",
    "paper_one_dof_allocator",
]

_log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: A request whose weighted residual exceeds this (N) is flagged ``saturated``.
_SATURATION_TOL = 1e-6
#: In-plane vectors shorter than this (N) count as zero: the servo keeps its angle.
_ZERO_FORCE_N = 1e-9
_MAX_NEWTON = 25
#: Dual multipliers beyond this mean the request is (nearly) unattainable: stop Newton.
_LAMBDA_MAX = 1e6


@dataclass(frozen=True)
class Allocation:
    """One allocation: per-thruster forces and tilts, and what they achieve."""

    force_n: FloatArray
    angle_rad: FloatArray
    wrench: FloatArray
    residual: FloatArray
    saturated: bool


@dataclass(frozen=True)
class ThrusterGroup:
    """Thrusters driven as one: ``c_i = sign_i * c_group``, optionally at a fixed tilt.

    ``members`` holds ``(thruster index, sign)`` pairs, the first being the leader;
    ``angle_rad`` (None = free) fixes the group's tilt, leaving only the signed force.
    """

    members: tuple[tuple[int, float], ...]
    angle_rad: float | None = None


def default_weights(vehicle: VehicleDescription) -> FloatArray:
    """Residual weights per DOF: 1 for forces, 1/arm for moments (the RMS thruster lever arm).

    A moment residual of ``arm`` N m then counts like a force residual of 1 N, so an
    unattainable request is approximated evenly in "equivalent thruster force".
    """
    arm_m = float(np.sqrt(np.mean(np.sum(vehicle.positions_m**2, axis=1))))
    arm_m = arm_m if arm_m > 0.0 else 1.0
    return np.array([1.0, 1.0, 1.0, 1.0 / arm_m, 1.0 / arm_m, 1.0 / arm_m])


# ------------------------------------------------------------------ solver


@dataclass(frozen=True)
class _Problem:
    """The scaled problem: ``min |y|^2`` s.t. ``B y = t``, ``|y_k| <= rho_k`` (else least squares).

    ``B = Q W[rows] S`` with ``S`` the group map scaled so that ``|y|^2`` is the effort.
    """

    b: FloatArray  # (m, 2 nb)
    rho: FloatArray  # (nb,)
    to_c: FloatArray  # (8, 2 nb): c = to_c @ y
    bt: FloatArray  # (2 nb, m) contiguous B'
    b3: FloatArray  # (m, nb, 2)
    gram: FloatArray  # (nb, m, m): B_k B_k' per block


def _build_problem(
    w: FloatArray, rows: Sequence[int], q: FloatArray, groups: Sequence[ThrusterGroup], force_max_n: float
) -> _Problem:
    n_thr = w.shape[1] // 2
    s = np.zeros((2 * n_thr, 2 * len(groups)))
    rho = np.empty(len(groups))
    for k, g in enumerate(groups):
        if g.angle_rad is None:
            e = np.eye(2)
        else:
            e = np.array([[math.sin(g.angle_rad), 0.0], [math.cos(g.angle_rad), 0.0]])
        n_k = len(g.members)
        for i, sign in g.members:
            s[2 * i : 2 * i + 2, 2 * k : 2 * k + 2] = sign * e / math.sqrt(n_k)
        # every member's vector has norm |z_k| = |y_k| / sqrt(n_k) <= f_max
        rho[k] = force_max_n * math.sqrt(n_k)
    b = (q[:, None] * w[list(rows)]) @ s
    b3 = b.reshape(b.shape[0], len(groups), 2)
    gram = np.einsum("mkj,nkj->kmn", b3, b3)
    return _Problem(b=b, rho=rho, to_c=s, bt=np.ascontiguousarray(b.T), b3=b3, gram=gram)


def _dual_value(lam: FloatArray, t: FloatArray, nv: FloatArray, rho: FloatArray, eps: float) -> float:
    huber = np.where(nv <= rho, 0.5 * nv**2, rho * nv - 0.5 * rho**2)
    return float(lam @ t - 0.5 * eps * (lam @ lam) - huber.sum())


def _primal(p: _Problem, lam: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """``y(lambda)``: each block of ``B' lambda`` projected on its disc; also v, |v|, the scale."""
    v = (p.bt @ lam).reshape(-1, 2)
    nv = np.sqrt(np.einsum("ij,ij->i", v, v))
    k = np.minimum(1.0, p.rho / np.maximum(nv, 1e-300))
    return (v * k[:, None]).ravel(), v, nv, k


def _newton(p: _Problem, t: FloatArray, lam: FloatArray, eps: float, tol: float) -> FloatArray:
    """Maximise the dual ``lambda't - eps|lambda|^2/2 - sum Huber`` by regularised semismooth Newton.

    The generalised Hessian ``sum_k B_k J_k B_k'`` (``J_k = I`` inside the disc,
    ``(rho/|v|)(I - u u')`` outside) is singular when several discs are saturated,
    hence the Levenberg-Marquardt term ``mu I`` with ``mu`` proportional to the
    gradient norm (superlinear convergence is kept). A full step is taken when it
    shrinks the gradient, else Armijo backtracking on the concave dual.
    """
    m = p.b.shape[0]
    b, rho = p.b, p.rho
    eye = np.eye(m)
    y, v, nv, k = _primal(p, lam)
    grad = t - eps * lam - b @ y
    gnorm = float(np.sqrt(grad @ grad))
    history: list[float] = []
    for it in range(_MAX_NEWTON):
        if gnorm <= tol or float(np.abs(lam).max(initial=0.0)) > _LAMBDA_MAX:
            break
        if it >= 3 and gnorm > 0.25 * history[-1]:
            break  # not converging fast: unattainable or on the boundary, the caller falls back
        history.append(gnorm)
        h = np.tensordot(k, p.gram, axes=1)
        sat = k < 1.0
        if sat.any():
            u = v[sat] / nv[sat, None]
            wv = np.einsum("mkj,kj->mk", p.b3[:, sat, :], u)
            h -= (wv * k[sat]) @ wv.T
        h += (eps + 1e-3 * min(1.0, gnorm)) * eye
        d = np.linalg.solve(h, grad)
        lam_new = lam + d
        y_new, v_new, nv_new, k_new = _primal(p, lam_new)
        grad_new = t - eps * lam_new - b @ y_new
        gnorm_new = float(np.sqrt(grad_new @ grad_new))
        if gnorm_new > 0.9 * gnorm:
            g0 = _dual_value(lam, t, nv, rho, eps)
            slope = float(grad @ d)
            step = 1.0
            for _ls in range(30):
                if _dual_value(lam_new, t, nv_new, rho, eps) >= g0 + 1e-4 * step * slope:
                    break
                step *= 0.5
                lam_new = lam + step * d
                y_new, v_new, nv_new, k_new = _primal(p, lam_new)
            else:
                break  # no ascent left within rounding
            grad_new = t - eps * lam_new - b @ y_new
            gnorm_new = float(np.sqrt(grad_new @ grad_new))
        lam, v, nv, k, grad, gnorm = lam_new, v_new, nv_new, k_new, grad_new, gnorm_new
    return lam


class _ConicFallback:
    """The allocation as second-order cone programs for Clarabel (interior point).

    Used when the Newton fast path does not reach an exact solution: the request is
    unattainable, or attainable only on the boundary of the attainable set, where
    the dual optimum lies at infinity. First ``min s`` with ``|B y - t| <= s`` and
    every ``|y_k| <= rho_k`` (a linear objective, so ``s`` comes out to the solver's
    tolerance, ~1e-10, not its square root); then, when ``s`` is not ~0, the
    minimum effort ``min |y|^2/2`` among the ``y`` with ``|B y - t| <= s (1 + 5e-10)``
    (kept only if its residual is within ``1e-9`` relative of ``s``).
    """

    def __init__(self, p: _Problem) -> None:
        import clarabel  # imported here: only the fallback needs it
        from scipy import sparse

        m, n = p.b.shape
        nb = p.rho.size
        self._n, self._m = n, m
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.tol_gap_abs = 1e-12
        settings.tol_gap_rel = 1e-12
        settings.tol_feas = 1e-12
        settings.presolve_enable = False
        cones = [clarabel.SecondOrderConeT(m + 1)] + [clarabel.SecondOrderConeT(3) for _ in range(nb)]
        rows = m + 1 + 3 * nb
        # x = [y, s]; slack = b - A x: (s, t - B y) then (rho_k, y_k)
        a = np.zeros((rows, n + 1))
        a[0, n] = -1.0
        a[1 : m + 1, :n] = p.b
        b = np.zeros(rows)
        for k in range(nb):
            a[m + 1 + 3 * k + 1, 2 * k] = -1.0
            a[m + 1 + 3 * k + 2, 2 * k + 1] = -1.0
            b[m + 1 + 3 * k] = p.rho[k]
        self._b = b
        self._a = a
        # keep every entry of the B block in the sparsity pattern so that held-angle
        # re-solves (other B, same shape) can update the data in place
        pattern = a.copy()
        pattern[1 : m + 1, :n] = 1.0
        ls_a = sparse.csc_matrix(pattern)
        self._ls_idx = (ls_a.indices.copy(), np.repeat(np.arange(n + 1), np.diff(ls_a.indptr)))
        ls_a.data = a[self._ls_idx]
        self._ls = clarabel.DefaultSolver(
            sparse.csc_matrix((n + 1, n + 1)), np.r_[np.zeros(n), 1.0], ls_a, b.copy(), cones, settings
        )
        # effort: x = y only, residual bound as data
        eff_a = sparse.csc_matrix(np.delete(pattern, n, axis=1))
        self._eff_idx = (eff_a.indices.copy(), np.repeat(np.arange(n), np.diff(eff_a.indptr)))
        eff_a.data = a[self._eff_idx]
        self._effort = clarabel.DefaultSolver(
            sparse.identity(n, format="csc"), np.zeros(n), eff_a, b.copy(), cones, settings
        )
        self._current = p.b.copy()

    def use(self, p: _Problem) -> _ConicFallback:
        """Switch to the matrix of ``p`` (same shape as the one built for); returns self."""
        if p.b.shape == self._current.shape and not np.array_equal(p.b, self._current):
            self._a[1 : self._m + 1, : self._n] = p.b
            self._ls.update(A=self._a[self._ls_idx])
            self._effort.update(A=self._a[self._eff_idx])
            self._current = p.b.copy()
        return self

    def least_squares(self, t: FloatArray) -> FloatArray:
        """A ``y`` in the discs minimising ``|B y - t|``."""
        b = self._b.copy()
        b[1 : self._m + 1] = t
        self._ls.update(b=b)
        return np.asarray(self._ls.solve().x, dtype=np.float64)[: self._n]

    def min_effort(self, t: FloatArray, bound: float) -> FloatArray:
        """The smallest ``y`` in the discs with ``|B y - t| <= bound``."""
        b = self._b.copy()
        b[0] = bound
        b[1 : self._m + 1] = t
        self._effort.update(b=b)
        return np.asarray(self._effort.solve().x, dtype=np.float64)


def _project_discs(p: _Problem, y: FloatArray) -> FloatArray:
    """Clip each block of ``y`` into its disc (removes the interior point's last 1e-9)."""
    yb = y.reshape(-1, 2).copy()
    n = np.sqrt((yb * yb).sum(axis=1))
    over = n > p.rho
    yb[over] *= (p.rho[over] / n[over])[:, None]
    return yb.ravel()


def _solve(
    p: _Problem, t: FloatArray, lam0: FloatArray | None, fallback: Callable[[], _ConicFallback]
) -> tuple[FloatArray, FloatArray | None, bool]:
    """Minimum-effort ``y`` with ``B y = t`` in the discs, else least squares; (y, lambda, exact).

    Fast path: the exact dual (``eps = 0``) by Newton, warm-started; it converges in
    a few steps for every request strictly inside the attainable set. Otherwise the
    conic fallback decides.
    """
    m = p.b.shape[0]
    scale = 1.0 + float(np.abs(t).max(initial=0.0))
    lam = np.zeros(m) if lam0 is None or lam0.shape != (m,) else lam0
    lam = _newton(p, t, lam, 0.0, 1e-11 * scale)
    y, *_ = _primal(p, lam)
    if float(np.abs(p.b @ y - t).max()) <= 1e-10 * scale:
        return y, lam, True
    _log.debug("allocation fast path did not converge (|t| = %.3g): cone-program fallback", scale - 1.0)
    fb = fallback().use(p)
    y = _project_discs(p, fb.least_squares(t))
    res = float(np.linalg.norm(p.b @ y - t))
    if res <= 1e-8 * scale:
        return y, None, False  # attainable, on the boundary
    y_eff = _project_discs(p, fb.min_effort(t, res * (1.0 + 5e-10)))
    if float(np.linalg.norm(p.b @ y_eff - t)) <= res * (1.0 + 1e-9):
        return y_eff, None, False
    return y, None, False


# ------------------------------------------------------------------ angles


def _fold(angle_rad: float) -> float:
    """The line direction of ``angle_rad`` folded into [-pi/2, pi/2]."""
    if angle_rad > math.pi / 2:
        return angle_rad - math.pi
    if angle_rad < -math.pi / 2:
        return angle_rad + math.pi
    return angle_rad


def _same_line(x_rad: float, y_rad: float, tol_rad: float = 1e-9) -> bool:
    """Whether two directions lie on one line through the origin (equal modulo pi)."""
    d = (x_rad - y_rad) % math.pi
    return min(d, math.pi - d) <= tol_rad


def _target_angle(a: float, b: float, prev: float, limit: float, margin: float) -> float:
    """The tilt for in-plane vector (a, b), continuous with ``prev`` (see module docstring)."""
    norm = math.hypot(a, b)
    if norm < _ZERO_FORCE_N:
        return prev
    phi = _fold(math.atan2(a, b))
    # the representation continuous with prev: phi or phi -+ pi, whichever is nearest
    cont = min((phi, phi - math.pi, phi + math.pi), key=lambda x: abs(x - prev))
    if abs(cont) <= limit + 1e-12:
        return max(-limit, min(limit, cont))
    if abs(cont) - limit <= margin and abs(prev) >= limit - margin:
        return math.copysign(limit, cont)  # hold at the limit: no 180 deg flip for a small crossing
    return max(-limit, min(limit, phi))


def _reach(g: ThrusterGroup, lo: FloatArray, hi: FloatArray) -> tuple[float, float]:
    """The tilt interval every member of ``g`` can reach this step (the leader's if they disagree)."""
    g_lo = max(float(lo[i]) for i, _ in g.members)
    g_hi = min(float(hi[i]) for i, _ in g.members)
    if g_lo > g_hi:
        lead = g.members[0][0]
        return float(lo[lead]), float(hi[lead])
    return g_lo, g_hi


# ------------------------------------------------------------------ allocator


class ThrustAllocator:
    """Stateful allocator for the control loop: remembers angles (continuity, slew) and the dual.

    ``dofs`` are the wrench components asked for (indices into [X, Y, Z, K, M, N]);
    the others are held at zero (``hold_others=True``) or left free. ``weights``
    (6,) weight the residual per DOF (default :func:`default_weights`).
    """

    def __init__(
        self,
        vehicle: VehicleDescription,
        dofs: Sequence[int] = range(6),
        weights: ArrayLike | None = None,
        *,
        hold_others: bool = True,
        groups: Sequence[ThrusterGroup] | None = None,
        flip_margin_rad: float = math.radians(2.0),
    ) -> None:
        self.vehicle = vehicle
        self.dofs = tuple(int(d) for d in dofs)
        if not self.dofs or len(set(self.dofs)) != len(self.dofs) or not all(0 <= d < 6 for d in self.dofs):
            raise AllocationError(f"dofs must be distinct indices in 0..5, got {self.dofs}")
        self.hold_others = hold_others
        self.rows = tuple(range(6)) if hold_others else tuple(sorted(self.dofs))
        q = default_weights(vehicle) if weights is None else np.asarray(weights, dtype=np.float64)
        if q.shape != (6,) or not np.all(np.isfinite(q)) or np.any(q <= 0.0):
            raise AllocationError(f"weights must be 6 positive finite numbers, got {q!r}")
        self.weights = q
        n_thr = len(vehicle.thrusters)
        if groups is None:
            groups = [ThrusterGroup(((i, 1.0),)) for i in range(n_thr)]
        seen = [i for g in groups for i, _ in g.members]
        if (
            len(seen) != len(set(seen))
            or not all(0 <= i < n_thr for i in seen)
            or any(not g.members for g in groups)
        ):
            raise AllocationError("each thruster may belong to at most one non-empty group")
        self.groups = tuple(groups)
        self.flip_margin_rad = float(flip_margin_rad)
        self._w = wrench_matrix(vehicle.positions_m, vehicle.tilt_planes)
        self._q_rows = q[list(self.rows)]
        self._base = _build_problem(self._w, self.rows, self._q_rows, self.groups, vehicle.force_max_n)
        self._angle = np.zeros(n_thr)
        self._lam: FloatArray | None = None
        self._conic: _ConicFallback | None = None

    def _fallback(self) -> _ConicFallback:
        if self._conic is None:
            self._conic = _ConicFallback(self._base)
        return self._conic

    @property
    def angle_rad(self) -> FloatArray:
        """The tilt angles the allocator believes the servos are at (its last output)."""
        return self._angle.copy()

    def reset(self, angle_rad: ArrayLike | None = None) -> None:
        """Forget the history; start from ``angle_rad`` (default all zero)."""
        n_thr = len(self.vehicle.thrusters)
        a = np.zeros(n_thr) if angle_rad is None else np.asarray(angle_rad, dtype=np.float64)
        if a.shape != (n_thr,) or not np.all(np.isfinite(a)):
            raise AllocationError(f"angle_rad must be {n_thr} finite numbers")
        lim = self.vehicle.angle_max_rad
        self._angle = np.clip(a, -lim, lim)
        self._lam = None

    def _requested(self, tau: ArrayLike) -> FloatArray:
        t = np.asarray(tau, dtype=np.float64).ravel()
        if t.size == 6:
            full = np.zeros(6)
            full[list(self.dofs)] = t[list(self.dofs)]
        elif t.size == len(self.dofs):
            full = np.zeros(6)
            full[list(self.dofs)] = t
        else:
            raise AllocationError(f"tau must have 6 or {len(self.dofs)} components, got {t.size}")
        if not np.all(np.isfinite(full)):
            raise AllocationError(f"tau must be finite, got {full}")
        return full

    def allocate(self, tau: ArrayLike, dt_s: float | None = None) -> Allocation:
        """Allocate ``tau`` ((6,) or one value per DOF in ``dofs``); ``dt_s`` enables the slew limit."""
        full = self._requested(tau)
        if dt_s is not None and not (math.isfinite(dt_s) and dt_s > 0.0):
            raise AllocationError(f"dt_s must be > 0, got {dt_s}")
        veh = self.vehicle
        lim = veh.angle_max_rad
        prev = self._angle
        if dt_s is None:
            lo = np.full(prev.shape, -lim)
            hi = np.full(prev.shape, lim)
        else:
            step = veh.servo.slew_rate_rad_s * dt_s
            lo = np.maximum(prev - step, -lim)
            hi = np.minimum(prev + step, lim)
        t = full[list(self.rows)] * self._q_rows
        groups = list(self.groups)
        problem = self._base
        y, lam, _ = _solve(problem, t, self._lam, self._fallback)
        self._lam = lam
        held: set[int] = set()
        for _pass in range(len(groups) + 1):
            c = (problem.to_c @ y).reshape(-1, 2)
            changed = False
            for k, g in enumerate(groups):
                if g.angle_rad is not None or k in held:
                    continue
                lead, lead_sign = g.members[0]
                a, b = lead_sign * c[lead]
                want = _target_angle(a, b, float(prev[lead]), lim, self.flip_margin_rad)
                g_lo, g_hi = _reach(g, lo, hi)
                reach = min(max(want, g_lo), g_hi)
                exact_ok = reach == want and _same_line(math.atan2(a, b), want)
                if not exact_ok and math.hypot(a, b) >= _ZERO_FORCE_N:
                    groups[k] = ThrusterGroup(g.members, reach)
                    held.add(k)
                    changed = True
            if not changed:
                break
            problem = _build_problem(self._w, self.rows, self._q_rows, groups, veh.force_max_n)
            y, _, _ = _solve(problem, t, lam, self._fallback)
        c = (problem.to_c @ y).reshape(-1, 2)
        force = np.zeros(len(veh.thrusters))
        angle = prev.copy()
        for g in groups:
            lead, lead_sign = g.members[0]
            if g.angle_rad is not None:
                theta = g.angle_rad
            else:
                a, b = lead_sign * c[lead]
                g_lo, g_hi = _reach(g, lo, hi)
                theta = _target_angle(a, b, float(prev[lead]), lim, self.flip_margin_rad)
                theta = min(max(theta, g_lo), g_hi)
            e = np.array([math.sin(theta), math.cos(theta)])
            f_lead = float(lead_sign * c[lead] @ e)
            for i, sign in g.members:
                angle[i] = theta
                force[i] = float(np.clip(sign * f_lead, -veh.force_max_n, veh.force_max_n))
        achieved = veh.wrench(force, angle)
        residual = full - achieved
        if not self.hold_others:
            free = [j for j in range(6) if j not in self.dofs]
            residual[free] = 0.0
        saturated = bool(np.linalg.norm(residual * self.weights) > _SATURATION_TOL)
        self._angle = angle
        return Allocation(
            force_n=force, angle_rad=angle.copy(), wrench=achieved, residual=residual, saturated=saturated
        )


# ------------------------------------------------------------------ helpers

_CACHE: dict[int, tuple[VehicleDescription, ThrustAllocator]] = {}


def allocate_once(
    vehicle: VehicleDescription,
    tau: ArrayLike,
    previous_angle_rad: ArrayLike | None = None,
    dt_s: float | None = None,
) -> Allocation:
    """Allocate one 6-DOF wrench without keeping state (continuity from ``previous_angle_rad``)."""
    hit = _CACHE.get(id(vehicle))
    if hit is None or hit[0] is not vehicle:
        hit = (vehicle, ThrustAllocator(vehicle))
        if len(_CACHE) > 8:
            _CACHE.clear()
        _CACHE[id(vehicle)] = hit
    alloc = hit[1]
    alloc.reset(previous_angle_rad)
    return alloc.allocate(tau, dt_s)


def paper_one_dof_allocator(vehicle: VehicleDescription, dof: int) -> ThrustAllocator:
    """The paper's 1-DOF case (eq. 4) for any single DOF: that component asked, the other five held at 0."""
    return ThrustAllocator(vehicle, dofs=(dof,))


def paper_four_dof_allocator(vehicle: VehicleDescription) -> ThrustAllocator:
    """The paper's depth-orientation case (eq. 5): Z, K, M, N with its thruster structure.

    Thrusters 1, 2 (left, right) vertical (``e = [0, 0, 1]``); thrusters 3, 4 (front,
    rear) at one common tilt with ``f3 = -f4``; X and Y are then zero by construction.
    """
    groups = [
        ThrusterGroup(((0, 1.0),), angle_rad=0.0),
        ThrusterGroup(((1, 1.0),), angle_rad=0.0),
        ThrusterGroup(((2, 1.0), (3, -1.0))),
    ]
    return ThrustAllocator(vehicle, dofs=(2, 3, 4, 5), groups=groups)
