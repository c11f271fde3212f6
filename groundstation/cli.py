"""``oat-gcs``: the ground station against a real or simulated board.

``oat-gcs --connect DEV_OR_URL [--baud N] --mission NAME_OR_FILE [--controller C]
[--rate HZ] [--camera URL] [--run-dir DIR] (--signing-key FILE | --no-signing) [--param NAME=VALUE ...]``
waits for the board, checks its parameters, arms, runs the mission, then commands
neutral and disarms. Exit 0 on success, 2 on an error before or during the run,
3 when the link is lost, 130 on Ctrl-C; the run directory is written in every case
except a refused start (no ``--signing-key`` and no ``--no-signing``: exit 2, DESIGN section 5).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

from groundstation.config import TUNINGS
from protocol.cli_support import add_verbose_argument, baud_rate, setup_logging
from protocol.errors import OatError

_log = logging.getLogger("groundstation.cli")


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    try:
        return name.strip().upper(), float(value)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{name}: {value!r} is not a number") from err


def build_parser() -> argparse.ArgumentParser:
    """The ``oat-gcs`` argument parser."""
    from protocol.signing import add_signing_arguments

    p = argparse.ArgumentParser(prog="oat-gcs", description=__doc__.splitlines()[0])
    p.add_argument(
        "--connect",
        required=True,
        metavar="DEV_OR_URL",
        help="board link: a serial device (a pty path works) or a tcp:/udpin:/udpout: spec",
    )
    p.add_argument("--baud", type=baud_rate, default=57600, help="serial baud rate (default 57600)")
    p.add_argument(
        "--mission",
        default="sine",
        metavar="NAME_OR_FILE",
        help="built-in mission name or a mission TOML/JSON file (default: sine)",
    )
    p.add_argument("--controller", default="ffampc", choices=("ffampc", "mpc", "pid"))
    p.add_argument(
        "--rate",
        type=float,
        default=None,
        metavar="HZ",
        help="control rate (default: the mission's, 20 Hz for the built-ins)",
    )
    p.add_argument("--duration", type=float, default=None, metavar="S", help="override the mission duration")
    p.add_argument(
        "--vision",
        "--camera",
        dest="camera",
        default=None,
        metavar="URL",
        help="pool camera link, e.g. udpin:127.0.0.1:14560 (ATT_POS_MOCAP / VISION_POSITION_ESTIMATE)",
    )
    p.add_argument(
        "--log-dir",
        "--run-dir",
        dest="run_dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="where the .tlog, run log and summary go (default: runs/<UTC time>-<mission>)",
    )
    p.add_argument("--sysid", type=int, default=255, help="our MAVLink system id (default 255)")
    p.add_argument("--target-system", type=int, default=1, help="the board's system id (default 1)")
    add_signing_arguments(p, "board link")
    p.add_argument("--vehicle", type=Path, default=None, metavar="FILE", help="vehicle description TOML")
    p.add_argument(
        "--param",
        type=_param,
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="set a board parameter before arming (repeatable)",
    )
    p.add_argument(
        "--heartbeat-timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="how long to wait for the board's first HEARTBEAT (default 10 s)",
    )
    p.add_argument(
        "--link-timeout",
        type=float,
        default=3.0,
        metavar="S",
        help="silence of the board's sensor stream that ends a run as link loss (default 3 s)",
    )
    p.add_argument(
        "--heartbeat-loss",
        type=float,
        default=5.0,
        metavar="S",
        help="the board's HEARTBEATs missing this long (its data still arriving) end a run "
        "(default 5 s: five missed 1 Hz beats, the RF-link norm; never below --link-timeout)",
    )
    p.add_argument(
        "--command-timeout",
        type=float,
        default=1.0,
        metavar="S",
        help="wait for each answer to a parameter read or set or a command (default 1 s)",
    )
    p.add_argument(
        "--command-retries",
        type=int,
        default=5,
        metavar="N",
        help="tries of each parameter read or set and command before giving up (default 5; "
        "a lossy radio loses requests and answers)",
    )
    p.add_argument(
        "--ready-timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="how long to wait for the estimator (sensors, surface pressure, camera)",
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="DESIGN section 7: answer every control tick of a board run with --lockstep "
        "(the plant is the clock)",
    )
    p.add_argument(
        "--lockstep-timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="lockstep: wall-clock seconds without a sample from the board that end the run",
    )
    p.add_argument(
        "--camera-rate",
        type=float,
        default=20.0,
        metavar="HZ",
        help="lockstep with --camera: the camera's rate on plant time, to know which control ticks "
        "have a fix to wait for (default 20, the plant's)",
    )
    p.add_argument(
        "--timer-driven",
        action="store_true",
        help="real time: run control steps on the fixed-rate timer only (default: on each SCALED_IMU "
        "arrival, the timer as fallback)",
    )
    p.add_argument(
        "--predict",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="real time: give the controller the state (and reference) at the instant its setpoint "
        "takes effect, the downlink measured with TIMESYNC (default off: no gain measured, see "
        "docs/groundstation.md; lockstep never needs it)",
    )
    p.add_argument(
        "--adapt-skip-slew",
        action="store_true",
        help="the adaptive law skips the periods a servo was slew-limited, as the offline runner "
        "(measured worse over the wire, see docs/groundstation.md)",
    )
    p.add_argument(
        "--stale-step",
        choices=("held", "extrapolated"),
        default="extrapolated",
        help="real time: a control step with no IMU sample since the one before (lost on the radio) "
        "gets the last two states fed to the controller carried one period on (extrapolated, default) "
        "or the estimator's last state (held); see docs/groundstation.md",
    )
    p.add_argument(
        "--tuning",
        choices=TUNINGS,
        default="estimated-state",
        help="controller tuning: the controller file's [estimated_state] overrides, made for the "
        "estimated state this process controls on (default), or the plain file (the offline "
        "runner's true-state tuning); see docs/controller.md",
    )
    p.add_argument("--no-status", action="store_true", help="no live status line on stderr")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    add_verbose_argument(p)
    return p  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``oat-gcs``."""
    os.environ.setdefault("MAVLINK20", "1")  # DESIGN section 12, before anything imports mavutil
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    from groundstation.loop import EXIT_ERROR, GcsOptions, run_gcs
    from protocol.signing import signing_key_from_args

    try:
        signing_key = signing_key_from_args(args)  # before the run directory exists: nothing to log yet
    except OatError as err:
        print(f"oat-gcs: error: {err}", file=sys.stderr)
        return EXIT_ERROR
    run_dir = args.run_dir
    if run_dir is None:
        stem = Path(args.mission).stem
        run_dir = Path("runs") / f"{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}-{stem}"
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old_int = signal.signal(signal.SIGINT, on_signal)
    old_term = signal.signal(signal.SIGTERM, on_signal)
    try:
        options = GcsOptions(
            connect=args.connect,
            run_dir=run_dir,
            mission=args.mission,
            controller=args.controller,
            baud=args.baud,
            rate_hz=args.rate,
            duration_s=args.duration,
            camera=args.camera,
            sysid=args.sysid,
            target_system=args.target_system,
            signing_key=signing_key,
            vehicle_path=args.vehicle,
            params=dict(args.param),
            heartbeat_timeout_s=args.heartbeat_timeout,
            link_timeout_s=args.link_timeout,
            heartbeat_loss_s=args.heartbeat_loss,
            ready_timeout_s=args.ready_timeout,
            command_timeout_s=args.command_timeout,
            command_retries=args.command_retries,
            status=not args.no_status,
            lockstep=args.lockstep,
            predict=args.predict,
            lockstep_timeout_s=args.lockstep_timeout,
            camera_rate_hz=args.camera_rate,
            event_driven=not args.timer_driven,
            skip_slew_limited=args.adapt_skip_slew,
            tuning=args.tuning,
            stale_step=args.stale_step,
        )
        result = run_gcs(options, stop=stop)
    except (OatError, OSError, ValueError) as err:
        print(f"oat-gcs: error: {err}", file=sys.stderr)
        return EXIT_ERROR
    finally:
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
    if args.json:
        print(json.dumps(result.summary, indent=2, sort_keys=True))
    if result.exit_code != 0:
        print(f"oat-gcs: {result.reason} (logs in {result.run_dir})", file=sys.stderr)
    else:
        print(f"oat-gcs: {result.reason}; logs in {result.run_dir}", file=sys.stderr)
    return result.exit_code


if __name__ == "__main__":
    sys.exit(main())
