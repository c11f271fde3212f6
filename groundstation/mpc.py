"""The incremental (velocity-form) MPC core of the cascade, solved by OSQP.

Wang (2009), "Model Predictive Control System Design and Implementation Using MATLAB",
ch. 1-2, as in the paper's eqs. 8-11: the plant ``x_{k+1} = Phi x_k + Gamma v_k`` with
``y = x`` is augmented to ``xa = [dx; y]``,

    A = [[Phi, 0], [Phi, I]],  B = [[Gamma], [Gamma]],  C = [0, I],

or, when only the first ``n_outputs`` states are outputs (``y = C_m x``, ``C_m = [I 0]``: the
inner loop's model with its thrust-lag state), ``A = [[Phi, 0], [C_m Phi, I]]``,
``B = [[Gamma], [C_m Gamma]]`` (Wang eq. 1.4);

the cost ``(Y - R)' R1 (Y - R) + dV' R2 dV`` over ``Np`` predictions and ``Nc`` moves
is condensed into a QP in ``dV``, with

- the terminal equality ``y_{k+Nc} = r_{k+Nc}`` (eq. 11) as hard equality rows. When no
  input sequence within the bounds reaches the reference in Nc moves (a large error: the
  paper's 0.25 m / 90 deg initial errors are out of reach in Nc = 8 moves at the vehicle's
  acceleration limits), those rows are opened (``l = -inf, u = +inf``, same pattern) for
  that step and the status says ``terminal_relaxed``. Reachability is checked before the
  solve per input (greedy bang-bang moves) whenever the terminal map decouples after
  ``Gamma^-1`` (``Phi = I``, as in the outer loop whatever ``J(eta)``, or diagonal
  ``Phi, Gamma``); otherwise, or if OSQP still finds the QP infeasible, the step is
  re-solved with the rows opened.
  (An exact L1 penalty with slacks keeps the QP always feasible, but measured here it
  needs 3-10x more ADMM iterations, so it was dropped.)
- input bounds ``v_min <= v_{k-1} + cumsum(dV) <= v_max`` and increment bounds
  ``|dv| <= dv_max``.

Condensing exploits the structure of the augmented model (no powers of the 2n x 2n
``A``): with ``T_q = sum_{p<=q} Phi^p`` the prediction is
``y_{k+j} = y_k + (T_j - I) dx_k + sum_{l<j} T_{j-1-l} Gamma dv_{k+l}``, a block-Toeplitz
matrix built from ``Np`` products ``C_m T_q Gamma``. ``set_model`` re-condenses and updates the
OSQP workspace in place (``update(Px=..., Ax=...)``) on a sparsity pattern fixed at setup,
dense where entries may become zero; ``solve`` updates ``q, l, u`` and warm-starts.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numba
import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from groundstation.config import SolverConfig

__all__ = ["IncrementalMPC", "MpcSolution", "augmented_model"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
_log = logging.getLogger(__name__)


# The two kernels below run every control period for both loops. They are compiled with
# numba because the same arithmetic in numpy is some 20 small-array calls per loop, each
# costing microseconds of interpreter overhead: more than OSQP's own solve here.


@numba.njit(cache=True)
def _condense_kernel(
    phi: FloatArray,
    gamma: FloatArray,
    np_h: int,
    nc: int,
    w1: FloatArray,
    w2: FloatArray,
    rows_u: IntArray,
    cols_u: IntArray,
    theta: FloatArray,
    s: FloatArray,
    hess: FloatArray,
    px: FloatArray,
    ginv: FloatArray,
    reach_w: FloatArray,
    decoupled: FloatArray,
) -> None:  # pragma: no cover - compiled
    nx, m = gamma.shape
    n = s.shape[1]  # outputs: the first n states (C = [I 0])
    pw = np.eye(nx)
    nxt = np.zeros((nx, nx))
    t = np.zeros((nx, nx))
    h = np.zeros((np_h, n, m))
    for q in range(np_h):
        for i in range(nx):
            for k in range(nx):
                t[i, k] += pw[i, k]  # T_q
        for i in range(n):
            for k in range(m):
                acc = 0.0
                for p in range(nx):
                    acc += t[i, p] * gamma[p, k]
                h[q, i, k] = acc  # C T_q Gamma
        for i in range(nx):
            for k in range(nx):
                acc = 0.0
                for p in range(nx):
                    acc += pw[i, p] * phi[p, k]
                nxt[i, k] = acc
        for i in range(nx):
            for k in range(nx):
                pw[i, k] = nxt[i, k]  # Phi^(q+1)
        for i in range(n):
            for k in range(nx):
                s[q, i, k] = t[i, k] + pw[i, k] - (1.0 if i == k else 0.0)  # C (T_{q+1} - I)
    theta[:, :] = 0.0
    for j in range(np_h):
        for lc in range(min(j + 1, nc)):
            for i in range(n):
                for k in range(m):
                    theta[j * n + i, lc * m + k] = h[j - lc, i, k]
    # Hessian by blocks: B(l1, l2) = sum_{j >= l2} H[j-l1]' W1 H[j-l2]. Only the first block
    # row is summed; B(l1+1, l2+1) = B(l1, l2) - H[Np-1-l1]' W1 H[Np-1-l2] gives the rest.
    for l2 in range(nc):
        for a in range(m):
            for b in range(m):
                acc = 0.0
                for j in range(l2, np_h):
                    for i in range(n):
                        acc += h[j, i, a] * w1[i] * h[j - l2, i, b]
                hess[a, l2 * m + b] = 2.0 * acc
    for l1 in range(1, nc):
        for l2 in range(l1, nc):
            for a in range(m):
                for b in range(m):
                    acc = 0.0
                    for i in range(n):
                        acc += h[np_h - l1, i, a] * w1[i] * h[np_h - l1 - (l2 - l1), i, b]
                    hess[l1 * m + a, l2 * m + b] = hess[(l1 - 1) * m + a, (l2 - 1) * m + b] - 2.0 * acc
    for a in range(nc * m):
        for b in range(a):
            hess[a, b] = hess[b, a]
    for a in range(nc * m):
        hess[a, a] += 2.0 * w2[a % m]
    for k in range(rows_u.shape[0]):
        px[k] = hess[rows_u[k], cols_u[k]]
    # Data for the terminal reachability check. y_{k+Nc} - free = sum_l H[Nc-1-l] dv_l; with
    # G_l = Gamma^-1 H[Nc-1-l] diagonal (Phi = I: G_l = (Nc - l) I; diagonal Phi and Gamma)
    # the condition Gamma^-1 need = sum_l G_l dv_l decouples per input.
    decoupled[0] = 0.0
    if n == m:
        g0 = np.ascontiguousarray(h[0])
        scale = 0.0
        for i in range(n):
            for k in range(n):
                scale = max(scale, abs(g0[i, k]))
        if scale > 0.0 and abs(np.linalg.det(g0 / scale)) > 1e-12:
            ginv[:, :] = np.linalg.inv(g0)
            ok = True
            for lc in range(nc):
                gl = ginv @ np.ascontiguousarray(h[nc - 1 - lc])
                for i in range(n):
                    reach_w[lc, i] = gl[i, i]
                    for k in range(n):
                        if i != k and abs(gl[i, k]) > 1e-9 * (abs(gl[i, i]) + abs(gl[k, k]) + 1e-300):
                            ok = False
            if ok:
                decoupled[0] = 1.0


@numba.njit(cache=True)
def _vectors_kernel(
    theta: FloatArray,
    s: FloatArray,
    dx: FloatArray,
    y: FloatArray,
    v_prev: FloatArray,
    ref: FloatArray,
    w1: FloatArray,
    v_min: FloatArray,
    v_max: FloatArray,
    dv_max: FloatArray,
    nc: int,
    terminal: bool,
    q: FloatArray,
    lo: FloatArray,
    up: FloatArray,
    flag: FloatArray,
    ginv: FloatArray,
    reach_w: FloatArray,
    decoupled: FloatArray,
) -> None:  # pragma: no cover - compiled
    np_h, n = ref.shape
    nx = dx.shape[0]
    m = v_prev.shape[0]
    nz = nc * m
    err = np.empty(np_h * n)
    for j in range(np_h):
        for i in range(n):
            acc = y[i] - ref[j, i]
            for k in range(nx):
                acc += s[j, i, k] * dx[k]
            err[j * n + i] = acc
    # q = 2 Theta' W1 err, row by row: theta is C-ordered, so this walks it contiguously and
    # takes w1[r % n] once per row (column-wise with the modulo inside cost ~8 us of a ~10 us call)
    for a in range(nz):
        q[a] = 0.0
    for r in range(np_h * n):
        we = 2.0 * w1[r % n] * err[r]
        for a in range(nz):
            q[a] += theta[r, a] * we
    off = 0
    feasible = True
    if terminal:
        for i in range(n):
            need = -err[(nc - 1) * n + i]
            lo[i] = need
            up[i] = need
        if decoupled[0] == 1.0:
            # per input: can sum_l g_l dv_l reach (Gamma^-1 need)_i? greedy moves, earliest first
            for i in range(m):
                need_i = 0.0
                for k in range(n):
                    need_i -= ginv[i, k] * err[(nc - 1) * n + k]
                v_hi = v_prev[i]
                v_lo = v_prev[i]
                reach_hi = 0.0
                reach_lo = 0.0
                for lc in range(nc):
                    g = reach_w[lc, i]
                    d_hi = max(min(dv_max[i], v_max[i] - v_hi), -dv_max[i])
                    d_lo = min(max(-dv_max[i], v_min[i] - v_lo), dv_max[i])
                    v_hi += d_hi
                    v_lo += d_lo
                    reach_hi += g * d_hi
                    reach_lo += g * d_lo
                hi_r = max(reach_hi, reach_lo)
                lo_r = min(reach_hi, reach_lo)
                slack = 1e-9 + 1e-6 * (hi_r - lo_r)
                if need_i > hi_r + slack or need_i < lo_r - slack:
                    feasible = False
        off = n
    flag[0] = 1.0 if feasible else 0.0
    for step in range(nc):
        for i in range(m):
            reach = (step + 1) * dv_max[i]
            k = off + step * m + i
            lo[k] = min(max(v_min[i] - v_prev[i], -reach), reach)
            up[k] = min(max(v_max[i] - v_prev[i], -reach), reach)
            lo[off + nz + step * m + i] = -dv_max[i]
            up[off + nz + step * m + i] = dv_max[i]


@numba.njit(cache=True)
def _post_kernel(
    x: FloatArray,
    v_prev: FloatArray,
    dv_max: FloatArray,
    theta: FloatArray,
    s: FloatArray,
    dx: FloatArray,
    y: FloatArray,
    ref: FloatArray,
    nc: int,
    dv: FloatArray,
    v: FloatArray,
    y_pred: FloatArray,
    full: bool,
) -> float:  # pragma: no cover - compiled
    np_h, n = ref.shape
    nx = dx.shape[0]
    m = v_prev.shape[0]
    for k in range(nc):
        for i in range(m):
            dv[k, i] = min(max(x[k * m + i], -dv_max[i]), dv_max[i])
    for i in range(m):
        acc = v_prev[i]
        for k in range(np_h):
            if k < nc:
                acc += dv[k, i]
            v[k, i] = acc
    gap = 0.0
    for j in range(np_h):
        if not full and j != nc - 1:
            continue  # only the terminal row is wanted
        for i in range(n):
            acc = y[i]
            for k in range(nx):
                acc += s[j, i, k] * dx[k]
            for kk in range(nc):
                for ii in range(m):
                    acc += theta[j * n + i, kk * m + ii] * dv[kk, ii]
            y_pred[j, i] = acc
            if j == nc - 1:
                gap = max(gap, abs(acc - ref[j, i]))
    return gap


def augmented_model(
    phi: FloatArray, gamma: FloatArray, n_outputs: int | None = None
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Wang's augmented (A, B, C) of ``x+ = Phi x + Gamma v``, ``y = C_m x`` (paper eq. 8).

    ``C_m = [I 0]`` selects the first ``n_outputs`` states (all of them by default, ``y = x``):
    ``A = [[Phi, 0], [C_m Phi, I]]``, ``B = [[Gamma], [C_m Gamma]]``, ``C = [0, I]`` (Wang 2009, eq. 1.4).
    """
    nx = gamma.shape[0]
    ny = nx if n_outputs is None else n_outputs
    cm = np.eye(ny, nx)
    a = np.block([[phi, np.zeros((nx, ny))], [cm @ phi, np.eye(ny)]])
    b = np.vstack([gamma, cm @ gamma])
    c = np.hstack([np.zeros((ny, nx)), np.eye(ny)])
    return a, b, c


@dataclass(frozen=True)
class MpcSolution:
    """One solve: the moves, the predicted inputs and outputs, and how it went."""

    delta_v: FloatArray  # (Nc, m) the optimal increments
    v: FloatArray  # (Np, m) the predicted inputs, held after Nc moves
    y_pred: FloatArray | None  # (Np, n) the predicted outputs y_{k+1..k+Np}; None unless predict_outputs
    status: str  # OSQP's status string
    solve_time_us: float  # wall time of the OSQP update + solve from Python
    osqp_time_us: float  # OSQP's own solve time
    iterations: int
    terminal_gap: float  # max |y_{k+Nc} - r_{k+Nc}| of the prediction (about 0 when eq. 11 holds)


class IncrementalMPC:
    """A condensed incremental MPC for ``x+ = Phi x + Gamma v``, ``y = x[:n_outputs]``, solved by OSQP.

    ``n_outputs`` (default: every state) lets the model carry states that are not tracked, such
    as the inner loop's thrust-lag state: weights, reference and the terminal equality act on
    the outputs only; ``solve`` takes the whole state increment ``dx`` and the outputs ``y``.
    """

    def __init__(
        self,
        phi: ArrayLike,
        gamma: ArrayLike,
        *,
        np_horizon: int,
        nc_horizon: int,
        r1: ArrayLike,
        r2: ArrayLike,
        v_min: ArrayLike,
        v_max: ArrayLike,
        dv_max: ArrayLike,
        terminal: bool,
        solver: SolverConfig,
        use_extension: bool = True,
        n_outputs: int | None = None,
    ) -> None:
        phi_a = np.array(phi, dtype=np.float64)
        gamma_a = np.array(gamma, dtype=np.float64)
        nx, m = gamma_a.shape
        if phi_a.shape != (nx, nx):
            raise ValueError(f"phi must be {nx}x{nx}, got {phi_a.shape}")
        if not 1 <= nc_horizon <= np_horizon:
            raise ValueError(f"need 1 <= nc <= np, got nc={nc_horizon}, np={np_horizon}")
        n = nx if n_outputs is None else int(n_outputs)
        if not 1 <= n <= nx:
            raise ValueError(f"need 1 <= n_outputs <= {nx} states, got {n}")
        self.n, self.m = n, m  # n: outputs (tracked, weighted, terminal rows)
        self.nx = nx  # states (the first n are the outputs)
        self.np_horizon, self.nc_horizon = np_horizon, nc_horizon
        self.terminal = terminal
        self._w1 = np.broadcast_to(np.asarray(r1, dtype=np.float64), (n,)).copy()
        self._w2 = np.broadcast_to(np.asarray(r2, dtype=np.float64), (m,)).copy()
        self.v_min = np.broadcast_to(np.asarray(v_min, dtype=np.float64), (m,)).copy()
        self.v_max = np.broadcast_to(np.asarray(v_max, dtype=np.float64), (m,)).copy()
        self.dv_max = np.broadcast_to(np.asarray(dv_max, dtype=np.float64), (m,)).copy()
        if np.any(self.v_min >= self.v_max) or np.any(self.dv_max <= 0.0):
            raise ValueError("need v_min < v_max and dv_max > 0")
        nz = nc_horizon * m
        self._nz = nz
        self._nvar = nz

        self._w1_big = np.tile(self._w1, np_horizon)
        # upper triangle of the dense dV block, in CSC order (column by column)
        cols_u: list[int] = []
        rows_u: list[int] = []
        for c in range(nz):
            rows_u.extend(range(c + 1))
            cols_u.extend([c] * (c + 1))
        self._rows_u = np.array(rows_u, dtype=np.int64)
        self._cols_u = np.array(cols_u, dtype=np.int64)
        # work arrays filled in place by the kernels
        self._theta = np.zeros((np_horizon * n, nz))
        self._s = np.zeros((np_horizon, n, nx))
        self._hess = np.zeros((nz, nz))
        self._px = np.zeros(self._rows_u.shape[0])
        n_rows = (n if terminal else 0) + 2 * nz
        self._q = np.zeros(nz)
        self._lo = np.zeros(n_rows)
        self._up = np.zeros(n_rows)
        self._flag = np.ones(1)
        self._ginv = np.zeros((n, n))
        self._reach_w = np.zeros((nc_horizon, m))
        self._decoupled = np.zeros(1)
        self._pending_mat = False

        self._condense(phi_a, gamma_a)
        p_mat = self._p_matrix()
        a_mat = self._a_matrix()
        self._vectors(np.zeros(nx), np.zeros(n), np.zeros(m), np.zeros((np_horizon, n)))
        self._solver = osqp.OSQP()
        self._solver.setup(
            p_mat,
            self._q.copy(),
            a_mat,
            self._lo.copy(),
            self._up.copy(),
            eps_abs=solver.eps_abs,
            eps_rel=solver.eps_rel,
            max_iter=solver.max_iter,
            polishing=solver.polishing,
            warm_starting=solver.warm_starting,
            check_termination=solver.check_termination,
            adaptive_rho_interval=solver.adaptive_rho_interval,
            verbose=False,
        )
        self._pending_mat = False
        #: relative model change below which set_model keeps the current QP (0: always update)
        self.model_update_tol = float(getattr(solver, "model_update_tol", 0.0))
        self.model_updates_skipped = 0
        #: fill MpcSolution.y_pred (the whole predicted output); the controllers switch it off
        self.predict_outputs = True
        # The osqp wrapper's update()/solve() add some 25 us each per call here (keyword
        # checks, a namespace of every info field, a deprecation warning); its extension
        # object takes the same data directly. Used when present (osqp 1.x), else the wrapper.
        ext = getattr(self._solver, "_solver", None)
        needed = ("update_data_vec", "update_data_mat", "solve", "solution", "info")
        self._ext = ext if ext is not None and all(hasattr(ext, a) for a in needed) else None
        if not use_extension:
            self._ext = None

    # ------------------------------------------------------------ condensing

    def _condense(self, phi: FloatArray, gamma: FloatArray) -> None:
        phi_c = np.ascontiguousarray(phi, dtype=np.float64)
        gamma_c = np.ascontiguousarray(gamma, dtype=np.float64)
        _condense_kernel(
            phi_c, gamma_c, self.np_horizon, self.nc_horizon, self._w1, self._w2,
            self._rows_u, self._cols_u, self._theta, self._s, self._hess, self._px,
            self._ginv, self._reach_w, self._decoupled,
        )  # fmt: skip
        self._phi = phi_c.copy()  # copies: callers may pass a buffer they refill (the cascade does)
        self._gamma = gamma_c.copy()
        if self.terminal:
            k, n = self.nc_horizon - 1, self.n
            self._term = self._theta[k * n : (k + 1) * n, :]
        self._pending_mat = True

    def _p_matrix(self) -> sp.csc_matrix:
        data = self._px.copy()
        nz = self._nz
        indptr = np.zeros(self._nvar + 1, dtype=np.int64)
        indptr[1 : nz + 1] = np.cumsum(np.arange(1, nz + 1))
        indptr[nz + 1 :] = indptr[nz]
        return sp.csc_matrix((data, self._rows_u.copy(), indptr), shape=(self._nvar, self._nvar))

    def _a_matrix(self) -> sp.csc_matrix:
        n, m, nc, nz = self.n, self.m, self.nc_horizon, self._nz
        blocks: list[FloatArray] = []
        if self.terminal:
            blocks.append(np.zeros((n, self._nvar)))
        cum = np.zeros((nz, self._nvar))
        cum[:, :nz] = np.kron(np.tril(np.ones((nc, nc))), np.eye(m))
        inc = np.zeros((nz, self._nvar))
        inc[:, :nz] = np.eye(nz)
        blocks += [cum, inc]
        dense = np.vstack(blocks)
        pattern = dense != 0.0
        if self.terminal:
            pattern[:n, :nz] = True  # the terminal row changes with the model: keep it dense
            dense[:n, :nz] = self._term
        rows, cols = np.nonzero(pattern.T)  # column-major order: (col, row) pairs
        cols, rows = rows, cols
        data = dense[rows, cols]
        indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=self._nvar))])
        mat = sp.csc_matrix((data, rows, indptr), shape=dense.shape)
        self._ax = data.copy()
        if self.terminal:
            sel = (rows < n) & (cols < nz)
            self._ax_term_pos = np.nonzero(sel)[0]
            self._ax_term_rows = rows[sel]
            self._ax_term_cols = cols[sel]
        return mat

    def _vectors(self, dx: FloatArray, y: FloatArray, v_prev: FloatArray, ref: FloatArray) -> None:
        _vectors_kernel(
            self._theta, self._s, dx, y, v_prev, ref, self._w1, self.v_min, self.v_max, self.dv_max,
            self.nc_horizon, self.terminal, self._q, self._lo, self._up, self._flag,
            self._ginv, self._reach_w, self._decoupled,
        )  # fmt: skip

    # ------------------------------------------------------------ public

    @property
    def prediction_matrices(self) -> tuple[FloatArray, FloatArray]:
        """``(S, Theta)``: ``Y = 1 y + S dx + Theta dV`` with S of shape (Np, n_outputs, n_states)."""
        return self._s.copy(), self._theta.copy()

    def _run(self, lo: FloatArray, up: FloatArray) -> tuple[FloatArray | None, str, float, int]:
        """Push the changed data into the OSQP workspace and solve (warm-started)."""
        ext = self._ext
        if ext is not None:
            ext.update_data_vec(q=self._q, l=lo, u=up)
            if self._pending_mat:
                ext.update_data_mat(P_x=self._px, P_i=None, A_x=self._sync_ax(), A_i=None)
            ext.solve()
            info = ext.info
            x: FloatArray | None = np.array(ext.solution.x)
            status, solve_s, iters = str(info.status), float(info.solve_time), int(info.iter)
        else:
            if self._pending_mat:
                self._solver.update(q=self._q, l=lo, u=up, Px=self._px, Ax=self._sync_ax())
            else:
                self._solver.update(q=self._q, l=lo, u=up)
            res = self._solver.solve(raise_error=False)
            x = None if res.x is None else np.array(res.x)
            status, solve_s, iters = str(res.info.status), float(res.info.solve_time), int(res.info.iter)
        self._pending_mat = False
        return x, status, solve_s * 1e6, iters

    def _sync_ax(self) -> FloatArray | None:
        if not self.terminal:
            return None
        self._ax[self._ax_term_pos] = self._term[self._ax_term_rows, self._ax_term_cols]
        return self._ax

    def set_model(self, phi: ArrayLike, gamma: ArrayLike) -> None:
        """Replace ``Phi, Gamma``: re-condense; P and A are updated in place at the next solve.

        A change smaller than ``model_update_tol`` (largest entry change over the largest
        entry, per matrix, against the model last condensed) is ignored: re-condensing and
        OSQP's re-factorisation cost more than the QP solve itself, and a 1e-4 relative
        model change is far inside the model's own uncertainty.
        """
        phi_a = np.asarray(phi, dtype=np.float64)
        gamma_a = np.asarray(gamma, dtype=np.float64)
        tol = self.model_update_tol
        if tol > 0.0 and _small_change(self._phi, phi_a, tol) and _small_change(self._gamma, gamma_a, tol):
            self.model_updates_skipped += 1
            return
        self._condense(phi_a, gamma_a)

    @property
    def model(self) -> tuple[FloatArray, FloatArray]:
        """``(Phi, Gamma)`` the QP is condensed with (no copies: read, do not modify)."""
        return self._phi, self._gamma

    @property
    def gamma(self) -> FloatArray:
        """The ``Gamma`` the QP is condensed with (a copy; ``set_model`` may keep an older one, see there)."""
        return self._gamma.copy()

    def solve(
        self,
        dx: ArrayLike,
        y: ArrayLike,
        v_prev: ArrayLike,
        ref: ArrayLike,
        v_offset: ArrayLike | None = None,
    ) -> MpcSolution:
        """Optimal moves from the augmented state ``[dx; y]``, the last input and ``ref`` (Np, n_outputs).

        ``dx`` is the increment of the whole state (``n_states``), ``y`` the outputs. ``v_offset``
        (one value per input) shifts this call's input bounds to ``v_min - v_offset .. v_max - v_offset``:
        for a caller whose input is a deviation from a known input sequence starting at ``v_offset``.
        """
        dx_a = np.ascontiguousarray(dx, dtype=np.float64)
        y_a = np.ascontiguousarray(y, dtype=np.float64)
        vp = np.ascontiguousarray(v_prev, dtype=np.float64)
        r = np.ascontiguousarray(ref, dtype=np.float64).reshape(self.np_horizon, self.n)
        if dx_a.shape != (self.nx,) or y_a.shape != (self.n,) or vp.shape != (self.m,):
            # the kernels do not bounds-check: a wrong size would read past the arrays
            raise ValueError(
                f"need dx ({self.nx},), y ({self.n},), v_prev ({self.m},); "
                f"got {dx_a.shape}, {y_a.shape}, {vp.shape}"
            )
        t0 = time.perf_counter_ns()
        if v_offset is None:
            self._vectors(dx_a, y_a, vp, r)
        else:
            off = np.ascontiguousarray(v_offset, dtype=np.float64)
            if off.shape != (self.m,):
                raise ValueError(f"need v_offset ({self.m},), got {off.shape}")
            v_min, v_max = self.v_min, self.v_max
            self.v_min, self.v_max = v_min - off, v_max - off
            try:
                self._vectors(dx_a, y_a, vp, r)
            finally:
                self.v_min, self.v_max = v_min, v_max
        relaxed = self.terminal and self._flag[0] == 0.0
        if relaxed:
            # eq. 11 is out of reach within the bounds (decoupled check): open its rows
            self._lo[: self.n] = -_INF
            self._up[: self.n] = _INF
        x, status, osqp_us, iters = self._run(self._lo, self._up)
        if self.terminal and not relaxed and status not in _SOLVED:
            # coupled case the check missed: open the terminal rows and solve again
            self._lo[: self.n] = -_INF
            self._up[: self.n] = _INF
            x, status, t2, i2 = self._run(self._lo, self._up)
            relaxed = True
            osqp_us += t2
            iters += i2
        if relaxed:
            status = f"terminal_relaxed:{status}"
        t1 = time.perf_counter_ns()
        if x is None or not math.isfinite(sum(x.tolist())):  # NaN and inf propagate into the sum
            _log.warning("OSQP returned no usable solution (%s): holding the input", status)
            x = np.zeros(self._nvar)
        dv = np.empty((self.nc_horizon, self.m))
        v = np.empty((self.np_horizon, self.m))
        y_pred = np.empty((self.np_horizon, self.n))
        gap = _post_kernel(
            x, vp, self.dv_max, self._theta, self._s, dx_a, y_a, r, self.nc_horizon, dv, v, y_pred,
            self.predict_outputs,
        )  # fmt: skip
        return MpcSolution(
            delta_v=dv,
            v=v,
            y_pred=y_pred if self.predict_outputs else None,
            status=status,
            solve_time_us=(t1 - t0) / 1e3,
            osqp_time_us=osqp_us,
            iterations=iters,
            terminal_gap=gap,
        )


@numba.njit(cache=True)
def _small_change(old: FloatArray, new: FloatArray, tol: float) -> bool:  # pragma: no cover - compiled
    """``max |new - old| <= tol max |old|`` (same shapes), in one pass."""
    if old.shape != new.shape:
        return False
    big = 0.0
    diff = 0.0
    for i in range(old.shape[0]):
        for j in range(old.shape[1]):
            big = max(big, abs(old[i, j]))
            diff = max(diff, abs(new[i, j] - old[i, j]))
    return diff <= tol * big


_SOLVED = frozenset({"solved", "solved inaccurate"})
_INF = 1e30  # OSQP_INFTY: bounds at or beyond it are treated as infinite
