"""``oat-hil run``: one offline experiment (plant + controller + allocation in one process)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any, TextIO

from groundstation.config import TUNINGS
from hil.cli_types import finite_float, int_at_least, output_dir, positive_float

HELP = "run one mission offline (plant, controller, allocation in one process) and print its metrics"


def _out(text: str) -> None:
    # A CLI module's output: sys.stdout directly (ruff's T20 exemption covers only cli.py).
    sys.stdout.write(text + "\n")


def _model_error_pct(text: str) -> float:
    """``--model-error``: finite and in the range a mission file accepts (one range, in missions)."""
    from groundstation.missions import MODEL_ERROR_PCT_RANGE  # here: keeps ``oat-hil --help`` fast

    lo, hi = MODEL_ERROR_PCT_RANGE
    return finite_float(lo, hi)(text)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``oat-hil run``."""
    parser.add_argument(
        "mission",
        metavar="MISSION_OR_FILE",
        help="a built-in mission (sine, depth-orientation, yaw-step, surge-roll, sway-pitch, helix, spiral) "
        "or a mission file (.toml / .json)",
    )
    parser.add_argument("--controller", choices=("ffampc", "mpc", "pid"), default="ffampc")
    dist = parser.add_mutually_exclusive_group()
    dist.add_argument(
        "--disturbance",
        dest="disturbance",
        action="store_true",
        default=None,
        help="turn the mission's disturbance on",
    )
    dist.add_argument(
        "--no-disturbance",
        dest="disturbance",
        action="store_false",
        help="turn the mission's disturbance off",
    )
    parser.add_argument(
        "--model-error",
        type=_model_error_pct,
        default=None,
        metavar="PCT",
        help="bias of the controller's initial model in percent (default: the mission's)",
    )
    parser.add_argument(
        "--seed", type=int_at_least(0), default=0, help="seed of the disturbance phases and PID tuning"
    )
    parser.add_argument(
        "--duration",
        type=positive_float,
        default=None,
        metavar="S",
        help="simulated seconds (default: the mission's)",
    )
    parser.add_argument(
        "--tuning",
        choices=TUNINGS,
        default="true-state",
        help="controller tuning: the plain controller file, for the true state this runner feeds "
        "(default), or its [estimated_state] overrides, what oat-gcs runs over the wire",
    )
    parser.add_argument("--json", action="store_true", help="print the metrics as JSON on stdout")
    parser.add_argument(
        "--plot", type=output_dir, default=None, metavar="DIR", help="write PNG figures to DIR"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar even on a terminal")
    parser.add_argument(
        "--no-theta-tilde",
        action="store_true",
        help="skip the per-step Theta-tilde bookkeeping (about 0.15 ms a step)",
    )


class ProgressBar:
    """A progress bar on ``stream`` redrawn at most every ``min_interval_s`` (cheap per call)."""

    def __init__(self, label: str, stream: TextIO = sys.stderr, min_interval_s: float = 0.1) -> None:
        self.label = label
        self.stream = stream
        self.min_interval_s = min_interval_s
        self._last = -math.inf
        self._start = time.perf_counter()

    def __call__(self, fraction: float) -> None:
        """Record progress; redraw when enough wall time passed or at the end."""
        now = time.perf_counter()
        if fraction < 1.0 and now - self._last < self.min_interval_s:
            return
        self._last = now
        width = 30
        filled = round(width * fraction)
        elapsed = now - self._start
        self.stream.write(
            f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] {100 * fraction:5.1f} % "
            f"{elapsed:5.1f} s"
        )
        if fraction >= 1.0:
            self.stream.write("\n")
        self.stream.flush()


def _fmt(x: Any, unit: str = "") -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.4g}{unit}"
    return str(x)


def _print_text(summary: dict[str, Any]) -> None:
    _out(
        f"mission {summary['mission']}  controller {summary['controller']}  "
        f"disturbance {'on' if summary['disturbance'] else 'off'}  "
        f"model error {summary['model_error_pct']} %  "
        f"seed {summary['seed']}"
    )
    _out(f"{'dof':>6} {'rmse':>10} {'settle_s':>9} {'band':>5} {'osc p-p':>10} {'ss err':>10}")
    for dof in summary["dofs"]:
        st = summary["settling_time_s"][dof]
        flag = "*" if st["flagged"] else ""
        _out(
            f"{dof:>6} {_fmt(summary['rmse'][dof]):>10} {_fmt(st['time_s']):>9} "
            f"{_fmt(st['band']) + flag:>5} {_fmt(summary['oscillation'][dof]):>10} "
            f"{_fmt(summary['steady_state_error'][dof]):>10}"
        )
    _out(f"rmse total {_fmt(summary['rmse']['total'])}   (* = 5 % band never held, 10 % used)")
    th = summary.get("theta_tilde_norm")
    if th:
        _out(
            f"theta-tilde norm: max {_fmt(th['max'])}, final bound {_fmt(th['final_bound'])}, "
            f"bounded {th['bounded']}"
        )
    sol = summary["solve_time_us"]
    _out(
        f"solve time us: median {_fmt(sol['median'])}, p99 {_fmt(sol['p99'])}; "
        f"wall {summary['wall_s']:.2f} s (x{summary['real_time_factor']:.1f} real time)"
    )


def run(args: argparse.Namespace) -> int:
    """Run the mission and report."""
    from groundstation.missions import load_mission
    from hil.runner import RunOptions, run_mission

    mission = load_mission(args.mission)
    options = RunOptions(
        controller=args.controller,
        disturbance=args.disturbance,
        model_error_pct=args.model_error,
        seed=args.seed,
        duration_s=args.duration,
        theta_tilde=not args.no_theta_tilde,
        tuning=args.tuning,
    )
    progress = None
    if not args.no_progress and sys.stderr.isatty():
        progress = ProgressBar(f"{mission.name}/{args.controller}")
    result = run_mission(mission, options, progress=progress)
    summary = result.to_json()
    if args.plot is not None:
        from hil.paper import plot_run

        for path in plot_run(result, args.plot):
            summary.setdefault("figures", []).append(str(path))
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        _print_text(summary)
    return 0
