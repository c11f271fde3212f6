"""The adaptive model law of FF-AMPC's inner loop (paper eqs. 12-13, after Zhu 2015 TAC).

``Theta_hat_{k+1} = Theta_hat_k + lambda x_tilde_{k+1} X_k'`` with the feasibility
condition ``X_k' X_k <= (2 - alpha) / lambda``, alpha in [0, 2].

The condition is enforced by normalising the step: when ``X'X`` exceeds the bound the
regressor that enters the update is scaled to ``X_n = X sqrt(bound / X'X)`` and the
prediction error with it (``x_tilde_n = x_tilde sqrt(bound / X'X)``), i.e. the update
uses the gain ``lambda_eff = lambda min(1, bound / X'X)``. For a plant that is exactly
``x+ = Theta X`` this gives, with ``Theta_tilde = Theta - Theta_hat``,

    ||Theta_tilde_{k+1}||_F^2 = ||Theta_tilde_k||_F^2 - lambda_eff ||x_tilde||^2 (2 - lambda_eff X'X)
                             <= ||Theta_tilde_k||_F^2 - alpha lambda_eff ||x_tilde||^2,

so the estimation error never grows (the Lyapunov argument of the paper's reference).
An optional dead zone (no update below a prediction-error size), an excitation threshold
(no update while ``X'X`` is below ``min_excitation``: a small regressor carries little
about Theta and mostly the unmodelled part, e.g. a wave disturbance) and a projection of
chosen entries into boxes keep the estimate usable with noise and unmodelled dynamics;
each is off unless configured. Skipping an update keeps ``||Theta_tilde||`` unchanged, so
none of them breaks the decrease below.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["AdaptiveEstimator", "AdaptiveStep"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class AdaptiveStep:
    """What one update did (for the run log and the tests)."""

    x_tilde: FloatArray  # prediction error before the update
    regressor_norm_sq: float  # X'X of the regressor as measured
    normalised_norm_sq: float  # X_n'X_n actually used: always <= (2 - alpha) / lambda
    gain: float  # lambda_eff
    updated: bool  # False inside the dead zone or below the excitation threshold


@numba.njit(cache=True)
def _update_kernel(
    theta: FloatArray,
    x: FloatArray,
    measured: FloatArray,
    lam: float,
    bound: float,
    dead_zone: float,
    min_excitation: float,
    lower: FloatArray,
    upper: FloatArray,
    x_tilde: FloatArray,
    out: FloatArray,
) -> None:  # pragma: no cover - compiled
    """Eq. 12 in place; ``out`` = [X'X, X_n'X_n, gain, updated]. Compiled: it runs every step."""
    n, p = theta.shape
    xx = 0.0
    for j in range(p):
        xx += x[j] * x[j]
    big = 0.0
    for i in range(n):
        acc = measured[i]
        for j in range(p):
            acc -= theta[i, j] * x[j]
        x_tilde[i] = acc
        big = max(big, abs(acc))
    out[0] = xx
    out[1] = 0.0
    out[2] = 0.0
    out[3] = 0.0
    if xx == 0.0 or not math.isfinite(xx) or not math.isfinite(big):
        return
    scale = min(1.0, bound / xx)  # normalisation: X_n'X_n = scale X'X <= bound
    out[1] = scale * xx
    if big <= dead_zone or xx < min_excitation:
        return
    gain = lam * scale
    for i in range(n):
        for j in range(p):
            v = theta[i, j] + gain * x_tilde[i] * x[j]
            theta[i, j] = min(max(v, lower[i, j]), upper[i, j])  # projection (box)
    out[2] = gain
    out[3] = 1.0


class AdaptiveEstimator:
    """``Theta_hat`` (n x p) of ``x+ = Theta X`` updated by eqs. 12-13 with a normalised step."""

    def __init__(
        self,
        theta0: ArrayLike,
        *,
        lam: float,
        alpha: float,
        dead_zone: float = 0.0,
        min_excitation: float = 0.0,
        lower: ArrayLike | None = None,
        upper: ArrayLike | None = None,
    ) -> None:
        if not lam > 0.0:
            raise ValueError(f"lambda must be > 0, got {lam}")
        if not 0.0 <= alpha <= 2.0:
            raise ValueError(f"alpha must be in [0, 2], got {alpha}")
        self.theta_hat = np.array(theta0, dtype=np.float64)
        if self.theta_hat.ndim != 2:
            raise ValueError("theta0 must be a matrix (n x p)")
        self.lam = float(lam)
        self.alpha = float(alpha)
        self.bound = (2.0 - self.alpha) / self.lam
        self.dead_zone = float(dead_zone)
        if not min_excitation >= 0.0:
            raise ValueError(f"min_excitation must be >= 0, got {min_excitation}")
        self.min_excitation = float(min_excitation)
        shape = self.theta_hat.shape
        lo = -np.inf if lower is None else np.asarray(lower, dtype=np.float64)
        hi = np.inf if upper is None else np.asarray(upper, dtype=np.float64)
        self._lower = np.ascontiguousarray(np.broadcast_to(lo, shape), dtype=np.float64)
        self._upper = np.ascontiguousarray(np.broadcast_to(hi, shape), dtype=np.float64)
        self._out = np.zeros(4)

    def predict(self, regressor: ArrayLike) -> FloatArray:
        """``Theta_hat X``: the model's one-step prediction."""
        return self.theta_hat @ np.asarray(regressor, dtype=np.float64)

    def update(self, regressor: ArrayLike, measured: ArrayLike) -> AdaptiveStep:
        """One step of eq. 12 from the regressor ``X_k`` and the measured ``x_{k+1}``."""
        x = np.ascontiguousarray(regressor, dtype=np.float64)
        y = np.ascontiguousarray(measured, dtype=np.float64)
        x_tilde = np.empty(self.theta_hat.shape[0])
        out = self._out
        _update_kernel(
            self.theta_hat, x, y, self.lam, self.bound, self.dead_zone, self.min_excitation,
            self._lower, self._upper, x_tilde, out,
        )  # fmt: skip
        return AdaptiveStep(x_tilde, float(out[0]), float(out[1]), float(out[2]), bool(out[3]))
