"""The paper's experiments (Section IV), run offline and written up beside the paper's numbers.

:func:`run_paper` runs every scenario with every controller (honest runs: the
missions, configs and seeds as shipped, nothing tuned toward the paper), and
:func:`write_report` writes ``report.md``, ``results.json`` and PNG figures of the
kinds of the paper's Figs. 7-10 plus the Theta-tilde norm.

The paper's numbers below are copied from ``shared/paper/oat-auv-paper.tex``
(Table III, Table IV, Section IV-B); each carries its source.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from groundstation.control_types import DOF_NAMES
from groundstation.controllers import attainable_box
from groundstation.metrics import tracking_error
from groundstation.missions import Mission, load_mission
from hil.dynamics import plant_model
from hil.runner import CONTROLLERS, RunOptions, RunResult, run_mission, wave_amplitude_from_pose
from protocol.vehicle import VehicleDescription, load_vehicle

__all__ = ["PAPER", "PaperRuns", "plot_run", "run_paper", "write_report"]

_log = logging.getLogger(__name__)

LABEL = {"ffampc": "FF-AMPC", "mpc": "MPC", "pid": "PID"}

#: The paper's figures. Sources: [paper] Table III ("RMSE of different methods", m),
#: Table IV ("Values of different methods in depth-orientation tracking"; PID settling
#: in the 10 % band, its footnote), Section IV-A-1 text (reductions 69.6 % / 68.5 %,
#: MPC x4.8), Section IV-B text (pool yaw step: 86.7 % vs 11.1 % converged within 13 s,
#: RMSE 0.1841 deg "outperforming PID by 68.6 %", oscillation 6.0 deg vs 40.0 deg).
PAPER: dict[str, Any] = {
    "table3": {"pid": (0.0471, 0.1488), "mpc": (0.0300, 0.1440), "ffampc": (0.0142, 0.0453)},
    "table3_reduction_pct": {"vs_pid": 69.6, "vs_mpc": 68.5},
    "table3_mpc_increase_x": 4.8,
    "table4": {
        "settling_time_s": {
            "pid": (2.65, 38.05, 38.05, 3.7),
            "mpc": (10.0, 11.85, 11.9, 10.75),
            "ffampc": (10.1, 10.7, 10.8, 10.5),
        },
        "rmse": {
            "pid": (0.0092, 0.0311, 0.0311, 0.044),
            "mpc": (0.0006, 0.0052, 0.0048, 0.0202),
            "ffampc": (0.0005, 0.0118, 0.0096, 0.0121),
        },
        "oscillation": {
            "pid": (0.042, 0.083, 0.083, 0.1131),
            "mpc": (0.0053, 0.0535, 0.0556, 0.0494),
            "ffampc": (0.0053, 0.05, 0.044, 0.0285),
        },
    },
    "table4_bands": {"depth_pct": 2.0, "orientation_pct": 5.0},
    "yaw_step": {
        "ffampc": {"converged_13s_pct": 86.7, "rmse_deg": 0.1841, "oscillation_deg": 6.0},
        # PID RMSE derived from "0.1841 deg ... outperforming PID by 68.6 %": 0.1841 / (1 - 0.686)
        "pid": {"converged_13s_pct": 11.1, "rmse_deg": 0.1841 / (1.0 - 0.686), "oscillation_deg": 40.0},
    },
}

#: Which of the paper's figures each of ours is the kind of (labels in the paper's source).
FIGURE_KINDS: dict[str, str] = {
    "fig_sine_tracking": "sine tracking, (a) without, (b) with disturbance: the paper's fig:simu_trajectory",
    "fig_theta_tilde_norm": "norm of the estimation error: the paper's fig:norm",
    "fig_depth_orientation": "depth, orientation: the paper's fig:simu_depth_orientation (all controllers)",
    "fig_yaw_step": "yaw step FF-AMPC, PID (and MPC): the paper's fig:trajectory_tracking (b, c), simulated",
    "fig_combined_motion": "surge-roll and sway-pitch: the paper's fig:combined_motion (b), (c), simulated",
    "fig_helix_spiral": "helix and spiral (the abstract's composite trajectories), simulated",
}

#: Time of the pool experiment's convergence figure ([paper] IV-B: "within 13 s").
YAW_WINDOW_S = 13.0


@dataclass
class PaperRuns:
    """Every run of the paper's set, keyed by (scenario, controller)."""

    seed: int
    duration_override_s: float | None
    runs: dict[tuple[str, str], RunResult] = field(default_factory=dict)
    missions: dict[str, Mission] = field(default_factory=dict)
    #: sine-with-disturbance RMSE (m) per controller over ``seed, seed + 1, ...`` (disturbance phases)
    sine_seed_rmse: dict[str, list[float]] = field(default_factory=dict)
    #: the disturbance sweep of the sine task: one dict per (period, size) cell, see run_paper
    sweep: list[dict[str, Any]] = field(default_factory=list)
    #: the sine task's disturbance calibrated on the paper's MPC x4.8: one dict per period, see run_paper
    calibrated: list[dict[str, Any]] = field(default_factory=list)


SCENARIOS: tuple[tuple[str, str, bool], ...] = (
    # (key, mission, disturbance on)
    ("sine-free", "sine", False),
    ("sine-disturbed", "sine", True),
    ("depth-orientation", "depth-orientation", True),
    ("yaw-step", "yaw-step", True),
)

#: Composite maneuvers, FF-AMPC only, no disturbance: the paper's pool combined motions
#: (surge-roll, sway-pitch) simulated, and the helix and spiral of its abstract.
COMPOSITES: tuple[str, ...] = ("surge-roll", "sway-pitch", "helix", "spiral")
COMPOSITE_CONTROLLER = "ffampc"

#: The sine task's disturbance swept (the paper gives neither its size nor its frequency, only
#: "a high-frequency sine wave", [paper] IV-A-1): surge wave-force periods (s) against the 20 s
#: reference, and amplitudes as fractions of the 1-DOF surge force bound (attainable_box, 9.99 N).
#: 0.38 x at 4 s is the shipped sine.toml (0.05 m pose-equivalent, the paper's eta_e of IV-A-2);
#: above 1 x the thrusters cannot cancel the force at any bandwidth.
SWEEP_PERIODS_S: tuple[float, ...] = (4.0, 2.0, 1.0)
SWEEP_FORCE_FRACTIONS: tuple[float, ...] = (0.4, 0.8, 1.2)
#: Seeds (disturbance phases) per sweep cell: seed, seed + 1, ...
SWEEP_SEEDS = 3

#: The sine task's disturbance calibrated on the one number the paper gives about its effect: with
#: it "the RMSE for the MPC increased by 4.8 times compared to the undisturbed case" ([paper] IV-A-1).
#: Per sweep period, the surge force (x the surge bound) at which the MPC baseline's disturbed RMSE,
#: mean over CALIBRATION_SEEDS seeds, is that multiple of its disturbance-free RMSE, by bisection in
#: CALIBRATION_BRACKET to CALIBRATION_TOL (FF-AMPC plays no part in it); then every controller on
#: CALIBRATED_SEEDS seeds at that force. Measured 2026-12-25 (``python -m studies.calibrated_disturbance``:
#: 10 seeds, and the same at 0.9 x and 1.1 x the force): the ratio is not smooth in the force at the
#: 1e-4 level (a line through a +-3 % scan crosses 4.8 within 1-1.5 % of the bisection's end), and the
#: ratio on seeds 0-2 and 0-9 differs by 10-13 %: the force is uncertain by several per cent, which is
#: why the tolerance is no finer.
CALIBRATION_TARGET_X = 4.8
CALIBRATION_BRACKET: tuple[float, float] = (0.1, 2.0)
CALIBRATION_TOL = 0.005
CALIBRATION_SEEDS = 3
CALIBRATED_SEEDS = 5


def run_paper(
    seed: int = 0,
    duration_s: float | None = None,
    controllers: Sequence[str] = CONTROLLERS,
    progress: Callable[[str, float], None] | None = None,
    vehicle: VehicleDescription | None = None,
    sine_seeds: int = 5,
    sweep: bool = True,
    calibrate: bool = True,
) -> PaperRuns:
    """Run the paper's scenarios with each controller; ``duration_s`` overrides every duration.

    The disturbed sine task is also repeated for ``sine_seeds - 1`` further seeds (other
    disturbance phases), so Table III's ranking is not one draw's. With ``sweep`` the sine task
    is run for every (period, size) of the disturbance sweep (``SWEEP_*``), ``SWEEP_SEEDS`` seeds each.
    """
    veh = vehicle or load_vehicle()
    out = PaperRuns(seed=seed, duration_override_s=duration_s)
    for key, mission_name, dist in SCENARIOS:
        mission = out.missions.setdefault(mission_name, load_mission(mission_name))
        for c in controllers:
            label = f"{key}/{c}"
            cb = None if progress is None else (lambda f, label=label: progress(label, f))
            options = RunOptions(controller=c, disturbance=dist, seed=seed, duration_s=duration_s)
            out.runs[(key, c)] = run_mission(mission, options, veh, progress=cb)
    sine = out.missions["sine"]
    for c in controllers:
        rmses = [float(out.runs[("sine-disturbed", c)].metrics["rmse"]["x"])]
        for extra in range(1, sine_seeds):
            options = RunOptions(controller=c, disturbance=True, seed=seed + extra, duration_s=duration_s)
            res = run_mission(sine, options, veh)
            rmses.append(float(res.metrics["rmse"]["x"]))
        out.sine_seed_rmse[c] = rmses
    if sweep:
        out.sweep = _run_sweep(sine, veh, seed, duration_s, controllers, progress)
    if calibrate and "mpc" in controllers:
        free_mpc = float(out.runs[("sine-free", "mpc")].metrics["rmse"]["x"])
        out.calibrated = _run_calibrated(sine, veh, seed, duration_s, controllers, free_mpc, progress)
    if COMPOSITE_CONTROLLER in controllers:
        for name in COMPOSITES:
            mission = out.missions.setdefault(name, load_mission(name))
            label = f"{name}/{COMPOSITE_CONTROLLER}"
            cb = None if progress is None else (lambda f, label=label: progress(label, f))
            options = RunOptions(
                controller=COMPOSITE_CONTROLLER, disturbance=False, seed=seed, duration_s=duration_s
            )
            out.runs[(name, COMPOSITE_CONTROLLER)] = run_mission(mission, options, veh, progress=cb)
    return out


def sweep_mission(
    sine: Mission, vehicle: VehicleDescription, period_s: float, force_fraction: float
) -> Mission:
    """The sine mission, its surge disturbance ``force_fraction`` of the surge bound at ``period_s``.

    The mission file states a disturbance as the pose peak it would cause open loop
    (eta_e); the same conversion (:func:`hil.dynamics.wave_amplitude_from_pose`) run backwards
    gives the pose-equivalent amplitude of the wanted force.
    """
    model = plant_model(vehicle, neutral_buoyancy=True)
    unit = float(wave_amplitude_from_pose(model, [1.0, 0, 0, 0, 0, 0], [period_s] * 6)[0])  # N per m
    force_n = force_fraction * float(attainable_box(vehicle, (0,))[0])
    pose = np.zeros(6)
    pose[0] = force_n / unit
    spec = dataclasses.replace(sine.disturbance, pose_amplitude=pose, period_s=np.full(6, period_s))
    return dataclasses.replace(sine, disturbance=spec)


def _run_sweep(
    sine: Mission,
    vehicle: VehicleDescription,
    seed: int,
    duration_s: float | None,
    controllers: Sequence[str],
    progress: Callable[[str, float], None] | None = None,
) -> list[dict[str, Any]]:
    bound = float(attainable_box(vehicle, (0,))[0])
    cells: list[dict[str, Any]] = []
    total = len(SWEEP_PERIODS_S) * len(SWEEP_FORCE_FRACTIONS)
    for period in SWEEP_PERIODS_S:
        for frac in SWEEP_FORCE_FRACTIONS:
            mission = sweep_mission(sine, vehicle, period, frac)
            cell: dict[str, Any] = {
                "period_s": period,
                "force_fraction": frac,
                "force_n": frac * bound,
                "pose_equivalent_m": float(mission.disturbance.pose_amplitude[0]),
                "seeds": list(range(seed, seed + SWEEP_SEEDS)),
                "rmse": {},
                "saturated_fraction": {},
            }
            for c in controllers:
                rm, sat = [], []
                for k in range(SWEEP_SEEDS):
                    options = RunOptions(
                        controller=c,
                        disturbance=True,
                        seed=seed + k,
                        duration_s=duration_s,
                        theta_tilde=False,
                    )
                    res = run_mission(mission, options, vehicle)
                    rm.append(float(res.metrics["rmse"]["x"]))
                    sat.append(float(res.metrics["saturated_fraction"]))
                cell["rmse"][c] = rm
                cell["saturated_fraction"][c] = float(np.mean(sat))
            cells.append(cell)
            if progress is not None:
                progress("disturbance sweep", len(cells) / total)
            _log.info("sweep %g s x%g: %s", period, frac, {c: np.mean(v) for c, v in cell["rmse"].items()})
    return cells


def bisect_crossing(
    f: Callable[[float], float], lo: float, hi: float, target: float, tol: float
) -> tuple[float | None, list[tuple[float, float]]]:
    """Where ``f`` (rising across the bracket) reaches ``target`` in [lo, hi], to ``tol``; every (x, f(x)).

    Bisects while ``f(lo) < target < f(hi)`` and returns, of every point evaluated, the one whose
    value is nearest the target, the latest of equals (``f`` need not be continuous or monotone: the
    MPC's ratio jumps at small changes of the force, and the last bracket's ends need not be the
    nearest values); None when the ends do not straddle the target or ``f`` gave NaN (the trace says
    which end and value). A point exactly on the target is returned at once.
    """
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError(f"bisect_crossing: need a finite bracket lo < hi, got [{lo}, {hi}]")
    if not tol > 0.0:
        raise ValueError(f"bisect_crossing: tol must be > 0, got {tol}")
    trace: list[tuple[float, float]] = []
    f_lo = f(lo)
    trace.append((lo, f_lo))
    if f_lo == target:
        return lo, trace
    f_hi = f(hi)
    trace.append((hi, f_hi))
    if f_hi == target:
        return hi, trace
    if not (f_lo < target < f_hi):  # (False for NaN too)
        return None, trace
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if not lo < mid < hi:  # the bracket is down to adjacent floats
            break
        f_mid = f(mid)
        trace.append((mid, f_mid))
        if math.isnan(f_mid):
            return None, trace
        if f_mid == target:
            return mid, trace
        if f_mid < target:
            lo = mid
        else:
            hi = mid
    # (ties: the latest, i.e. the nearest the crossing, as with a step: all values 1 or 9)
    best = min(reversed(trace), key=lambda p: abs(p[1] - target))
    return best[0], trace


def _run_calibrated(
    sine: Mission,
    vehicle: VehicleDescription,
    seed: int,
    duration_s: float | None,
    controllers: Sequence[str],
    free_mpc_rmse: float,
    progress: Callable[[str, float], None] | None = None,
) -> list[dict[str, Any]]:
    bound = float(attainable_box(vehicle, (0,))[0])
    lo0, hi0 = CALIBRATION_BRACKET
    evaluations = 2 + math.ceil(math.log2((hi0 - lo0) / CALIBRATION_TOL))
    per_period = evaluations * CALIBRATION_SEEDS + len(controllers) * CALIBRATED_SEEDS
    done = [0]  # runs so far (the progress line's estimate: a bracket without a crossing ends early)
    # (the MPC's calibration seeds at the force found are among the comparison's: run once)
    cache: dict[tuple[str, float, float, int], float] = {}

    def rmse(c: str, period: float, frac: float, k: int) -> float:
        key = (c, period, frac, k)
        if key in cache:
            return cache[key]
        mission = sweep_mission(sine, vehicle, period, frac)
        options = RunOptions(controller=c, disturbance=True, seed=seed + k, duration_s=duration_s,
                             theta_tilde=False)  # fmt: skip
        value = cache[key] = float(run_mission(mission, options, vehicle).metrics["rmse"]["x"])
        done[0] += 1
        if progress is not None:
            progress("calibrated disturbance", min(done[0] / (per_period * len(SWEEP_PERIODS_S)), 0.999))
        return value

    def mpc_x(period: float, frac: float) -> float:
        mean = float(np.mean([rmse("mpc", period, frac, k) for k in range(CALIBRATION_SEEDS)]))
        return mean / free_mpc_rmse

    out: list[dict[str, Any]] = []
    for period in SWEEP_PERIODS_S:
        lo, hi = CALIBRATION_BRACKET
        frac, trace = bisect_crossing(
            functools.partial(mpc_x, period), lo, hi, CALIBRATION_TARGET_X, CALIBRATION_TOL
        )
        row: dict[str, Any] = {
            "period_s": period,
            "target_x": CALIBRATION_TARGET_X,
            "calibration_seeds": list(range(seed, seed + CALIBRATION_SEEDS)),
            "trace": [[x, fx] for x, fx in trace],
            "force_fraction": frac,
        }
        if frac is not None:
            row["force_n"] = frac * bound
            mission = sweep_mission(sine, vehicle, period, frac)
            row["pose_equivalent_m"] = float(mission.disturbance.pose_amplitude[0])
            row["mpc_x_calibration"] = dict(trace)[frac]
            row["seeds"] = list(range(seed, seed + CALIBRATED_SEEDS))
            row["rmse"] = {
                c: [rmse(c, period, frac, k) for k in range(CALIBRATED_SEEDS)] for c in controllers
            }
        out.append(row)
        if progress is not None and len(out) == len(SWEEP_PERIODS_S):
            progress("calibrated disturbance", 1.0)
        _log.info("calibrated %g s: fraction %s, %s", period, frac,
                  {c: np.mean(v) for c, v in row.get("rmse", {}).items()})  # fmt: skip
    return out


def _ffampc_best_seeds(rmse: Mapping[str, np.ndarray]) -> int:
    """In how many seeds FF-AMPC's RMSE is the lowest of the three controllers'."""
    n = len(rmse["ffampc"])
    return sum(min(("ffampc", "mpc", "pid"), key=lambda c: float(rmse[c][k])) == "ffampc" for k in range(n))


def _free_sine_rmse(runs: PaperRuns) -> dict[str, float]:
    """The disturbance-free sine's surge RMSE per controller (what the disturbed ones are divided by)."""
    return {c: runs.runs[("sine-free", c)].metrics["rmse"]["x"] for (k, c) in runs.runs if k == "sine-free"}


def _calibrated_summary(runs: PaperRuns) -> list[dict[str, Any]]:
    free = _free_sine_rmse(runs)
    out = []
    for cell in runs.calibrated:
        row = dict(cell)
        rm = {c: np.asarray(v) for c, v in cell.get("rmse", {}).items()}
        if rm:
            row["mean"] = {c: float(v.mean()) for c, v in rm.items()}
            row["lowest"] = min(row["mean"], key=lambda c: row["mean"][c])
            row["increase_x_vs_free"] = {c: row["mean"][c] / free[c] for c in rm if free.get(c)}
            if {"ffampc", "mpc", "pid"} <= set(rm):
                row["ffampc_best_seeds"] = _ffampc_best_seeds(rm)
                row["mean_reduction_pct"] = {
                    "vs_pid": _reduction_pct(row["mean"]["ffampc"], row["mean"]["pid"]),
                    "vs_mpc": _reduction_pct(row["mean"]["ffampc"], row["mean"]["mpc"]),
                }
        out.append(row)
    return out


def _sweep_summary(runs: PaperRuns) -> list[dict[str, Any]]:
    out = []
    free = _free_sine_rmse(runs)
    for cell in runs.sweep:
        rm = {c: np.asarray(v) for c, v in cell["rmse"].items()}
        row = {k: v for k, v in cell.items() if k != "rmse"}
        row["rmse"] = {c: v.tolist() for c, v in rm.items()}
        row["mean"] = {c: float(v.mean()) for c, v in rm.items()}
        row["std"] = {c: float(v.std(ddof=1)) if len(v) > 1 else 0.0 for c, v in rm.items()}
        row["lowest"] = min(row["mean"], key=lambda c: row["mean"][c])
        if {"ffampc", "mpc", "pid"} <= set(rm):
            row["ffampc_best_seeds"] = _ffampc_best_seeds(rm)
        row["increase_x_vs_free"] = {c: row["mean"][c] / free[c] for c in rm if free.get(c)}
        out.append(row)
    return out


# ---------------------------------------------------------------- derived figures


def yaw_step_metrics(result: RunResult) -> dict[str, float]:
    """The pool experiment's figures for a yaw-step run (definitions in the report)."""
    rec = result.record
    e = tracking_error(rec.eta, rec.eta_ref, (5,))[:, 0]
    step = abs(float(e[0])) or math.pi / 4
    t = rec.t_s
    k13 = int(np.searchsorted(t, YAW_WINDOW_S))
    k13 = min(k13, len(t) - 1)
    frac = 1.0 - abs(float(e[k13])) / step
    band = 0.05 * step
    in_band = np.abs(e[: k13 + 1]) <= band
    m = result.metrics
    return {
        "converged_13s_pct": 100.0 * max(0.0, min(1.0, frac)),
        "time_in_band_13s_pct": 100.0 * float(np.mean(in_band)),
        "rmse_deg": math.degrees(m["rmse"]["yaw"]),
        "rmse_after_settling_deg": math.degrees(m["rmse_after_settling"]["yaw"]),
        "oscillation_deg": math.degrees(m["oscillation"]["yaw"]),
        "settling_time_s": m["settling_time_s"]["yaw"]["time_s"],
        "settling_band": m["settling_time_s"]["yaw"]["band"],
    }


#: Where Table III's sine RMSE is also split (s): the start, where the reference sets off at its
#: full speed (0.094 m/s) with the vehicle at rest, against the tracking after it. Ours (measured
#: 2026-12-25, seed 0, disturbed): the first 5 s hold 90 % of FF-AMPC's squared error, 95 % of the
#: MPC's (PID's: 47 %), so the whole-run figure of the cascades mostly ranks their start.
START_WINDOW_S: float = 5.0


def rmse_split(t_s: NDArray[np.float64], error: NDArray[np.float64], split_s: float) -> dict[str, float]:
    """RMSE of ``error`` before ``split_s`` and from it on, and the share of the squared error before it.

    A window without samples has NaN RMSE; the share is NaN when the error is zero throughout.
    """
    t = np.asarray(t_s, dtype=np.float64)
    e2 = np.asarray(error, dtype=np.float64) ** 2
    if t.shape != e2.shape:
        raise ValueError(f"t_s and error differ in shape: {t.shape} vs {e2.shape}")
    early = t < split_s
    total = float(e2.sum())

    def rms(mask: NDArray[np.bool_]) -> float:
        return float(np.sqrt(e2[mask].mean())) if mask.any() else math.nan

    return {
        "split_s": float(split_s),
        "start": rms(early),
        "after_start": rms(~early),
        "start_share_of_squared_error": float(e2[early].sum()) / total if total > 0 else math.nan,
    }


def _sine_split(result: RunResult) -> dict[str, float]:
    rec = result.record  # the error metrics["rmse"]["x"] is of
    return rmse_split(rec.t_s, tracking_error(rec.eta, rec.eta_ref, (0,))[:, 0], START_WINDOW_S)


def _reduction_pct(ours: float, theirs: float) -> float:
    return 100.0 * (1.0 - ours / theirs) if theirs > 0 else math.nan


def summarize(runs: PaperRuns) -> dict[str, Any]:
    """The tables and the must-show checks as one JSON-ready mapping."""
    r = runs.runs
    ctrls = sorted({c for _, c in r}, key=CONTROLLERS.index)
    out: dict[str, Any] = {"seed": runs.seed, "duration_override_s": runs.duration_override_s}
    t3: dict[str, Any] = {}
    for c in ctrls:
        t3[c] = {
            "free": r[("sine-free", c)].metrics["rmse"]["x"] if ("sine-free", c) in r else math.nan,
            "disturbed": r[("sine-disturbed", c)].metrics["rmse"]["x"]
            if ("sine-disturbed", c) in r
            else math.nan,
            "split": {
                label: _sine_split(r[(key, c)])
                for key, label in (("sine-free", "free"), ("sine-disturbed", "disturbed"))
                if (key, c) in r
            },
        }
    out["table3"] = t3
    if {"ffampc", "mpc", "pid"} <= set(ctrls):
        ff, mpc, pid = (t3[c]["disturbed"] for c in ("ffampc", "mpc", "pid"))
        out["table3_reduction_pct"] = {"vs_pid": _reduction_pct(ff, pid), "vs_mpc": _reduction_pct(ff, mpc)}
        out["table3_mpc_increase_x"] = t3["mpc"]["disturbed"] / t3["mpc"]["free"]
    if runs.sine_seed_rmse:
        seeds = {c: np.asarray(v) for c, v in runs.sine_seed_rmse.items()}
        n = min(len(v) for v in seeds.values())
        out["table3_seeds"] = {
            "seeds": list(range(runs.seed, runs.seed + n)),
            "rmse": {c: v[:n].tolist() for c, v in seeds.items()},
            "mean": {c: float(v[:n].mean()) for c, v in seeds.items()},
            "std": {c: float(v[:n].std(ddof=1)) if n > 1 else 0.0 for c, v in seeds.items()},
        }
        if {"ffampc", "mpc", "pid"} <= set(seeds):
            best = [min(("ffampc", "mpc", "pid"), key=lambda c: float(seeds[c][k])) for k in range(n)]
            out["table3_seeds"]["ffampc_best_count"] = sum(b == "ffampc" for b in best)
            out["table3_seeds"]["mean_reduction_pct"] = {
                "vs_pid": _reduction_pct(float(seeds["ffampc"][:n].mean()), float(seeds["pid"][:n].mean())),
                "vs_mpc": _reduction_pct(float(seeds["ffampc"][:n].mean()), float(seeds["mpc"][:n].mean())),
            }
    dofs4 = ("z", "roll", "pitch", "yaw")
    t4: dict[str, Any] = {
        "settling_time_s": {},
        "settling_band": {},
        "rmse": {},
        "rmse_after_settling": {},
        "oscillation": {},
        "steady_state_error": {},
        "settled_within": {},
    }
    for c in ctrls:
        m = r[("depth-orientation", c)].metrics
        t4["settling_time_s"][c] = [m["settling_time_s"][d]["time_s"] for d in dofs4]
        t4["settling_band"][c] = [m["settling_time_s"][d]["band"] for d in dofs4]
        t4["rmse"][c] = [m["rmse"][d] for d in dofs4]
        t4["rmse_after_settling"][c] = [m["rmse_after_settling"][d] for d in dofs4]
        t4["oscillation"][c] = [m["oscillation"][d] for d in dofs4]
        t4["steady_state_error"][c] = [m["steady_state_error"][d] for d in dofs4]
        t4["settled_within"][c] = {d: m["settled_within"][d] for d in dofs4}
        t4.setdefault("steady_state_max_pct", {})[c] = [
            100.0 * m["steady_state_max"][d] / m["settling_scale"][d] for d in dofs4
        ]
    out["table4"] = t4
    out["yaw_step"] = {c: yaw_step_metrics(r[("yaw-step", c)]) for c in ctrls}
    out["theta_tilde_norm"] = {
        f"{key}/{c}": r[(key, c)].metrics["theta_tilde_norm"]
        for key, c in r
        if c in ("ffampc", "mpc") and r[(key, c)].metrics["theta_tilde_norm"] is not None
    }
    out["adaptation"] = {
        f"{key}/{c}": r[(key, c)].metrics["adaptation"]
        for key, c in r
        if c == "ffampc" and r[(key, c)].metrics.get("adaptation") is not None
    }
    out["theta_tilde_rel"] = {
        f"{key}/{c}": r[(key, c)].metrics.get("theta_tilde_rel")
        for key, c in r
        if c in ("ffampc", "mpc") and r[(key, c)].metrics.get("theta_tilde_rel") is not None
    }
    out["wall_s"] = {f"{key}/{c}": res.wall_s for (key, c), res in r.items()}
    out["solve_time_us"] = {f"{key}/{c}": res.metrics["solve_time_us"] for (key, c), res in r.items()}
    out["step_time_us"] = {f"{key}/{c}": res.metrics["step_time_us"] for (key, c), res in r.items()}
    out["allocation_time_us"] = {
        f"{key}/{c}": res.metrics["allocation_time_us"] for (key, c), res in r.items()
    }
    out["composites"] = {
        name: {
            "rmse": r[(name, COMPOSITE_CONTROLLER)].metrics["rmse"],
            "max_abs_error_after_10s": _max_error_after(r[(name, COMPOSITE_CONTROLLER)], 10.0),
            "saturated_fraction": r[(name, COMPOSITE_CONTROLLER)].metrics["saturated_fraction"],
        }
        for name in COMPOSITES
        if (name, COMPOSITE_CONTROLLER) in r
    }
    out["disturbance_sweep"] = _sweep_summary(runs)
    out["calibrated_disturbance"] = _calibrated_summary(runs)
    out["checks"] = _checks(out, ctrls)
    return out


def _max_error_after(result: RunResult, t0_s: float) -> dict[str, float]:
    rec = result.record
    e = tracking_error(rec.eta, rec.eta_ref, result.mission.dofs)
    late = rec.t_s >= t0_s
    if not np.any(late):
        return {DOF_NAMES[d]: math.nan for d in result.mission.dofs}
    m = np.abs(e[late]).max(axis=0)
    return {DOF_NAMES[d]: float(m[j]) for j, d in enumerate(result.mission.dofs)}


def _calibrated_check(cal: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
    """The calibrated disturbance's check: FF-AMPC lowest at every period (None: not run).

    Every period counts: one where no force was found (nothing compared there) is not a pass."""
    if not cal:
        return None
    parts = []
    for c in cal:
        if "mean_reduction_pct" in c:
            parts.append(
                f"{c['period_s']:g} s ({_f(c['force_n'], 3)} N): lowest {LABEL[c['lowest']]}, "
                f"FF-AMPC {_f(c['mean_reduction_pct']['vs_mpc'], 3)} % below the MPC, "
                f"{_f(c['mean_reduction_pct']['vs_pid'], 3)} % below PID"
            )
        else:
            parts.append(f"{c['period_s']:g} s: not compared ({_no_crossing_text(c)})")
    return {
        "claim": "sine with the disturbance calibrated on the paper's MPC x4.8, at every period "
        "of the sweep: FF-AMPC's mean RMSE below MPC's and PID's",
        "pass": all(c.get("lowest") == "ffampc" for c in cal),
        "measured": "; ".join(parts),
    }


def _checks(s: Mapping[str, Any], ctrls: Sequence[str]) -> list[dict[str, Any]]:
    checks: list[dict[str, Any]] = []
    if {"ffampc", "mpc", "pid"} <= set(ctrls):
        t3 = s["table3"]
        ff = t3["ffampc"]["disturbed"]
        ok = ff < t3["mpc"]["disturbed"] and ff < t3["pid"]["disturbed"]
        red = s["table3_reduction_pct"]
        cells = s.get("disturbance_sweep") or []
        if cells:
            wins = [c for c in cells if c["lowest"] == "ffampc"]
            checks.append(
                {
                    "claim": "sine with disturbance, every cell of the size/frequency sweep: FF-AMPC's mean "
                    "RMSE below MPC's and PID's",
                    "pass": len(wins) == len(cells),
                    "measured": f"lowest in {len(wins)} of {len(cells)} cells ("
                    + ", ".join(f"{c['period_s']:g} s x{c['force_fraction']:g}" for c in wins)
                    + ")",
                }
            )
        calibrated = _calibrated_check(s.get("calibrated_disturbance") or [])
        if calibrated is not None:
            checks.append(calibrated)
        checks.append(
            {
                "claim": "sine with disturbance: FF-AMPC RMSE below MPC's and PID's",
                "pass": bool(ok),
                "measured": f"FF-AMPC {ff:.4f} m, MPC {t3['mpc']['disturbed']:.4f} m, "
                f"PID {t3['pid']['disturbed']:.4f} m; "
                f"reduction {red['vs_pid']:.1f} % vs PID (paper 69.6 %), {red['vs_mpc']:.1f} % vs MPC "
                f"(paper 68.5 %)",
            }
        )
    if "ffampc" in ctrls:
        sw = s["table4"]["settled_within"]["ffampc"]
        pct = dict(
            zip(("z", "roll", "pitch", "yaw"), s["table4"]["steady_state_max_pct"]["ffampc"], strict=True)
        )
        checks.append(
            {
                "claim": "depth-orientation, FF-AMPC: depth stays within 2 % of its initial error over "
                "the last 20 % of the run",
                "pass": bool(pct["z"] <= 2.0),
                "measured": f"max |depth error| there = {_f(pct['z'], 3)} % of 0.25 m; the 2 % band is held "
                f"from t = {_f(sw['z']['0.02'])} s (5 % from {_f(sw['z']['0.05'])} s)",
            }
        )
        checks.append(
            {
                "claim": "depth-orientation, FF-AMPC: roll, pitch and yaw stay within 5 % of their initial "
                "errors over the last 20 % of the run",
                "pass": bool(all(pct[d] <= 5.0 for d in ("roll", "pitch", "yaw"))),
                "measured": ", ".join(
                    f"{d} max {_f(pct[d], 3)} % (5 % band held from t = {_f(sw[d]['0.05'])} s)"
                    for d in ("roll", "pitch", "yaw")
                ),
            }
        )
        for key in ("sine-disturbed", "depth-orientation", "yaw-step", "sway-pitch"):
            th = s["theta_tilde_norm"].get(f"{key}/ffampc")
            if th is None:
                continue
            checks.append(
                {
                    "claim": f"{key}, FF-AMPC: the Theta-tilde norm is ultimately bounded (final-quarter max "
                    "not above the quarter before beyond what the moving target explains, finite)",
                    "pass": bool(th["bounded"]),
                    "measured": f"initial {_f(th['initial'])}, max {_f(th['max'])}, previous-quarter bound "
                    f"{_f(th['previous_bound'])}, final-quarter bound {_f(th['final_bound'])}, "
                    f"target-motion slack {_f(th.get('target_motion_slack'), 2)}",
                }
            )
    return checks


def _isnan(x: Any) -> bool:
    return x is None or (isinstance(x, float) and math.isnan(x))


def _f(x: Any, digits: int = 4) -> str:
    if _isnan(x):
        return "NaN"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return str(x)


# ---------------------------------------------------------------- figures


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_run(result: RunResult, out_dir: Path) -> list[Path]:
    """PNGs of one run: tracking per DOF, actuators, and the Theta-tilde norm if recorded."""
    plt = _plt()
    out_dir.mkdir(parents=True, exist_ok=True)
    rec = result.record
    stem = f"{result.mission.name}_{result.options.controller}"
    dofs = result.mission.dofs
    paths: list[Path] = []
    fig, axes = plt.subplots(len(dofs), 1, figsize=(8, 1.9 * len(dofs) + 0.6), sharex=True, squeeze=False)
    for ax, d in zip(axes[:, 0], dofs, strict=True):
        ax.plot(rec.t_s, rec.eta_ref[:, d], "k--", lw=1.0, label="reference")
        ax.plot(rec.t_s, rec.eta[:, d], lw=1.2, label=LABEL.get(result.options.controller, "measured"))
        ax.set_ylabel(f"{DOF_NAMES[d]} ({'m' if d < 3 else 'rad'})")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("t (s)")
    fig.suptitle(f"{result.mission.name}, {LABEL.get(result.options.controller, result.options.controller)}")
    fig.tight_layout()
    paths.append(out_dir / f"{stem}_tracking.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(8, 6.5), sharex=True)
    axes[0].plot(rec.t_s, rec.force_n)
    axes[0].set_ylabel("force (N)")
    axes[1].plot(rec.t_s, np.degrees(rec.angle_rad))
    axes[1].set_ylabel("tilt (deg)")
    axes[2].plot(rec.t_s, rec.esc_pwm_us)
    axes[2].set_ylabel("ESC PWM (us)")
    axes[2].set_xlabel("t (s)")
    axes[0].legend(["1 left", "2 right", "3 front", "4 rear"], fontsize=8, ncol=4)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(out_dir / f"{stem}_actuators.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    if np.any(np.isfinite(rec.theta_tilde_norm)):
        fig, ax = plt.subplots(figsize=(8, 3))
        ax.plot(rec.t_s, rec.theta_tilde_norm)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("||Theta - Theta_hat||_F (law coords)")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        paths.append(out_dir / f"{stem}_theta_tilde.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths


def _paper_figures(runs: PaperRuns, out_dir: Path) -> list[Path]:
    plt = _plt()
    r = runs.runs
    ctrls = sorted({c for _, c in r}, key=CONTROLLERS.index)
    paths: list[Path] = []

    # Fig. 7 kind: sine tracking (a) without, (b) with disturbance; errors below (curves overlap)
    fig, axes = plt.subplots(2, 2, figsize=(11, 6), sharex=True)
    for col, (key, title) in enumerate(
        (("sine-free", "(a) without disturbance"), ("sine-disturbed", "(b) with disturbance"))
    ):
        first = r[(key, ctrls[0])].record
        axes[0, col].plot(first.t_s, first.eta_ref[:, 0], "k--", lw=1.0, label="reference")
        for c in ctrls:
            rec = r[(key, c)].record
            axes[0, col].plot(rec.t_s, rec.eta[:, 0], lw=1.1, label=LABEL[c])
            axes[1, col].plot(rec.t_s, 100.0 * (rec.eta[:, 0] - rec.eta_ref[:, 0]), lw=1.0, label=LABEL[c])
        axes[0, col].set_title(title, fontsize=10)
        axes[1, col].set_xlabel("t (s)")
        for row in (0, 1):
            axes[row, col].grid(alpha=0.3)
    axes[0, 0].set_ylabel("x (m)")
    axes[1, 0].set_ylabel("x error (cm)")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    paths.append(out_dir / "fig_sine_tracking.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    # Fig. 8 kind: norm of the estimation error
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.6), sharex=True)
    for key in ("sine-disturbed", "depth-orientation", "yaw-step"):
        for c in ("ffampc", "mpc"):
            if (key, c) in r and np.any(np.isfinite(r[(key, c)].record.theta_tilde_norm)):
                rec = r[(key, c)].record
                style = {"lw": 1.1, "ls": "-" if c == "ffampc" else ":", "label": f"{key}, {LABEL[c]}"}
                axes[0].plot(rec.t_s, rec.theta_tilde_norm, **style)
                if rec.theta_tilde_rel is not None:
                    axes[1].plot(rec.t_s, rec.theta_tilde_rel, **style)
    axes[0].set_ylabel("||Theta - Theta_hat||_F (law coords)")
    axes[1].set_ylabel("relative (per block)")
    axes[1].set_xlabel("t (s)")
    axes[0].set_title("Inner-model estimation error (MPC: its fixed biased model)", fontsize=10)
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    paths.append(out_dir / "fig_theta_tilde_norm.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    # Fig. 9 kind: depth-orientation, every controller
    fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
    for ax, d in zip(axes.ravel(), (2, 3, 4, 5), strict=True):
        first = r[("depth-orientation", ctrls[0])].record
        ax.plot(first.t_s, first.eta_ref[:, d], "k--", lw=1.0, label="reference")
        for c in ctrls:
            rec = r[("depth-orientation", c)].record
            ax.plot(rec.t_s, rec.eta[:, d], lw=1.1, label=LABEL[c])
        ax.set_ylabel(f"{DOF_NAMES[d]} ({'m' if d < 3 else 'rad'})")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    axes[1, 0].set_xlabel("t (s)")
    axes[1, 1].set_xlabel("t (s)")
    fig.suptitle("Depth-orientation: (a) depth, (b) roll, pitch, yaw", fontsize=10)
    fig.tight_layout()
    paths.append(out_dir / "fig_depth_orientation.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    # Fig. 10 kind: yaw step, (b) FF-AMPC, (c) PID (MPC beside)
    fig, axes = plt.subplots(len(ctrls), 1, figsize=(8, 2.4 * len(ctrls)), sharex=True, squeeze=False)
    for ax, c in zip(axes[:, 0], ctrls, strict=True):
        rec = r[("yaw-step", c)].record
        ax.plot(rec.t_s, np.degrees(rec.eta_ref[:, 5]), "k--", lw=1.0, label="target")
        ax.plot(rec.t_s, np.degrees(rec.eta[:, 5]), lw=1.2, label=LABEL[c])
        ax.axvline(YAW_WINDOW_S, color="grey", lw=0.8, ls=":")
        ax.set_ylabel("yaw (deg)")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    fig.suptitle("Yaw step 0 -> 45 deg (simulated pool experiment)", fontsize=10)
    fig.tight_layout()
    paths.append(out_dir / "fig_yaw_step.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    # combined motion kind: linear distance (left axis) and angle (right axis), simulated
    if ("surge-roll", COMPOSITE_CONTROLLER) in r and ("sway-pitch", COMPOSITE_CONTROLLER) in r:
        fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
        for ax, name, lin, ang in zip(axes, ("surge-roll", "sway-pitch"), (0, 1), (3, 4), strict=True):
            rec = r[(name, COMPOSITE_CONTROLLER)].record
            ax.plot(rec.t_s, rec.eta_ref[:, lin], "k--", lw=0.9)
            ax.plot(rec.t_s, rec.eta[:, lin], "C0", lw=1.2, label=f"{DOF_NAMES[lin]} (m)")
            ax.set_ylabel(f"{DOF_NAMES[lin]} (m)", color="C0")
            ax2 = ax.twinx()
            ax2.plot(rec.t_s, np.degrees(rec.eta_ref[:, ang]), "k:", lw=0.9)
            ax2.plot(rec.t_s, np.degrees(rec.eta[:, ang]), "C3", lw=1.2)
            ax2.set_ylabel(f"{DOF_NAMES[ang]} (deg)", color="C3")
            ax.set_xlabel("t (s)")
            ax.set_title(f"{name} (FF-AMPC, simulated; dashed: reference)", fontsize=9)
            ax.grid(alpha=0.3)
        fig.tight_layout()
        paths.append(out_dir / "fig_combined_motion.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)
    if ("helix", COMPOSITE_CONTROLLER) in r and ("spiral", COMPOSITE_CONTROLLER) in r:
        fig = plt.figure(figsize=(11, 4.2))
        for i, name in enumerate(("helix", "spiral")):
            rec = r[(name, COMPOSITE_CONTROLLER)].record
            ax = fig.add_subplot(1, 2, i + 1, projection="3d")
            ax.plot(
                rec.eta_ref[:, 1], rec.eta_ref[:, 0], -rec.eta_ref[:, 2], "k--", lw=0.9, label="reference"
            )
            ax.plot(rec.eta[:, 1], rec.eta[:, 0], -rec.eta[:, 2], "C0", lw=1.2, label="FF-AMPC")
            ax.set_xlabel("east y (m)")
            ax.set_ylabel("north x (m)")
            ax.set_zlabel("up -z (m)")
            ax.set_title(name, fontsize=9)
            ax.legend(fontsize=7)
        fig.tight_layout()
        paths.append(out_dir / "fig_helix_spiral.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)
    return paths


# ---------------------------------------------------------------- report


def _scenario_text(mission: Mission, runs: PaperRuns, vehicle: VehicleDescription) -> str:
    model = plant_model(vehicle, neutral_buoyancy=True)
    d = mission.disturbance
    amp = wave_amplitude_from_pose(model, d.pose_amplitude, d.period_s)
    dur = runs.duration_override_s or mission.duration_s
    ref0, _ = mission.reference(0.0)
    err0 = mission.initial.eta - ref0
    lines = [
        f"- **{mission.name}** ({mission.description}): DOF {', '.join(mission.dof_names)}; "
        f"{dur:g} s at {mission.control_rate_hz:g} Hz control, 1 kHz plant; seed {runs.seed}.",
        f"  - initial pose eta(0) = {_vec(mission.initial.eta)}, initial error = {_vec(err0)}; "
        f"controller reset with {100 * mission.initial.controller_error:g} % extra initial error "
        f"(eta_c(0) = {_vec(mission.controller_initial_eta())}).",
        f"  - disturbance (when on): pose amplitude eta_e = {_vec(d.pose_amplitude)} (m, rad), periods "
        f"{_vec(d.period_s)} s, applied as body wave forces/moments of amplitude {_vec(amp, 3)} (N, N m), "
        f"seeded phases; constant current {_vec(d.current_ned_m_s)} m/s.",
        f"  - model bias of the MPC and FF-AMPC initial inner model: {mission.model_error_pct:g} % "
        "(M x (1 + e), D_lin x (1 - e)).",
    ]
    return "\n".join(lines)


def _vec(v: Any, digits: int = 4) -> str:
    return "[" + ", ".join(f"{float(x):.{digits}g}" for x in np.asarray(v).ravel()) + "]"


def _table3(s: Mapping[str, Any], ctrls: Sequence[str]) -> list[str]:
    rows = [
        "| Method | ours, disturbance-free (m) | paper | ours, with disturbance (m) | paper |",
        "|---|---|---|---|---|",
    ]
    for c in ctrls:
        p = PAPER["table3"][c]
        o = s["table3"][c]
        rows.append(f"| {LABEL[c]} | {_f(o['free'])} | {p[0]} | {_f(o['disturbed'])} | {p[1]} |")
    if "table3_reduction_pct" in s:
        red = s["table3_reduction_pct"]
        rows.append("")
        rows.append(
            f"With disturbance, FF-AMPC's RMSE is {_f(red['vs_pid'], 3)} % below PID's (paper 69.6 %) and "
            f"{_f(red['vs_mpc'], 3)} % below MPC's (paper 68.5 %). MPC's RMSE grows "
            f"x{_f(s['table3_mpc_increase_x'], 3)} with the disturbance (paper x4.8)."
        )
    rows.extend(_table3_split(s, ctrls))
    return rows


def _table3_split(s: Mapping[str, Any], ctrls: Sequence[str]) -> list[str]:
    """Table III's runs split at START_WINDOW_S: the start against the tracking after it."""
    splits = {c: s["table3"][c].get("split") or {} for c in ctrls}
    if not any(splits.values()):
        return []
    cut = next(part["split_s"] for split in splits.values() for part in split.values())
    rows = [
        "",
        f"The same runs split at {cut:g} s. The reference sets off at its full speed with the vehicle at "
        f"rest, so the first {cut:g} s are a start transient the disturbance does not cause; after them the "
        "vehicle tracks the moving reference under the wave:",
        "",
        f"| Method | free: first {cut:g} s (m) | free: after (m) | disturbed: first {cut:g} s (m) "
        f"| disturbed: after (m) | disturbed: share of the squared error in the first {cut:g} s |",
        "|---|---|---|---|---|---|",
    ]
    for c in ctrls:
        free, dist = splits[c].get("free", {}), splits[c].get("disturbed", {})
        share = dist.get("start_share_of_squared_error", math.nan)
        share_txt = "NaN" if _isnan(share) else f"{_f(100.0 * share, 3)} %"
        rows.append(
            f"| {LABEL[c]} | {_f(free.get('start', math.nan))} | {_f(free.get('after_start', math.nan))} "
            f"| {_f(dist.get('start', math.nan))} | {_f(dist.get('after_start', math.nan))} "
            f"| {share_txt} |"
        )
    after = {c: splits[c].get("disturbed", {}).get("after_start", math.nan) for c in ctrls}
    finite = {c: v for c, v in after.items() if not _isnan(v)}
    if finite:
        best = min(finite, key=lambda c: finite[c])
        rows.append("")
        rows.append(
            f"After the start, with the disturbance, the lowest RMSE is {LABEL[best]}'s"
            + (
                f"; FF-AMPC's is {_f(100.0 * (finite['ffampc'] / finite[best] - 1.0), 3)} % above it."
                if best != "ffampc" and "ffampc" in finite and finite[best] > 0.0
                else "."
            )
        )
    return rows


def _table3_seeds(s: Mapping[str, Any], ctrls: Sequence[str]) -> list[str]:
    ts = s.get("table3_seeds")
    if not ts:
        return []
    seeds = ts["seeds"]
    rows = [
        "",
        f"Disturbed sine over {len(seeds)} seeds ({seeds[0]}..{seeds[-1]}, other disturbance phases), "
        "RMSE mean +- sd (m): "
        + ", ".join(f"{LABEL[c]} {_f(ts['mean'][c])} +- {_f(ts['std'][c], 2)}" for c in ctrls)
        + ".",
    ]
    if "ffampc_best_count" in ts:
        red = ts["mean_reduction_pct"]
        rows[-1] += (
            f" FF-AMPC has the lowest RMSE in {ts['ffampc_best_count']} of {len(seeds)} seeds; mean "
            f"reduction {_f(red['vs_pid'], 3)} % vs PID, {_f(red['vs_mpc'], 3)} % vs MPC."
        )
    return rows


def _sweep_section(s: Mapping[str, Any], ctrls: Sequence[str]) -> list[str]:
    cells = s.get("disturbance_sweep") or []
    rows = [
        "The paper's sine task has \"a high-frequency sine wave added as a disturbance\" ([paper] IV-A-1) "
        "and gives neither its size, its frequency nor where it enters; only the depth-orientation task "
        "gives a size, \"a sine disturbance with a peak value of eta_e = [0.05 m, 0.05 rad, 0.05 rad, "
        "0.05 rad]\" ([paper] IV-A-2), again without a frequency. Our reading: eta_e is the peak pose "
        "excursion the disturbance would cause on the uncontrolled vehicle, applied as a body wave force "
        "A sin(w t + phase) with A = eta_e |-M w^2 + j D_lin w| (a physical push the controller can act "
        "against, not an offset added to the measured pose, which no controller could remove). The "
        "shipped sine task reuses eta_e = 0.05 m on surge at a 4 s period (about 0.38 of the surge force "
        "bound). Since the size and the frequency are open, the sweep below runs the sine task for "
        "surge force amplitudes of 0.4, 0.8 and 1.2 times the 1-DOF surge bound at periods of 4, 2 and "
        "1 s (against the 20 s reference), each over several seeds (disturbance phases); nothing else "
        "changes (same missions, controllers, gains).",
        "",
    ]
    if not cells:
        return rows
    rows += [
        "| period (s) | force amplitude (N, x bound) | pose-equivalent eta_e (m) | "
        + " | ".join(f"{LABEL[c]} RMSE mean +- sd (m)" for c in ctrls)
        + " | lowest mean | FF-AMPC lowest in seeds | MPC x vs disturbance-free |",
        "|---|---|---|" + "---|" * len(ctrls) + "---|---|---|",
    ]
    for cell in cells:
        best = cell.get("ffampc_best_seeds")
        best_txt = "-" if best is None else f"{best} of {len(cell['seeds'])}"
        mpc_x = cell["increase_x_vs_free"].get("mpc")
        mpc_txt = "-" if mpc_x is None else "x" + _f(mpc_x, 3)
        rows.append(
            f"| {cell['period_s']:g} | {_f(cell['force_n'], 3)} ({cell['force_fraction']:g}) "
            f"| {_f(cell['pose_equivalent_m'], 3)} | "
            + " | ".join(f"{_f(cell['mean'][c], 3)} +- {_f(cell['std'][c], 2)}" for c in ctrls)
            + f" | {LABEL[cell['lowest']]} | {best_txt} | {mpc_txt} |"
        )
    rows.append("")
    if {"ffampc", "mpc", "pid"} <= set(ctrls):
        wins = [c for c in cells if c["lowest"] == "ffampc"]
        where = ", ".join(f"{c['period_s']:g} s x{c['force_fraction']:g}" for c in wins) or "none"
        rows.append(
            f"FF-AMPC has the lowest mean RMSE in {len(wins)} of {len(cells)} cells ({where}). "
            + "The paper's claim (FF-AMPC below MPC and PID with disturbance) holds "
            + (
                "in every cell of the sweep."
                if len(wins) == len(cells)
                else "only in part of the sweep, not for every size and frequency."
                if wins
                else "in no cell of the sweep."
            )
        )
        mx = [c["increase_x_vs_free"]["mpc"] for c in cells if "mpc" in c["increase_x_vs_free"]]
        if mx:
            rows.append(
                f"MPC's RMSE with the disturbance is x{_f(min(mx), 3)} to x{_f(max(mx), 3)} its "
                "disturbance-free RMSE across the sweep (paper x4.8 for its unstated disturbance)."
            )
    return rows


def _no_crossing_text(cell: Mapping[str, Any]) -> str:
    """Why a calibration period has no force: the bracket's end values (or the NaN) from its trace."""
    trace = cell.get("trace") or []
    nan = [x for x, fx in trace if _isnan(fx)]
    if nan:
        return f"the MPC's ratio was NaN at {_f(nan[0], 3)} x the bound"
    ends = ", ".join(f"x{_f(fx, 3)} at {_f(x, 3)} x the bound" for x, fx in trace[:2])
    return f"the MPC's ratio {ends}: no crossing of x{_f(cell.get('target_x'), 3)} between them"


def _calibrated_section(s: Mapping[str, Any], ctrls: Sequence[str]) -> list[str]:
    cal = s.get("calibrated_disturbance") or []
    rows = [
        "The one number the paper gives about its sine task's disturbance is its effect on the MPC: "
        "\"the RMSE for the MPC increased by 4.8 times compared to the undisturbed case\" ([paper] "
        "IV-A-1). Here, for each period of the sweep, the surge wave force is set by bisection so that "
        f"our MPC baseline's disturbed RMSE (mean over {CALIBRATION_SEEDS} seeds) is "
        f"{CALIBRATION_TARGET_X:g} times its disturbance-free one; FF-AMPC plays no part in choosing it. "
        f"Then every controller runs at that force on {CALIBRATED_SEEDS} seeds. Two limits to how well "
        "the force is set: the MPC's ratio is not smooth in the force (it jumps at small changes of it), "
        "and three seeds are a small sample of the disturbance's phase (the MPC's ratio over the "
        "comparison's seeds is the column beside it).",
        "",
        "| period (s) | force (N, x bound) | pose-equivalent eta_e (m) | MPC x, calibration seeds | "
        "MPC x, comparison seeds | "
        + " | ".join(f"{LABEL[c]} mean RMSE (m)" for c in ctrls)
        + " | lowest mean | FF-AMPC lowest in seeds | FF-AMPC reduction vs MPC / vs PID "
        "(paper 68.5 / 69.6 %) |",
        "|---|---|---|---|---|" + "---|" * len(ctrls) + "---|---|---|",
    ]
    for c in cal:
        if "mean" not in c:
            empty = " |" * (len(ctrls) + 6)
            rows.append(f"| {c['period_s']:g} | not found: {_no_crossing_text(c)} |{empty}")
            continue
        best = c.get("ffampc_best_seeds")
        best_txt = "-" if best is None else f"{best} of {len(c['seeds'])}"
        red = c.get("mean_reduction_pct")
        mpc_x = c.get("increase_x_vs_free", {}).get("mpc")
        rows.append(
            f"| {c['period_s']:g} | {_f(c['force_n'], 3)} ({_f(c['force_fraction'], 3)}) "
            f"| {_f(c['pose_equivalent_m'], 3)} | x{_f(c['mpc_x_calibration'], 3)} | "
            + ("-" if mpc_x is None else f"x{_f(mpc_x, 3)}")
            + " | "
            + " | ".join(_f(c["mean"][k], 4) for k in ctrls)
            + f" | {LABEL[c['lowest']]} | {best_txt} | "
            + ("-" if red is None else f"{_f(red['vs_mpc'], 3)} % / {_f(red['vs_pid'], 3)} %")
            + " |"
        )
    rows.append("")
    if cal and {"ffampc", "mpc", "pid"} <= set(ctrls):
        wins = [f"{c['period_s']:g} s" for c in cal if c.get("lowest") == "ffampc"]
        missing = [f"{c['period_s']:g} s" for c in cal if "lowest" not in c]
        text = (
            f"Plainly: calibrated this way, FF-AMPC has the lowest mean RMSE at {len(wins)} of {len(cal)} "
            f"periods ({', '.join(wins) or 'none'})"
        )
        if missing:
            text += f"; at {', '.join(missing)} no force was found, so nothing was compared there"
        reds = [c["mean_reduction_pct"]["vs_mpc"] for c in cal if "mean_reduction_pct" in c]
        if reds and all(r < 68.5 for r in reds):
            text += ". None of the reductions against the MPC is the paper's 68.5 %"
        rows.append(text + ".")
    return rows


def _table4(s: Mapping[str, Any], ctrls: Sequence[str]) -> list[str]:
    t4 = s["table4"]
    p4 = PAPER["table4"]
    rows = ["| Metric | Method | Depth (ours / paper) | Roll | Pitch | Yaw |", "|---|---|---|---|---|---|"]
    for metric, title in (
        ("settling_time_s", "Settling time (s)"),
        ("rmse", "RMSE, whole run (m, rad)"),
        ("rmse_after_settling", "RMSE after settling (m, rad)"),
        ("oscillation", "Oscillation p-p after settling (m, rad)"),
    ):
        for c in ctrls:
            ours = t4[metric][c]
            paper = p4["rmse" if metric.startswith("rmse") else metric][c]
            cells = []
            for j in range(4):
                o = _f(ours[j])
                if metric == "settling_time_s" and t4["settling_band"][c][j] > 0.05:
                    o += " (10 %)"
                cells.append(f"{o} / {paper[j]}")
            rows.append(f"| {title} | {LABEL[c]} | " + " | ".join(cells) + " |")
    rows.append("")
    rows.append(
        "The paper's Table IV gives one RMSE per DOF without its window; its values (0.5 mm for depth "
        "after a 0.25 m initial error) are only possible after the transient, so both whole-run and "
        "after-settling RMSE are shown against the same paper value. Settling time: first time after "
        "which the error stays within 5 % of the initial error (10 % where 5 % is never held, marked, as "
        "the paper's footnote does for PID)."
    )
    return rows


def _yaw_table(s: Mapping[str, Any], ctrls: Sequence[str]) -> list[str]:
    rows = [
        "| Method | converged at 13 s (ours / paper) | time in 5 % band in 0-13 s | RMSE whole run (deg) | "
        "RMSE after settling (deg) / paper | oscillation p-p after settling (deg) / paper | settling (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in ctrls:
        y = s["yaw_step"][c]
        p = PAPER["yaw_step"].get(c)
        pc = f"{p['converged_13s_pct']} %" if p else "-"
        pr = _f(p["rmse_deg"]) if p else "-"
        po = _f(p["oscillation_deg"]) if p else "-"
        rows.append(
            f"| {LABEL[c]} | {_f(y['converged_13s_pct'], 3)} % / {pc} "
            f"| {_f(y['time_in_band_13s_pct'], 3)} % | {_f(y['rmse_deg'])} "
            f"| {_f(y['rmse_after_settling_deg'])} / {pr} | {_f(y['oscillation_deg'])} / {po} "
            f"| {_f(y['settling_time_s'])} |"
        )
    rows.append("")
    rows.append(
        "Converged at 13 s = 1 - |yaw error(13 s)| / (pi/4), the fraction of the step covered at 13 s (our "
        'reading of the paper\'s "86.7 % convergence within 13 s"; the paper does not define it). The '
        'paper\'s PID RMSE is derived from its "outperforming PID by 68.6 %". Ours is a simulation of '
        "the pool experiment, not the pool."
    )
    return rows


def write_report(runs: PaperRuns, out_dir: Path, vehicle: VehicleDescription | None = None) -> Path:
    """Write ``report.md``, ``results.json`` and the figures to ``out_dir``; the report's path."""
    veh = vehicle or load_vehicle()
    out_dir.mkdir(parents=True, exist_ok=True)
    s = summarize(runs)
    ctrls = sorted({c for _, c in runs.runs}, key=CONTROLLERS.index)
    figs = _paper_figures(runs, out_dir)
    (out_dir / "results.json").write_text(json.dumps(_clean(s), indent=2) + "\n", encoding="utf-8")

    lines = ["# OAT-AUV: the paper's experiments, reproduced offline", ""]
    lines.append(
        "Generated by `oat-hil paper`. Every number here comes from one honest run per (scenario, "
        "controller): shipped missions (`protocol/data/missions/`), shipped controller config "
        "(`groundstation/data/controller.toml`), shipped PID gains, the plant of `hil/` "
        "(6-DOF Fossen model, scaled BlueROV2 coefficients, ESC lag and dead band, servo slew), "
        "perfect state to the controller. Nothing was tuned toward the paper's numbers."
    )
    lines.append("")
    lines.append('## Checks (the issue\'s "must show")')
    lines.append("")
    for ch in s["checks"]:
        lines.append(f"- **{'PASS' if ch['pass'] else 'FALLS SHORT'}**: {ch['claim']}. {ch['measured']}.")
    lines.append("")
    lines.append("## Scenarios")
    lines.append("")
    for name in dict.fromkeys(m for _, m, _ in SCENARIOS):
        lines.append(_scenario_text(runs.missions[name], runs, veh))
    for name in COMPOSITES:
        if name in runs.missions:
            m = runs.missions[name]
            dur = runs.duration_override_s or m.duration_s
            lines.append(
                f"- **{name}** ({m.description}): all six DOF, FF-AMPC only, no disturbance, "
                f"model bias {m.model_error_pct:g} %, {dur:g} s."
            )
    lines.append(
        "- The disturbance's pose amplitude becomes a force: A_i = eta_e,i |-M_ii w^2 + j D_lin,ii w| "
        "(the steady open-loop response of the linearly damped, uncoupled DOF i to that force is a sine "
        "of peak eta_e,i; quadratic damping makes the true open-loop response somewhat smaller)."
    )
    lines.append(
        "- Sine task: the paper gives no amplitude, period or disturbance size; ours are in "
        "`sine.toml`. The yaw step is the pool experiment *simulated*, with the simulation's eta_e as "
        "its disturbance."
    )
    lines.append("")
    lines.append("## Table III: sine tracking RMSE (surge x)")
    lines.append("")
    lines.extend(_table3(s, ctrls))
    lines.extend(_table3_seeds(s, ctrls))
    lines.append("")
    lines.append("## The disturbance: the paper's, ours, and a sweep of its size and frequency")
    lines.append("")
    lines.extend(_sweep_section(s, ctrls))
    lines.append("")
    if s.get("calibrated_disturbance"):
        lines.append("## The disturbance calibrated on the paper's MPC x4.8")
        lines.append("")
        lines.extend(_calibrated_section(s, ctrls))
        lines.append("")
    lines.append("## Table IV: depth-orientation")
    lines.append("")
    lines.extend(_table4(s, ctrls))
    lines.append("")
    sw = s["table4"]["settled_within"]
    lines.append(
        "Bands held to the end of the run (time from which |e| stays within 2 / 5 / 10 % of the "
        "initial error; NaN = not held): "
        + "; ".join(
            f"{LABEL[c]}: "
            + ", ".join(
                f"{d} {_f(sw[c][d]['0.02'])}/{_f(sw[c][d]['0.05'])}/{_f(sw[c][d]['0.1'])} s"
                for d in ("z", "roll", "pitch", "yaw")
            )
            for c in ctrls
        )
        + "."
    )
    lines.append("")
    lines.append("## Pool experiment (simulated): yaw step 0 -> pi/4")
    lines.append("")
    lines.extend(_yaw_table(s, ctrls))
    lines.append("")
    if s["composites"]:
        lines.append("## Composite maneuvers (beyond the paper's simulations), FF-AMPC, all six DOF")
        lines.append("")
        lines.append(
            "| mission | RMSE x, y, z (m) | RMSE roll, pitch, yaw (rad) | max abs error after 10 s "
            "(x y z m; roll pitch yaw rad) | allocation saturated |"
        )
        lines.append("|---|---|---|---|---|")
        for name, c in s["composites"].items():
            rm, mx = c["rmse"], c["max_abs_error_after_10s"]
            lines.append(
                f"| {name} | {', '.join(_f(rm[d], 3) for d in ('x', 'y', 'z'))} "
                f"| {', '.join(_f(rm[d], 3) for d in ('roll', 'pitch', 'yaw'))} "
                f"| {' '.join(_f(mx[d], 3) for d in DOF_NAMES)} | {100 * c['saturated_fraction']:.0f} % |"
            )
        lines.append("")
        lines.append(
            "The pool's surge-roll and sway-pitch runs of the paper are open-ended demonstrations "
            "(no numbers); these are simulated closed-loop versions."
        )
        lines.append("")
    lines.append("## Theta-tilde norm")
    lines.append("")
    lines.append(
        "||Theta - Theta_hat||_F of the inner model [Phi2 Gamma2] in the adaptive law's normalised "
        "coordinates (`CascadeMPC.theta_tilde_norm`, the norm eq. 12 bounds; the physical matrix mixes "
        "units whose entries span 1e-3..1); Theta is the plant's velocity dynamics linearised at the "
        "measured velocity every control step (Coriolis and quadratic damping included, exact ZOH over "
        "the control period, `hil/runner.py`). The MPC's is its fixed biased model against the same truth."
    )
    lines.append("")
    lines.append(
        "| run | initial | max | bound, previous quarter | bound, final quarter | target-motion slack "
        "| not growing | (fixed-target criterion) | relative: initial / final bound |"
    )
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for k, th in s["theta_tilde_norm"].items():
        rel = s["theta_tilde_rel"].get(k)
        rel_txt = f"{_f(rel['initial'])} / {_f(rel['final_bound'])}" if rel else "-"
        lines.append(
            f"| {k} | {_f(th['initial'])} | {_f(th['max'])} | {_f(th['previous_bound'])} | "
            f"{_f(th['final_bound'])} | {_f(th.get('target_motion_slack'), 2)} | {th['bounded']} "
            f"| {th.get('bounded_fixed_target')} | {rel_txt} |"
        )
    lines.append("")
    lines.append(
        "Not growing: final-quarter bound <= 1.05 x the previous quarter's + the target-motion slack. "
        "Theta here is the plant linearised at the measured velocity, a moving target; the slack is "
        "how much the distance can grow from one quarter to the next from the target's motion alone with "
        "Theta_hat held (`groundstation.metrics.target_motion_slack`); growth beyond it is the law "
        "moving away. The fixed-target column is the same test with no slack."
    )
    lines.append("")
    if s.get("adaptation"):
        lines.append(
            "What the law learned from (FF-AMPC, over its updates; law coordinates): x_tilde is its "
            "prediction error, w = x_{k+1} - Theta X_k the part of the measured increment no inner model "
            "explains (disturbance, ESC lag and servo slew beyond the lag model, couplings). One update "
            "can only be guaranteed to shrink ||Theta_tilde|| when |x_tilde| >= 2 |w| / alpha "
            "(docs/controller.md); where w is as large as x_tilde the law follows w and Theta-tilde "
            "wanders inside the projection box instead of converging."
        )
        lines.append("")
        lines.append(
            "| run | updates | median abs x_tilde | median abs w | p90 abs w | decrease guaranteed |"
        )
        lines.append("|---|---|---|---|---|---|")
        for k, a in s["adaptation"].items():
            lines.append(
                f"| {k} | {a['updates']} | {_f(a['x_tilde_median'], 3)} | {_f(a['residual_median'], 3)} "
                f"| {_f(a['residual_p90'], 3)} | {100 * a['decrease_guaranteed_fraction']:.0f} % |"
            )
        lines.append("")
    lines.append(
        "Relative = sqrt((||Phi~||/||Phi||)^2 + (||Gamma~||/||Gamma||)^2): the input matrix's entries "
        "(about dT/M) are some 500 times smaller than the state matrix's, so the plain norm sees Phi only."
    )
    lines.append("")
    lines.append("## Where ours fall short of the paper")
    lines.append("")
    lines.extend(_shortfalls(s, ctrls))
    lines.append("")
    lines.append("## Cost")
    lines.append("")
    lines.append(
        "| run | wall (s) | QP solve median / p99 (us) | controller step median / p99 (us) "
        "| allocation median / p99 (us) |"
    )
    lines.append("|---|---|---|---|---|")
    for k, w in s["wall_s"].items():
        st, cs, al = s["solve_time_us"][k], s["step_time_us"][k], s["allocation_time_us"][k]
        lines.append(
            f"| {k} | {w:.2f} | {_f(st['median'])} / {_f(st['p99'])} | {_f(cs['median'])} / {_f(cs['p99'])} "
            f"| {_f(al['median'])} / {_f(al['p99'])} |"
        )
    lines.append("")
    lines.append(
        "Wall time of the whole run (plant at 1 kHz, controller and allocation at 20 Hz, Theta-tilde "
        "bookkeeping), on a 2-core machine shared with other jobs: noisy. PID reports no QP (0)."
    )
    lines.append("")
    lines.append("## Figures")
    lines.append("")
    for p in figs:
        lines.append(f"- {FIGURE_KINDS.get(p.stem, p.stem)}")
        lines.append("")
        lines.append(f"  ![{p.stem}]({p.name})")
        lines.append("")
    lines.append("")
    path = out_dir / "report.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


def _shortfalls(s: Mapping[str, Any], ctrls: Sequence[str]) -> list[str]:
    out: list[str] = []
    for ch in s["checks"]:
        if not ch["pass"]:
            out.append(f"- Not shown: {ch['claim']} ({ch['measured']}).")
    if "table3_reduction_pct" in s:
        red = s["table3_reduction_pct"]
        for k, paper in (("vs_pid", 69.6), ("vs_mpc", 68.5)):
            if _isnan(red[k]) or red[k] < paper:
                out.append(
                    f"- Sine RMSE reduction {k.replace('_', ' ').replace('vs', 'vs.')}: ours "
                    f"{_f(red[k], 3)} %, paper {paper} %."
                )
    if {"ffampc", "mpc", "pid"} <= set(ctrls):
        free = {c: s["table3"][c]["free"] for c in ("ffampc", "mpc", "pid")}
        best = min(free, key=lambda c: free[c])
        if best != "ffampc":
            out.append(
                f"- Sine, disturbance-free: {LABEL[best]} has the lowest RMSE ({_f(free[best])} m; FF-AMPC "
                f"{_f(free['ffampc'])} m); the paper has FF-AMPC best in both columns."
            )
        if s["table3_mpc_increase_x"] < 2.0:
            out.append(
                "- Our sine disturbance hardly hurts: MPC's RMSE changes "
                f"x{_f(s['table3_mpc_increase_x'], 3)} (paper x4.8); the paper does not give its "
                "disturbance, ours (sine.toml) is rejected well by all three controllers, so the "
                "reductions are small."
            )
    drift = [
        f"{key.removesuffix('/ffampc')} {_f(th['initial'], 3)} -> {_f(th['final_bound'], 3)}"
        for key, th in s["theta_tilde_norm"].items()
        if key.endswith("/ffampc") and th["final_bound"] > th["initial"]
    ]
    if drift:
        out.append(
            "- FF-AMPC's adapted inner model ends further from the plant's linearisation than the biased "
            "initial one (Theta-tilde initial -> final-quarter bound: " + "; ".join(drift) + "). The "
            "adaptive law learns from the delivered wrench through the ESC lag model and only from "
            "regressors above its excitation threshold, but what is left in the measured velocity "
            "increments (servo slew inside the period, the wave disturbance, Coriolis coupling the diagonal "
            "structure leaves out) is fitted too; our Theta is the rigid body's alone. Bounded, as the paper "
            "says, but in these runs not converging to the truth."
        )
    for key, th in s["theta_tilde_norm"].items():
        if key.endswith("/ffampc") and not th["bounded"]:
            new_high = th["final_bound"] >= th["max"]
            out.append(
                f"- {key}: the Theta-tilde norm's final-quarter bound ({_f(th['final_bound'])}) is more "
                f"than 5 % above the quarter before ({_f(th['previous_bound'])}); "
                + (
                    "it reaches its run maximum at the end."
                    if new_high
                    else f"it stays below its earlier maximum ({_f(th['max'])}), so it is not diverging, "
                    "but by our stated criterion the run does not show it settled."
                )
            )
    t4 = s["table4"]
    if "ffampc" in ctrls:
        for metric in ("rmse_after_settling", "oscillation"):
            paper = PAPER["table4"]["rmse" if metric != "oscillation" else "oscillation"]["ffampc"]
            worse = [
                f"{d} {_f(t4[metric]['ffampc'][j])} vs {paper[j]}"
                for j, d in enumerate(("depth", "roll", "pitch", "yaw"))
                if _isnan(t4[metric]["ffampc"][j]) or t4[metric]["ffampc"][j] > paper[j]
            ]
            if worse:
                out.append(
                    f"- Depth-orientation FF-AMPC {metric.replace('_', ' ')} above the paper's: "
                    + "; ".join(worse)
                    + "."
                )
        if "pid" in ctrls and "mpc" in ctrls:
            for j, d in enumerate(("depth", "roll", "pitch", "yaw")):
                ff = t4["rmse_after_settling"]["ffampc"][j]
                others = [t4["rmse_after_settling"][c][j] for c in ("mpc", "pid")]
                if not (_isnan(ff) and all(_isnan(o) for o in others)) and (
                    _isnan(ff) or any(not _isnan(o) and o < ff for o in others)
                ):
                    out.append(
                        f"- Depth-orientation {d}: FF-AMPC is not the best after settling "
                        f"(FF-AMPC {_f(ff)}, MPC {_f(others[0])}, PID {_f(others[1])})."
                    )
    y = s["yaw_step"]
    if "ffampc" in y:
        p = PAPER["yaw_step"]["ffampc"]
        if y["ffampc"]["converged_13s_pct"] < p["converged_13s_pct"]:
            out.append(
                f"- Yaw step: FF-AMPC covers {_f(y['ffampc']['converged_13s_pct'], 3)} % of the step at 13 s "
                f"(paper {p['converged_13s_pct']} %)."
            )
        if "pid" in y and y["pid"]["rmse_deg"] < y["ffampc"]["rmse_deg"]:
            out.append(
                f"- Yaw step: PID's whole-run RMSE ({_f(y['pid']['rmse_deg'])} deg) is below FF-AMPC's "
                f"({_f(y['ffampc']['rmse_deg'])} deg), unlike the paper."
            )
    out.append(
        "- Hydrodynamic coefficients are a scaled BlueROV2's (the paper gives none), the sine task's "
        "amplitude/period and every disturbance period are ours, and the pool experiment is simulated: "
        "agreement in absolute numbers is not expected, only in the ranking and the order of magnitude."
    )
    return out


def _clean(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, np.bool_ | bool):
        return bool(x)
    if isinstance(x, np.floating | float):
        return float(x) if math.isfinite(x) else None
    return x
