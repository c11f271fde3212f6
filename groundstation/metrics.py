"""Tracking metrics as pure functions: RMSE, settling time, oscillation, steady-state error.

Shared by the offline runner (``oat-hil run``), ``oat-gcs`` and ``oat-telemetry`` so
that one run measured three ways gives one set of numbers. Inputs are sampled
time series (``t_s`` of shape (n,), signals of shape (n,) or (n, k)).

Definitions (the paper names the metrics but not their formulas; ours):

- error ``e = y - r``, angles wrapped to (-pi, pi];
- RMSE ``sqrt(mean(e^2))`` over the whole run;
- settling time: the first sample time after which ``|e|`` stays within
  ``band * scale`` to the end of the run; ``scale`` is the initial error for a step
  (the paper's "5 % error range"), else the reference's span. When the 5 % band is
  never held, the 10 % band is used and the result flagged (the paper's Table IV
  footnote does the same for its PID);
- oscillation: the peak-to-peak of ``e`` after the settling time (whole run if unsettled);
- steady-state error: the mean of ``|e|`` over the run's final ``tail_fraction`` (20 %);
  ``steady_state_max`` its maximum there.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "ANGLE_DOFS",
    "Settling",
    "UltimateBound",
    "command_ripple",
    "oscillation",
    "percentiles_us",
    "rmse",
    "settling_time",
    "steady_state_error",
    "steady_state_max",
    "target_motion_slack",
    "tracking_error",
    "ultimate_bound",
    "wrap_angle",
]

FloatArray = NDArray[np.float64]

#: Indices of eta that are angles (roll, pitch, yaw).
ANGLE_DOFS: tuple[int, ...] = (3, 4, 5)


def wrap_angle(angle_rad: ArrayLike) -> FloatArray:
    """Angles wrapped to (-pi, pi]."""
    a = np.asarray(angle_rad, dtype=np.float64)
    return np.asarray(np.pi - np.mod(np.pi - a, 2.0 * np.pi))


def tracking_error(eta: ArrayLike, eta_ref: ArrayLike, dofs: Sequence[int] = range(6)) -> FloatArray:
    """``eta - eta_ref`` on ``dofs`` (columns in that order), angles wrapped; shape (n, len(dofs))."""
    y = np.asarray(eta, dtype=np.float64)
    r = np.asarray(eta_ref, dtype=np.float64)
    cols = []
    for d in dofs:
        e = y[..., d] - r[..., d]
        cols.append(wrap_angle(e) if d in ANGLE_DOFS else e)
    return np.stack(cols, axis=-1)


def rmse(error: ArrayLike) -> FloatArray | float:
    """Root-mean-square of ``error`` along time (axis 0): per column, or a float for 1-D input."""
    e = np.asarray(error, dtype=np.float64)
    out = np.sqrt(np.mean(e * e, axis=0))
    return float(out) if np.ndim(out) == 0 else out


@dataclass(frozen=True)
class Settling:
    """A settling time and the band it was measured in.

    ``time_s`` is NaN when not even ``band`` was held at the end; ``flagged`` is True
    when the requested band was never held and the fallback band was used.
    """

    time_s: float
    band: float
    flagged: bool

    @property
    def settled(self) -> bool:
        """Whether the error stayed within ``band`` to the end of the run."""
        return not math.isnan(self.time_s)


def _settle_once(t: FloatArray, abs_e: FloatArray, limit: float) -> float:
    outside = np.nonzero(abs_e > limit)[0]
    if outside.size == 0:
        return float(t[0])
    last = int(outside[-1])
    if last == len(t) - 1:
        return math.nan
    return float(t[last + 1])


def settling_time(
    t_s: ArrayLike,
    error: ArrayLike,
    scale: float,
    band: float = 0.05,
    fallback_band: float | None = 0.10,
) -> Settling:
    """First time after which ``|error| <= band * scale`` holds to the end (fallback band if never)."""
    t = np.asarray(t_s, dtype=np.float64)
    abs_e = np.abs(np.asarray(error, dtype=np.float64))
    if t.shape != abs_e.shape or t.ndim != 1 or t.size == 0:
        raise ValueError(f"t_s and error must be equal-length 1-D arrays, got {t.shape} and {abs_e.shape}")
    if not scale > 0.0:
        raise ValueError(f"scale must be > 0, got {scale}")
    ts = _settle_once(t, abs_e, band * scale)
    if not math.isnan(ts) or fallback_band is None:
        return Settling(ts, band, False)
    return Settling(_settle_once(t, abs_e, fallback_band * scale), fallback_band, True)


def oscillation(t_s: ArrayLike, error: ArrayLike, after_s: float = math.nan) -> float:
    """Peak-to-peak of ``error`` at ``t_s >= after_s`` (the whole series when ``after_s`` is NaN)."""
    t = np.asarray(t_s, dtype=np.float64)
    e = np.asarray(error, dtype=np.float64)
    sel = e if math.isnan(after_s) else e[t >= after_s]
    if sel.size == 0:
        return 0.0
    return float(sel.max() - sel.min())


def _tail(t_s: ArrayLike, error: ArrayLike, tail_fraction: float) -> FloatArray:
    if not 0.0 < tail_fraction <= 1.0:
        raise ValueError(f"tail_fraction must be in (0, 1], got {tail_fraction}")
    t = np.asarray(t_s, dtype=np.float64)
    e = np.abs(np.asarray(error, dtype=np.float64))
    start = t[-1] - tail_fraction * (t[-1] - t[0])
    return np.asarray(e[t >= start])


def steady_state_error(t_s: ArrayLike, error: ArrayLike, tail_fraction: float = 0.2) -> float:
    """Mean ``|error|`` over the final ``tail_fraction`` of the run's time span."""
    return float(np.mean(_tail(t_s, error, tail_fraction)))


def steady_state_max(t_s: ArrayLike, error: ArrayLike, tail_fraction: float = 0.2) -> float:
    """Max ``|error|`` over the final ``tail_fraction`` of the run (what "stays within x %" checks)."""
    return float(np.max(_tail(t_s, error, tail_fraction)))


@dataclass(frozen=True)
class UltimateBound:
    """How a norm behaves over a run: its maximum, its bound over the final window, and the trend.

    ``final_bound`` is the maximum over the last ``tail_fraction``; ``previous_bound``
    the maximum over the window of the same length just before it. "Ultimately
    bounded" in the run's sense: finite, and ``final_bound`` not above
    ``previous_bound`` by more than ``growth_tolerance`` (5 %: a level signal's
    windowed maxima fluctuate by a few percent; a growing one exceeds that) plus
    ``slack``: for a distance ``||x(t) - y(t)||`` to a *moving* target ``x`` the growth
    the target's own motion explains (see :func:`target_motion_slack`), 0 for a fixed one.
    """

    max: float
    final_bound: float
    previous_bound: float
    initial: float
    tail_fraction: float
    growth_tolerance: float = 0.05
    slack: float = 0.0

    @property
    def bounded(self) -> bool:
        """Finite and not growing (beyond ``growth_tolerance`` and ``slack``) over the final window."""
        return math.isfinite(self.final_bound) and self.final_bound <= self.previous_bound * (
            1.0 + self.growth_tolerance
        ) + self.slack


def target_motion_slack(t_s: ArrayLike, target: ArrayLike, tail_fraction: float = 0.25) -> float:
    """How much a distance to the moving ``target`` may grow from one window to the next with ``y`` held.

    ``target`` (n, k): one flattened target per sample. With ``y`` constant over the last two
    windows, ``||x(t) - y|| <= ||x(s) - y|| + ||x(t) - x(s)||`` for every ``s`` of the previous
    window, so the final window's maximum exceeds the previous one's by at most
    ``max_t min_s ||x(t) - x(s)||`` (t in the final window, s in the previous): any growth
    beyond it is ``y`` moving away. NaN rows are ignored; 0 when a window is empty.
    """
    t = np.asarray(t_s, dtype=np.float64)
    x = np.asarray(target, dtype=np.float64).reshape(len(t), -1)
    ok = np.all(np.isfinite(x), axis=1)
    t, x = t[ok], x[ok]
    if len(t) < 2:
        return 0.0
    span = t[-1] - t[0]
    t_final = t[-1] - tail_fraction * span
    t_prev = t_final - tail_fraction * span
    fin = x[t >= t_final]
    prev = x[(t >= t_prev) & (t < t_final)]
    if not len(fin) or not len(prev):
        return 0.0
    dist = np.sqrt(((fin[:, None, :] - prev[None, :, :]) ** 2).sum(axis=2))
    return float(dist.min(axis=1).max())


def ultimate_bound(
    t_s: ArrayLike, norm: ArrayLike, tail_fraction: float = 0.25, slack: float = 0.0
) -> UltimateBound:
    """Max, final-window bound and previous-window bound of a non-negative series (NaNs ignored)."""
    t = np.asarray(t_s, dtype=np.float64)
    x = np.asarray(norm, dtype=np.float64)
    ok = np.isfinite(x)
    if not np.any(ok):
        nan = math.nan
        return UltimateBound(nan, nan, nan, nan, tail_fraction, slack=slack)
    t, x = t[ok], x[ok]
    span = t[-1] - t[0]
    t_final = t[-1] - tail_fraction * span
    t_prev = t_final - tail_fraction * span
    final = x[t >= t_final]
    prev = x[(t >= t_prev) & (t < t_final)]
    return UltimateBound(
        max=float(x.max()),
        final_bound=float(final.max()),
        previous_bound=float(prev.max()) if prev.size else float(final.max()),
        initial=float(x[0]),
        tail_fraction=tail_fraction,
        slack=float(slack),
    )


def percentiles_us(samples_us: ArrayLike) -> dict[str, float]:
    """``{"median": .., "p99": .., "max": ..}`` of a series of durations (NaNs ignored)."""
    x = np.asarray(samples_us, dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"median": math.nan, "p99": math.nan, "max": math.nan}
    return {
        "median": float(np.median(x)),
        "p99": float(np.percentile(x, 99)),
        "max": float(x.max()),
    }


def command_ripple(
    t_s: ArrayLike, command: ArrayLike, after_s: float = 0.0, window_s: float = 1.0
) -> FloatArray:
    """Peak-to-peak of ``command`` minus its centred ``window_s`` moving average, after ``after_s``.

    What a limit cycle adds to a command on top of the trajectory's slow part: a command that
    follows a smooth reference has a ripple near zero, one chattering at 2 Hz between the
    wrench bounds has a ripple of the order of the bounds. Per column, shape (k,).
    """
    t = np.asarray(t_s, dtype=np.float64)
    c = np.asarray(command, dtype=np.float64)
    c2 = c.reshape(len(t), -1)
    if len(t) < 2:
        return np.zeros(c2.shape[1])
    k = max(1, round(window_s / float(t[1] - t[0])))
    kernel = np.ones(k) / k
    trend = np.stack([np.convolve(col, kernel, mode="same") for col in c2.T], axis=1)
    half = k // 2 + 1  # the moving average is biased within half a window of either end
    sel = np.zeros(len(t), dtype=bool)
    sel[half : len(t) - half] = True
    sel &= t >= after_s
    if not np.any(sel):
        return np.zeros(c2.shape[1])
    return np.ptp((c2 - trend)[sel], axis=0)
