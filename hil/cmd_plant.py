"""``oat-hil plant``: the plant as the vehicle on the bus (actuator commands in, sensor samples out)."""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import threading
from dataclasses import asdict
from pathlib import Path
from types import FrameType
from typing import Any

from hil.cli_types import positive_float

HELP = "the plant on the vehicle bus: PWM in, IMU/pressure/mag/ESC status out, camera fixes to the GCS"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``oat-hil plant``."""
    from protocol.canbus import add_can_arguments

    add_can_arguments(parser, default=None)
    parser.add_argument(
        "--vision", default=None, metavar="URL", help="send camera fixes here, e.g. udpout:127.0.0.1:14551"
    )
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="lockstep", action="store_true", help="the plant is the clock")
    mode.add_argument(
        "--realtime", dest="lockstep", action="store_false", help="paced by the wall clock (default)"
    )
    parser.set_defaults(lockstep=False)
    parser.add_argument(
        "--mission", default=None, metavar="NAME_OR_FILE", help="initial state, duration and disturbance"
    )
    parser.add_argument(
        "--duration", type=positive_float, default=None, metavar="S", help="plant seconds to run"
    )
    parser.add_argument("--seed", type=int, default=None, help="seed of the sensor noise and disturbances")
    parser.add_argument("--log", type=Path, default=None, metavar="FILE", help="truth log, JSON lines")
    parser.add_argument(
        "--lockstep-timeout", type=float, default=5.0, metavar="S", help="wall-clock wait for the board"
    )
    parser.add_argument(
        "--lockstep-start-timeout",
        type=float,
        default=30.0,
        metavar="S",
        help="wall-clock wait for the board's first answer (it may still be starting)",
    )
    parser.add_argument(
        "--lockstep-resend",
        type=float,
        default=0.2,
        metavar="S",
        help="resend an unanswered step (all its samples) this often (default 0.2; 0: off)",
    )
    parser.add_argument(
        "--no-speculation",
        dest="speculate",
        action="store_false",
        help="lockstep: do not compute the next step while the board answers this one (the output is "
        "the same either way; for measuring what it saves)",
    )
    parser.add_argument("--vehicle", type=Path, default=None, metavar="TOML", help="vehicle description")
    parser.add_argument("--json", action="store_true", help="print the final statistics as JSON")


def _emit(text: str) -> None:
    # A CLI module's output (ruff's T20 exemption covers cli.py / *_cli.py, not hil/cmd_*.py).
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def scenario_from_mission(name_or_path: str, vehicle: Any, seed: int | None) -> tuple[Any, Any, float]:
    """(PlantConfig, initial PlantState, duration_s) of a mission: where it starts, what the world does.

    The mission file's shared parts come from :mod:`protocol.scenario` (the plant does not
    import the ground station); the pose-amplitude -> wave-force conversion is the one the
    offline runner uses (:func:`hil.dynamics.wave_amplitude_from_pose`).
    """
    from hil.disturbances import CurrentConfig, WaveConfig
    from hil.dynamics import plant_model, wave_amplitude_from_pose
    from hil.plant import PlantConfig, PlantState
    from protocol.scenario import load_scenario

    mission = load_scenario(name_or_path)
    waves, current = WaveConfig(), CurrentConfig()
    if mission.disturbance.enabled:
        spec = mission.disturbance
        model = plant_model(vehicle, neutral_buoyancy=True)
        waves = WaveConfig(
            amplitude=tuple(wave_amplitude_from_pose(model, spec.pose_amplitude, spec.period_s)),
            period_s=tuple(spec.period_s),
        )
        current = CurrentConfig(mean_ned_m_s=tuple(spec.current_ned_m_s))
    config = PlantConfig(dt_s=0.001, neutral_buoyancy=True, current=current, waves=waves, seed=seed)
    initial = PlantState.from_eta(mission.initial.eta, mission.initial.nu)
    return config, initial, mission.duration_s


def run(args: argparse.Namespace) -> int:
    """Run the plant node until its duration has passed or SIGINT/SIGTERM."""
    import can

    from hil.errors import PlantNodeConfigError, PlantNodeError
    from hil.plant import PlantConfig
    from hil.plant_node import PlantNode, PlantNodeConfig, open_truth_log
    from protocol.canbus import bus_from_args
    from protocol.links import open_link
    from protocol.vehicle import load_vehicle

    vehicle = load_vehicle(args.vehicle)
    plant_config, initial, duration_s = PlantConfig(dt_s=0.001, seed=args.seed), None, None
    if args.mission is not None:
        plant_config, initial, duration_s = scenario_from_mission(args.mission, vehicle, args.seed)
    if args.duration is not None:
        duration_s = args.duration
    config = PlantNodeConfig(
        lockstep=args.lockstep,
        lockstep_timeout_s=args.lockstep_timeout,
        lockstep_start_timeout_s=args.lockstep_start_timeout,
        lockstep_resend_s=args.lockstep_resend,
        speculate=args.speculate,
    )
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old = {signum: signal.signal(signum, on_signal) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        with contextlib.ExitStack() as stack:
            bus = bus_from_args(args)
            stack.callback(bus.shutdown)
            vision = open_link(args.vision) if args.vision is not None else None
            if vision is not None:
                stack.callback(vision.close)
            try:
                truth = open_truth_log(args.log) if args.log is not None else None
            except OSError as err:
                raise PlantNodeConfigError(
                    f"--log {args.log}: cannot write the truth log: {err.strerror}"
                ) from err
            if truth is not None:
                stack.enter_context(truth)
            node = PlantNode(
                vehicle, bus, config, plant_config=plant_config, initial=initial, vision=vision,
                truth_log=truth, seed=args.seed,
            )  # fmt: skip
            mode = "lockstep" if args.lockstep else "real time"
            _emit(f"plant: {vehicle.name} on {args.can} ({mode}), camera fixes to {args.vision or 'nowhere'}")
            try:
                stats = node.run(duration_s, stop)
            except can.CanError as err:  # the board's end of the bus went away (its process ended)
                raise PlantNodeError(f"--can {args.can}: the vehicle bus failed: {err}") from err
    finally:
        for signum, handler in old.items():
            signal.signal(signum, handler)
    if args.json:
        _emit(json.dumps(asdict(stats)))
    else:
        _emit(
            f"plant: {stats.plant_time_s:.3f} s plant time, {stats.lockstep_steps} IMU steps, "
            f"{stats.commands_applied} commands, {stats.late_events} late, bus dropped {stats.bus.dropped}"
        )
    return 0
