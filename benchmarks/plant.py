"""Plant speed: 1 kHz RK4 with actuators, single vehicle and batched, against a per-step numpy baseline.

``python -m benchmarks.plant --json``. The baseline is :func:`hil.dynamics.reference_step`,
the same model written the way Fossen's Python Vehicle Simulator writes it (matrices
built every step, ``np.linalg.solve``), measured in the same run. Figures are the best
of ``--repeat`` runs (the machine is shared, so expect noise).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable

import numpy as np

from hil.batch import BatchPlant
from hil.dynamics import N_STATE, advance, new_buffer, reference_step
from hil.plant import Plant, PlantConfig
from protocol.vehicle import load_vehicle


def _best_s(fn: Callable[[], None], repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def measure(repeat: int = 5, n_batch: int = 1000) -> dict[str, object]:
    """Run every case; return the JSON-ready figures."""
    vehicle = load_vehicle()
    config = PlantConfig(dt_s=0.001)
    dt = config.dt_s
    esc = [vehicle.esc.pwm_from_thrust(2.0)] * 4
    servo = [vehicle.servo.pwm_from_angle(i, 0.6) for i in range(4)]

    plant = Plant(vehicle, config)
    plant.step(esc, servo, 10)  # compile / load the cached kernel

    n_calls = 2000

    def per_call() -> None:
        for _ in range(n_calls):
            plant.step(esc, servo, 1)

    t_per_call = _best_s(per_call, repeat) / n_calls

    n_held, hold = 100, 50

    def held() -> None:
        for _ in range(n_held):
            plant.step(esc, servo, hold)

    t_held = _best_s(held, repeat) / (n_held * hold)

    esc_seq = [[e + 0.01 * k] * 4 for k in range(n_calls) for e in (esc[0],)]

    def per_call_changing() -> None:
        for cmd in esc_seq:
            plant.step(cmd, servo, 1)

    t_per_call_changing = _best_s(per_call_changing, repeat) / n_calls

    n_kernel = 20000
    buf = new_buffer(1)
    targets = np.array([[2.0] * 4 + [0.6] * 4])
    phases = np.zeros((1, 9))
    p = plant._p  # the plant's packed parameters: same model

    def kernel() -> None:
        advance(buf, targets, 0.0, n_kernel, p, phases)

    t_kernel = _best_s(kernel, repeat) / n_kernel

    batch = BatchPlant(vehicle, config, n_batch)
    esc_b = np.tile(esc, (n_batch, 1))
    servo_b = np.tile(servo, (n_batch, 1))
    batch.step(esc_b, servo_b, 1)
    n_batch_steps = 20

    def batched() -> None:
        batch.step(esc_b, servo_b, n_batch_steps)

    t_batch = _best_s(batched, repeat) / (n_batch * n_batch_steps)

    model = plant.model
    xr = np.zeros(N_STATE)
    xr[3] = 1.0
    fr, ar = np.zeros(4), np.zeros(4)
    ft, at = np.full(4, 2.0), np.full(4, 0.6)
    n_ref = 300

    def reference() -> None:
        nonlocal xr, fr, ar
        for k in range(n_ref):
            xr, fr, ar = reference_step(model, xr, fr, ar, ft, at, k * dt, dt)

    t_ref = _best_s(reference, max(2, repeat // 2)) / n_ref

    def case(t_step_s: float, per: str) -> dict[str, float]:
        return {
            f"us_per_{per}": round(t_step_s * 1e6, 4),
            "real_time_factor": round(dt / t_step_s, 1),
            "speedup_vs_numpy_reference": round(t_ref / t_step_s, 1),
        }

    return {
        "benchmark": "plant",
        "dt_s": dt,
        "integrator": "RK4, actuators (ESC lag, servo slew/dead band) every step",
        "numpy_reference": {"us_per_step": round(t_ref * 1e6, 2), "real_time_factor": round(dt / t_ref, 2)},
        "single_step_per_call": case(t_per_call, "step"),
        "single_step_per_call_new_command_each_call": case(t_per_call_changing, "step"),
        "single_held_50_steps_per_call": case(t_held, "step"),
        "kernel_only": case(t_kernel, "step"),
        f"batch_{n_batch}_vehicles_20_steps_per_call": case(t_batch, "vehicle_step"),
        "targets": {"single_us_per_step": 10.0, "batch_us_per_vehicle_step_at_1000": 2.0},
        "met": {
            "single_step_per_call": t_per_call * 1e6 <= 10.0,
            "single_step_per_call_new_command": t_per_call_changing * 1e6 <= 10.0,
            "single_held": t_held * 1e6 <= 10.0,
            "batch": t_batch * 1e6 <= 2.0,
        },
    }


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m benchmarks.plant``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.add_argument("--repeat", type=int, default=5, help="runs per case, best kept")
    parser.add_argument("--vehicles", type=int, default=1000, help="vehicles in the batched case")
    args = parser.parse_args(argv)
    res = measure(args.repeat, args.vehicles)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        for key, val in res.items():
            print(f"{key}: {val}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
