"""``oat-firmware``: the simulated onboard controller as a process.

``oat-firmware --link DEV [--baud 57600] --can IFACE:CHANNEL [--params FILE]
(--signing-key FILE | --no-signing) [--sysid N] [--lockstep]`` runs the board on the wall
clock (or, with ``--lockstep``, on the plant's sample clock) until SIGINT or SIGTERM, then
sends neutral outputs on the bus and exits 0. Without a key it refuses to start (exit 2)
unless ``--no-signing`` says so (DESIGN section 5). In lockstep, a peer silent past
``--lockstep-timeout`` is an error (exit 2, neutral outputs sent first).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

from protocol.cli_support import add_verbose_argument, baud_rate, setup_logging
from protocol.errors import OatError

logger = logging.getLogger("firmware_sim.cli")

MAX_IDLE_WAIT_S = 0.01  # longest sleep between ticks (a stop signal is seen within it)


def build_parser() -> argparse.ArgumentParser:
    """The ``oat-firmware`` argument parser."""
    from protocol.canbus import add_can_arguments
    from protocol.signing import add_signing_arguments

    p = argparse.ArgumentParser(prog="oat-firmware", description=__doc__.splitlines()[0])
    p.add_argument(
        "--link",
        required=True,
        metavar="DEV",
        help="GCS link: a serial device (a pty path works) or tcp:/udpin:/udpout: spec",
    )
    p.add_argument("--baud", type=baud_rate, default=57600, help="serial baud rate (default 57600)")
    add_can_arguments(p, default=None)
    p.add_argument(
        "--params",
        type=Path,
        default=None,
        metavar="FILE",
        help="parameter file (.parm, NAME VALUE); created with the defaults when missing",
    )
    add_signing_arguments(p, "GCS link")
    p.add_argument("--sysid", type=int, default=None, metavar="N", help="override SYSID_THISMAV (1..255)")
    p.add_argument(
        "--vehicle",
        type=Path,
        default=None,
        metavar="FILE",
        help="vehicle description TOML (default: the shipped OAT-AUV)",
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="lockstep (DESIGN section 7): the plant's samples are the clock; answer each, and on "
        "control ticks while armed wait for the GCS setpoint answering it",
    )
    p.add_argument("--control-hz", type=float, default=20.0, help="lockstep control rate in Hz (default 20)")
    p.add_argument(
        "--lockstep-timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="lockstep: wall-clock seconds a silent plant or GCS is waited for (default 5)",
    )
    p.add_argument(
        "--lockstep-no-hold",
        action="store_true",
        help="lockstep: answer samples at once before the first arming (default: the first "
        "sample is held, plant time standing still, until the GCS arms: a deterministic "
        "start); for a plant and board without a GCS",
    )
    add_verbose_argument(p)
    return p


def run(args: argparse.Namespace) -> int:
    """Open the link and the bus, run the board until a stop signal, then go neutral."""
    from firmware_sim.board import Board, LockstepConfig
    from firmware_sim.errors import LockstepTimeoutError
    from firmware_sim.params import ParamTable, default_param_specs
    from protocol.canbus import CanNode, bus_from_args
    from protocol.links import ReopeningLink, open_link, reopener_for
    from protocol.signing import SigningConfig, load_key, signing_key_from_args, state_path_for
    from protocol.vehicle import load_vehicle

    key_path = signing_key_from_args(args)  # refuses neither --signing-key nor --no-signing, first
    if args.sysid is not None and not 1 <= args.sysid <= 255:
        raise ValueError(f"--sysid must be in 1..255, got {args.sysid}")
    vehicle = load_vehicle(args.vehicle)
    specs = default_param_specs(vehicle)
    params = ParamTable.open(specs, args.params) if args.params is not None else ParamTable(specs)
    sysid = args.sysid if args.sysid is not None else params.get_int("SYSID_THISMAV")
    signing = None
    if key_path is not None:
        key = load_key(key_path)
        signing = SigningConfig(key=key, state_path=state_path_for(key_path, sysid, 1))
    else:
        logger.warning("--no-signing: the GCS link is unsigned, anyone on the radio can command the board "
                       "(tests only; DESIGN section 5)")  # fmt: skip

    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old_int = signal.signal(signal.SIGINT, on_signal)
    old_term = signal.signal(signal.SIGTERM, on_signal)
    # a board keeps its loop (and its failsafe) when the radio goes away: reads idle, and a serial
    # device is opened again every second (an unplugged USB radio plugged back in)
    link = ReopeningLink(reopener_for(args.link, args.baud), open_link(args.link, args.baud))
    try:
        bus = bus_from_args(args)
    except BaseException:
        link.close()
        raise
    try:
        node = CanNode(bus, vehicle.can_node_ids["board"])
        lockstep = (
            LockstepConfig(args.control_hz, args.lockstep_timeout, hold_until_armed=not args.lockstep_no_hold)
            if args.lockstep
            else None
        )
        board = Board(vehicle, params, link, node, signing=signing, sysid=sysid, lockstep=lockstep)
        t0 = time.monotonic()
        logger.info(
            "oat-firmware: sysid %d, link %s, bus %s, %s%s",
            sysid,
            args.link,
            args.can,
            "signed" if signing else "UNSIGNED",
            ", lockstep" if lockstep else "",
        )
        now = 0.0
        if lockstep is not None:
            try:
                while not stop.is_set():
                    t = board.lockstep_step(should_stop=stop.is_set)
                    now = now if t is None else t
            except LockstepTimeoutError:
                board.shutdown(now)
                raise
            board.shutdown(now)
        else:
            while not stop.is_set():
                now = time.monotonic() - t0
                board.tick(now)
                wait = board.next_due_s() - (time.monotonic() - t0)
                if wait > 0.0:
                    # idle: wait on the GCS link and the bus together, so a setpoint goes to the
                    # bus and a sensor sample to the link on arrival
                    board.wait_io(min(wait, MAX_IDLE_WAIT_S), lambda: time.monotonic() - t0)
            board.shutdown(time.monotonic() - t0)
        st = board.stats
        logger.info(
            "stopped: link dropped %d, setpoints %d accepted / %d refused / %d carried on, overruns %d",
            st.link_dropped,
            st.setpoints_accepted,
            st.setpoints_refused,
            st.setpoints_coasted,
            st.scheduler.overruns,
        )
    finally:
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
        bus.shutdown()
        link.close()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``oat-firmware``."""
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    try:
        return run(args)
    except (OatError, ValueError, OSError) as err:
        print(f"oat-firmware: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
