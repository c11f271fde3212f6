"""Offline run cost: a 40 s depth-orientation run with FF-AMPC (20 Hz control, 1 kHz plant).

Issue 3's target: it finishes in <= 2 s wall. ``python -m benchmarks.runner --json``.

Timed: :func:`hil.runner.run_mission` as ``oat-hil run`` calls it (its loop: perfect state,
controller step, allocation with slew, PWM maps, plant; the Theta-tilde record included),
``--repeats`` times, median and spread of the whole call and of the loop alone
(``metrics["wall_s"]``), with the controller / allocation / rest split from the run's
own per-step timers.

Baseline, measured in the same run and interleaved with it: the plant alone over the same
40 s — the same :func:`hil.runner.plant_setup` (disturbance on, as the mission says), the same
800 calls of ``plant.step(esc, servo, 50)`` with neutral PWM — so the ratio says what the
control side costs on top of the physics, whatever the load of the shared machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from groundstation.missions import load_mission
from hil.plant import Plant
from hil.runner import RunOptions, plant_setup, run_mission
from protocol.vehicle import VehicleDescription, load_vehicle

MISSION = "depth-orientation"
TARGET_WALL_S = 2.0  # issue 3


def plant_alone(vehicle: VehicleDescription, duration_s: float) -> float:
    """Wall seconds of the mission's plant stepped for ``duration_s`` in control-period chunks."""
    mission = load_mission(MISSION)
    cfg, initial = plant_setup(mission, vehicle, mission.disturbance.enabled, 0)
    plant = Plant(vehicle, cfg, initial=initial)
    n_sub = round(mission.control_dt_s / cfg.dt_s)
    n_steps = round(duration_s / mission.control_dt_s)
    esc = [vehicle.esc.pwm_from_thrust(0.0)] * len(vehicle.thrusters)
    servo = [vehicle.servo.pwm_from_angle(i, 0.0) for i in range(len(vehicle.thrusters))]
    with threadpool_limits(limits=1, user_api="blas"):  # as run_mission does
        t0 = time.perf_counter()
        for _ in range(n_steps):
            plant.step(esc, servo, n_sub)
        return time.perf_counter() - t0


def _stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values)
    return {"median": float(np.median(a)), "min": float(a.min()), "max": float(a.max())}


def measure(repeats: int = 5) -> dict[str, Any]:
    """Run the mission and the baseline ``repeats`` times each, interleaved; JSON-ready figures."""
    vehicle = load_vehicle()
    mission = load_mission(MISSION)
    options = RunOptions(controller="ffampc")
    # warm-up: numba cache, imports
    run_mission(mission, RunOptions(controller="ffampc", duration_s=1.0), vehicle)
    whole, loop, ctrl_s, alloc_s, rest_s, base = [], [], [], [], [], []
    metrics: Mapping[str, Any] = {}
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = run_mission(mission, options, vehicle)
        whole.append(time.perf_counter() - t0)
        metrics = res.metrics
        loop.append(float(metrics["wall_s"]))
        ctrl_s.append(float(np.sum(res.record.step_time_us)) * 1e-6)
        alloc_s.append(float(np.sum(res.record.allocation_time_us)) * 1e-6)
        rest_s.append(float(metrics["loop_overhead_s"]))
        base.append(plant_alone(vehicle, mission.duration_s))
    med_whole = float(np.median(whole))
    med_base = float(np.median(base))
    return {
        "mission": MISSION,
        "controller": "ffampc",
        "simulated_s": mission.duration_s,
        "control_hz": 1.0 / mission.control_dt_s,
        "plant_hz": 1.0 / options.plant_dt_s,
        "repeats": repeats,
        "run_mission_wall_s": _stats(whole),
        "loop_wall_s": _stats(loop),
        "split_s": {
            "controller_step": _stats(ctrl_s),
            "allocation": _stats(alloc_s),
            "plant_pwm_record_rest": _stats(rest_s),
        },
        "baseline_plant_alone_s": _stats(base),
        "run_over_plant_alone": med_whole / med_base if med_base > 0 else float("nan"),
        "real_time_factor": mission.duration_s / med_whole,
        "target_wall_s": TARGET_WALL_S,
        "target_met": med_whole <= TARGET_WALL_S,
        "total_rmse": float(metrics["rmse"]["total"]),  # the run did what it should, not only fast
        "allocation_saturated_fraction": float(metrics["saturated_fraction"]),
    }


def main(argv: list[str] | None = None) -> int:
    """Command line: ``--json`` prints the figures as JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("--repeats", type=int, default=5, help="runs of the mission (and of the baseline)")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    res = measure(args.repeats)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(
            f"{res['mission']} {res['simulated_s']:.0f} s with FF-AMPC: "
            f"median {res['run_mission_wall_s']['median']:.2f} s "
            f"wall (target {TARGET_WALL_S} s), plant alone {res['baseline_plant_alone_s']['median']:.2f} s, "
            f"x{res['run_over_plant_alone']:.2f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
