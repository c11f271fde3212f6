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
An optional dead zone (no update below a prediction-error size) and a projection of
chosen entries into boxes keep the estimate usable with noise and unmodelled dynamics;
both are off unless configured.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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
    updated: bool  # False inside the dead zone


class AdaptiveEstimator:
    """``Theta_hat`` (n x p) of ``x+ = Theta X`` updated by eqs. 12-13 with a normalised step."""

    def __init__(
        self,
        theta0: ArrayLike,
        *,
        lam: float,
        alpha: float,
        dead_zone: float = 0.0,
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
        shape = self.theta_hat.shape
        self._lower = None if lower is None else np.broadcast_to(np.asarray(lower, float), shape)
        self._upper = None if upper is None else np.broadcast_to(np.asarray(upper, float), shape)

    def predict(self, regressor: ArrayLike) -> FloatArray:
        """``Theta_hat X``: the model's one-step prediction."""
        return self.theta_hat @ np.asarray(regressor, dtype=np.float64)

    def update(self, regressor: ArrayLike, measured: ArrayLike) -> AdaptiveStep:
        """One step of eq. 12 from the regressor ``X_k`` and the measured ``x_{k+1}``."""
        x = np.asarray(regressor, dtype=np.float64)
        x_tilde = np.asarray(measured, dtype=np.float64) - self.theta_hat @ x
        xx = float(x @ x)
        if xx == 0.0 or not math.isfinite(xx) or not np.all(np.isfinite(x_tilde)):
            return AdaptiveStep(x_tilde, xx, 0.0, 0.0, False)
        scale = min(1.0, self.bound / xx)  # normalisation: X_n'X_n = scale X'X <= bound
        gain = self.lam * scale
        if float(np.max(np.abs(x_tilde))) <= self.dead_zone:
            return AdaptiveStep(x_tilde, xx, scale * xx, 0.0, False)
        self.theta_hat += gain * np.outer(x_tilde, x)
        if self._lower is not None or self._upper is not None:
            np.clip(self.theta_hat, self._lower, self._upper, out=self.theta_hat)
        return AdaptiveStep(x_tilde, xx, scale * xx, gain, True)
