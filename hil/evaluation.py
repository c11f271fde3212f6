"""Evaluation of a finished split-system run against the plant's truth.

The offline runner's metrics (:mod:`hil.runner`, :mod:`groundstation.metrics`) applied to
a wire run's logs: the plant's truth log (plant time) against the reference the GCS logged
(mission time). Like the offline runner, and unlike the processes it evaluates, this module
may import the ground station (DESIGN section 2); the launcher imports it only to write the
summary of a run that has ended.

Time alignment: in real time the three processes run on their own clocks and no message
carries plant time to the GCS, so the truth is matched to the GCS's run log by a fitted
offset (:func:`fit_time_offset`); in lockstep the offset is exact (:func:`lockstep_offset_s`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil.errors import LauncherError
from hil.launcher import RunLogTail

__all__ = ["Truth", "fit_time_offset", "lockstep_offset_s", "read_truth", "truth_metrics"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Truth:
    """The plant's truth log as arrays (one row per IMU sample)."""

    t_s: FloatArray
    eta: FloatArray  # (n, 6): NED position and Euler angles (roll, yaw unwrapped)
    esc_pwm_us: FloatArray  # (n, 4)
    wall_s: FloatArray  # (n,) plant wall clock since its start (NaN in lockstep)


def read_truth(path: Path) -> Truth:
    """Load a truth log written by ``oat-hil plant --log`` (a torn last line is skipped)."""
    recs = RunLogTail(path).read()
    if not recs:
        raise LauncherError(f"{path}: no truth records")
    t = np.array([r["t_s"] for r in recs], dtype=np.float64)
    eta = np.array([list(r["position_m"]) + list(r["euler_rad"]) for r in recs], dtype=np.float64)
    eta[:, 3:] = np.unwrap(eta[:, 3:], axis=0)
    pwm = np.array([r["esc_pwm_us"] for r in recs], dtype=np.float64)
    wall = np.array([r.get("wall_s", math.nan) for r in recs], dtype=np.float64)
    return Truth(t, eta, pwm, wall)


def _records(path: Path, kind: str) -> tuple[FloatArray, FloatArray]:
    recs = [r for r in RunLogTail(path).read() if r.get("kind") == kind and r.get("eta") is not None]
    t = np.array([float(r["t_s"]) for r in recs], dtype=np.float64)
    eta = np.array([[math.nan if v is None else v for v in r["eta"]] for r in recs], dtype=np.float64)
    return t, eta.reshape(len(recs), 6)


def _truth_at(truth: Truth, t_s: FloatArray) -> FloatArray:
    return np.stack([np.interp(t_s, truth.t_s, truth.eta[:, j]) for j in range(6)], axis=1)


def fit_time_offset(truth: Truth, t_est: FloatArray, eta_est: FloatArray, dofs: Sequence[int]) -> float:
    """Plant time minus GCS mission time that best lines the estimates up with the truth.

    A grid over every offset the runs allow (10 ms steps, then 1 ms around the best):
    the mean squared pose difference over ``dofs`` is minimised. Written by hand because
    the cost is piecewise linear in the offset with local minima (periodic waves), where
    a bounded scalar minimiser (scipy) finds the nearest one, not the best.
    """
    ok = np.all(np.isfinite(eta_est[:, list(dofs)]), axis=1)
    t_e, y = t_est[ok], eta_est[ok]
    if t_e.size < 2:
        raise LauncherError("too few estimates to line the GCS log up with the truth")
    y = y.copy()
    y[:, 3:] = np.unwrap(y[:, 3:], axis=0)
    lo, hi = truth.t_s[0] - t_e[0], truth.t_s[-1] - t_e[-1]
    if hi < lo:
        hi = lo

    def cost(offsets: FloatArray) -> FloatArray:
        out = np.empty(offsets.size)
        for i, off in enumerate(offsets):
            e = _truth_at(truth, t_e + off) - y
            cols = [_wrap_arr(e[:, d]) if d >= 3 else e[:, d] for d in dofs]
            out[i] = float(np.mean(np.square(cols)))
        return out

    grid = np.arange(lo, hi + 0.01, 0.01)
    best = float(grid[int(np.argmin(cost(grid)))])
    fine = np.arange(best - 0.01, best + 0.0105, 0.001)
    return float(fine[int(np.argmin(cost(fine)))])


def _wrap_arr(a: FloatArray) -> FloatArray:
    return np.asarray((a + np.pi) % (2.0 * np.pi) - np.pi)


def lockstep_offset_s(runlog: Path) -> float | None:
    """Lockstep: plant time minus mission time, exactly, from the GCS's estimate records.

    In lockstep every stream carries plant time and the GCS logs it (``data_t_s``) next to
    the mission time (``t_s``): no fit needed. None when the log has no such record.
    """
    for r in RunLogTail(runlog).read():
        if r.get("kind") == "estimate" and r.get("data_t_s") is not None and r.get("t_s") is not None:
            return float(r["data_t_s"]) - float(r["t_s"])
    return None


def truth_metrics(
    truth: Truth, runlog: Path, mission_name: str, offset_s: float | None = None
) -> dict[str, Any]:
    """RMSE and settling of the plant's truth against the GCS's reference, per controlled DOF.

    The truth is sampled at each reference time plus ``offset_s`` (fitted when None).
    Settling bands are fractions of the initial error (``hil.runner.settling_scale``).
    """
    from groundstation.control_types import DOF_NAMES
    from groundstation.metrics import rmse, settling_time, tracking_error
    from groundstation.missions import load_mission
    from hil.runner import BANDS, settling_scale

    mission = load_mission(mission_name)
    dofs = list(mission.dofs)
    t_ref, eta_ref = _records(runlog, "reference")
    t_est, eta_est = _records(runlog, "estimate")
    if t_ref.size < 2:
        raise LauncherError(f"{runlog}: fewer than two reference records")
    if offset_s is None:
        offset_s = fit_time_offset(truth, t_est, eta_est, dofs)
    inside = (t_ref + offset_s >= truth.t_s[0]) & (t_ref + offset_s <= truth.t_s[-1])
    t = t_ref[inside]
    eta_true = _truth_at(truth, t + offset_s)
    err = tracking_error(eta_true, eta_ref[inside], dofs)
    per = np.atleast_1d(rmse(err))
    out: dict[str, Any] = {
        "time_offset_s": offset_s,
        "samples": int(t.size),
        "rmse": {DOF_NAMES[d]: float(per[j]) for j, d in enumerate(dofs)},
        "settled_within": {},
        "settling_scale": {},
        "final_abs_error": {},
    }
    out["rmse"]["total"] = float(np.sqrt(np.mean(err * err))) if err.size else math.nan
    for j, d in enumerate(dofs):
        name = DOF_NAMES[d]
        e = err[:, j]
        scale = settling_scale(mission, eta_ref[inside], float(e[0]), d)
        out["settling_scale"][name] = scale
        out["settled_within"][name] = {f"{b:g}": settling_time(t, e, scale, b, None).time_s for b in BANDS}
        out["final_abs_error"][name] = float(abs(e[-1]))
    return out
