"""Ground-station costs: the estimator per IMU sample, the allocation per call, the writers per record.

``python -m benchmarks.groundstation --json``. Baselines measured in the same run:
for the estimator, a bare gyro-only quaternion propagation (the least any attitude
filter must do per sample) and the numpy reference of the same filter
(``StateEstimator(fast=False)``); for the allocation, the cone solver on every call
(``ThrustAllocator(fast_path=False)``) on the same smooth depth-orientation-like requests
at 20 Hz with the slew limit; for the writers, the same bytes written by a plain
``os.write`` loop (the syscall our writers are built on) and, for the run log, the same
records through ``json.dumps`` + ``os.write``. Figures are the best of ``--repeat``
runs (the machine is shared: expect noise).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from groundstation.allocation import ThrustAllocator
from groundstation.estimation import (
    ImuSample,
    PositionFix,
    PressureSample,
    StateEstimator,
    _quat_exp,
    _quat_mul,
    compile_kernels,
)
from groundstation.telemetry import RunLog, TlogWriter
from protocol.vehicle import load_vehicle


def _best_s(fn: Callable[[], None], repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _streams(n: int) -> tuple[list[ImuSample], list[PressureSample], list[PositionFix]]:
    rng = np.random.default_rng(0)
    imu = [
        ImuSample(
            0.05 * k,
            rng.normal(0.0, 1e-3, 3) + np.array([0.0, 0.0, 0.05]),
            np.array([0.0, 0.0, -9.80665]) + rng.normal(0.0, 0.02, 3),
            np.array([0.2, 0.0, 0.45]) + rng.normal(0.0, 4e-3, 3),
        )
        for k in range(n)
    ]
    pressure = [PressureSample(0.05 * k + 0.01, 101_325.0 + 5000.0 + rng.normal(0.0, 20.0)) for k in range(n)]
    fixes = [
        PositionFix(0.05 * k + 0.02, np.array([1.0, 2.0, 0.5]) + rng.normal(0.0, 0.005, 3)) for k in range(n)
    ]
    return imu, pressure, fixes


def measure(
    repeat: int = 3, n_samples: int = 2000, n_records: int = 20_000, n_alloc: int = 400
) -> dict[str, object]:
    """Run every case; return the JSON-ready figures."""
    imu, pressure, fixes = _streams(n_samples)

    def estimator(fast: bool = True) -> None:
        est = StateEstimator(fast=fast)
        for i in range(n_samples):
            est.update_imu(imu[i])
            est.update_pressure(pressure[i])
            est.update_fix(fixes[i])
            est.state()

    def gyro_only() -> None:
        q = np.array([1.0, 0.0, 0.0, 0.0])
        for s in imu:
            q = _quat_mul(q, _quat_exp(s.gyro_rad_s * 0.05))
            q /= np.linalg.norm(q)

    compile_kernels()
    est_s = _best_s(estimator, repeat)
    est_ref_s = _best_s(lambda: estimator(fast=False), repeat)
    base_s = _best_s(gyro_only, repeat)

    vehicle = load_vehicle()
    requests = [
        np.array(
            [
                0.0,
                0.0,
                1.5 + 0.5 * math.sin(t),
                0.2 * math.sin(0.7 * t),
                0.1 * math.cos(0.5 * t),
                0.3 * math.sin(0.3 * t),
            ]
        )
        for t in 0.05 * np.arange(n_alloc)
    ]

    def allocation(fast: bool) -> Callable[[], None]:
        alloc = ThrustAllocator(vehicle, (2, 3, 4, 5), fast_path=fast)  # the depth-orientation DOFs

        def run() -> None:
            alloc.reset()
            for tau in requests:
                alloc.allocate(tau, 0.05)

        return run

    alloc_s = _best_s(allocation(True), repeat)
    alloc_ref_s = _best_s(allocation(False), repeat)

    packet = bytes(range(40))  # a 40-byte MAVLink-sized frame
    eta = np.arange(6.0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)

        def tlog() -> None:
            path = tmp_path / "t.tlog"
            path.unlink(missing_ok=True)
            with TlogWriter(path) as w:
                for _ in range(n_records):
                    w.write(packet, "rx")

        def raw_write() -> None:
            path = tmp_path / "raw.bin"
            path.unlink(missing_ok=True)
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
            try:
                record = b"\x00" * 8 + packet
                for _ in range(n_records):
                    os.write(fd, record)
            finally:
                os.close(fd)

        def runlog() -> None:
            path = tmp_path / "r.jsonl"
            path.unlink(missing_ok=True)
            with RunLog(path) as log:
                for k in range(n_records):
                    log.record("estimate", 0.05 * k, eta=eta, nu=eta)

        def raw_json() -> None:
            path = tmp_path / "rj.jsonl"
            path.unlink(missing_ok=True)
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
            try:
                for k in range(n_records):
                    line = json.dumps(
                        {"kind": "estimate", "t_s": 0.05 * k, "eta": eta.tolist(), "nu": eta.tolist()}
                    )
                    os.write(fd, (line + "\n").encode())
            finally:
                os.close(fd)

        def tlog_batched() -> None:  # the receive path: the packets of one read in one write
            path = tmp_path / "tb.tlog"
            path.unlink(missing_ok=True)
            with TlogWriter(path) as w:
                for _ in range(n_records // 4):
                    w.write_many([packet] * 4, "rx")

        tlog_s = _best_s(tlog, repeat)
        tlog_batched_s = _best_s(tlog_batched, repeat)
        raw_s = _best_s(raw_write, repeat)
        runlog_s = _best_s(runlog, repeat)
        raw_json_s = _best_s(raw_json, repeat)

    return {
        "estimator_us_per_imu_step": 1e6 * est_s / n_samples,
        "estimator_note": "one IMU + one pressure + one camera sample + state() per step",
        "baseline_gyro_only_us_per_step": 1e6 * base_s / n_samples,
        "estimator_vs_gyro_only": est_s / base_s,
        "estimator_numpy_reference_us_per_imu_step": 1e6 * est_ref_s / n_samples,
        "estimator_reference_over_fast": est_ref_s / est_s,
        "allocation_us_per_call": 1e6 * alloc_s / n_alloc,
        "allocation_cone_solver_only_us_per_call": 1e6 * alloc_ref_s / n_alloc,
        "allocation_reference_over_fast": alloc_ref_s / alloc_s,
        "estimator_share_of_20hz_period": (est_s / n_samples) / 0.05,
        "tlog_us_per_packet": 1e6 * tlog_s / n_records,
        "baseline_os_write_us_per_packet": 1e6 * raw_s / n_records,
        "tlog_vs_os_write": tlog_s / raw_s,
        "tlog_batched_4_us_per_packet": 1e6 * tlog_batched_s / n_records,
        "runlog_us_per_record": 1e6 * runlog_s / n_records,
        "baseline_json_os_write_us_per_record": 1e6 * raw_json_s / n_records,
        "runlog_vs_json_os_write": runlog_s / raw_json_s,
        "repeat": repeat,
    }


def main(argv: list[str] | None = None) -> int:
    """Print the figures (JSON with ``--json``)."""
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.groundstation", description=__doc__.splitlines()[0]
    )
    p.add_argument("--json", action="store_true")
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args(argv)
    figures = measure(args.repeat)
    if args.json:
        print(json.dumps(figures, indent=2))
    else:
        for k, v in figures.items():
            print(f"{k:40s} {v:.3f}" if isinstance(v, float) else f"{k:40s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
