"""The allocation hot and cold: ``python -m benchmarks.allocation --json``.

Why (docs/groundstation.md, "Cold steps"): in oat-gcs a control step runs after ~50 ms idle, and on
this kind of shared virtual machine each numpy call then costs 5-10x its time in a tight loop, so a
hot-loop figure understates what the GCS pays. This replays one sequence of allocation requests into a
fresh allocator per variant, in order and with its own state carried from call to call (tilts, holds,
sides) as in a run, and times each call:

- ``hot``: back to back (the usual micro-benchmark);
- ``cold``: after a ``--pause-ms`` sleep before each call (default 50: one control period).

Variants: the estimated state's allocation (oat-gcs's: ``[estimated_state.allocation]``), the same with
a turn weight of 1 (the wire's measured-but-not-shipped setting), and the true state's (offline:
turn weight 10; the sides apply to six-DOF missions only). The requests are those of an offline run of
``--mission`` (default helix: six DOF) with FF-AMPC on the true state, recorded from its allocator.
The JSON gives each variant's median and p90 in microseconds and its cold / hot ratio (the baseline is
the same variant, hot, measured in the same run).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from typing import Any

import numpy as np

from groundstation.allocation import ThrustAllocator
from groundstation.config import AllocationConfig, load_controller_config
from groundstation.errors import MissionError
from groundstation.missions import load_mission
from hil.runner import RunOptions, run_mission
from protocol.vehicle import VehicleDescription, load_vehicle

Request = tuple[np.ndarray, float | None]  # (tau, dt_s)


def record_requests(vehicle: VehicleDescription, mission_name: str, duration_s: float) -> list[Request]:
    """The allocation requests of an offline FF-AMPC run of ``mission_name`` (true state)."""
    requests: list[Request] = []
    original = ThrustAllocator.allocate

    def recording(self: ThrustAllocator, tau: Any, dt_s: float | None = None) -> Any:
        requests.append((np.array(tau, dtype=np.float64), dt_s))
        return original(self, tau, dt_s)

    ThrustAllocator.allocate = recording  # type: ignore[method-assign]
    try:
        opts = RunOptions(controller="ffampc", duration_s=duration_s)
        run_mission(load_mission(mission_name), opts, vehicle)
    finally:
        ThrustAllocator.allocate = original  # type: ignore[method-assign]
    return requests


def time_variant(
    vehicle: VehicleDescription, dofs: tuple[int, ...], alloc_cfg: AllocationConfig, requests: list[Request],
    pause_s: float,
) -> list[float]:  # fmt: skip
    """Microseconds per replayed call, each after a ``pause_s`` sleep (0: back to back)."""
    alloc = ThrustAllocator(
        vehicle, dofs, turn_weight=alloc_cfg.turn_weight, side_lock=alloc_cfg.side_lock_for(dofs)
    )
    times = []
    for tau, dt_s in requests:
        if pause_s > 0.0:
            time.sleep(pause_s)
        t0 = time.perf_counter()
        alloc.allocate(tau, dt_s)
        times.append((time.perf_counter() - t0) * 1e6)
    return times


def _stats(us: list[float]) -> dict[str, float]:
    a = np.asarray(us)
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90))}


def measure(mission_name: str, duration_s: float, pause_ms: float, max_requests: int) -> dict[str, Any]:
    vehicle = load_vehicle()
    mission = load_mission(mission_name)
    dofs = tuple(mission.dofs)
    cfg = load_controller_config()
    wire = cfg.for_estimated_state().allocation
    variants = {
        "estimated_state": wire,
        "estimated_state_turn_weight_1": dataclasses.replace(wire, turn_weight=1.0),
        "true_state": cfg.allocation,
    }
    requests = record_requests(vehicle, mission_name, duration_s)[:max_requests]
    out: dict[str, Any] = {"mission": mission_name, "dofs": list(dofs), "requests": len(requests),
                           "pause_ms": pause_ms, "variants": {}}  # fmt: skip
    for name, alloc_cfg in variants.items():
        hot = time_variant(vehicle, dofs, alloc_cfg, requests, 0.0)
        cold = time_variant(vehicle, dofs, alloc_cfg, requests, pause_ms / 1000.0)
        out["variants"][name] = {
            "turn_weight": alloc_cfg.turn_weight,
            "side_lock": alloc_cfg.side_lock_for(dofs),
            "hot_us": _stats(hot),
            "cold_us": _stats(cold),
            "cold_over_hot_median": float(np.median(cold) / np.median(hot)),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    """Command line: ``--json`` prints the figures as JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("--mission", default="helix", help="mission whose requests are replayed (helix)")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of that mission (default 10)")
    parser.add_argument("--pause-ms", type=float, default=50.0, help="sleep before each cold call (50)")
    parser.add_argument("--max-requests", type=int, default=200, help="requests replayed (default 200)")
    args = parser.parse_args(argv)
    if args.duration <= 0.0 or args.pause_ms < 0.0 or args.max_requests < 1:
        parser.error("--duration must be > 0, --pause-ms >= 0, --max-requests >= 1")
    try:
        load_mission(args.mission)
    except MissionError as err:
        parser.error(str(err))
    res = measure(args.mission, args.duration, args.pause_ms, args.max_requests)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        for name, v in res["variants"].items():
            print(f"{name}: hot {v['hot_us']['median']:.0f} us, cold {v['cold_us']['median']:.0f} us "
                  f"(x{v['cold_over_hot_median']:.1f})")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
