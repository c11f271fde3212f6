"""Sine task: the surge disturbance calibrated on the paper's MPC x4.8, then all three controllers.

For each wave period (4, 2, 1 s) the surge wave force (as a fraction of the 1-DOF surge force
bound, ``hil.paper.sweep_mission``) is found by bisection at which the MPC baseline's disturbed
RMSE, mean over seeds 0-2, is 4.8 x its disturbance-free RMSE ([paper] IV-A-1). FF-AMPC is not
run during the calibration. At each calibrated fraction, and at 0.9 x and 1.1 x it, FF-AMPC, MPC
and PID run on seeds 0-9. Everything else is as shipped: the sine mission (40 s, 20 % model
error), the controller config and PID gains; ``theta_tilde=False`` (bookkeeping only, as in
``hil.paper._run_sweep``; checked below to leave the RMSE unchanged).

Offline only (666 runs, about 3.5 min on the 2-core machine of 2026-12-25). Prints one JSON document
on stdout, progress on stderr; the figures in docs/paper-reproduction.md ("The disturbance calibrated on
the paper's x4.8") are its output at commit 635b3f0::

    python -m studies.calibrated_disturbance > cal_study.json

``oat-hil paper`` runs a shorter form of it (3 calibration seeds, 5 comparison seeds, no 0.9 x / 1.1 x:
``hil.paper.CALIBRATION_*``, through ``hil.paper.bisect_crossing``). This study keeps its own grid scan and
bisection (the last bracket's nearer end, to 1e-4) so that its output stays the one the docs quote; it
is not the report's search.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import platform
import subprocess
import sys
import time
from collections import Counter
from typing import Any

import numpy as np

from groundstation.controllers import attainable_box, make_controller
from groundstation.missions import Mission, load_mission
from hil.dynamics import plant_model, wave_amplitude_from_pose
from hil.paper import PAPER, sweep_mission
from hil.runner import CONTROLLERS, RunOptions, _controller_config, run_mission
from protocol.vehicle import load_vehicle

PERIODS_S = (4.0, 2.0, 1.0)
TARGET_X = float(PAPER["table3_mpc_increase_x"])  # 4.8
CAL_SEEDS = (0, 1, 2)
CMP_SEEDS = tuple(range(10))
SCALES = (1.0, 0.9, 1.1)
GRID = tuple(round(0.1 * k, 2) for k in range(1, 21))  # 0.1 .. 2.0 x the surge bound
BISECT_TOL = 1e-4  # bracket width in force fraction (about 1 mN)
LATE_S = 10.0  # "after the start transient" window for a secondary RMSE
#: after the bisection: MPC (seeds 0-2) at fraction * (1 + LOCAL_STEP k), |k| <= LOCAL_K, to show how
#: sharply the 4.8 crossing is defined (the ratio is not smooth in the fraction at the 1e-4 level)
LOCAL_STEP, LOCAL_K = 0.005, 6

T_START = time.perf_counter()
WALLS: list[dict[str, Any]] = []


def log(msg: str) -> None:
    sys.stderr.write(f"[{time.perf_counter() - T_START:7.1f} s] {msg}\n")
    sys.stderr.flush()


class _Recorder:
    """Forwards everything to the controller; counts its QP status and saturation flags per step."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner
        self.qp_status: Counter[float] = Counter()
        self.tau_saturated = 0
        self.steps = 0

    def step(self, state: Any, window: Any) -> Any:
        out = self._inner.step(state, window)
        self.steps += 1
        self.qp_status[float(out.internals.get("qp_status", math.nan))] += 1
        self.tau_saturated += int(float(out.internals.get("tau_saturated", 0.0)) > 0.5)
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


def run(
    mission: Mission, controller: str, seed: int, disturbed: bool, tag: str, record: bool = True
) -> dict[str, Any]:
    """One offline run; the controller built exactly as ``run_mission`` builds it, wrapped to count."""
    options = RunOptions(controller=controller, disturbance=disturbed, seed=seed, theta_tilde=False)
    cfg = _controller_config(options, mission.model_error_pct)
    rec = _Recorder(make_controller(controller, VEH, mission.dofs, cfg, seed))
    t0 = time.perf_counter()
    res = run_mission(mission, options, VEH, controller=rec)  # type: ignore[arg-type]
    wall = time.perf_counter() - t0
    r = res.record
    err = r.eta[:, 0] - r.eta_ref[:, 0]
    late = r.t_s >= LATE_S
    out = {
        "rmse": float(res.metrics["rmse"]["total"]),
        "rmse_x": float(res.metrics["rmse"]["x"]),
        "rmse_after_10s": float(np.sqrt(np.mean(err[late] ** 2))),
        "max_abs_err": float(np.max(np.abs(err))),
        "finite": bool(np.all(np.isfinite(r.eta)) and np.all(np.isfinite(r.wrench_cmd))),
        "saturated_fraction": float(res.metrics["saturated_fraction"]),
        "saturated_fraction_late": float(res.metrics["saturated_fraction_late"]),
        "tau_saturated_fraction": rec.tau_saturated / max(rec.steps, 1),
        "qp_status_counts": {str(k): v for k, v in sorted(rec.qp_status.items())},
        "pwm_clamped": int(res.metrics["pwm_clamped"]),
        "max_abs_wrench_alloc_x_n": float(np.max(np.abs(r.wrench_alloc[:, 0]))),
        "wall_s": wall,
    }
    if record:
        WALLS.append({"tag": tag, "controller": controller, "wall_s": wall})
    return out


def mpc_ratio(period: float, frac: float, free_mpc: float, trace: list[dict[str, Any]], stage: str) -> float:
    mission = sweep_mission(SINE, VEH, period, frac)
    per = [run(mission, "mpc", s, True, f"cal-{stage}")["rmse"] for s in CAL_SEEDS]
    ratio = float(np.mean(per)) / free_mpc
    trace.append(
        {"stage": stage, "fraction": frac, "mpc_rmse_seeds": per, "mean": float(np.mean(per)), "ratio": ratio}
    )
    log(f"  P={period:g} s  f={frac:.5f}  MPC mean {1e3 * np.mean(per):.3f} mm  x{ratio:.3f}")
    return ratio


def calibrate(period: float, free_mpc: float) -> dict[str, Any]:
    trace: list[dict[str, Any]] = []
    ratios = [mpc_ratio(period, f, free_mpc, trace, "grid") for f in GRID]
    crossings = [
        (GRID[i], GRID[i + 1])
        for i in range(len(GRID) - 1)
        if (ratios[i] - TARGET_X) * (ratios[i + 1] - TARGET_X) <= 0
    ]
    monotone = bool(all(b >= a for a, b in itertools.pairwise(ratios)))
    if not crossings:
        return {"period_s": period, "calibrated": False, "grid_monotone": monotone, "trace": trace}
    lo, hi = crossings[0]
    r_lo, r_hi = ratios[GRID.index(lo)], ratios[GRID.index(hi)]
    while hi - lo > BISECT_TOL:
        mid = 0.5 * (lo + hi)
        r_mid = mpc_ratio(period, mid, free_mpc, trace, "bisect")
        if (r_mid - TARGET_X) * (r_lo - TARGET_X) <= 0:
            hi, r_hi = mid, r_mid
        else:
            lo, r_lo = mid, r_mid
    # the end of the final bracket whose ratio is nearer the target
    frac, ratio = (lo, r_lo) if abs(r_lo - TARGET_X) <= abs(r_hi - TARGET_X) else (hi, r_hi)
    return {
        "period_s": period,
        "calibrated": True,
        "fraction": frac,
        "force_n": frac * BOUND,
        "pose_equivalent_m": float(sweep_mission(SINE, VEH, period, frac).disturbance.pose_amplitude[0]),
        "mpc_ratio_at_fraction_seeds_0_2": ratio,
        "final_bracket": [lo, hi],
        "final_bracket_ratio": [r_lo, r_hi],
        "grid_crossings": [list(c) for c in crossings],
        "local_scan": local_scan(period, frac, free_mpc, trace),
        "grid_monotone": monotone,
        "trace": trace,
    }


def local_scan(period: float, frac: float, free_mpc: float, trace: list[dict[str, Any]]) -> dict[str, Any]:
    fr = [frac * (1.0 + LOCAL_STEP * k) for k in range(-LOCAL_K, LOCAL_K + 1)]
    ra = [mpc_ratio(period, f, free_mpc, trace, "local") for f in fr]
    slope, icpt = np.polyfit(fr, ra, 1)
    resid = np.asarray(ra) - (slope * np.asarray(fr) + icpt)
    return {
        "fractions": fr,
        "ratios": ra,
        "ratio_min_max": [float(min(ra)), float(max(ra))],
        "linear_fit_slope_per_unit_fraction": float(slope),
        "linear_fit_crossing_fraction": float((TARGET_X - icpt) / slope),
        "linear_fit_residual_std": float(resid.std(ddof=2)),
        "fractions_with_ratio_within_10pct_of_target": [
            f for f, r in zip(fr, ra, strict=True) if abs(r / TARGET_X - 1.0) <= 0.10
        ],
    }


def compare(period: float, frac: float, free: dict[str, float]) -> dict[str, Any]:
    mission = sweep_mission(SINE, VEH, period, frac)
    runs = {c: [run(mission, c, s, True, "compare") for s in CMP_SEEDS] for c in CONTROLLERS}
    rm = {c: np.array([r["rmse"] for r in runs[c]]) for c in CONTROLLERS}
    winners = [min(CONTROLLERS, key=lambda c: float(rm[c][k])) for k in range(len(CMP_SEEDS))]
    mean = {c: float(rm[c].mean()) for c in CONTROLLERS}

    def red(a: str, b: str) -> float:
        return 100.0 * (1.0 - mean[a] / mean[b])

    out = {
        "fraction": frac,
        "force_n": frac * BOUND,
        "seeds": list(CMP_SEEDS),
        "rmse": {c: rm[c].tolist() for c in CONTROLLERS},
        "mean": mean,
        "std": {c: float(rm[c].std(ddof=1)) for c in CONTROLLERS},
        "lowest_mean": min(mean, key=lambda c: mean[c]),
        "winner_per_seed": winners,
        "wins": {c: winners.count(c) for c in CONTROLLERS},
        "ffampc_below_mpc_seeds": int(np.sum(rm["ffampc"] < rm["mpc"])),
        "ffampc_below_pid_seeds": int(np.sum(rm["ffampc"] < rm["pid"])),
        "reduction_of_means_pct": {"vs_mpc": red("ffampc", "mpc"), "vs_pid": red("ffampc", "pid")},
        "mean_of_per_seed_reductions_pct": {
            "vs_mpc": float(np.mean(100.0 * (1.0 - rm["ffampc"] / rm["mpc"]))),
            "vs_pid": float(np.mean(100.0 * (1.0 - rm["ffampc"] / rm["pid"]))),
        },
        "increase_x_vs_free": {c: mean[c] / free[c] for c in CONTROLLERS},
        "mean_rmse_after_10s": {
            c: float(np.mean([r["rmse_after_10s"] for r in runs[c]])) for c in CONTROLLERS
        },
        "max_abs_err": {c: float(max(r["max_abs_err"] for r in runs[c])) for c in CONTROLLERS},
        "all_finite": all(r["finite"] for c in CONTROLLERS for r in runs[c]),
        "saturated_fraction_mean": {
            c: float(np.mean([r["saturated_fraction"] for r in runs[c]])) for c in CONTROLLERS
        },
        "saturated_fraction_late_mean": {
            c: float(np.mean([r["saturated_fraction_late"] for r in runs[c]])) for c in CONTROLLERS
        },
        "tau_saturated_fraction_mean": {
            c: float(np.mean([r["tau_saturated_fraction"] for r in runs[c]])) for c in CONTROLLERS
        },
        "qp_status_counts": {
            c: dict(sum((Counter(r["qp_status_counts"]) for r in runs[c]), Counter())) for c in CONTROLLERS
        },
        "pwm_clamped_total": {c: int(sum(r["pwm_clamped"] for r in runs[c])) for c in CONTROLLERS},
        "max_abs_wrench_alloc_x_n": {
            c: float(max(r["max_abs_wrench_alloc_x_n"] for r in runs[c])) for c in CONTROLLERS
        },
    }
    log(
        f"  P={period:g} s f={frac:.4f} ({frac * BOUND:.3f} N): means mm "
        + ", ".join(f"{c} {1e3 * mean[c]:.3f}" for c in CONTROLLERS)
        + f"; wins {out['wins']}; MPC x{out['increase_x_vs_free']['mpc']:.3f}"
    )
    return out


def main() -> None:
    global VEH, SINE, BOUND
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--periods", type=float, nargs="*", default=list(PERIODS_S))
    args = ap.parse_args()

    VEH = load_vehicle()
    SINE = load_mission("sine")
    BOUND = float(attainable_box(VEH, (0,))[0])
    model = plant_model(VEH, neutral_buoyancy=True)
    shipped_force = float(
        wave_amplitude_from_pose(model, SINE.disturbance.pose_amplitude, SINE.disturbance.period_s)[0]
    )
    shipped_frac = shipped_force / BOUND

    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
    ).stdout
    doc: dict[str, Any] = {
        "what": "sine task, surge wave force calibrated per period so that MPC mean(seeds 0-2) disturbed "
        "RMSE = 4.8 x its disturbance-free RMSE; then FF-AMPC/MPC/PID on seeds 0-9 at 1.0, 0.9, 1.1 x that "
        "force",
        "commit": commit,
        "tracked_changes": bool(dirty.strip()),
        "python": platform.python_version(),
        "mission": {
            "name": SINE.name,
            "duration_s": SINE.duration_s,
            "model_error_pct": SINE.model_error_pct,
            "control_rate_hz": SINE.control_rate_hz,
            "shipped_disturbance_period_s": float(SINE.disturbance.period_s[0]),
            "shipped_disturbance_force_n": shipped_force,
            "shipped_disturbance_fraction": shipped_frac,
        },
        "surge_force_bound_n": BOUND,
        "target_mpc_increase_x": TARGET_X,
        "paper": {
            "table3": PAPER["table3"],
            "reduction_pct": PAPER["table3_reduction_pct"],
        },
        "rmse_metric": "metrics['rmse']['total'] (1-DOF surge: identical to rmse['x']), m",
    }

    # warm-up (numba compile on a fresh tree), not counted in the timing table
    log("warm-up")
    t0 = time.perf_counter()
    for c in CONTROLLERS:
        run(SINE, c, 0, False, "warmup", record=False)
    doc["warmup_wall_s"] = time.perf_counter() - t0

    # disturbance-free RMSE per controller, seeds 0-2 (should not depend on the seed)
    log("disturbance-free runs")
    free_runs = {c: [run(SINE, c, s, False, "free") for s in CAL_SEEDS] for c in CONTROLLERS}
    free = {c: free_runs[c][0]["rmse"] for c in CONTROLLERS}
    doc["free"] = {
        c: {
            "rmse_seeds_0_2": [r["rmse"] for r in free_runs[c]],
            "seed_independent": len({r["rmse"] for r in free_runs[c]}) == 1,
            "rmse_after_10s": free_runs[c][0]["rmse_after_10s"],
            "saturated_fraction": free_runs[c][0]["saturated_fraction"],
        }
        for c in CONTROLLERS
    }
    log("free RMSE mm: " + ", ".join(f"{c} {1e3 * v:.4f}" for c, v in free.items()))

    # consistency: the wrapped controller and theta_tilde=False change nothing; sweep_mission at the
    # shipped fraction reproduces the shipped disturbed run
    log("consistency checks")
    checks = {}
    for c in CONTROLLERS:
        plain = run_mission(SINE, RunOptions(controller=c, disturbance=True, seed=0), VEH)
        wrapped = run(SINE, c, 0, True, "check", record=False)
        swept = run(sweep_mission(SINE, VEH, 4.0, shipped_frac), c, 0, True, "check", record=False)
        checks[c] = {
            "shipped_disturbed_seed0_plain_run_mission": float(plain.metrics["rmse"]["total"]),
            "wrapped_theta_tilde_off": wrapped["rmse"],
            "sweep_mission_at_shipped_fraction": swept["rmse"],
            "identical": float(plain.metrics["rmse"]["total"]) == wrapped["rmse"],
            "sweep_rel_diff": abs(swept["rmse"] - wrapped["rmse"]) / wrapped["rmse"],
        }
    doc["consistency"] = checks
    log(f"consistency: {checks}")

    doc["periods"] = []
    for period in args.periods:
        log(f"calibrating P = {period:g} s")
        t0 = time.perf_counter()
        cal = calibrate(period, free["mpc"])
        cal["calibration_wall_s"] = time.perf_counter() - t0
        entry: dict[str, Any] = {"period_s": period, "calibration": cal, "comparison": {}}
        if cal["calibrated"]:
            for scale in SCALES:
                log(f"comparing P = {period:g} s at {scale:g} x calibrated")
                entry["comparison"][f"{scale:g}"] = compare(period, scale * cal["fraction"], free)
        doc["periods"].append(entry)

    walls: dict[str, list[float]] = {}
    for w in WALLS:
        walls.setdefault(w["controller"], []).append(w["wall_s"])
    doc["timing"] = {
        "per_run_wall_s": {
            c: {"n": len(v), "median": float(np.median(v)), "min": float(np.min(v)), "max": float(np.max(v))}
            for c, v in walls.items()
        },
        "runs": len(WALLS),
        "total_wall_s": time.perf_counter() - T_START,
        "note": "wall of run_mission (40 s simulated, plant 1 kHz, control 20 Hz) under nice -n 19 on the "
        "shared 2-core machine",
    }
    json.dump(doc, sys.stdout, indent=1)
    sys.stdout.write("\n")
    log("done")


if __name__ == "__main__":
    main()
