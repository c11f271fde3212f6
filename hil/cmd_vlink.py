"""``oat-hil vlink``: a virtual null-modem between two pty devices, like socat, with impairments."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from dataclasses import asdict
from pathlib import Path
from types import FrameType

from hil.cli_types import milliseconds, probability
from hil.errors import VlinkError

HELP = "virtual null-modem: two linked pty devices with baud pacing, latency, loss and bit errors"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``oat-hil vlink``."""
    parser.add_argument(
        "--baud",
        type=int,
        default=57600,
        help="emulated baud rate, 10 bits a byte (default 57600; 0: no pacing)",
    )
    parser.add_argument("--no-pacing", action="store_true", help="relay at full speed (same as --baud 0)")
    parser.add_argument("--latency-ms", type=milliseconds, default=0.0, help="fixed one-way delay in ms")
    parser.add_argument(
        "--jitter-ms", type=milliseconds, default=0.0, help="extra delay uniform in [0, Y] ms per chunk"
    )
    parser.add_argument(
        "--loss", type=probability, default=0.0, help="probability a block of the stream is lost"
    )
    parser.add_argument(
        "--loss-block",
        type=int,
        default=1,
        metavar="BYTES",
        help="size of the lost blocks (default 1: per byte)",
    )
    parser.add_argument(
        "--loss-unit",
        choices=("block", "mavlink"),  # = hil.vlink.LOSS_UNITS
        default="block",
        help="what --loss loses: blocks of --loss-block stream bytes (default), or whole MAVLink "
        "frames (a SiK radio with MAVLink framing)",
    )
    parser.add_argument(
        "--ber", type=probability, default=0.0, help="bit error rate: probability each bit is flipped"
    )
    parser.add_argument("--seed", type=int, default=None, help="seed of the loss, bit-error and jitter draws")
    parser.add_argument(
        "--link-a", type=Path, default=None, help="make a symlink PATH to device A (socat link=)"
    )
    parser.add_argument("--link-b", type=Path, default=None, help="make a symlink PATH to device B")
    parser.add_argument(
        "--paths-file", type=Path, default=None, help='write {"a": ..., "b": ..., "pid": ...} as JSON here'
    )
    parser.add_argument("--json", action="store_true", help="machine-readable output on stdout")


def _emit(text: str) -> None:
    # A CLI module's output; sys.stdout directly because ruff's T20 exemption in
    # pyproject.toml covers cli.py / *_cli.py but not hil/cmd_*.py (not my file).
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def _write_paths_file(path: Path, content: dict[str, object]) -> None:
    # Atomic: a script polling for the file never reads half of it.
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(content) + "\n", encoding="utf-8")
        os.replace(tmp, path)
    except OSError as err:
        raise VlinkError(f"cannot write --paths-file {path}: {err.strerror}") from err


def run(args: argparse.Namespace) -> int:
    """Run the null-modem until SIGINT or SIGTERM, then print its statistics."""
    from hil.vlink import Impairments, VirtualNullModem

    imp = Impairments(
        baud=0 if args.no_pacing else args.baud,
        latency_s=args.latency_ms / 1000.0,
        jitter_s=args.jitter_ms / 1000.0,
        loss=args.loss,
        ber=args.ber,
        loss_block_bytes=args.loss_block,
        loss_unit=args.loss_unit,
    )
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old = {signum: signal.signal(signum, on_signal) for signum in (signal.SIGINT, signal.SIGTERM)}
    modem = VirtualNullModem(imp, seed=args.seed, link_a=args.link_a, link_b=args.link_b)
    wrote_paths_file = False
    try:
        modem.start()
        a, b = modem.paths
        info: dict[str, object] = {
            "a": a,
            "b": b,
            "pty_a": modem.path_a,
            "pty_b": modem.path_b,
            "pid": os.getpid(),
            "impairments": asdict(imp),
        }
        if args.json:
            _emit(json.dumps(info))
        else:
            _emit(f"vlink a: {a}\nvlink b: {b}")
        if args.paths_file is not None:
            _write_paths_file(args.paths_file, info)
            wrote_paths_file = True
        while not stop.wait(0.5):
            modem.check()
    finally:
        modem.stop()
        for signum, handler in old.items():
            signal.signal(signum, handler)
        if wrote_paths_file:
            args.paths_file.unlink(missing_ok=True)
    stats = {name: asdict(s) for name, s in modem.stats().items()}
    if args.json:
        _emit(json.dumps({"stats": stats}))
    else:
        for name, counters in stats.items():
            fields = " ".join(f"{k}={v}" for k, v in counters.items())
            _emit(f"vlink {name}: {fields}")
    return 0
