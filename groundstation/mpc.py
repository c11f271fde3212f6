"""The incremental (velocity-form) MPC core of the cascade, solved by OSQP.

Wang (2009), "Model Predictive Control System Design and Implementation Using MATLAB",
ch. 1-2, as in the paper's eqs. 8-11: the plant ``x_{k+1} = Phi x_k + Gamma v_k`` with
``y = x`` is augmented to ``xa = [dx; y]``,

    A = [[Phi, 0], [Phi, I]],  B = [[Gamma], [Gamma]],  C = [0, I],

the cost ``(Y - R)' R1 (Y - R) + dV' R2 dV`` over ``Np`` predictions and ``Nc`` moves
is condensed into a QP in ``dV``, with

- the terminal equality ``y_{k+Nc} = r_{k+Nc}`` (eq. 11) as hard equality rows. When no
  input sequence within the bounds reaches the reference in Nc moves, OSQP reports the QP
  primal infeasible (in about 25 iterations here); the step is then re-solved with those
  rows opened (``l = -inf, u = +inf``, same pattern) and flagged ``terminal_relaxed``.
  (An exact L1 penalty with slacks keeps the QP always feasible, but measured here it
  needs 3-10x more ADMM iterations, so it was dropped.)
- input bounds ``v_min <= v_{k-1} + cumsum(dV) <= v_max`` and increment bounds
  ``|dv| <= dv_max``.

Condensing exploits the structure of the augmented model (no powers of the 2n x 2n
``A``): with ``T_q = sum_{p<=q} Phi^p`` the prediction is
``y_{k+j} = y_k + (T_j - I) dx_k + sum_{l<j} T_{j-1-l} Gamma dv_{k+l}``, a block-Toeplitz
matrix built from ``Np`` products ``T_q Gamma``. ``set_model`` re-condenses and updates the
OSQP workspace in place (``update(Px=..., Ax=...)``) on a sparsity pattern fixed at setup,
dense where entries may become zero; ``solve`` updates ``q, l, u`` and warm-starts.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from groundstation.config import SolverConfig

__all__ = ["IncrementalMPC", "MpcSolution", "augmented_model"]

FloatArray = NDArray[np.float64]
_log = logging.getLogger(__name__)


def augmented_model(phi: FloatArray, gamma: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Wang's augmented (A, B, C) of ``x+ = Phi x + Gamma v``, ``y = x`` (paper eq. 8)."""
    n, m = gamma.shape
    a = np.block([[phi, np.zeros((n, n))], [phi, np.eye(n)]])
    b = np.vstack([gamma, gamma])
    c = np.hstack([np.zeros((n, n)), np.eye(n)])
    return a, b, c


@dataclass(frozen=True)
class MpcSolution:
    """One solve: the moves, the predicted inputs and outputs, and how it went."""

    delta_v: FloatArray  # (Nc, m) the optimal increments
    v: FloatArray  # (Np, m) the predicted inputs, held after Nc moves
    y_pred: FloatArray  # (Np, n) the predicted outputs y_{k+1..k+Np}
    status: str  # OSQP's status string
    solve_time_us: float  # wall time of the OSQP update + solve from Python
    osqp_time_us: float  # OSQP's own solve time
    iterations: int
    terminal_gap: float  # max |y_{k+Nc} - r_{k+Nc}| of the prediction (about 0 when eq. 11 holds)


class IncrementalMPC:
    """A condensed incremental MPC for ``x+ = Phi x + Gamma v``, ``y = x``, solved by OSQP."""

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
    ) -> None:
        phi_a = np.array(phi, dtype=np.float64)
        gamma_a = np.array(gamma, dtype=np.float64)
        n, m = gamma_a.shape
        if phi_a.shape != (n, n):
            raise ValueError(f"phi must be {n}x{n}, got {phi_a.shape}")
        if not 1 <= nc_horizon <= np_horizon:
            raise ValueError(f"need 1 <= nc <= np, got nc={nc_horizon}, np={np_horizon}")
        self.n, self.m = n, m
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

        # Toeplitz block index: block (j, l) of Theta is H[j - l] (index 0 = zero block).
        j = np.arange(np_horizon)[:, None]
        lcol = np.arange(nc_horizon)[None, :]
        self._toe = np.where(j >= lcol, j - lcol + 1, 0)
        self._w1_big = np.tile(self._w1, np_horizon)
        self._w2_big = np.tile(self._w2, nc_horizon)
        # upper triangle of the dense dV block, in CSC order (column by column)
        cols_u, rows_u = [], []
        for c in range(nz):
            rows_u.extend(range(c + 1))
            cols_u.extend([c] * (c + 1))
        self._rows_u = np.array(rows_u)
        self._cols_u = np.array(cols_u)
        # steps ahead for the cumulative bounds (1..Nc), per input
        self._steps = np.repeat(np.arange(1, nc_horizon + 1, dtype=np.float64), m)

        self._condense(phi_a, gamma_a)
        p_mat = self._p_matrix()
        a_mat = self._a_matrix()
        q, lo, up = self._vectors(np.zeros(n), np.zeros(n), np.zeros(m), np.zeros((np_horizon, n)))
        self._solver = osqp.OSQP()
        self._solver.setup(
            p_mat,
            q,
            a_mat,
            lo,
            up,
            eps_abs=solver.eps_abs,
            eps_rel=solver.eps_rel,
            max_iter=solver.max_iter,
            polishing=solver.polishing,
            warm_starting=solver.warm_starting,
            verbose=False,
        )

    # ------------------------------------------------------------ condensing

    def _condense(self, phi: FloatArray, gamma: FloatArray) -> None:
        n, m, nh = self.n, self.m, self.np_horizon
        if np.array_equal(phi, np.eye(n)):
            # integrator (outer loop, Phi1 = I): T_q = (q + 1) I in closed form
            k = np.arange(1, nh + 1, dtype=np.float64)
            h = k[:, None, None] * gamma[None, :, :]
            s = np.zeros((nh, n, n))
            s[:] = np.eye(n)
            s *= k[:, None, None]
        else:
            # powers Phi^0..Phi^Np by doubling (a handful of batched products)
            pw = np.empty((nh + 1, n, n))
            pw[0] = np.eye(n)
            pw[1] = phi
            have = 2
            while have < nh + 1:
                base = pw[have - 1] @ phi  # Phi^have
                take = min(have, nh + 1 - have)
                pw[have : have + take] = pw[:take] @ base
                have += take
            t = np.cumsum(pw, axis=0)  # T_0..T_Np
            h = t[:nh] @ gamma  # T_q Gamma, q = 0..Np-1
            s = t[1:] - np.eye(n)  # S_j = T_j - I, j = 1..Np
        hpad = np.concatenate([np.zeros((1, n, m)), h], axis=0)
        theta = hpad[self._toe]  # (Np, Nc, n, m)
        self._theta = theta.transpose(0, 2, 1, 3).reshape(nh * n, self.nc_horizon * m)
        self._s = s  # (Np, n, n) free response of dx
        self._phi = phi
        self._gamma = gamma

    def _hessian(self) -> FloatArray:
        th = self._theta
        return 2.0 * (th.T @ (self._w1_big[:, None] * th)) + np.diag(2.0 * self._w2_big)

    def _p_matrix(self) -> sp.csc_matrix:
        data = self._hessian()[self._rows_u, self._cols_u]
        nz = self._nz
        indptr = np.zeros(self._nvar + 1, dtype=np.int64)
        indptr[1 : nz + 1] = np.cumsum(np.arange(1, nz + 1))
        indptr[nz + 1 :] = indptr[nz]
        return sp.csc_matrix((data, self._rows_u.copy(), indptr), shape=(self._nvar, self._nvar))

    def _terminal_block(self) -> FloatArray:
        n, k = self.n, self.nc_horizon - 1
        return self._theta[k * n : (k + 1) * n, :]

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
            dense[:n, :nz] = self._terminal_block()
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

    def _vectors(
        self, dx: FloatArray, y: FloatArray, v_prev: FloatArray, ref: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        n, nc = self.n, self.nc_horizon
        free = y[None, :] + self._s @ dx  # (Np, n)
        err = (free - ref).reshape(-1)
        q = np.zeros(self._nvar)
        q[: self._nz] = 2.0 * (self._theta.T @ (self._w1_big * err))
        reach = self._steps * np.tile(self.dv_max, nc)
        lo_c = np.clip(np.tile(self.v_min - v_prev, nc), -reach, reach)
        hi_c = np.clip(np.tile(self.v_max - v_prev, nc), -reach, reach)
        dvm = np.tile(self.dv_max, nc)
        lo_parts = [lo_c, -dvm]
        up_parts = [hi_c, dvm]
        if self.terminal:
            rhs = ref[nc - 1] - free[nc - 1]
            lo_parts = [rhs, *lo_parts]
            up_parts = [rhs, *up_parts]
        return q, np.concatenate(lo_parts), np.concatenate(up_parts)

    # ------------------------------------------------------------ public

    @property
    def prediction_matrices(self) -> tuple[FloatArray, FloatArray]:
        """``(S, Theta)``: ``Y = 1 y + S dx + Theta dV`` with S of shape (Np, n, n)."""
        return self._s.copy(), self._theta.copy()

    def set_model(self, phi: ArrayLike, gamma: ArrayLike) -> None:
        """Replace ``Phi, Gamma``: re-condense and update P and A in place (same pattern)."""
        phi_a = np.asarray(phi, dtype=np.float64)
        gamma_a = np.asarray(gamma, dtype=np.float64)
        self._condense(phi_a, gamma_a)
        px = self._hessian()[self._rows_u, self._cols_u]
        if self.terminal:
            self._ax[self._ax_term_pos] = self._terminal_block()[self._ax_term_rows, self._ax_term_cols]
            self._solver.update(Px=px, Ax=self._ax)
        else:
            self._solver.update(Px=px)

    def solve(self, dx: ArrayLike, y: ArrayLike, v_prev: ArrayLike, ref: ArrayLike) -> MpcSolution:
        """Optimal moves from the augmented state ``[dx; y]``, the last input and ``ref`` (Np, n)."""
        dx_a = np.asarray(dx, dtype=np.float64)
        y_a = np.asarray(y, dtype=np.float64)
        vp = np.asarray(v_prev, dtype=np.float64)
        r = np.asarray(ref, dtype=np.float64).reshape(self.np_horizon, self.n)
        t0 = time.perf_counter_ns()
        q, lo, up = self._vectors(dx_a, y_a, vp, r)
        self._solver.update(q=q, l=lo, u=up)
        res = self._solver.solve()
        status = str(res.info.status)
        osqp_us = float(res.info.solve_time) * 1e6
        iters = int(res.info.iter)
        if self.terminal and status not in _SOLVED:
            # the terminal equality cannot be met within the bounds: open its rows
            lo[: self.n] = -np.inf
            up[: self.n] = np.inf
            self._solver.update(l=lo, u=up)
            res = self._solver.solve()
            status = f"terminal_relaxed:{res.info.status}"
            osqp_us += float(res.info.solve_time) * 1e6
            iters += int(res.info.iter)
        t1 = time.perf_counter_ns()
        x = res.x
        if x is None or not np.all(np.isfinite(x)):
            _log.warning("OSQP returned no usable solution (%s): holding the input", status)
            x = np.zeros(self._nvar)
        dv = np.clip(x[: self._nz].reshape(self.nc_horizon, self.m), -self.dv_max, self.dv_max)
        v = np.empty((self.np_horizon, self.m))
        v[: self.nc_horizon] = vp + np.cumsum(dv, axis=0)
        v[self.nc_horizon :] = v[self.nc_horizon - 1]
        y_pred = (y_a[None, :] + self._s @ dx_a) + (self._theta @ dv.reshape(-1)).reshape(
            self.np_horizon, self.n
        )
        gap = float(np.max(np.abs(y_pred[self.nc_horizon - 1] - r[self.nc_horizon - 1])))
        return MpcSolution(
            delta_v=dv,
            v=v,
            y_pred=y_pred,
            status=status,
            solve_time_us=(t1 - t0) / 1e3,
            osqp_time_us=osqp_us,
            iterations=iters,
            terminal_gap=gap,
        )


_SOLVED = frozenset({"solved", "solved inaccurate"})
