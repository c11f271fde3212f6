"""``oat-hil up``: the whole split system (plant, oat-firmware, oat-gcs) as three processes, virtual links."""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from pathlib import Path
from types import FrameType
from typing import Any

from hil.cli_types import milliseconds, probability
from protocol.cli_support import baud_rate

HELP = "the whole split system as three processes over virtual links: plant, oat-firmware, oat-gcs"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``oat-hil up``."""
    parser.add_argument("--mission", default="helix", metavar="NAME_OR_FILE", help="mission (default: helix)")
    parser.add_argument("--controller", default="ffampc", choices=("ffampc", "mpc", "pid"))
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="mission seconds")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="lockstep", action="store_true", help="the plant is the clock")
    mode.add_argument("--realtime", dest="lockstep", action="store_false", help="wall clock (default)")
    parser.set_defaults(lockstep=False)
    parser.add_argument("--baud", type=baud_rate, default=57600, help="radio baud rate (default 57600)")
    parser.add_argument("--no-pacing", action="store_true", help="radio at full speed (no baud emulation)")
    g = parser.add_argument_group("wireless-link impairments (oat-hil vlink's)")
    g.add_argument("--latency-ms", type=milliseconds, default=0.0, help="one-way delay in ms")
    g.add_argument("--jitter-ms", type=milliseconds, default=0.0, help="extra delay uniform in [0, Y] ms")
    g.add_argument(
        "--loss", type=probability, default=0.0, help="probability a block of the byte stream is lost"
    )
    g.add_argument("--loss-block", type=int, default=1, metavar="BYTES", help="lost block size (default 1)")
    g.add_argument(
        "--loss-unit",
        choices=("block", "mavlink"),  # = hil.vlink.LOSS_UNITS
        default="block",
        help="what --loss loses: blocks of --loss-block bytes (default) or whole MAVLink frames",
    )
    g.add_argument("--ber", type=probability, default=0.0, help="bit error rate")
    g.add_argument(
        "--impair",
        choices=("both", "uplink", "downlink"),  # = hil.launcher.IMPAIRED_DIRECTIONS
        default="both",
        help="which way the impairments apply: both (default), uplink (GCS -> board) or downlink "
        "(board -> GCS); the baud pacing applies both ways",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the plant and the link (default 0)")
    parser.add_argument(
        "--log-dir", type=Path, default=None, metavar="DIR", help="default runs/up-<UTC time>-<mission>"
    )
    parser.add_argument("--timeout", type=float, default=None, metavar="S", help="wall-clock limit")
    parser.add_argument("--no-signing", action="store_true", help="unsigned MAVLink (tests only)")
    parser.add_argument("--no-camera", action="store_true", help="no pool camera fixes")
    parser.add_argument("--no-plot", action="store_true", help="skip the plots")
    parser.add_argument(
        "--relay-links",
        action="store_true",
        help="relay the bus (and a clean radio) through vlink null-modems instead of direct pty pairs",
    )
    parser.add_argument(
        "--cpu-pinning",
        choices=("auto", "off"),  # = hil.launcher.CPU_PINNING_MODES
        default="auto",
        help="auto (default): in lockstep, with two or more CPUs, oat-firmware on one CPU and the plant "
        "and oat-gcs on another (the chain runs faster on warm caches); off: the scheduler's choice. "
        "Real-time runs are never pinned",
    )
    parser.add_argument(
        "--gcs-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="one more argument for oat-gcs, repeatable (e.g. --gcs-arg=--predict)",
    )
    parser.add_argument(
        "--plant-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="one more argument for oat-hil plant, repeatable (e.g. --plant-arg=--no-speculation)",
    )
    parser.add_argument("--json", action="store_true", help="only the summary, as JSON, on stdout")


def _fmt(x: Any, spec: str) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def run(args: argparse.Namespace) -> int:
    """Run the split system once; print and write the summary."""
    from hil.launcher import Progress, UpConfig, check_run_inputs, run_up

    log_dir = args.log_dir
    if log_dir is None:
        stem = Path(args.mission).stem
        log_dir = Path("runs") / f"up-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}-{stem}"
    config = UpConfig(
        log_dir=log_dir,
        mission=args.mission,
        controller=args.controller,
        duration_s=args.duration,
        lockstep=args.lockstep,
        baud=args.baud,
        pacing=not args.no_pacing,
        latency_s=args.latency_ms / 1000.0,
        jitter_s=args.jitter_ms / 1000.0,
        loss=args.loss,
        loss_block_bytes=args.loss_block,
        loss_unit=args.loss_unit,
        ber=args.ber,
        impaired_direction=args.impair,
        seed=args.seed,
        signing=not args.no_signing,
        camera=not args.no_camera,
        timeout_s=args.timeout,
        plot=not args.no_plot,
        relay_links=args.relay_links,
        cpu_pinning=args.cpu_pinning,
        gcs_args=tuple(args.gcs_arg),
        plant_args=tuple(args.plant_arg),
    )
    check_run_inputs(config)  # refused before the banner (run_up checks again: the API's callers)
    tty = sys.stderr.isatty()
    if not args.json:
        print(f"oat-hil up: {args.mission} / {args.controller}, logs in {log_dir}", file=sys.stderr)

    def show(p: Progress) -> None:
        line = (
            f"\r  t {p.mission_t_s:6.1f} s  rtf {_fmt(p.realtime_factor, '4.2f')}  "
            f"err {_fmt(p.tracking_error, '6.3f')}  setpoints {p.setpoints_sent}  "
            f"lost {p.lost}  crc {p.crc_errors} "
        )
        sys.stderr.write(line)
        sys.stderr.flush()

    def on_term(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt  # the launcher's cleanup path: children and links are stopped

    old = {sig: signal.signal(sig, on_term) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        summary = run_up(config, progress=show if tty else None)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    if tty:
        sys.stderr.write("\n")
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True))
    else:
        rmse = summary.get("rmse") or {}
        cells = " ".join(f"{k}={v:.4f}" for k, v in rmse.items() if v is not None)
        print(f"rmse (truth): {cells or 'n/a'}")
        print(
            f"wall {_fmt(summary.get('wall_s'), '.1f')} s, plant {_fmt(summary.get('sim_s'), '.1f')} s, "
            f"real-time factor {_fmt(summary.get('realtime_factor'), '.2f')}; "
            f"gcs: {summary.get('gcs_reason')}; exit codes {summary.get('exit_codes')}"
        )
        codec = (summary.get("link") or {}).get("gcs_codec") or {}
        print(
            f"link: rx {codec.get('rx_packets')} / tx {codec.get('tx_packets')} packets, "
            f"lost {codec.get('lost')}, crc errors {codec.get('crc_errors')}"
        )
        print(f"summary: {Path(log_dir) / 'summary.json'}; tlog: {summary.get('tlog')}")
    if summary.get("error") == "interrupted":
        return 130
    if summary.get("error") is not None:
        print(f"oat-hil up: error: {summary['error']}", file=sys.stderr)
        return 2
    return int(summary.get("gcs_exit_code") or 0)
