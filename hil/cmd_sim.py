"""``oat-hil sim``: an open-loop run of the plant under a fixed thruster schedule."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from hil.cli_types import finite_float, output_dir

HELP = "open-loop plant run under a fixed thruster schedule (helix, surge, spin): summary and plots"

FloatArray = NDArray[np.float64]
#: A schedule: time (s) -> (force_n (4,), angle_rad (4,)) per thruster [left, right, front, rear].
Schedule = Callable[[float], tuple[FloatArray, FloatArray]]

_TILT_RAD = math.radians(75.0)  # mostly horizontal thrust, cos(75 deg) = 26 % of it down (heave)


def _helix(t_s: float) -> tuple[FloatArray, FloatArray]:
    # side pair pushes forward, front/rear pair gives yaw (front +y, rear -y), all tilted 15 deg
    # off horizontal so a quarter of every thrust pushes down: a descending helix.
    return np.array([3.0, 3.0, 1.5, 1.5]), np.array([_TILT_RAD, _TILT_RAD, _TILT_RAD, -_TILT_RAD])


def _surge(t_s: float) -> tuple[FloatArray, FloatArray]:
    return np.array([3.0, 3.0, 0.0, 0.0]), np.array([math.pi / 2, math.pi / 2, 0.0, 0.0])


def _spin(t_s: float) -> tuple[FloatArray, FloatArray]:
    return np.array([0.0, 0.0, 2.0, 2.0]), np.array([0.0, 0.0, math.pi / 2, -math.pi / 2])


MANEUVERS: dict[str, Schedule] = {"helix": _helix, "surge": _surge, "spin": _spin}


#: the largest current component taken (m/s): twice the vehicle's 3 kn top speed (1.54 m/s, paper
#: Sec. II) and more than any pool or harbour; far beyond it the 1 ms integration blows up to NaN
MAX_CURRENT_M_S = 3.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``oat-hil sim``."""
    parser.add_argument("--maneuver", choices=sorted(MANEUVERS), default="helix")
    parser.add_argument("--duration", type=float, default=30.0, metavar="S", help="simulated seconds")
    parser.add_argument("--dt", type=float, default=0.001, metavar="S", help="plant step (default 1 ms)")
    parser.add_argument("--command-rate", type=float, default=50.0, metavar="HZ", help="schedule update rate")
    parser.add_argument("--vehicle", type=Path, default=None, help="vehicle description TOML")
    parser.add_argument(
        "--current", type=finite_float(-MAX_CURRENT_M_S, MAX_CURRENT_M_S), nargs=3, default=(0.0, 0.0, 0.0),
        metavar=("N", "E", "D"), help=f"constant current in NED (m/s, each within +-{MAX_CURRENT_M_S:g})",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument(
        "--plot", type=output_dir, default=None, metavar="DIR", help="write a PNG of the run to DIR"
    )


def simulate(
    maneuver: str, duration_s: float, dt_s: float = 0.001, command_rate_hz: float = 50.0,
    vehicle_path: Path | None = None, progress: Callable[[float], None] | None = None,
    current_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> tuple[dict[str, object], dict[str, FloatArray]]:  # fmt: skip
    """Run a maneuver open loop; return the summary and the sampled trajectory.

    The wall time (and real-time factor) excludes loading the compiled kernel.
    """
    from hil.plant import CurrentConfig, Plant, PlantConfig
    from protocol.vehicle import load_vehicle

    vehicle = load_vehicle(vehicle_path)
    Plant(vehicle, PlantConfig(dt_s=dt_s)).step(
        [vehicle.esc.pwm_neutral_us] * 4, [1500.0] * 4, 1
    )  # load kernel
    plant = Plant(vehicle, PlantConfig(dt_s=dt_s, current=CurrentConfig(mean_ned_m_s=current_ned_m_s)))
    schedule = MANEUVERS[maneuver]
    hold = max(1, round(1.0 / (command_rate_hz * dt_s)))
    n_chunks = max(1, round(duration_s / (hold * dt_s)))
    rows = [np.concatenate([[plant.t_s], plant.state.eta, plant.state.nu, plant.state.thrust_n])]
    last: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    esc: list[float] = []
    servo: list[float] = []
    t_wall = time.perf_counter()
    for k in range(n_chunks):
        force_n, angle_rad = schedule(plant.t_s)
        key = (tuple(force_n), tuple(angle_rad))
        if key != last:  # the firmware's maps, run only when the schedule changes
            esc = [vehicle.esc.pwm_from_thrust(float(f)) for f in force_n]
            servo = [vehicle.servo.pwm_from_angle(i, float(a)) for i, a in enumerate(angle_rad)]
            last = key
        s = plant.step(esc, servo, hold)
        rows.append(np.concatenate([[s.t_s], s.eta, s.nu, s.thrust_n]))
        if progress is not None and k % 50 == 0:
            progress((k + 1) / n_chunks)
    wall_s = time.perf_counter() - t_wall
    data = np.array(rows)
    traj = {
        "t_s": data[:, 0],
        "eta": data[:, 1:7],
        "nu": data[:, 7:13],
        "thrust_n": data[:, 13:17],
    }
    pos = traj["eta"][:, :3]
    heading = np.unwrap(traj["eta"][:, 5])
    sim_s = float(traj["t_s"][-1] - traj["t_s"][0])
    summary: dict[str, object] = {
        "maneuver": maneuver,
        "current_ned_m_s": list(current_ned_m_s),
        "sim_time_s": round(sim_s, 6),
        "steps": n_chunks * hold,
        "distance_m": round(float(np.sum(np.linalg.norm(np.diff(pos, axis=0), axis=1))), 4),
        "displacement_m": round(float(np.linalg.norm(pos[-1] - pos[0])), 4),
        "depth_change_m": round(float(pos[-1, 2] - pos[0, 2]), 4),
        "heading_change_deg": round(math.degrees(float(heading[-1] - heading[0])), 2),
        "max_speed_m_s": round(float(np.max(np.linalg.norm(traj["nu"][:, :3], axis=1))), 4),
        "final_eta": [round(float(v), 4) for v in traj["eta"][-1]],
        "wall_time_s": round(wall_s, 4),
        "real_time_factor": round(sim_s / wall_s, 1) if wall_s > 0 else None,
        "pwm_clamped": plant.pwm_clamped,
    }
    return summary, traj


def plot(traj: dict[str, FloatArray], maneuver: str, out_dir: Path) -> Path:
    """Write the trajectory and states of a run as one PNG; return its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    t, eta, nu = traj["t_s"], traj["eta"], traj["nu"]
    fig = plt.figure(figsize=(12, 9))
    ax = fig.add_subplot(2, 2, 1, projection="3d")
    ax.plot(eta[:, 1], eta[:, 0], -eta[:, 2])
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_zlabel("up = -depth (m)")
    ax.set_title(f"trajectory ({maneuver})")
    ax2 = fig.add_subplot(2, 2, 2)
    for j, name in enumerate(("roll", "pitch", "yaw")):
        ax2.plot(t, np.degrees(eta[:, 3 + j]), label=name)
    ax2.set_ylabel("deg")
    ax2.set_title("attitude (ZYX)")
    ax2.legend()
    ax3 = fig.add_subplot(2, 2, 3)
    for j, name in enumerate(("u", "v", "w")):
        ax3.plot(t, nu[:, j], label=name)
    ax3.set_ylabel("m/s")
    ax3.set_xlabel("t (s)")
    ax3.set_title("body velocity")
    ax3.legend()
    ax4 = fig.add_subplot(2, 2, 4)
    for j, name in enumerate(("p", "q", "r")):
        ax4.plot(t, nu[:, 3 + j], label=name)
    ax4.set_ylabel("rad/s")
    ax4.set_xlabel("t (s)")
    ax4.set_title("body rates")
    ax4.legend()
    fig.tight_layout()
    path = out_dir / f"sim_{maneuver}.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def run(args: argparse.Namespace) -> int:
    """Run ``oat-hil sim``."""
    from hil.dynamics import PlantConfigError

    if not (math.isfinite(args.duration) and args.duration > 0.0):
        raise PlantConfigError(f"--duration must be > 0 s, got {args.duration}")
    if not (math.isfinite(args.command_rate) and args.command_rate > 0.0):
        raise PlantConfigError(f"--command-rate must be > 0 Hz, got {args.command_rate}")
    progress = None
    if sys.stderr.isatty():

        def progress(frac: float) -> None:
            sys.stderr.write(f"\rsim {args.maneuver}: {100.0 * frac:5.1f} %")
            sys.stderr.flush()

    summary, traj = simulate(
        args.maneuver, args.duration, args.dt, args.command_rate, args.vehicle, progress, tuple(args.current)
    )
    if progress is not None:
        sys.stderr.write("\n")
    if args.plot is not None:
        summary["plot"] = str(plot(traj, args.maneuver, args.plot))
    if args.json:
        sys.stdout.write(json.dumps(summary, indent=2) + "\n")
    else:
        for key, val in summary.items():
            sys.stdout.write(f"{key:>20}: {val}\n")
    return 0
