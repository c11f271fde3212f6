"""The ground station's answer time (issue 5): ``python -m benchmarks.gcs --json``.

The time from a telemetry packet's arrival at the GCS to the departure of the setpoint
that answers it, measured inside the real loop code (``groundstation.loop``): the
receive thread stamps ``time.perf_counter()`` when the read that delivered the
SCALED_IMU returns, the control step stamps it when the write of the
OAT_VECTOR_SETPOINT answering that sample returns; each step logs the difference
(``rx_to_tx_us`` in the run log's ``control`` records) next to the controller's own
time (``step_time_us``) and the allocation's (``allocation.solve_time_us``).

The peer is the real board (``firmware_sim.board.Board``, on the wall clock as
``oat-firmware`` runs it, idle time waiting on the link) with a still vehicle's sensors on
a python-can virtual bus at 100 Hz, over a signed link without serial pacing (the figure is
the GCS's, not the radio's): by default the board runs in its own process over TCP on
loopback (``--board process``), as on the vehicle where it does not share the GCS's
interpreter lock; ``--board inproc`` runs it in a thread of the GCS's process over a
``protocol.links.MemoryLink`` (measured about the same, 0.2-0.4 ms faster: no TCP). The GCS runs
event-driven (a step on each SCALED_IMU, 20 Hz). Target: median <= 2 ms.

Baselines, measured in the same run: the bare codec work of one answer, i.e. decoding
one signed SCALED_IMU frame and encoding one signed setpoint (``protocol.mavlink_codec``),
which any GCS pays whatever its controller; and (``--reference``, default FF-AMPC) the same
loop on the reference paths (``GcsOptions.reference_paths``: the numpy estimator, the
allocation always through the cone solver), as before the fast paths, so the JSON carries
``reference_over_fast_median``. ``shares_median_us`` splits the answer: the read's decoding,
the estimator's update, estimator -> step start (the rest of the read, the thread hand-over),
controller, allocation, setpoint built/encoded/written (medians: not exactly additive);
``allocation_cpu_us`` is the allocation's thread CPU time (equal to its wall time: the GCS's steps
run cold after the idle between samples, not preempted; docs/groundstation.md, "Cold steps").
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import can
import numpy as np

from firmware_sim.board import Board
from firmware_sim.harness import SensorFeeder
from firmware_sim.params import ParamTable, default_param_specs
from groundstation.loop import GcsOptions, run_gcs
from groundstation.telemetry import RUNLOG_NAME, read_runlog
from protocol.canbus import CanNode
from protocol.links import open_link
from protocol.mavlink_codec import MavCodec, VectorSetpoint, mavlink
from protocol.signing import SigningConfig, load_key, write_key
from protocol.vehicle import load_vehicle

_names = itertools.count()
GCS_SYSID = 255
GCS_COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER


def _stats(values: list[float]) -> dict[str, float | int | None]:
    if not values:
        return {"n": 0, "median": None, "p99": None}
    a = np.asarray(values, dtype=np.float64)
    return {"n": int(a.size), "median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}  # fmt: skip


def codec_baseline_us(key: bytes, n: int = 3000) -> dict[str, float | int | None]:
    """Decode one signed SCALED_IMU and encode one signed setpoint: the bare codec cost of an answer."""
    board = MavCodec(1, mavlink.MAV_COMP_ID_AUTOPILOT1, SigningConfig(key=key))
    gcs = MavCodec(GCS_SYSID, GCS_COMPID, SigningConfig(key=key))
    times = []
    for i in range(n):
        frame = board.encode(mavlink.MAVLink_scaled_imu_message(i * 50, 1, 2, -1000, 3, 4, 5, 200, 0, 450, 0))
        sp = VectorSetpoint(i * 50_000, i, (1.0, -1.0, 0.5, 0.0), (0.1, 0.2, -0.3, 0.0), 1, 0, 0)
        t0 = time.perf_counter()
        msgs = gcs.decode(frame)
        out = gcs.encode(sp.to_message())
        times.append((time.perf_counter() - t0) * 1e6)
        assert msgs and out
    return _stats(times)


def _free_tcp_port() -> int:
    # the kernel picks a free port; another process could take it first (acceptable here)
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _board_process(link_spec: str, key: bytes, stop: Any) -> None:
    """Child process: the real board and the sensors until ``stop`` (a multiprocessing Event) is set."""
    vehicle = load_vehicle()
    channel = f"bench-gcs-child-{os.getpid()}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(2)]
    link = open_link(link_spec)
    node = CanNode(buses[0], vehicle.can_node_ids["board"])
    params = ParamTable(default_param_specs(vehicle))
    board = Board(vehicle, params, link, node, signing=SigningConfig(key=key))
    runner = _BoardRunner(board, SensorFeeder(buses[1], vehicle))
    runner.thread.start()
    try:
        stop.wait()
    finally:
        runner.stop.set()
        runner.thread.join(5.0)
        for bus in buses:
            bus.shutdown()
        link.close()


class _BoardRunner:
    """The real board on the wall clock, as ``oat-firmware``'s loop runs it, and the sensors at 100 Hz."""

    def __init__(self, board: Board, feeder: SensorFeeder) -> None:
        self.board = board
        self.feeder = feeder
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="board", daemon=True)

    def _run(self) -> None:
        t0 = time.monotonic()
        next_feed = 0.0
        while not self.stop.is_set():
            now = time.monotonic() - t0
            if now >= next_feed:
                self.feeder.publish()
                next_feed = now + 0.01
            self.board.tick(now)
            wait = min(self.board.next_due_s(), next_feed) - (time.monotonic() - t0)
            if wait > 0.0:
                self.board.wait_link(min(wait, 0.01), lambda: time.monotonic() - t0)


def gcs_answer_time(
    duration_s: float, controller: str, work: Path, board_mode: str = "process", reference: bool = False
) -> dict[str, Any]:
    """One real-time GCS run against the real board; the answer-time figures from its run log."""
    import multiprocessing

    tag = f"{controller}-{board_mode}" + ("-reference" if reference else "")
    key_path = work / f"key-{tag}"
    write_key(key_path, overwrite=True)
    key = load_key(key_path)
    cleanup: list[Any] = []
    if board_mode == "process":
        port = _free_tcp_port()
        ctx = multiprocessing.get_context("spawn")
        stop = ctx.Event()
        child = ctx.Process(target=_board_process, args=(f"tcpin:127.0.0.1:{port}", key, stop), daemon=True)
        child.start()
        connect = f"tcp:127.0.0.1:{port}"
        deadline = time.monotonic() + 30.0
        while True:  # the child imports and opens its server first
            try:
                open_link(connect).close()
                break
            except OSError:
                if time.monotonic() > deadline or not child.is_alive():
                    raise
                time.sleep(0.1)

        def _stop_child() -> None:
            stop.set()
            child.join(10.0)

        cleanup.append(_stop_child)
    else:
        vehicle = load_vehicle()
        name = f"bench-gcs-{os.getpid()}-{next(_names)}"
        board_link = open_link(f"memory:{name}")
        channel = f"bench-gcs-bus-{next(_names)}"
        buses = [can.Bus(interface="virtual", channel=channel) for _ in range(2)]
        node = CanNode(buses[0], vehicle.can_node_ids["board"])
        params = ParamTable(default_param_specs(vehicle))
        board = Board(vehicle, params, board_link, node, signing=SigningConfig(key=key))
        runner = _BoardRunner(board, SensorFeeder(buses[1], vehicle))
        runner.thread.start()
        connect = f"memory:{name}"

        def _stop_inproc() -> None:
            runner.stop.set()
            runner.thread.join(5.0)
            for bus in buses:
                bus.shutdown()
            board_link.close()

        cleanup.append(_stop_inproc)
    try:
        options = GcsOptions(connect=connect, run_dir=work / f"run-{tag}",
                             mission="depth-orientation", controller=controller, duration_s=duration_s,
                             signing_key=key_path, status=False, reference_paths=reference)  # fmt: skip
        result = run_gcs(options)
    finally:
        for fn in cleanup:
            fn()
    log = read_runlog(result.run_dir / RUNLOG_NAME)
    controls = log.of_kind("control")
    allocs = log.of_kind("allocation")
    rx_tx = [float(r["rx_to_tx_us"]) for r in controls if r.get("rx_to_tx_us") is not None]
    ctrl = [float(r["step_time_us"]) for r in controls if r.get("step_time_us") is not None]
    before = [float(r["rx_to_step_us"]) for r in controls if r.get("rx_to_step_us") is not None]
    alloc = [float(r["solve_time_us"]) for r in allocs if r.get("solve_time_us") is not None]

    def median_of(key: str) -> float | None:
        vals = [float(r[key]) for r in controls if r.get(key) is not None]
        return float(np.median(vals)) if vals else None

    shares: dict[str, float | None] = {
        k: median_of(k) for k in ("decode_us", "estimator_us", "wake_us", "setpoint_us")
    }
    shares["controller_us"] = float(np.median(ctrl)) if ctrl else None
    shares["allocation_us"] = float(np.median(alloc)) if alloc else None
    acpu = [float(r["cpu_time_us"]) for r in allocs if r.get("cpu_time_us") is not None]
    shares["allocation_cpu_us"] = float(np.median(acpu)) if acpu else None
    out: dict[str, Any] = {
        "controller": controller,
        "board": board_mode,
        "paths": "reference" if reference else "fast",
        "tuning": options.tuning,  # GcsOptions' default: the controller file's estimated-state keys
        "exit_code": result.exit_code,
        "reason": result.reason,
        "regrids": result.summary.get("regrids"),
        "steps_answered_in_receive_thread": result.summary.get("inline_steps"),
        "steps": len(controls),
        "answered_steps": len(rx_tx),
        "timer_ticks": result.summary.get("timer_ticks"),
        "overruns": result.summary.get("overruns"),
        "rx_to_tx_us": _stats(rx_tx),
        "arrival_to_step_start_us": _stats(before),
        "controller_us": _stats(ctrl),
        "allocation_us": _stats(alloc),
        # medians of the parts (not additive to the median exactly): read -> decoded (the codec,
        # the whole read), the estimator's update with the sample (and the measurements due with
        # it), estimator done -> step start (the rest of the read, the thread hand-over, state()),
        # controller, allocation, setpoint built + encoded + written
        "shares_median_us": shares,
        "target_median_us": 2000.0,
    }
    med = out["rx_to_tx_us"]["median"]
    if med:
        out["target_met"] = bool(med <= 2000.0)
        out["controller_share_of_median"] = float(np.median(ctrl)) / med if ctrl else None
        out["allocation_share_of_median"] = float(np.median(alloc)) / med if alloc else None
    return out


def main() -> int:
    """Run the figures; print JSON (``--json``) or a short table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true")
    p.add_argument("--duration", type=float, default=10.0, help="mission seconds per controller (default 10)")
    p.add_argument("--controllers", default="ffampc,pid", help="comma-separated (default ffampc,pid)")
    p.add_argument("--board", default="process", help="process, inproc, or both, comma-separated")
    p.add_argument(
        "--reference",
        default="ffampc",
        help="controllers also run on the reference paths (numpy estimator, cone-solver-only "
        "allocation) in the same run, comma-separated, '' for none (default ffampc)",
    )
    args = p.parse_args()
    reference = [c for c in args.reference.split(",") if c]
    with tempfile.TemporaryDirectory(prefix="bench-gcs-") as tmp:
        work = Path(tmp)
        write_key(work / "baseline.key", overwrite=True)
        result: dict[str, Any] = {
            "load_average": os.getloadavg(),
            "baseline_codec_round_trip_us": codec_baseline_us(load_key(work / "baseline.key")),
            "runs": [
                gcs_answer_time(args.duration, c, work, b)
                for b in args.board.split(",")
                for c in args.controllers.split(",")
            ]
            + [
                gcs_answer_time(args.duration, c, work, b, reference=True)
                for b in args.board.split(",")
                for c in reference
            ],
        }
    base = result["baseline_codec_round_trip_us"]["median"]
    for r in result["runs"]:
        med = r["rx_to_tx_us"]["median"]
        r["rx_to_tx_over_codec_baseline"] = med / base if med and base else None
    # the fast paths against the reference paths, same controller, board mode and machine state
    for r in result["runs"]:
        if r["paths"] != "reference":
            continue
        fast = next((f for f in result["runs"] if f["paths"] == "fast" and f["controller"] == r["controller"]
                     and f["board"] == r["board"]), None)  # fmt: skip
        if fast is not None and fast["rx_to_tx_us"]["median"] and r["rx_to_tx_us"]["median"]:
            fast["reference_over_fast_median"] = r["rx_to_tx_us"]["median"] / fast["rx_to_tx_us"]["median"]
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"codec baseline {base:.0f} us")
        for r in result["runs"]:
            rt, ct, al = r["rx_to_tx_us"], r["controller_us"], r["allocation_us"]
            print(f"{r['controller']} ({r['paths']}): rx->tx median {rt['median']} us, p99 {rt['p99']} us, "
                  f"controller {ct['median']} us, allocation {al['median']} us")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
